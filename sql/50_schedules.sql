-- Precomputed schedules: per vehicle, problem, origin segment and hour, x_origin(E) as
-- clamp((E - a) / e, 0, 1) (Problems 1/3) or piecewise-linear breakpoints (Problem 2).
CREATE TABLE IF NOT EXISTS schedules (
    vehicle_id   VARCHAR NOT NULL,
    problem      VARCHAR NOT NULL,
    origin_segment_id VARCHAR NOT NULL,
    hour         INTEGER NOT NULL,
    a_kwh        DOUBLE,               -- expected energy of the segments ranked above the origin
    e_kwh        DOUBLE,               -- the origin's own energy
    breakpoints  DOUBLE[][],           -- Problem 2: [[E, x], ...]
    run_id       BIGINT,
    PRIMARY KEY (vehicle_id, problem, origin_segment_id, hour)
);
