-- Run log: one row per stage execution. Written by pipeline.db.stage_run.
CREATE SEQUENCE IF NOT EXISTS runs_seq START 1;
CREATE TABLE IF NOT EXISTS runs (
    run_id      BIGINT PRIMARY KEY,
    stage       VARCHAR NOT NULL,
    started_at  TIMESTAMPTZ NOT NULL,
    ended_at    TIMESTAMPTZ,
    status      VARCHAR NOT NULL,      -- running | ok | failed | aborted
    rows_in     BIGINT DEFAULT 0,
    rows_out    BIGINT DEFAULT 0,
    params      JSON,
    message     VARCHAR
);
