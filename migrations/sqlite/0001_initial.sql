-- bimloc's storage, version 1.
--
-- Conventions: singular table names, lower-case SQL, times are RFC 3339 UTC text
-- (e.g. 2026-12-12T08:42:39.123Z), poses are world_from_camera in the IFC world frame (metres,
-- Z up) with OpenCV camera axes (+x right, +y down, +z forward), quaternions (qw, qx, qy, qz).
-- Binary arrays are little-endian and packed without padding.

-- A building that photos are localized in.
create table project (
    id          text primary key not null, -- URL-safe slug ([a-z0-9][a-z0-9_-]*): what {project} takes in paths
    name        text not null,             -- human name, as given
    description text not null default '',  -- free text
    created_at  text not null,             -- when the project was created
    updated_at  text not null              -- last change to the project or anything it owns
) strict;

-- The project's BIM model (one per project; a new upload replaces it).
create table bim_model (
    project_id         text primary key not null references project (id) on delete cascade, -- owner
    file_name          text not null,    -- the uploaded file name, as given
    sha256             text not null,    -- lower-case hex SHA-256 of content
    size_bytes         integer not null, -- length of content
    schema_name        text not null,    -- FILE_SCHEMA from the STEP header, e.g. IFC4, IFC2X3
    originating_system text,             -- FILE_NAME's originating_system from the STEP header
    content            blob not null,    -- the IFC file's bytes
    uploaded_at        text not null     -- when it was stored
) strict;

-- A keyframe database as imported from one dataset (docs/dataset-format.md). A project has at
-- most one active set; an import writes a staging set and swaps it in with one transaction, so a
-- failed or interrupted import never touches the active one. Staging sets left by a crash are
-- deleted at start-up.
create table keyframe_set (
    id             text primary key not null, -- uuid
    project_id     text not null references project (id) on delete cascade, -- owner
    state          text not null check (state in ('staging', 'active')), -- staging while importing
    role           text not null default 'keyframes', -- manifest role
    manifest       text not null,             -- manifest.json as imported (JSON)
    bim_sha256     text,                      -- manifest source.bim_sha256, when given
    feature_config text not null,             -- ORB config the features were extracted with (JSON)
    keyframe_count integer not null default 0, -- keyframes in the set (set when activated)
    created_at     text not null,             -- import start
    activated_at   text                       -- when it became the active set
) strict;
create unique index keyframe_set_one_active on keyframe_set (project_id) where state = 'active';
create index keyframe_set_project on keyframe_set (project_id);

-- One rendered view with a known pose.
create table keyframe (
    id           integer primary key,  -- row id; what {keyframe} takes in paths
    set_id       text not null references keyframe_set (id) on delete cascade, -- owning set
    name         text not null,        -- dataset frame name (no extension)
    x            real not null,        -- camera centre in world, metres
    y            real not null,
    z            real not null,
    qw           real not null,        -- unit quaternion, world_from_camera rotation
    qx           real not null,
    qy           real not null,
    qz           real not null,
    width        integer not null,     -- image size, pixels
    height       integer not null,
    fx           real not null,        -- pinhole intrinsics, OpenCV pixel convention
    fy           real not null,
    cx           real not null,
    cy           real not null,
    space_number text,                 -- room number from poses.csv, when given
    storey       text,                 -- storey name from poses.csv, when given
    path         text,                 -- inspection path id, when given
    path_index   integer,              -- position along the path, when given
    image_format text not null check (image_format in ('png', 'jpeg')), -- encoding of image
    image        blob not null,        -- the RGB image file's bytes, as imported
    depth_format text check (depth_format in ('png16', 'npy')), -- encoding of depth (null: none)
    depth_scale  real,                 -- metres per depth unit for png16
    depth        blob,                 -- the depth file's bytes, as imported
    unique (set_id, name)
) strict;

-- ORB features of one keyframe, lifted to 3D with its depth. n = feature_count.
create table keyframe_feature (
    keyframe_id     integer primary key not null references keyframe (id) on delete cascade,
    feature_count   integer not null, -- n
    uv_in_image     blob not null,    -- n x 2 f32: keypoint (u, v), pixels, OpenCV convention
    keypoint_meta   blob not null,    -- n x 4 f32: size (px), angle (deg), response, octave
    descriptors     blob not null,    -- n x 32 u8: ORB descriptors
    points_in_world blob not null     -- n x 3 f64: the keypoint's surface point, world metres
) strict;

-- Rooms (IfcSpace) of the project, from the dataset's spaces.json.
create table space (
    id         integer primary key, -- row id
    project_id text not null references project (id) on delete cascade, -- owner
    number     text not null,       -- room number (IfcSpace Name)
    name       text not null,       -- room name (IfcSpace LongName)
    storey     text not null,       -- storey name
    elevation  real not null,       -- storey elevation, metres
    z_min      real not null,       -- bottom of the room's volume, world metres
    z_max      real not null,       -- top of the room's volume, world metres
    footprint  text not null        -- JSON [[x, y], ...]: outline on the plan, world metres
) strict;
create index space_project on space (project_id);

-- The project's PoseNet model (ONNX, contract posenet-v1; one per project, a new upload replaces it).
create table model (
    project_id   text primary key not null references project (id) on delete cascade, -- owner
    file_name    text not null,    -- uploaded file name, as given
    sha256       text not null,    -- lower-case hex SHA-256 of onnx
    size_bytes   integer not null, -- length of onnx
    contract     text not null,    -- model contract name, e.g. posenet-v1
    input_width  integer not null, -- network input size, pixels
    input_height integer not null,
    metadata     text not null,    -- JSON: mean, std and every metadata property of the model
    onnx         blob not null,    -- the ONNX file's bytes
    uploaded_at  text not null     -- when it was stored
) strict;

-- History of localized photos (kept when a localize request asks store=true).
create table localization (
    id         text primary key not null, -- uuid
    project_id text not null references project (id) on delete cascade, -- owner
    created_at text not null,             -- when the photo was localized
    refined    integer not null,          -- 1 when PnP refined the pose, 0 for a coarse-only answer
    result     text not null,             -- the localize answer as returned (JSON)
    thumbnail  blob                       -- JPEG of the photo, longest side <= 640 px
) strict;
create index localization_project on localization (project_id, created_at);

-- Background work (keyframe imports, ...), visible through GET /v1/jobs/{job}.
create table job (
    id             text primary key not null, -- uuid
    project_id     text references project (id) on delete cascade, -- the project it works on
    kind           text not null,             -- e.g. keyframe_import
    status         text not null check (status in ('queued', 'running', 'succeeded', 'failed')),
    phase          text,                      -- what it is doing now, e.g. extracting_features
    progress_done  integer not null default 0, -- units of work done
    progress_total integer not null default 0, -- units of work in all (0: not known yet)
    error          text,                      -- JSON {"code", "message"} when failed
    result         text,                      -- JSON summary when succeeded
    created_at     text not null,
    started_at     text,
    finished_at    text
) strict;
create index job_project on job (project_id);
