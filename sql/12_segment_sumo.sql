-- Mapping segment <-> SUMO edge of the netconvert-built net of the same OSM.
CREATE TABLE IF NOT EXISTS segment_sumo (
    segment_id   VARCHAR NOT NULL,
    sumo_edge_id VARCHAR NOT NULL,
    overlap_m    DOUBLE,              -- length of the segment covered by this edge
    PRIMARY KEY (segment_id, sumo_edge_id)
);
-- Position ranges both ways (added by the network stage): this segment's [seg_start_m, seg_end_m]
-- (segment metres) lies on [edge_start_m, edge_end_m] of the SUMO edge (lane-length metres, as
-- traci.vehicle.getLanePosition reports them).
ALTER TABLE segment_sumo ADD COLUMN IF NOT EXISTS seg_start_m DOUBLE;
ALTER TABLE segment_sumo ADD COLUMN IF NOT EXISTS seg_end_m DOUBLE;
ALTER TABLE segment_sumo ADD COLUMN IF NOT EXISTS edge_start_m DOUBLE;
ALTER TABLE segment_sumo ADD COLUMN IF NOT EXISTS edge_end_m DOUBLE;
ALTER TABLE segment_sumo ADD COLUMN IF NOT EXISTS mean_dist_m DOUBLE;    -- mean distance segment <-> lane (m)
ALTER TABLE segment_sumo ADD COLUMN IF NOT EXISTS way_match BOOLEAN;     -- matched through a shared OSM way id
