//! Importing a keyframe dataset into a project: all or nothing.
//!
//! [`prepare`] unpacks (when given an archive) and validates the dataset, cheaply, so that bad
//! input is refused before any work starts. [`run`] then extracts and lifts the features of every
//! frame in parallel, writes them into a staging set chunk by chunk, and activates it in one
//! transaction, which also marks the import's job `succeeded`. Any failure deletes the staging
//! set; a crash leaves one that recovery deletes when it takes the job back (at start-up on
//! SQLite; on PostgreSQL, any replica once the job's lease has expired: `store::reap`). The
//! previous active set stays untouched until the final transaction. HTTP imports go through the
//! queue that replicas share ([`super::queue`]); [`run`] imports where it is called.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use rayon::prelude::*;

use super::archive::{self, ArchiveLimits};
use super::dataset::{self, Dataset, DatasetError, DepthEncoding, Role};
use super::lift::KeyframeDepth;
use super::{FeatureConfig, depth, extract_keyframe_features};
use crate::store::{self, Pool, keyframes::NewKeyframe};

/// Why an import did not happen: a stable code, the file it concerns, a message.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{message}")]
pub struct ImportError {
    pub code: &'static str,
    pub message: String,
    /// Client error (bad input) or server-side failure.
    pub client: bool,
}

impl ImportError {
    fn client(code: &'static str, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
            client: true,
        }
    }

    /// A client error about the project's state rather than the dataset (HTTP 409).
    fn conflict(code: &'static str, message: impl Into<String>) -> Self {
        Self::client(code, message)
    }

    /// The codes of [`Self::conflict`]: the project's state, not the input, is in the way.
    pub const CONFLICTS: [&'static str; 6] = [
        "bim_mismatch",
        "no_keyframe_set",
        "keyframe_set_unreadable",
        "set_replaced",
        "keyframe_name_taken",
        "no_mesh",
    ];

    pub(crate) fn server(message: impl std::fmt::Display) -> Self {
        Self {
            code: "import_failed",
            message: message.to_string(),
            client: false,
        }
    }
}

impl From<DatasetError> for ImportError {
    fn from(e: DatasetError) -> Self {
        Self::client(e.code, e.to_string())
    }
}

impl From<archive::ArchiveError> for ImportError {
    fn from(e: archive::ArchiveError) -> Self {
        match e {
            archive::ArchiveError::Io(io) => Self::server(io),
            other => Self::client(other.code(), other.to_string()),
        }
    }
}

impl From<sqlx::Error> for ImportError {
    fn from(e: sqlx::Error) -> Self {
        Self::server(e)
    }
}

/// Settings of an import.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Import even when the dataset was rendered from another BIM file than the project's.
    pub force: bool,
    /// Add the dataset's frames to the project's active set (described with its feature config,
    /// `features` is not used) instead of replacing the set: a capture of the real building
    /// beside the BIM's renders. The set's spaces and mesh stay; the dataset's are not read.
    pub append: bool,
    pub archive_limits: ArchiveLimits,
    pub features: FeatureConfig,
    /// Threads for feature extraction.
    pub threads: usize,
    /// Frames written per transaction (and per progress update).
    pub chunk: usize,
    /// How long the import's job is held without a renewal (renewed every third of it); a
    /// replica that dies loses its jobs this long after its last renewal.
    pub job_lease: std::time::Duration,
}

impl Default for ImportOptions {
    fn default() -> Self {
        Self {
            force: false,
            append: false,
            archive_limits: ArchiveLimits::default(),
            features: FeatureConfig::default(),
            threads: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2),
            chunk: 16,
            job_lease: std::time::Duration::from_secs(30),
        }
    }
}

/// A validated dataset, ready to import; owns the unpacked files (deleted on drop).
pub struct Prepared {
    pub dataset: Dataset,
    _unpacked: Option<tempfile::TempDir>,
}

/// Unpacks `source` when it is a file (zip, tar, tar.gz) into a temporary directory under
/// `work_dir`, and opens and validates the dataset. Blocking: call off the async threads.
pub fn prepare(
    source: &Path,
    work_dir: &Path,
    options: &ImportOptions,
) -> Result<Prepared, ImportError> {
    if source.is_dir() {
        return Ok(Prepared {
            dataset: dataset::open(source)?,
            _unpacked: None,
        });
    }
    std::fs::create_dir_all(work_dir).map_err(ImportError::server)?;
    let unpacked = tempfile::Builder::new()
        .prefix(&temp_prefix(IMPORT_PREFIX))
        .tempdir_in(work_dir)
        .map_err(ImportError::server)?;
    archive::unpack(source, unpacked.path(), options.archive_limits)?;
    let dataset = dataset::open(unpacked.path())?;
    Ok(Prepared {
        dataset,
        _unpacked: Some(unpacked),
    })
}

/// The start of the names of archives being uploaded, in the work directory.
pub const UPLOAD_PREFIX: &str = "bimloc-upload-";
/// The start of the names of directories archives are unpacked into, in the work directory.
pub const IMPORT_PREFIX: &str = "bimloc-import-";

/// The name prefix of this process's temporary files of kind `prefix` (`UPLOAD_PREFIX`,
/// `IMPORT_PREFIX`): the process id is in it, so that start-up recovery can tell a crashed
/// process's files from those of a service running beside it.
pub fn temp_prefix(prefix: &str) -> String {
    format!("{prefix}p{}-", std::process::id())
}

/// Removes the temporary uploads and unpacked archives that a crashed (or killed) process left
/// in `work_dir`: those named for a process that no longer runs, and, of files named without a
/// process id, those untouched for a day. Returns how many were removed.
pub fn remove_leftovers(work_dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(work_dir) else {
        return 0;
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        let Some(rest) = [UPLOAD_PREFIX, IMPORT_PREFIX]
            .iter()
            .find_map(|p| name.strip_prefix(p))
        else {
            continue;
        };
        let owner = rest
            .strip_prefix('p')
            .and_then(|r| r.split_once('-'))
            .and_then(|(pid, _)| pid.parse::<u32>().ok());
        let stale = match owner {
            Some(pid) => pid != std::process::id() && !process_runs(pid),
            None => entry
                .metadata()
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.elapsed().ok())
                .is_some_and(|age| age > std::time::Duration::from_secs(24 * 3600)),
        };
        if !stale {
            continue;
        }
        let path = entry.path();
        let result = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        match result {
            Ok(()) => removed += 1,
            Err(e) => {
                tracing::warn!(path = %path.display(), error = %e, "could not remove a leftover temporary file")
            }
        }
    }
    removed
}

/// Whether a process `pid` runs (on Linux, by `/proc`; elsewhere assumed).
fn process_runs(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new("/proc").join(pid.to_string()).exists()
    } else {
        true
    }
}

/// Progress of a running import: phase, done, total.
pub type ProgressFn = Arc<dyn Fn(&'static str, u64, u64) + Send + Sync>;

/// What an import did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ImportSummary {
    /// The set made active, or (`append`) the active set the keyframes were added to.
    pub keyframe_set: String,
    /// `replace` or `append`.
    pub mode: &'static str,
    /// Keyframes imported (appended).
    pub keyframes: u64,
    /// Keyframes in the set after the import: `keyframes`, or with `append` the set's earlier
    /// ones too.
    pub set_keyframes: u64,
    pub spaces: Option<usize>,
    pub features_total: u64,
    pub features_median: u64,
    pub seconds: f64,
    /// `orb` or `sift`.
    pub feature_kind: crate::vision::FeatureKind,
    /// The extractor's name with its settings, e.g. `sift-n2000-l3-c0.01-e10-s1.6-g8x6`.
    pub feature_config: String,
    /// The mesh's triangles, when the dataset has `mesh.ply`, and the share of the sampled depth
    /// pixels it agrees with.
    pub mesh: Option<MeshSummary>,
    /// Frames whose depth was ray-cast from the set's mesh at their pose (posed photos without
    /// depth, appended): absent when every frame brought its own.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub depth_from_mesh: Option<u64>,
}

/// The imported mesh, in the import's result.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MeshSummary {
    pub triangles: usize,
    pub bytes: usize,
    /// Share of the sampled keyframe depth pixels within 2 cm (or 1 %) of the mesh's depth.
    pub depth_agreement: f64,
    pub pixels_compared: usize,
}

/// Imports the prepared dataset into `project_id` as a new job of this replica (see the module
/// docs), recorded like an HTTP import's: for tools, benchmarks and tests.
pub async fn run(
    pool: &Pool,
    project_id: &str,
    prepared: Prepared,
    options: &ImportOptions,
    progress: ProgressFn,
) -> Result<ImportSummary, ImportError> {
    let job = store::jobs::create(pool, JOB_KIND, Some(project_id), options.job_lease).await?;
    let lease = store::jobs::Lease::hold(pool.clone(), job.id.clone(), options.job_lease);
    run_job(
        pool, &job.id, &lease, project_id, prepared, options, progress,
    )
    .await
}

/// The kind of an import's job.
pub const JOB_KIND: &str = "keyframe_import";

/// Runs the import as the job `job_id`, whose lease `lease` holds: marks it `running`, records
/// progress, and ends it `succeeded` (in the transaction that activates the set) or `failed` with
/// the error's code and message.
pub(crate) async fn run_job(
    pool: &Pool,
    job_id: &str,
    lease: &store::jobs::Lease,
    project_id: &str,
    prepared: Prepared,
    options: &ImportOptions,
    progress: ProgressFn,
) -> Result<ImportSummary, ImportError> {
    if let Err(e) = store::jobs::set_running(pool, job_id).await {
        tracing::error!(%job_id, error = %e, "could not mark the import job running");
    }
    // Progress: the extraction threads publish the latest value, one task writes it.
    let (tx, mut rx) = tokio::sync::watch::channel(("queued", 0u64, 0u64));
    let report: ProgressFn = Arc::new(move |phase, done, total| {
        progress(phase, done, total);
        let _ = tx.send((phase, done, total));
    });
    let writer_pool = pool.clone();
    let writer_job = job_id.to_string();
    let writer = tokio::spawn(async move {
        while rx.changed().await.is_ok() {
            let (phase, done, total) = *rx.borrow_and_update();
            if let Err(e) =
                store::jobs::set_progress(&writer_pool, &writer_job, phase, done, total).await
            {
                tracing::warn!(job_id = %writer_job, error = %e, "could not record import progress");
            }
        }
    });
    let outcome = import(pool, job_id, lease, project_id, prepared, options, report).await;
    let _ = writer.await; // the sender is gone with `report`: the writer ends after the last value
    match &outcome {
        Ok(summary) => {
            tracing::info!(%job_id, project = %project_id, keyframes = summary.keyframes, seconds = summary.seconds, "keyframes imported");
        }
        Err(e) => {
            tracing::warn!(%job_id, project = %project_id, code = e.code, error = %e.message, "keyframe import failed");
            if let Err(e) = store::jobs::fail(pool, job_id, e.code, &e.message).await {
                tracing::error!(%job_id, error = %e, "could not record the import job's failure");
            }
        }
    }
    outcome
}

async fn import(
    pool: &Pool,
    job_id: &str,
    lease: &store::jobs::Lease,
    project_id: &str,
    prepared: Prepared,
    options: &ImportOptions,
    progress: ProgressFn,
) -> Result<ImportSummary, ImportError> {
    let started = std::time::Instant::now();
    let dataset = Arc::new(prepared.dataset);
    let target = match options.append {
        true => Some(append_target(pool, project_id).await?),
        false => None,
    };
    check(pool, project_id, &dataset, options.force, target.as_ref()).await?;
    // Appended frames are described exactly as the set's own were.
    let mut options = options.clone();
    if let Some(target) = &target {
        options.features = target.features;
    }
    // Frames without depth (posed photos) take it from the set's mesh at their pose; `check`
    // made sure that they are appended to a set that has one.
    let raycaster = match (&target, &dataset.manifest.depth) {
        (Some(target), None) => Some(set_raycaster(pool, &target.set_id).await?),
        _ => None,
    };
    let manifest_json = serde_json::to_value(&dataset.manifest).map_err(ImportError::server)?;
    let set_id = store::keyframes::create_staging(
        pool,
        project_id,
        job_id,
        "keyframes",
        &manifest_json,
        dataset.manifest.bim_sha256().as_deref(),
        &options.features,
    )
    .await?;
    let result = async {
        if target.is_none()
            && let Some(mesh) = &dataset.mesh
        {
            store::keyframes::put_mesh(pool, &set_id, mesh).await?;
        }
        let source = Source {
            dataset: &dataset,
            raycaster,
        };
        let summary = fill(pool, lease, &set_id, source, &options, &progress, started).await?;
        match &target {
            None => activate(pool, job_id, project_id, &set_id, &dataset, summary).await,
            Some(target) => {
                append_to(pool, job_id, project_id, &target.set_id, &set_id, summary).await
            }
        }
    }
    .await;
    if result.is_err()
        && let Err(cleanup) = store::keyframes::delete_set(pool, &set_id).await
    {
        tracing::error!(%set_id, error = %cleanup, "could not delete the staging set of a failed import");
    }
    result
}

fn interrupted() -> ImportError {
    ImportError {
        code: "interrupted",
        message: "another replica ended this job: its lease expired while it ran".into(),
        client: false,
    }
}

/// Extracts and lifts the features of every frame into the staging set `set_id`, chunk by chunk;
/// the summary of what it wrote (`mode` replace).
async fn fill(
    pool: &Pool,
    lease: &store::jobs::Lease,
    set_id: &str,
    source: Source<'_>,
    options: &ImportOptions,
    progress: &ProgressFn,
    started: std::time::Instant,
) -> Result<ImportSummary, ImportError> {
    let Source { dataset, raycaster } = source;
    let total = dataset.frames.len() as u64;
    progress("extracting_features", 0, total);
    let threads = Arc::new(
        rayon::ThreadPoolBuilder::new()
            .num_threads(options.threads.max(1))
            .thread_name(|i| format!("import-{i}"))
            .build()
            .map_err(ImportError::server)?,
    );
    let mut counts = Vec::with_capacity(dataset.frames.len());
    let chunk = options.chunk.max(1);
    for start in (0..dataset.frames.len()).step_by(chunk) {
        if lease.is_lost() {
            return Err(interrupted());
        }
        let end = (start + chunk).min(dataset.frames.len());
        let (dataset_c, threads_c, features) = (dataset.clone(), threads.clone(), options.features);
        let raycaster_c = raycaster.clone();
        let keyframes = tokio::task::spawn_blocking(move || {
            threads_c.install(|| {
                dataset_c.frames[start..end]
                    .par_iter()
                    .map(|frame| {
                        process_frame(&dataset_c.root, frame, &features, raycaster_c.as_deref())
                    })
                    .collect::<Result<Vec<_>, _>>()
            })
        })
        .await
        .map_err(|e| ImportError::server(format!("feature extraction panicked: {e}")))??;
        counts.extend(keyframes.iter().map(|k| k.features.len() as u64));
        store::keyframes::insert(pool, set_id, &keyframes).await?;
        progress("extracting_features", end as u64, total);
    }
    progress("activating", total, total);
    counts.sort_unstable();
    Ok(ImportSummary {
        keyframe_set: set_id.to_string(),
        mode: "replace",
        keyframes: counts.len() as u64,
        set_keyframes: counts.len() as u64,
        spaces: (!dataset.spaces.is_empty()).then_some(dataset.spaces.len()),
        features_total: counts.iter().sum(),
        features_median: counts.get(counts.len() / 2).copied().unwrap_or(0),
        seconds: started.elapsed().as_secs_f64(),
        feature_kind: options.features.kind,
        feature_config: options.features.name(),
        mesh: dataset.mesh.as_ref().map(|m| MeshSummary {
            triangles: m.triangles,
            bytes: m.bytes.len(),
            depth_agreement: m.agreement,
            pixels_compared: m.compared,
        }),
        depth_from_mesh: raycaster
            .is_some()
            .then(|| dataset.frames.iter().filter(|f| f.depth.is_none()).count() as u64),
    })
}

/// The ray caster over the stored mesh of the set `set_id` (built off the async threads).
async fn set_raycaster(
    pool: &Pool,
    set_id: &str,
) -> Result<Arc<crate::geometry::RayCaster>, ImportError> {
    let Some(bytes) = store::keyframes::mesh(pool, set_id).await? else {
        return Err(no_mesh());
    };
    tokio::task::spawn_blocking(move || {
        crate::geometry::Mesh::from_ply(&bytes)
            .map(|mesh| Arc::new(crate::geometry::RayCaster::new(&mesh)))
            .map_err(|e| {
                ImportError::server(format!(
                    "the keyframe set's stored mesh does not parse: {e}"
                ))
            })
    })
    .await
    .map_err(|e| ImportError::server(format!("building the ray caster panicked: {e}")))?
}

fn no_mesh() -> ImportError {
    ImportError::conflict(
        "no_mesh",
        "the frames have no depth, and the project's keyframe set has no mesh to ray-cast it \
         from: give the frames depth, or import the set again with its mesh.ply",
    )
}

/// The frames an import describes, and where the depth of those without it comes from.
struct Source<'a> {
    dataset: &'a Arc<Dataset>,
    /// The set's mesh, for frames without depth (posed photos appended to the set).
    raycaster: Option<Arc<crate::geometry::RayCaster>>,
}

/// Makes the filled staging set the project's active set (with the dataset's spaces) and ends
/// the job `succeeded`, in one transaction.
async fn activate(
    pool: &Pool,
    job_id: &str,
    project_id: &str,
    set_id: &str,
    dataset: &Dataset,
    summary: ImportSummary,
) -> Result<ImportSummary, ImportError> {
    let spaces = (!dataset.spaces.is_empty()).then_some(dataset.spaces.as_slice());
    let result = serde_json::to_value(&summary).map_err(ImportError::server)?;
    match store::keyframes::activate(pool, project_id, set_id, spaces, job_id, &result).await? {
        Some(_) => Ok(summary),
        None => Err(interrupted()),
    }
}

/// Moves the filled staging set's keyframes into the active set `active_id` and ends the job
/// `succeeded`, in one transaction (`store::keyframes::append`).
async fn append_to(
    pool: &Pool,
    job_id: &str,
    project_id: &str,
    active_id: &str,
    staging_id: &str,
    mut summary: ImportSummary,
) -> Result<ImportSummary, ImportError> {
    summary.keyframe_set = active_id.to_string();
    summary.mode = "append";
    summary.spaces = None;
    summary.mesh = None;
    use store::keyframes::Appended;
    match store::keyframes::append(pool, project_id, active_id, staging_id, job_id, |total| {
        summary.set_keyframes = total;
        serde_json::to_value(&summary).unwrap_or_default()
    })
    .await?
    {
        Appended::Done => Ok(summary),
        Appended::NameTaken(name) => Err(name_taken(&name)),
        Appended::SetReplaced => Err(ImportError::conflict(
            "set_replaced",
            "the project's keyframe set was replaced while appending to it: append again",
        )),
        Appended::JobLost => Err(interrupted()),
    }
}

fn process_frame(
    root: &Path,
    frame: &dataset::Frame,
    features: &FeatureConfig,
    raycaster: Option<&crate::geometry::RayCaster>,
) -> Result<NewKeyframe, ImportError> {
    let rel = |p: &PathBuf| p.strip_prefix(root).unwrap_or(p).display().to_string();
    let image = std::fs::read(&frame.rgb).map_err(ImportError::server)?;
    let image_format = match image::guess_format(&image) {
        Ok(image::ImageFormat::Png) => "png",
        Ok(image::ImageFormat::Jpeg) => "jpeg",
        _ => {
            return Err(ImportError::client(
                "image_invalid",
                format!("{}: not a PNG or JPEG", rel(&frame.rgb)),
            ));
        }
    };
    let invalid =
        |e: String| ImportError::client("image_invalid", format!("{}: {e}", rel(&frame.rgb)));
    // A JPEG once and strictly: `image` alone would fill a truncated one with grey.
    let rgb = if image_format == "jpeg" {
        crate::jpeg::decode_strict(&image, u64::MAX)
            .map_err(|e| invalid(e.to_string()))?
            .image
    } else {
        image::load_from_memory(&image).map_err(|e| invalid(e.to_string()))?
    }
    .into_rgb8();
    // The frame's own depth; or, for a posed photo appended to a set with a mesh, depth ray-cast
    // from the mesh at its pose and lifted as rendered depth, as the map that learns keeps a
    // photo (`localize::keep`).
    let (depth_map, sigma_m, quantum_m, stored_depth) = match (&frame.depth, raycaster) {
        (Some(depth_file), _) => {
            let depth_bytes = std::fs::read(&depth_file.path).map_err(ImportError::server)?;
            let depth_map = depth::decode(&depth_bytes, depth_file.encoding, depth_file.scale)
                .map_err(|e| {
                    ImportError::client("depth_invalid", format!("{}: {e}", rel(&depth_file.path)))
                })?;
            let (format, quantum_m) = match depth_file.encoding {
                DepthEncoding::Png16 => ("png16", depth_file.scale),
                DepthEncoding::Npy => ("npy", 0.0),
            };
            let stored = (format, depth_file.scale, depth_bytes);
            (depth_map, depth_file.sigma_m, quantum_m, stored)
        }
        (None, Some(raycaster)) => {
            let depth_map = depth::DepthMap {
                width: frame.width,
                height: frame.height,
                metres: raycaster.depth_image(
                    &frame.world_from_camera,
                    &frame.intrinsics,
                    frame.width,
                    frame.height,
                    features.lift.max_depth_m,
                ),
            };
            let stored = ("png16", 0.001, depth::png16_millimetres(&depth_map));
            (depth_map, 0.0, 0.0, stored)
        }
        (None, None) => {
            return Err(ImportError::client(
                "file_missing",
                format!("keyframe {} has no depth", frame.name),
            ));
        }
    };
    let extracted = extract_keyframe_features(
        &rgb,
        &KeyframeDepth {
            map: &depth_map,
            image_width: rgb.width(),
            image_height: rgb.height(),
            sigma_m,
            quantum_m,
        },
        &frame.intrinsics,
        &frame.world_from_camera,
        features,
    )
    .map_err(|e| ImportError::client("features_failed", format!("{}: {e}", rel(&frame.rgb))))?;
    Ok(NewKeyframe {
        name: frame.name.clone(),
        world_from_camera: frame.world_from_camera,
        intrinsics: frame.intrinsics,
        width: frame.width,
        height: frame.height,
        space: frame.space.clone(),
        storey: frame.storey.clone(),
        path: frame.path.clone(),
        path_index: frame.index,
        image_format,
        image,
        depth: Some(stored_depth),
        features: extracted,
    })
}

/// Checks that the prepared dataset may be imported into `project_id`: it is a keyframe set, it
/// was rendered from the project's BIM model (unless `force`), and, appended to the set
/// `append_to` ([`append_target`]), none of its names is taken there. Cheap; [`run`] repeats it.
pub async fn check(
    pool: &Pool,
    project_id: &str,
    dataset: &Dataset,
    force: bool,
    append_to: Option<&AppendTarget>,
) -> Result<(), ImportError> {
    if dataset.manifest.role != Role::Keyframes {
        return Err(ImportError::client(
            "wrong_role",
            "manifest.json: role is \"queries\"; only a keyframes set can be imported",
        ));
    }
    if let (Some(project_sha), Some(dataset_sha)) = (
        store::bim::sha256(pool, project_id).await?,
        dataset.manifest.bim_sha256(),
    ) && project_sha != dataset_sha
        && !force
    {
        return Err(ImportError::client(
            "bim_mismatch",
            format!(
                "manifest.json: source.bim_sha256 is {dataset_sha}, but the project's BIM model is {project_sha}; \
                 the keyframes were rendered from another file (use force to import anyway)"
            ),
        ));
    }
    if dataset.manifest.depth.is_none() {
        let Some(target) = append_to else {
            return Err(ImportError::client(
                "depth_missing",
                "manifest.json has no \"depth\" section: keyframes need depth, unless they are \
                 posed photos appended (mode append) to a set with a mesh, which gives each its \
                 depth at its pose",
            ));
        };
        if !store::keyframes::has_mesh(pool, &target.set_id).await? {
            return Err(no_mesh());
        }
    }
    if let Some(target) = append_to {
        let names: Vec<&str> = dataset.frames.iter().map(|f| f.name.as_str()).collect();
        if let Some(name) = store::keyframes::first_name_taken(pool, &target.set_id, &names).await?
        {
            return Err(name_taken(&name));
        }
    }
    Ok(())
}

/// The active set an `append` import adds to.
pub struct AppendTarget {
    pub set_id: String,
    pub features: FeatureConfig,
}

/// The project's active set and its feature config, for an `append` import: `no_keyframe_set`
/// without one, `keyframe_set_unreadable` when its stored config does not parse.
pub async fn append_target(pool: &Pool, project_id: &str) -> Result<AppendTarget, ImportError> {
    let Some(set_id) = store::keyframes::active_set_id(pool, project_id).await? else {
        return Err(ImportError::conflict(
            "no_keyframe_set",
            "the project has no keyframe set to append to: import one first",
        ));
    };
    match store::keyframes::feature_config(pool, &set_id).await? {
        Some(Ok(features)) => Ok(AppendTarget { set_id, features }),
        Some(Err(reason)) => Err(ImportError::conflict(
            "keyframe_set_unreadable",
            format!("the project's keyframe set {set_id} cannot be used: {reason}"),
        )),
        None => Err(ImportError::conflict(
            "set_replaced",
            "the project's keyframe set was replaced while appending to it",
        )),
    }
}

fn name_taken(name: &str) -> ImportError {
    ImportError::conflict(
        "keyframe_name_taken",
        format!(
            "the project's keyframe set already has a keyframe {name:?}: appended frames need \
             names of their own"
        ),
    )
}

/// [`prepare`] and [`run`] in one call, without progress reporting: for tools, benchmarks and
/// tests that import a dataset on disk into an existing project.
pub async fn import_path(
    pool: &Pool,
    project_id: &str,
    source: &Path,
    work_dir: &Path,
    options: &ImportOptions,
) -> Result<ImportSummary, ImportError> {
    let (source, work_dir, prepare_options) = (
        source.to_path_buf(),
        work_dir.to_path_buf(),
        options.clone(),
    );
    let prepared =
        tokio::task::spawn_blocking(move || prepare(&source, &work_dir, &prepare_options))
            .await
            .map_err(|e| ImportError::server(format!("preparing the import panicked: {e}")))??;
    run(pool, project_id, prepared, options, Arc::new(|_, _, _| {})).await
}
