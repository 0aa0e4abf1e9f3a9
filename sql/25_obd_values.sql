-- Every decoded OBD-II PID value as polled (long form); the mapped quantities also go to
-- can_signals on the 1 Hz grid.
CREATE TABLE IF NOT EXISTS obd_values (
    vehicle_id   VARCHAR NOT NULL,
    t            TIMESTAMPTZ NOT NULL,
    header       VARCHAR,
    mode_pid     VARCHAR,
    name         VARCHAR,
    short_name   VARCHAR,
    value        DOUBLE,
    unit         VARCHAR,
    file_sha256  VARCHAR,
    row_number   BIGINT
);
