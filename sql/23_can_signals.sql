-- Decoded vehicle signals on a regular 1 Hz grid (whole seconds, same clock as GPS); NULL
-- where a quantity is not in the signal map. source: can | obd | ved.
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
    file_sha256     VARCHAR,
    rpm             DOUBLE,
    ignition_on     BOOLEAN,
    trip_id         VARCHAR,
    source          VARCHAR
);
ALTER TABLE can_signals ADD COLUMN IF NOT EXISTS rpm DOUBLE;
ALTER TABLE can_signals ADD COLUMN IF NOT EXISTS ignition_on BOOLEAN;
ALTER TABLE can_signals ADD COLUMN IF NOT EXISTS trip_id VARCHAR;
ALTER TABLE can_signals ADD COLUMN IF NOT EXISTS source VARCHAR;
