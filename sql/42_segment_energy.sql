-- Electric energy per segment traversal statistics, per vehicle.
CREATE TABLE IF NOT EXISTS segment_energy (
    vehicle_id   VARCHAR NOT NULL,
    segment_id   VARCHAR NOT NULL,
    n            BIGINT NOT NULL,
    mean_kwh     DOUBLE,
    max_kwh      DOUBLE,
    p90_kwh      DOUBLE,
    std_kwh      DOUBLE,
    source       VARCHAR,             -- observed | model
    PRIMARY KEY (vehicle_id, segment_id)
);
