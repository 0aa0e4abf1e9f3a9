-- The version of each vehicle's last export file: it only grows (the car refuses a file older
-- than the one it accepted, so a replayed old export cannot roll it back). Bumped in the same
-- transaction as the export's run row; never reused, whatever the problem exported.
CREATE TABLE IF NOT EXISTS export_versions (
    vehicle_id      VARCHAR PRIMARY KEY,
    export_version  BIGINT NOT NULL,       -- the version written into the last file's header
    key_id          VARCHAR,               -- signing key id of that file (NULL = unsigned)
    exported_at     TIMESTAMPTZ
);
