-- Validation per segment traversal of each replayed (trip, strategy): what the car did there.
CREATE TABLE IF NOT EXISTS validation_segments (
    vehicle_id           VARCHAR NOT NULL,
    trip_id              VARCHAR NOT NULL,
    strategy             VARCHAR NOT NULL,
    seq                  INTEGER NOT NULL,
    segment_id           VARCHAR NOT NULL,
    t_enter              DOUBLE,      -- simulation seconds
    t_exit               DOUBLE,
    length_m             DOUBLE,      -- metres driven on it
    ev_m                 DOUBLE,
    ev_s                 DOUBLE,
    x                    DOUBLE,      -- planned EV fraction at entry
    elec_kwh             DOUBLE,
    co2_mg               DOUBLE,
    nox_mg               DOUBLE,
    pmx_mg               DOUBLE,
    density              DOUBLE,      -- d_s of the trip's hour (persons/h)
    persons_sumo         DOUBLE,      -- SUMO walkers on its edges while the car was there
    exposure_nox_density DOUBLE,
    exposure_nox_sumo    DOUBLE,
    energy_used_kwh      DOUBLE,      -- cumulative EV energy of the trip at segment exit
    PRIMARY KEY (vehicle_id, trip_id, strategy, seq)
);
