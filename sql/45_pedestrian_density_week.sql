-- Hour-of-week profile of d_s: how = day_of_week * 24 + hour, Monday 00:00-00:59 = 0 ... Sunday 23:00 = 167.
-- Same units and sources as pedestrian_density (whose hour 0-23 is the mean over the week's days).
CREATE TABLE IF NOT EXISTS pedestrian_density_week (
    segment_id   VARCHAR NOT NULL,
    how          INTEGER NOT NULL,
    persons      DOUBLE NOT NULL,
    source       VARCHAR,
    PRIMARY KEY (segment_id, how)
);
