-- Validation (kerb validate): one row per held-out trip and strategy, replayed in SUMO with
-- pedestrians. Energies in kWh, exhaust in g, exposures in mg NOx x persons. A rerun for a
-- vehicle replaces its rows; run_id is the runs row that wrote them.
CREATE TABLE IF NOT EXISTS validation (
    run_id               BIGINT,
    vehicle_id           VARCHAR NOT NULL,
    trip_id              VARCHAR NOT NULL,
    strategy             VARCHAR NOT NULL,
    hour                 INTEGER,
    budget_kwh           DOUBLE,
    energy_used_kwh      DOUBLE,
    overrun              BOOLEAN,
    overrun_kwh          DOUBLE,
    clean_air            DOUBLE,      -- sum d_s x_s (planned x, the paper's clean-air factor)
    clean_air_realised   DOUBLE,      -- sum d_s (EV metres / metres driven on s)
    objective_realised   DOUBLE,      -- sum d_s x EV kWh used on s
    co2_g                DOUBLE,
    nox_g                DOUBLE,
    pmx_g                DOUBLE,
    exposure_nox_density DOUBLE,      -- sum over segments NOx mg x d_s (persons/h)
    exposure_nox_sumo    DOUBLE,      -- sum over steps NOx mg x SUMO walkers on the edge
    ev_share_m           DOUBLE,
    distance_m           DOUBLE,
    duration_s           DOUBLE,
    segments             INTEGER,
    replans              INTEGER,
    walkers              INTEGER,
    arrived              BOOLEAN,
    teleported           BOOLEAN,
    wall_s               DOUBLE,
    error                VARCHAR,
    guard_cut            BOOLEAN,     -- the budget guard switched to petrol (the plan would have overrun)
    guard_cut_t          DOUBLE,      -- when (simulation s)
    guard_cut_ev_m       DOUBLE,      -- planned EV metres it turned to petrol
    PRIMARY KEY (vehicle_id, trip_id, strategy)
);
ALTER TABLE validation ADD COLUMN IF NOT EXISTS guard_cut BOOLEAN;
ALTER TABLE validation ADD COLUMN IF NOT EXISTS guard_cut_t DOUBLE;
ALTER TABLE validation ADD COLUMN IF NOT EXISTS guard_cut_ev_m DOUBLE;
