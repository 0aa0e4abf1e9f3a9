-- Precomputed schedules: per vehicle, problem, origin segment and hour, the origin's EV fraction
-- x(E) for remaining energy E, for every problem: x = clamp((E - a_kwh) / e_kwh, 0, 1), x = 1 when
-- e_kwh = 0 (Problem 2 rows also hold the same function as breakpoints [[E, x], ...]).
CREATE TABLE IF NOT EXISTS schedules (
    vehicle_id   VARCHAR NOT NULL,
    problem      VARCHAR NOT NULL,
    origin_segment_id VARCHAR NOT NULL,
    hour         INTEGER NOT NULL,
    a_kwh        DOUBLE,               -- P1/P3: expected energy of the segments ranked above the origin; P2: budget the rest gets first
    e_kwh        DOUBLE,               -- the denominator: P1/P3 expected energy of the origin's tie group; P2 the origin's kWh
    breakpoints  DOUBLE[][],           -- Problem 2: [[E, x], ...] (same function as a/e)
    run_id       BIGINT,
    PRIMARY KEY (vehicle_id, problem, origin_segment_id, hour)
);
-- Added by the planner (older databases get them here too).
ALTER TABLE schedules ADD COLUMN IF NOT EXISTS origin_energy_kwh DOUBLE;   -- the origin's own mean/max kWh
ALTER TABLE schedules ADD COLUMN IF NOT EXISTS energy VARCHAR;             -- mean (Average-) | max (Max-Forecast)
ALTER TABLE schedules ADD COLUMN IF NOT EXISTS density_missing BOOLEAN;    -- origin had no density that hour (0 used)
ALTER TABLE schedules ADD COLUMN IF NOT EXISTS inputs JSON;                -- lineage: what the plan was made from
