-- Pedestrian density d_s per segment and hour of day (0-23): persons per hour along the segment,
-- the mean over all days with a reading. The hour-of-week profile is in pedestrian_density_week.
-- source: footfall | edgedata | csv | osm (the OpenStreetMap proxy, pipeline/mine/density_osm.py).
-- A segment with no row has no estimate (unknown, not zero).
CREATE TABLE IF NOT EXISTS pedestrian_density (
    segment_id   VARCHAR NOT NULL,
    hour         INTEGER NOT NULL,
    persons      DOUBLE NOT NULL,
    source       VARCHAR,
    PRIMARY KEY (segment_id, hour)
);
