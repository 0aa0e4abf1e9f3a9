-- Petrol-mode exhaust per segment traversal, per vehicle: what driving the segment electric
-- avoids. fuel_ml from the CAN fuel rate (fuel_source 'can') or the emission model ('model');
-- NOx from SUMO's HBEFA4 PHEV petrol class on the traversal's speed trace (nox_source).
-- source: observed (n petrol traversals) | model (length x median per metre, n = 0).
CREATE TABLE IF NOT EXISTS segment_exhaust (
    vehicle_id   VARCHAR NOT NULL,
    segment_id   VARCHAR NOT NULL,
    n            BIGINT NOT NULL,
    fuel_ml      DOUBLE,
    nox_mg       DOUBLE,
    nox_mg_max   DOUBLE,
    fuel_source  VARCHAR,
    nox_source   VARCHAR,
    source       VARCHAR,
    PRIMARY KEY (vehicle_id, segment_id)
);
