-- Relative traffic flow f_s per segment (Problem 3).
CREATE TABLE IF NOT EXISTS segment_flow (
    segment_id   VARCHAR NOT NULL,
    hour         INTEGER NOT NULL,
    flow         DOUBLE NOT NULL,
    source       VARCHAR,
    PRIMARY KEY (segment_id, hour)
);
