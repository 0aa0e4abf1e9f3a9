-- Lineage: which input files (by content hash, see ingested_files) a stage run's results came
-- from. run_id is the run that wrote the rows (schedules.run_id of a plan run, or an export run);
-- an export's lineage also travels beside the file as FILE.lineage.json.
CREATE TABLE IF NOT EXISTS lineage (
    run_id        BIGINT NOT NULL,
    vehicle_id    VARCHAR NOT NULL,
    input_sha256  VARCHAR NOT NULL,
    input_kind    VARCHAR NOT NULL,    -- osm | gps | can | obd | density
    PRIMARY KEY (run_id, vehicle_id, input_sha256, input_kind)
);
-- Every export the nightly wrote: where, from which schedule run, and the file's own hash.
CREATE TABLE IF NOT EXISTS exports (
    vehicle_id       VARCHAR NOT NULL,
    problem          VARCHAR NOT NULL,
    path             VARCHAR NOT NULL,
    schedule_run_id  BIGINT,           -- the plan run whose schedule rows were exported
    run_id           BIGINT,           -- the nightly.export run
    export_sha256    VARCHAR,          -- hash of the file bytes (they include the creation time)
    exported_at      TIMESTAMPTZ,
    PRIMARY KEY (vehicle_id, problem)
);
