-- Clean GPS fixes, one row per fix; (vehicle_id, t) is unique (a second fix at the same
-- time is quarantined as a duplicate). source_trip: the trip number a file gave (VED).
CREATE TABLE IF NOT EXISTS gps_points (
    vehicle_id   VARCHAR NOT NULL,
    t            TIMESTAMPTZ NOT NULL,
    lat          DOUBLE NOT NULL,
    lon          DOUBLE NOT NULL,
    speed_kmh    DOUBLE,
    trip_id      VARCHAR,
    file_sha256  VARCHAR,
    row_number   BIGINT,
    source_trip  VARCHAR
);
ALTER TABLE gps_points ADD COLUMN IF NOT EXISTS source_trip VARCHAR;
