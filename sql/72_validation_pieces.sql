-- What the all-electric and all-petrol replays of each held-out trip realised, per traversal and
-- per piece (a tenth of the distance driven into it, in driving order: piece 0 is the head).
-- Every run of a trip drives the same trajectory (kerb validate's fair replay), so any policy's
-- outcome composes from these rows without SUMO: a traversal driven electric for its first
-- x of length takes the all_ev rows of its first 10·x pieces and the all_petrol rows of the rest.
CREATE TABLE IF NOT EXISTS validation_pieces (
    vehicle_id           VARCHAR NOT NULL,
    trip_id              VARCHAR NOT NULL,
    strategy             VARCHAR NOT NULL,  -- 'all_ev' or 'all_petrol'
    seq                  INTEGER NOT NULL,  -- the traversal, as validation_segments.seq of that run
    piece                INTEGER NOT NULL,  -- 0 .. 9 along the traversal
    segment_id           VARCHAR NOT NULL,
    occ                  INTEGER NOT NULL,  -- how many earlier traversals of the same segment in the trip
    length_m             DOUBLE,            -- metres driven in the piece
    seconds              DOUBLE,            -- time spent in it (standing still counts where it stood)
    elec_kwh             DOUBLE,            -- SUMO's electricity (all_ev; ~0 for all_petrol)
    nox_mg               DOUBLE,            -- exhaust NOx (all_petrol; 0 for all_ev)
    exposure_nox_density DOUBLE,            -- nox_mg × d_s of the trip's hour (the headline's exposure)
    exposure_nox_sumo    DOUBLE,            -- Σ over steps of NOx × walkers on the car's edge at that step
    person_s             DOUBLE,            -- Σ over steps of walkers on the car's edge × step length
    PRIMARY KEY (vehicle_id, trip_id, strategy, seq, piece)
);
