-- Key/value facts about the built network (source file, its sha256, fingerprint, SUMO net path ...).
CREATE TABLE IF NOT EXISTS network_meta (
    key    VARCHAR PRIMARY KEY,
    value  VARCHAR
);
