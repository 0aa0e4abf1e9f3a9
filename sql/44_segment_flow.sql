-- Relative traffic flow f_s per segment and hour of day (Problem 3): the segment's vehicle count
-- divided by the mean count of the segments with traffic in that hour (1 = an average road).
-- source: fleet (matched trips of all vehicles) | edgedata (SUMO counts; takes precedence).
CREATE TABLE IF NOT EXISTS segment_flow (
    segment_id   VARCHAR NOT NULL,
    hour         INTEGER NOT NULL,
    flow         DOUBLE NOT NULL,
    source       VARCHAR,
    PRIMARY KEY (segment_id, hour)
);
