-- Which segment may follow which (no U-turn onto the reverse twin except at dead ends).
CREATE TABLE IF NOT EXISTS segment_successors (
    segment_id       VARCHAR NOT NULL,
    next_segment_id  VARCHAR NOT NULL,
    PRIMARY KEY (segment_id, next_segment_id)
);
