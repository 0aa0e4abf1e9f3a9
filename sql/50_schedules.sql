-- Precomputed schedules: per vehicle, problem, origin segment and hour, the origin's EV fraction
-- x(E) for remaining energy E: x = clamp((E - a_kwh) / e_kwh, 0, 1) (Problems 1/3; x = 1 when
-- e_kwh = 0) or piecewise-linear breakpoints [[E, x], ...] (Problem 2).
CREATE TABLE IF NOT EXISTS schedules (
    vehicle_id   VARCHAR NOT NULL,
    problem      VARCHAR NOT NULL,
    origin_segment_id VARCHAR NOT NULL,
    hour         INTEGER NOT NULL,
    a_kwh        DOUBLE,               -- expected energy of the segments ranked above the origin
    e_kwh        DOUBLE,               -- the denominator: expected energy of the origin's tie group
    breakpoints  DOUBLE[][],           -- Problem 2: [[E, x], ...]
    run_id       BIGINT,
    PRIMARY KEY (vehicle_id, problem, origin_segment_id, hour)
);
-- Added by the planner (older databases get them here too).
ALTER TABLE schedules ADD COLUMN IF NOT EXISTS origin_energy_kwh DOUBLE;   -- the origin's own mean/max kWh
ALTER TABLE schedules ADD COLUMN IF NOT EXISTS energy VARCHAR;             -- mean (Average-) | max (Max-Forecast)
ALTER TABLE schedules ADD COLUMN IF NOT EXISTS density_missing BOOLEAN;    -- origin had no density that hour (0 used)
ALTER TABLE schedules ADD COLUMN IF NOT EXISTS inputs JSON;                -- lineage: what the plan was made from
