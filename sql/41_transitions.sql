-- Markov model: transition counts between consecutive segments (context of order k).
CREATE TABLE IF NOT EXISTS transitions (
    vehicle_id       VARCHAR NOT NULL,
    context          VARCHAR[],          -- the k-1 segments before from_segment_id (empty for order 1)
    from_segment_id  VARCHAR NOT NULL,
    to_segment_id    VARCHAR NOT NULL,   -- '' = trip ended here
    count            BIGINT NOT NULL
);
