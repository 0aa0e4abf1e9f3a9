-- Every input file ingested, by content hash: the same file ingested again is a no-op.
CREATE TABLE IF NOT EXISTS ingested_files (
    sha256       VARCHAR NOT NULL,
    path         VARCHAR NOT NULL,
    kind         VARCHAR NOT NULL,     -- gps | can | obd | density
    vehicle_id   VARCHAR,
    rows_ok      BIGINT,
    rows_bad     BIGINT,
    ingested_at  TIMESTAMPTZ,
    run_id       BIGINT,
    PRIMARY KEY (sha256, kind)
);
