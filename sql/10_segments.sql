-- Road segments of the drivable network: junction-to-junction OSM edges cut into equal parts
-- of at most max_segment_m. segment_id is derived from OSM identities (way, end nodes, part).
CREATE TABLE IF NOT EXISTS segments (
    segment_id  VARCHAR PRIMARY KEY,
    osm_way_id  BIGINT,
    from_node   BIGINT,
    to_node     BIGINT,
    part        INTEGER,             -- 0-based index of this piece along its OSM edge
    n_parts     INTEGER,             -- how many pieces the OSM edge was cut into
    length_m    DOUBLE NOT NULL,
    highway     VARCHAR,
    name        VARCHAR,
    oneway      BOOLEAN,
    reverse_segment_id VARCHAR,      -- the twin in the opposite direction, if the road is two-way
    geometry    BLOB                 -- WKB LineString, WGS84 (lon, lat)
);
