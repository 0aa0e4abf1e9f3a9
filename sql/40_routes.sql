-- Route store per vehicle: distinct driven segment sequences with counts (bounded capacity).
CREATE TABLE IF NOT EXISTS routes (
    vehicle_id   VARCHAR NOT NULL,
    route_id     VARCHAR NOT NULL,
    segments     VARCHAR[] NOT NULL,
    count        BIGINT NOT NULL,
    last_seen    TIMESTAMPTZ,
    PRIMARY KEY (vehicle_id, route_id)
);
