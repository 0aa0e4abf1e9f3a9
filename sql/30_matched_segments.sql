-- Map-matching result: per trip the ordered segments driven, with interpolated times.
CREATE TABLE IF NOT EXISTS matched_segments (
    vehicle_id   VARCHAR NOT NULL,
    trip_id      VARCHAR NOT NULL,
    seq          INTEGER NOT NULL,
    segment_id   VARCHAR NOT NULL,
    t_enter      TIMESTAMPTZ,
    t_exit       TIMESTAMPTZ,
    piece        INTEGER DEFAULT 0,    -- matched piece of the trip (split at gaps / breaks)
    fraction     DOUBLE DEFAULT 1.0,   -- covered fraction (first/last segments may be partial)
    n_fixes      INTEGER,
    PRIMARY KEY (vehicle_id, trip_id, seq)
);
