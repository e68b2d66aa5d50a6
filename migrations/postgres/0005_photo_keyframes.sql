-- bimloc's storage, version 5 (PostgreSQL): the building's mesh travels with its keyframe set, and photos
-- localized with confidence can be kept as keyframes of the set (the map learns the building's
-- real appearance; docs/dataset-format.md, `mesh.ply`).

-- The dataset's mesh.ply as imported: the service ray-casts it for the depth of kept photos.
create table keyframe_set_mesh (
    set_id         text primary key not null references keyframe_set (id) on delete cascade, -- owning set
    file_name      text not null,    -- the file's name in the dataset
    sha256         text not null,    -- lower-case hex SHA-256 of content
    size_bytes     bigint not null, -- length of content
    triangle_count bigint not null, -- triangles in it
    content        bytea not null    -- the PLY file's bytes (binary little-endian)
);

alter table keyframe add column origin text not null default 'render'
    check (origin in ('render', 'photo')); -- render: imported with the set; photo: a localized photo kept as a keyframe
alter table keyframe add column localization_id text; -- photo keyframes: the stored localization it was kept from (null: not stored); no reference, the history may be cleared
alter table keyframe add column kept_at text; -- photo keyframes: when it was kept

alter table keyframe_set add column revision bigint not null default 0; -- bumped whenever keyframes are added to or removed from the set after its import (cached indexes of older revisions are reloaded)
