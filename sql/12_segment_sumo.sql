-- Mapping segment <-> SUMO edge of the netconvert-built net of the same OSM.
CREATE TABLE IF NOT EXISTS segment_sumo (
    segment_id   VARCHAR NOT NULL,
    sumo_edge_id VARCHAR NOT NULL,
    overlap_m    DOUBLE,              -- length of the segment covered by this edge
    PRIMARY KEY (segment_id, sumo_edge_id)
);
