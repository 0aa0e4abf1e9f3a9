-- A vehicle's stream split into trips (time gap or ignition off).
CREATE TABLE IF NOT EXISTS trips (
    vehicle_id   VARCHAR NOT NULL,
    trip_id      VARCHAR NOT NULL,
    t_start      TIMESTAMPTZ NOT NULL,
    t_end        TIMESTAMPTZ NOT NULL,
    n_points     BIGINT,
    short        BOOLEAN,
    matched      BOOLEAN DEFAULT FALSE,
    PRIMARY KEY (vehicle_id, trip_id)
);
