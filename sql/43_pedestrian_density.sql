-- Pedestrian density d_s per segment and hour (hour 0-23, or hour of week 0-167 with how='week').
CREATE TABLE IF NOT EXISTS pedestrian_density (
    segment_id   VARCHAR NOT NULL,
    hour         INTEGER NOT NULL,
    persons      DOUBLE NOT NULL,
    source       VARCHAR,
    PRIMARY KEY (segment_id, hour)
);
