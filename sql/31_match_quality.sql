-- Map-matching outcome per trip: what happened and how good the match is.
-- status: ok (one matched piece) | split (several pieces: gaps, unreachable steps)
--       | partial (under 80 % of fixes matched: outliers skipped, off-network stretches)
--       | off_network (no fix near a road) | too_few_fixes | unmatched (no two fixes linkable)
CREATE TABLE IF NOT EXISTS match_quality (
    vehicle_id   VARCHAR NOT NULL,
    trip_id      VARCHAR NOT NULL,
    status       VARCHAR NOT NULL,
    n_fixes      INTEGER,
    n_matched    INTEGER,              -- fixes inside a matched piece
    n_pieces     INTEGER,
    n_segments   INTEGER,
    score        DOUBLE,               -- 0..1: matched share x mean emission likelihood ratio
    mean_dist_m  DOUBLE,               -- mean fix-to-road distance of matched fixes
    sigma_m      DOUBLE,               -- GPS sigma used (estimated unless set)
    beta_m       DOUBLE,               -- transition beta used (estimated unless set)
    message      VARCHAR,
    run_id       BIGINT,
    PRIMARY KEY (vehicle_id, trip_id)
);
