//! Keyframe sets, keyframes, their features, and the project's spaces.
//!
//! An import writes a `staging` set frame by frame and then [`activate`]s it in one
//! transaction that also removes the previous active set and replaces the spaces: readers see
//! the old set or the new one, never a mix, and a failed import leaves nothing behind once its
//! staging set is deleted (by the import itself, or by start-up recovery after a crash).

use serde::Serialize;
use sqlx::Row;

use super::{Pool, now};
use crate::geometry::{Intrinsics, Point3, Quaternion, UnitQuaternion, WorldFromCamera};
use crate::keyframes::dataset::SpaceRecord;
use crate::keyframes::{FeatureConfig, KeyframeFeatures};

/// A keyframe ready to be stored.
pub struct NewKeyframe {
    pub name: String,
    pub world_from_camera: WorldFromCamera,
    pub intrinsics: Intrinsics,
    pub width: u32,
    pub height: u32,
    pub space: Option<String>,
    pub storey: Option<String>,
    pub path: Option<String>,
    pub path_index: Option<i64>,
    /// `png` or `jpeg`.
    pub image_format: &'static str,
    pub image: Vec<u8>,
    /// `png16` or `npy`, with metres per unit.
    pub depth: Option<(&'static str, f64, Vec<u8>)>,
    pub features: KeyframeFeatures,
}

/// Creates an empty staging set for `project_id`, written by the import job `job_id`; returns
/// its id. The set goes with its job: when the job's replica dies, the replica that fails the
/// job deletes the set ([`super::reap`]).
pub async fn create_staging(
    pool: &Pool,
    project_id: &str,
    job_id: &str,
    role: &str,
    manifest: &serde_json::Value,
    bim_sha256: Option<&str>,
    feature_config: &FeatureConfig,
) -> Result<String, sqlx::Error> {
    let id = uuid::Uuid::new_v4().to_string();
    let config_json =
        serde_json::to_string(feature_config).map_err(|e| sqlx::Error::Encode(Box::new(e)))?;
    sqlx::query(
        "insert into keyframe_set (id, project_id, state, role, manifest, bim_sha256, feature_config, feature_kind, created_at, job_id)
         values ($1, $2, 'staging', $3, $4, $5, $6, $7, $8, $9)",
    )
    .bind(&id)
    .bind(project_id)
    .bind(role)
    .bind(manifest.to_string())
    .bind(bim_sha256)
    .bind(config_json)
    .bind(feature_config.kind.as_str())
    .bind(now())
    .bind(job_id)
    .execute(pool)
    .await?;
    Ok(id)
}

/// Inserts keyframes with their features into a (staging) set, in one transaction.
pub async fn insert(
    pool: &Pool,
    set_id: &str,
    keyframes: &[NewKeyframe],
) -> Result<(), sqlx::Error> {
    let mut tx = super::begin(pool).await?;
    for kf in keyframes {
        insert_one(&mut tx, set_id, kf, None).await?;
    }
    tx.commit().await
}

/// Where a photo keyframe came from.
pub struct PhotoOrigin<'a> {
    /// The stored localization it was kept from, when the answer was stored.
    pub localization_id: Option<&'a str>,
}

async fn insert_one(
    tx: &mut super::Transaction,
    set_id: &str,
    kf: &NewKeyframe,
    photo: Option<&PhotoOrigin<'_>>,
) -> Result<i64, sqlx::Error> {
    let p = kf.world_from_camera.position();
    let q = Quaternion::from_unit(&kf.world_from_camera.orientation());
    let (depth_format, depth_scale, depth) = match &kf.depth {
        Some((format, scale, bytes)) => (Some(*format), Some(*scale), Some(bytes.as_slice())),
        None => (None, None, None),
    };
    let id: i64 = sqlx::query(
        "insert into keyframe (set_id, name, x, y, z, qw, qx, qy, qz, width, height, fx, fy, cx, cy,
                               space_number, storey, path, path_index, image_format, image,
                               depth_format, depth_scale, depth, origin, localization_id, kept_at)
         values ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18, $19, $20, $21, $22, $23, $24, $25, $26, $27)
         returning id",
    )
    .bind(set_id)
    .bind(&kf.name)
    .bind(p.x)
    .bind(p.y)
    .bind(p.z)
    .bind(q.qw)
    .bind(q.qx)
    .bind(q.qy)
    .bind(q.qz)
    .bind(kf.width as i64)
    .bind(kf.height as i64)
    .bind(kf.intrinsics.fx)
    .bind(kf.intrinsics.fy)
    .bind(kf.intrinsics.cx)
    .bind(kf.intrinsics.cy)
    .bind(&kf.space)
    .bind(&kf.storey)
    .bind(&kf.path)
    .bind(kf.path_index)
    .bind(kf.image_format)
    .bind(kf.image.as_slice())
    .bind(depth_format)
    .bind(depth_scale)
    .bind(depth)
    .bind(if photo.is_some() { "photo" } else { "render" })
    .bind(photo.and_then(|p| p.localization_id))
    .bind(photo.map(|_| now()))
    .fetch_one(&mut **tx)
    .await?
    .get(0);
    sqlx::query(
        "insert into keyframe_feature (keyframe_id, feature_count, uv_in_image, keypoint_meta, descriptors, points_in_world)
         values ($1, $2, $3, $4, $5, $6)",
    )
    .bind(id)
    .bind(kf.features.len() as i64)
    .bind(kf.features.uv_blob())
    .bind(kf.features.meta_blob())
    .bind(kf.features.descriptor_blob())
    .bind(kf.features.points_blob())
    .execute(&mut **tx)
    .await?;
    Ok(id)
}

/// Stores a (staging) set's mesh: the PLY file's bytes as imported.
pub async fn put_mesh(
    pool: &Pool,
    set_id: &str,
    mesh: &crate::keyframes::dataset::MeshFile,
) -> Result<(), sqlx::Error> {
    sqlx::query(
        "insert into keyframe_set_mesh (set_id, file_name, sha256, size_bytes, triangle_count, content)
         values ($1, $2, $3, $4, $5, $6)",
    )
    .bind(set_id)
    .bind(&mesh.file_name)
    .bind(&mesh.sha256)
    .bind(mesh.bytes.len() as i64)
    .bind(mesh.triangles as i64)
    .bind(mesh.bytes.as_slice())
    .execute(pool)
    .await
    .map(|_| ())
}

/// Does the set `set_id` have a mesh?
pub async fn has_mesh(pool: &Pool, set_id: &str) -> Result<bool, sqlx::Error> {
    let count: i64 = sqlx::query_scalar("select count(*) from keyframe_set_mesh where set_id = $1")
        .bind(set_id)
        .fetch_one(pool)
        .await?;
    Ok(count > 0)
}

/// A set's mesh file (PLY bytes), if it has one.
pub async fn mesh(pool: &Pool, set_id: &str) -> Result<Option<Vec<u8>>, sqlx::Error> {
    sqlx::query_scalar("select content from keyframe_set_mesh where set_id = $1")
        .bind(set_id)
        .fetch_optional(pool)
        .await
}

/// What [`add_photo_keyframe`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kept {
    /// Stored as keyframe `id`; the set is now at `revision`.
    Stored { id: i64, revision: i64 },
    /// The set is no longer the project's active set (replaced, or the project deleted).
    SetGone,
}

/// Adds a photo keyframe to the active set `set_id` of `project_id` and bumps the set's revision
/// and keyframe count, in one transaction.
pub async fn add_photo_keyframe(
    pool: &Pool,
    project_id: &str,
    set_id: &str,
    keyframe: &NewKeyframe,
    origin: &PhotoOrigin<'_>,
) -> Result<Kept, sqlx::Error> {
    let mut tx = super::begin(pool).await?;
    // The update first: on PostgreSQL it locks the set's row against a concurrent swap.
    let revision: Option<i64> = sqlx::query_scalar(
        "update keyframe_set set revision = revision + 1, keyframe_count = keyframe_count + 1
         where id = $1 and project_id = $2 and state = 'active' returning revision",
    )
    .bind(set_id)
    .bind(project_id)
    .fetch_optional(&mut *tx)
    .await?;
    let Some(revision) = revision else {
        tx.rollback().await?;
        return Ok(Kept::SetGone);
    };
    let id = insert_one(&mut tx, set_id, keyframe, Some(origin)).await?;
    super::projects::touch(&mut *tx, project_id).await?;
    tx.commit().await?;
    Ok(Kept::Stored { id, revision })
}

/// What [`delete_photo_keyframe`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Removed {
    Deleted,
    /// No such keyframe in the project's active set.
    NotFound,
    /// The keyframe came with the set's import: only photo keyframes are removed one by one.
    NotPhoto,
}

/// Removes a photo keyframe of the project's active set and bumps the set's revision.
pub async fn delete_photo_keyframe(
    pool: &Pool,
    project_id: &str,
    keyframe_id: i64,
) -> Result<Removed, sqlx::Error> {
    let mut tx = super::begin(pool).await?;
    let row = sqlx::query(
        "select k.set_id, k.origin from keyframe k
         join keyframe_set s on s.id = k.set_id and s.state = 'active' and s.project_id = $1
         where k.id = $2",
    )
    .bind(project_id)
    .bind(keyframe_id)
    .fetch_optional(&mut *tx)
    .await?;
    let Some(row) = row else {
        tx.rollback().await?;
        return Ok(Removed::NotFound);
    };
    let (set_id, origin): (String, String) = (row.get(0), row.get(1));
    if origin != "photo" {
        tx.rollback().await?;
        return Ok(Removed::NotPhoto);
    }
    sqlx::query(
        "update keyframe_set set revision = revision + 1, keyframe_count = keyframe_count - 1
         where id = $1",
    )
    .bind(&set_id)
    .execute(&mut *tx)
    .await?;
    sqlx::query("delete from keyframe where id = $1")
        .bind(keyframe_id)
        .execute(&mut *tx)
        .await?;
    super::projects::touch(&mut *tx, project_id).await?;
    tx.commit().await?;
    Ok(Removed::Deleted)
}

/// Makes the staging set `set_id` the project's active set, removing the previous one, replaces
/// the project's spaces when `spaces` is given, and marks the import job `job_id` succeeded with
/// `result`. One transaction: the set is active exactly when its job succeeded. Returns the
/// set's keyframe count, or `None` (and changes nothing) when the job is no longer this
/// replica's or the staging set is gone: another replica took the job back (its lease had
/// expired: it was put back in the queue or failed as `interrupted`), or the project was deleted.
pub async fn activate(
    pool: &Pool,
    project_id: &str,
    set_id: &str,
    spaces: Option<&[SpaceRecord]>,
    job_id: &str,
    result: &serde_json::Value,
) -> Result<Option<u64>, sqlx::Error> {
    let mut tx = super::begin(pool).await?;
    let count: i64 = sqlx::query("select count(*) from keyframe where set_id = $1")
        .bind(set_id)
        .fetch_one(&mut *tx)
        .await?
        .get(0);
    // Before anything else is written: on PostgreSQL this locks the job's row, so a replica
    // reaping the job meanwhile waits, then finds it finished.
    let n = count.max(0) as u64;
    if !super::jobs::set_progress(&mut *tx, job_id, "activating", n, n).await? {
        tx.rollback().await?;
        return Ok(None);
    }
    sqlx::query("delete from keyframe_set where project_id = $1 and state = 'active'")
        .bind(project_id)
        .execute(&mut *tx)
        .await?;
    let activated = sqlx::query("update keyframe_set set state = 'active', keyframe_count = $1, activated_at = $2 where id = $3 and state = 'staging'")
        .bind(count)
        .bind(now())
        .bind(set_id)
        .execute(&mut *tx)
        .await?
        .rows_affected();
    if activated != 1 {
        // The staging set is gone: keep the active one.
        tx.rollback().await?;
        return Ok(None);
    }
    if let Some(spaces) = spaces {
        sqlx::query("delete from space where project_id = $1")
            .bind(project_id)
            .execute(&mut *tx)
            .await?;
        for space in spaces {
            sqlx::query(
                "insert into space (project_id, number, name, storey, elevation, z_min, z_max, footprint)
                 values ($1, $2, $3, $4, $5, $6, $7, $8)",
            )
            .bind(project_id)
            .bind(&space.number)
            .bind(&space.name)
            .bind(&space.storey)
            .bind(space.elevation)
            .bind(space.z_min)
            .bind(space.z_max)
            .bind(serde_json::to_string(&space.footprint).unwrap_or_else(|_| "[]".into()))
            .execute(&mut *tx)
            .await?;
        }
    }
    super::projects::touch(&mut *tx, project_id).await?;
    if !super::jobs::succeed(&mut tx, job_id, result).await? {
        tx.rollback().await?;
        return Ok(None);
    }
    tx.commit().await?;
    Ok(Some(count as u64))
}

/// The first of `names` that the set `set_id` already has, if any.
pub async fn first_name_taken(
    pool: &Pool,
    set_id: &str,
    names: &[&str],
) -> Result<Option<String>, sqlx::Error> {
    let taken: std::collections::HashSet<String> =
        sqlx::query_scalar("select name from keyframe where set_id = $1")
            .bind(set_id)
            .fetch_all(pool)
            .await?
            .into_iter()
            .collect();
    Ok(names
        .iter()
        .find(|n| taken.contains(**n))
        .map(|n| n.to_string()))
}

/// What [`append`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Appended {
    Done,
    /// The active set has a keyframe of this name already.
    NameTaken(String),
    /// The set is no longer the project's active set (replaced, or the project deleted).
    SetReplaced,
    /// The job is no longer this replica's (see [`activate`]).
    JobLost,
}

/// Moves every keyframe of the filled staging set `staging_id` into the project's active set
/// `active_id`, deletes the staging set, bumps the active set's revision and keyframe count, and
/// marks the import job `job_id` succeeded with `result(keyframes in the set now)`. One
/// transaction: the keyframes are in the set exactly when the job succeeded; on any other
/// outcome nothing changes (the caller deletes the staging set).
pub async fn append(
    pool: &Pool,
    project_id: &str,
    active_id: &str,
    staging_id: &str,
    job_id: &str,
    result: impl FnOnce(u64) -> serde_json::Value,
) -> Result<Appended, sqlx::Error> {
    let mut tx = super::begin(pool).await?;
    let staged: i64 = sqlx::query("select count(*) from keyframe where set_id = $1")
        .bind(staging_id)
        .fetch_one(&mut *tx)
        .await?
        .get(0);
    // The job's row first, as in `activate`.
    let n = staged.max(0) as u64;
    if !super::jobs::set_progress(&mut *tx, job_id, "activating", n, n).await? {
        tx.rollback().await?;
        return Ok(Appended::JobLost);
    }
    // Then the set's row: on PostgreSQL it locks the set against a concurrent swap or keep.
    let total: Option<i64> = sqlx::query_scalar(
        "update keyframe_set set revision = revision + 1, keyframe_count = keyframe_count + $1
         where id = $2 and project_id = $3 and state = 'active' returning keyframe_count",
    )
    .bind(staged)
    .bind(active_id)
    .bind(project_id)
    .fetch_optional(&mut *tx)
    .await?;
    let Some(total) = total else {
        tx.rollback().await?;
        return Ok(Appended::SetReplaced);
    };
    let clash: Option<String> = sqlx::query_scalar(
        "select s.name from keyframe s join keyframe a on a.name = s.name and a.set_id = $1
         where s.set_id = $2 limit 1",
    )
    .bind(active_id)
    .bind(staging_id)
    .fetch_optional(&mut *tx)
    .await?;
    if let Some(name) = clash {
        tx.rollback().await?;
        return Ok(Appended::NameTaken(name));
    }
    sqlx::query("update keyframe set set_id = $1 where set_id = $2")
        .bind(active_id)
        .bind(staging_id)
        .execute(&mut *tx)
        .await?;
    sqlx::query("delete from keyframe_set where id = $1")
        .bind(staging_id)
        .execute(&mut *tx)
        .await?;
    super::projects::touch(&mut *tx, project_id).await?;
    if !super::jobs::succeed(&mut tx, job_id, &result(total.max(0) as u64)).await? {
        tx.rollback().await?;
        return Ok(Appended::JobLost);
    }
    tx.commit().await?;
    Ok(Appended::Done)
}

/// Deletes a set and everything in it.
pub async fn delete_set(pool: &Pool, set_id: &str) -> Result<(), sqlx::Error> {
    sqlx::query("delete from keyframe_set where id = $1")
        .bind(set_id)
        .execute(pool)
        .await
        .map(|_| ())
}

/// The project's active set id, if any.
pub async fn active_set_id(pool: &Pool, project_id: &str) -> Result<Option<String>, sqlx::Error> {
    Ok(active_set(pool, project_id).await?.map(|(id, _)| id))
}

/// The project's active set id and revision (bumped when keyframes are kept or removed after
/// the import), if any.
pub async fn active_set(
    pool: &Pool,
    project_id: &str,
) -> Result<Option<(String, i64)>, sqlx::Error> {
    let row = sqlx::query(
        "select id, revision from keyframe_set where project_id = $1 and state = 'active'",
    )
    .bind(project_id)
    .fetch_optional(pool)
    .await?;
    Ok(row.map(|r| (r.get(0), r.get(1))))
}

/// The feature kind of the project's active set, if any.
pub async fn active_feature_kind(
    pool: &Pool,
    project_id: &str,
) -> Result<Option<String>, sqlx::Error> {
    sqlx::query_scalar(
        "select feature_kind from keyframe_set where project_id = $1 and state = 'active'",
    )
    .bind(project_id)
    .fetch_optional(pool)
    .await
}

/// A stored keyframe as the API lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct KeyframeSummary {
    pub id: i64,
    pub name: String,
    pub pose: PoseJson,
    pub intrinsics: Intrinsics,
    pub width: u32,
    pub height: u32,
    pub space: Option<String>,
    pub storey: Option<String>,
    pub path: Option<String>,
    pub path_index: Option<i64>,
    pub feature_count: i64,
    /// `render` (imported with the set) or `photo` (a localized photo kept as a keyframe).
    pub origin: String,
    /// Photo keyframes: the stored localization it was kept from.
    pub localization_id: Option<String>,
    /// Photo keyframes: when it was kept.
    pub kept_at: Option<String>,
}

/// `{"position": {x, y, z}, "orientation": {qw, qx, qy, qz}}`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct PoseJson {
    pub position: PositionJson,
    pub orientation: Quaternion,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct PositionJson {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl PoseJson {
    /// The pose these numbers describe (the quaternion normalised).
    pub fn to_pose(&self) -> WorldFromCamera {
        let q = &self.orientation;
        WorldFromCamera::new(
            Point3::new(self.position.x, self.position.y, self.position.z),
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.qw, q.qx, q.qy, q.qz)),
        )
    }

    pub fn from_pose(pose: &WorldFromCamera) -> Self {
        let p = pose.position();
        Self {
            position: PositionJson {
                x: p.x,
                y: p.y,
                z: p.z,
            },
            orientation: Quaternion::from_unit(&pose.orientation()),
        }
    }
}

const SUMMARY_COLUMNS: &str = "k.id, k.name, k.x, k.y, k.z, k.qw, k.qx, k.qy, k.qz, k.width, k.height, k.fx, k.fy, k.cx, k.cy,
     k.space_number, k.storey, k.path, k.path_index, coalesce(f.feature_count, 0) as feature_count,
     k.origin, k.localization_id, k.kept_at";

fn summary_from_row(row: &sqlx::any::AnyRow) -> KeyframeSummary {
    let pose = PoseJson {
        position: PositionJson {
            x: row.get("x"),
            y: row.get("y"),
            z: row.get("z"),
        },
        orientation: Quaternion {
            qw: row.get("qw"),
            qx: row.get("qx"),
            qy: row.get("qy"),
            qz: row.get("qz"),
        },
    };
    KeyframeSummary {
        id: row.get("id"),
        name: row.get("name"),
        pose,
        intrinsics: Intrinsics {
            fx: row.get("fx"),
            fy: row.get("fy"),
            cx: row.get("cx"),
            cy: row.get("cy"),
        },
        width: row.get::<i64, _>("width") as u32,
        height: row.get::<i64, _>("height") as u32,
        space: row.get("space_number"),
        storey: row.get("storey"),
        path: row.get("path"),
        path_index: row.get("path_index"),
        feature_count: row.get("feature_count"),
        origin: row.get("origin"),
        localization_id: row.get("localization_id"),
        kept_at: row.get("kept_at"),
    }
}

/// A page of the project's active keyframes with ids greater than `after`, by id.
pub async fn list(
    pool: &Pool,
    project_id: &str,
    after: i64,
    limit: i64,
) -> Result<Vec<KeyframeSummary>, sqlx::Error> {
    let sql = format!(
        "select {SUMMARY_COLUMNS} from keyframe k
         join keyframe_set s on s.id = k.set_id and s.state = 'active' and s.project_id = $1
         left join keyframe_feature f on f.keyframe_id = k.id
         where k.id > $2 order by k.id limit $3"
    );
    let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
        .bind(project_id)
        .bind(after)
        .bind(limit)
        .fetch_all(pool)
        .await?;
    Ok(rows.iter().map(summary_from_row).collect())
}

/// One active keyframe of the project.
pub async fn get(
    pool: &Pool,
    project_id: &str,
    keyframe_id: i64,
) -> Result<Option<KeyframeSummary>, sqlx::Error> {
    let sql = format!(
        "select {SUMMARY_COLUMNS} from keyframe k
         join keyframe_set s on s.id = k.set_id and s.state = 'active' and s.project_id = $1
         left join keyframe_feature f on f.keyframe_id = k.id
         where k.id = $2"
    );
    let row = sqlx::query(sqlx::AssertSqlSafe(sql))
        .bind(project_id)
        .bind(keyframe_id)
        .fetch_optional(pool)
        .await?;
    Ok(row.as_ref().map(summary_from_row))
}

/// The image file of an active keyframe: (`png` | `jpeg`, bytes).
pub async fn image(
    pool: &Pool,
    project_id: &str,
    keyframe_id: i64,
) -> Result<Option<(String, Vec<u8>)>, sqlx::Error> {
    let row = sqlx::query(
        "select k.image_format, k.image from keyframe k
         join keyframe_set s on s.id = k.set_id and s.state = 'active' and s.project_id = $1
         where k.id = $2",
    )
    .bind(project_id)
    .bind(keyframe_id)
    .fetch_optional(pool)
    .await?;
    Ok(row.map(|r| (r.get(0), r.get(1))))
}

/// A keyframe with its features, as the localizer keeps it in memory.
#[derive(Debug, Clone)]
pub struct IndexedKeyframe {
    pub id: i64,
    pub name: String,
    pub world_from_camera: WorldFromCamera,
    pub intrinsics: Intrinsics,
    pub features: KeyframeFeatures,
}

/// The stored feature config of a set: `None` when there is no such set, `Some(Err(..))` when
/// the stored JSON does not parse (the set cannot be used; never read as a default).
pub async fn feature_config(
    pool: &Pool,
    set_id: &str,
) -> Result<Option<Result<FeatureConfig, String>>, sqlx::Error> {
    let json: Option<String> =
        sqlx::query_scalar("select feature_config from keyframe_set where id = $1")
            .bind(set_id)
            .fetch_optional(pool)
            .await?;
    Ok(json.map(|j| FeatureConfig::from_stored(&j)))
}

/// Loads every keyframe of a set with its features (no images); the descriptors are of `kind`.
pub async fn load_features(
    pool: &Pool,
    set_id: &str,
    kind: crate::vision::FeatureKind,
) -> Result<Vec<IndexedKeyframe>, sqlx::Error> {
    let rows = sqlx::query(
        "select k.id, k.name, k.x, k.y, k.z, k.qw, k.qx, k.qy, k.qz, k.fx, k.fy, k.cx, k.cy,
                f.feature_count, f.uv_in_image, f.keypoint_meta, f.descriptors, f.points_in_world
         from keyframe k join keyframe_feature f on f.keyframe_id = k.id
         where k.set_id = $1 order by k.id",
    )
    .bind(set_id)
    .fetch_all(pool)
    .await?;
    let mut out = Vec::with_capacity(rows.len());
    for row in rows {
        let count = row.get::<i64, _>("feature_count") as usize;
        let features = KeyframeFeatures::from_blobs(
            kind,
            count,
            row.get::<&[u8], _>("uv_in_image"),
            row.get::<&[u8], _>("keypoint_meta"),
            row.get::<&[u8], _>("descriptors"),
            row.get::<&[u8], _>("points_in_world"),
        )
        .ok_or_else(|| {
            sqlx::Error::Decode(
                format!(
                    "keyframe {}: feature blobs disagree with the count",
                    row.get::<i64, _>("id")
                )
                .into(),
            )
        })?;
        let q =
            nalgebra::Quaternion::new(row.get("qw"), row.get("qx"), row.get("qy"), row.get("qz"));
        out.push(IndexedKeyframe {
            id: row.get("id"),
            name: row.get("name"),
            world_from_camera: WorldFromCamera::new(
                Point3::new(row.get("x"), row.get("y"), row.get("z")),
                UnitQuaternion::from_quaternion(q),
            ),
            intrinsics: Intrinsics {
                fx: row.get("fx"),
                fy: row.get("fy"),
                cx: row.get("cx"),
                cy: row.get("cy"),
            },
            features,
        });
    }
    Ok(out)
}

/// A room as the API shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Space {
    pub id: i64,
    pub number: String,
    pub name: String,
    pub storey: String,
    pub elevation: f64,
    pub z_min: f64,
    pub z_max: f64,
    pub footprint: Vec<[f64; 2]>,
}

/// The project's spaces, by storey elevation then number.
pub async fn spaces(pool: &Pool, project_id: &str) -> Result<Vec<Space>, sqlx::Error> {
    let rows = sqlx::query(
        "select id, number, name, storey, elevation, z_min, z_max, footprint from space
         where project_id = $1 order by elevation, storey, number",
    )
    .bind(project_id)
    .fetch_all(pool)
    .await?;
    Ok(rows
        .iter()
        .map(|r| Space {
            id: r.get("id"),
            number: r.get("number"),
            name: r.get("name"),
            storey: r.get("storey"),
            elevation: r.get("elevation"),
            z_min: r.get("z_min"),
            z_max: r.get("z_max"),
            footprint: serde_json::from_str(r.get::<&str, _>("footprint")).unwrap_or_default(),
        })
        .collect())
}
