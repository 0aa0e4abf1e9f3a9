-- Clean GPS fixes, one row per fix.
CREATE TABLE IF NOT EXISTS gps_points (
    vehicle_id   VARCHAR NOT NULL,
    t            TIMESTAMPTZ NOT NULL,
    lat          DOUBLE NOT NULL,
    lon          DOUBLE NOT NULL,
    speed_kmh    DOUBLE,
    trip_id      VARCHAR,
    file_sha256  VARCHAR,
    row_number   BIGINT
);
