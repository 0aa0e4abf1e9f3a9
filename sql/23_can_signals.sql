-- Decoded vehicle signals on a regular time grid; NULL where a quantity is not in the signal map.
CREATE TABLE IF NOT EXISTS can_signals (
    vehicle_id      VARCHAR NOT NULL,
    t               TIMESTAMPTZ NOT NULL,
    speed_kmh       DOUBLE,
    engine_running  BOOLEAN,
    hv_current_a    DOUBLE,
    hv_voltage_v    DOUBLE,
    soc_pct         DOUBLE,
    fuel_rate_lph   DOUBLE,
    hv_power_kw     DOUBLE,
    ev_mode         BOOLEAN,
    file_sha256     VARCHAR
);
