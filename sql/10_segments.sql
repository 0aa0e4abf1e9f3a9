-- Road segments of the drivable network: junction-to-junction OSM edges cut into equal parts
-- of at most max_segment_m. segment_id is derived from OSM identities (way, end nodes, part):
-- see pipeline/network/segments.py for the rule.
CREATE TABLE IF NOT EXISTS segments (
    segment_id  VARCHAR PRIMARY KEY,
    osm_way_id  BIGINT,              -- the edge's representative way: the smallest id of its ways
    from_node   BIGINT,              -- OSM node id of the edge's start junction
    to_node     BIGINT,              -- OSM node id of the edge's end junction
    part        INTEGER,             -- 0-based index of this piece along its OSM edge
    n_parts     INTEGER,             -- how many pieces the OSM edge was cut into
    length_m    DOUBLE NOT NULL,
    highway     VARCHAR,
    name        VARCHAR,
    oneway      BOOLEAN,
    reverse_segment_id VARCHAR,      -- the twin in the opposite direction, if the road is two-way
    geometry    BLOB                 -- WKB LineString, WGS84 (lon, lat)
);
-- Added by the network stage (ALTER keeps databases made by older versions usable).
ALTER TABLE segments ADD COLUMN IF NOT EXISTS osm_way_ids BIGINT[];      -- every way the edge runs along
ALTER TABLE segments ADD COLUMN IF NOT EXISTS edge_offset_m DOUBLE;      -- where this piece starts along its edge
ALTER TABLE segments ADD COLUMN IF NOT EXISTS edge_length_m DOUBLE;      -- length of the whole junction-to-junction edge
