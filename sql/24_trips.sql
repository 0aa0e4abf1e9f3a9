-- A vehicle's stream split into trips (time gap, ignition off, or a file's own trip number).
-- matched goes back to FALSE whenever a trip's points change (re-split after new files).
CREATE TABLE IF NOT EXISTS trips (
    vehicle_id   VARCHAR NOT NULL,
    trip_id      VARCHAR NOT NULL,
    t_start      TIMESTAMPTZ NOT NULL,
    t_end        TIMESTAMPTZ NOT NULL,
    n_points     BIGINT,
    short        BOOLEAN,
    matched      BOOLEAN DEFAULT FALSE,
    split_reason VARCHAR,
    PRIMARY KEY (vehicle_id, trip_id)
);
ALTER TABLE trips ADD COLUMN IF NOT EXISTS split_reason VARCHAR;
