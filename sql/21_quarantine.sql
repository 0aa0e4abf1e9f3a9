-- Rows that could not be used, with the reason. Good rows of the same file go on.
CREATE TABLE IF NOT EXISTS quarantine (
    source_path  VARCHAR NOT NULL,
    row_number   BIGINT,
    reason       VARCHAR NOT NULL,
    raw          VARCHAR,
    file_sha256  VARCHAR,
    run_id       BIGINT
);
