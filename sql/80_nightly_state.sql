-- Nightly batch bookkeeping (pipeline.nightly): the input fingerprint each step last ran on,
-- so a step whose inputs did not change is skipped; and a path/size/mtime -> sha256 cache so
-- unchanged inbox files are not re-hashed every night.
CREATE TABLE IF NOT EXISTS nightly_state (
    step         VARCHAR NOT NULL,     -- network | mine | plan | validate | export
    scope        VARCHAR NOT NULL,     -- vehicle id, 'vehicle/problem', or '' for global steps
    fingerprint  VARCHAR NOT NULL,     -- hash of the step's inputs when it last completed
    run_id       BIGINT,               -- the nightly.state run that recorded it
    updated_at   TIMESTAMPTZ,
    PRIMARY KEY (step, scope)
);
CREATE TABLE IF NOT EXISTS nightly_files (
    path         VARCHAR PRIMARY KEY,
    size         BIGINT NOT NULL,
    mtime_ns     BIGINT NOT NULL,
    sha256       VARCHAR NOT NULL
);
