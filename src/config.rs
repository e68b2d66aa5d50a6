//! The service's configuration: one clap struct, every option a flag with a `BIMLOC_*`
//! environment variable. `bimloc serve --help` documents all of it; `bimloc.env.example` is a
//! sample environment file.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

use crate::localize::LocalizeConfig;
use crate::vision::{PnpConfig, PnpSolver};

pub use crate::vision::FeatureKind;

/// bimloc: visual localization of photos in a building's BIM model.
#[derive(Debug, Parser)]
#[command(name = "bimloc", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// What to run.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the HTTP service.
    Serve(Box<Config>),
    /// Import a keyframe dataset (format v1 directory or archive, or Isaac Sim Replicator
    /// output) into a project of a database, locally, with a progress bar.
    Import(ImportArgs),
}

/// `bimloc import`.
#[derive(Debug, Clone, clap::Args)]
pub struct ImportArgs {
    /// The database: a SQLite file (a path or `sqlite://PATH`; created if missing) or a
    /// PostgreSQL database (`postgres://user[:password]@host[:port]/db`).
    #[arg(long, env = "BIMLOC_DB", default_value = "./bimloc.db")]
    pub db: crate::store::Location,

    /// The project to import into.
    #[arg(long)]
    pub project: String,

    /// Create the project (named as its id) when it does not exist.
    #[arg(long)]
    pub create: bool,

    /// Import even when the dataset was rendered from another BIM file than the project's.
    #[arg(long)]
    pub force: bool,

    /// Add the dataset's frames to the project's keyframe set (described with the set's feature
    /// config; `--features` is not used) instead of replacing it: a capture of the real building
    /// beside the BIM's renders.
    #[arg(long)]
    pub append: bool,

    /// Threads extracting features. Default: the number of CPU cores.
    #[arg(long, env = "BIMLOC_IMPORT_THREADS")]
    pub threads: Option<usize>,

    /// Most bytes an archive may expand to.
    #[arg(long, env = "BIMLOC_MAX_ARCHIVE_EXPANDED_BYTES", default_value_t = 8 << 30)]
    pub max_archive_expanded_bytes: u64,

    /// The feature kind to extract: `orb` or `sift` (RootSIFT).
    #[arg(long, env = "BIMLOC_FEATURES", default_value_t = FeatureKind::default_kind())]
    pub features: FeatureKind,

    /// The dataset: a directory, or a .zip / .tar / .tar.gz archive.
    pub path: PathBuf,
}

/// Log line format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Human,
    /// One JSON object per line.
    Json,
}

/// Configuration of `bimloc serve`.
#[derive(Debug, Clone, Parser)]
pub struct Config {
    /// Address to listen on. Anything but loopback needs a token (or --insecure-open).
    #[arg(long, env = "BIMLOC_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,

    /// The database: a SQLite file (a path or `sqlite://PATH`; created, with its schema, on first
    /// start), or a PostgreSQL database that replicas share
    /// (`postgres://user[:password]@host[:port]/db`; the schema is created in it).
    #[arg(long, env = "BIMLOC_DB", default_value = "./bimloc.db")]
    pub db: crate::store::Location,

    /// Bearer token that may read and write everything (create/delete projects, uploads, imports).
    #[arg(long, env = "BIMLOC_ADMIN_TOKEN", hide_env_values = true)]
    pub admin_token: Option<String>,

    /// Bearer token that may read and localize, but not write.
    #[arg(long, env = "BIMLOC_CLIENT_TOKEN", hide_env_values = true)]
    pub client_token: Option<String>,

    /// File of further tokens, one `admin:TOKEN` or `client:TOKEN` per line (`#` starts a comment).
    #[arg(long, env = "BIMLOC_TOKENS_FILE")]
    pub tokens_file: Option<PathBuf>,

    /// Run without tokens on a non-loopback address (everyone may read and write).
    #[arg(long, env = "BIMLOC_INSECURE_OPEN")]
    pub insecure_open: bool,

    /// Log format.
    #[arg(long, env = "BIMLOC_LOG_FORMAT", value_enum, default_value_t = LogFormat::Human)]
    pub log_format: LogFormat,

    /// Concurrent CPU-heavy requests (imports, localize); more are answered 503 + Retry-After.
    /// Default: the number of CPU cores.
    #[arg(long, env = "BIMLOC_CPU_WORKERS")]
    pub cpu_workers: Option<usize>,

    /// Largest JSON request body, bytes.
    #[arg(long, env = "BIMLOC_MAX_JSON_BYTES", default_value_t = 1 << 20)]
    pub max_json_bytes: usize,

    /// Largest upload (keyframe archive, IFC file, ONNX model), bytes. Applies to those routes only.
    #[arg(long, env = "BIMLOC_MAX_UPLOAD_BYTES", default_value_t = 2 << 30)]
    pub max_upload_bytes: usize,

    /// Largest photo sent to localize, bytes.
    #[arg(long, env = "BIMLOC_MAX_IMAGE_BYTES", default_value_t = 32 << 20)]
    pub max_image_bytes: usize,

    /// Time limit for one request (upload routes excepted), seconds.
    #[arg(long, env = "BIMLOC_REQUEST_TIMEOUT_SECS", default_value_t = 120)]
    pub request_timeout_secs: u64,

    /// Time limit for one upload request (sending the body included), seconds. Work an upload
    /// starts in the background (imports) is not bound by it.
    #[arg(long, env = "BIMLOC_UPLOAD_TIMEOUT_SECS", default_value_t = 3600)]
    pub upload_timeout_secs: u64,

    /// On SIGTERM / Ctrl-C, how long in-flight requests may take to finish, seconds.
    #[arg(long, env = "BIMLOC_SHUTDOWN_GRACE_SECS", default_value_t = 30)]
    pub shutdown_grace_secs: u64,

    /// Most connections open at once. One more closes the oldest idle connection (one with no
    /// request in flight), or is closed itself when every open one is busy.
    #[arg(long, env = "BIMLOC_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,

    /// A new connection's first request header must be complete this long after it opened,
    /// seconds; else it is closed.
    #[arg(long, env = "BIMLOC_HEADER_TIMEOUT_SECS", default_value_t = 10)]
    pub header_timeout_secs: u64,

    /// A kept-alive connection is closed this long after its last response unless the next
    /// request's header is complete by then, seconds.
    #[arg(long, env = "BIMLOC_KEEP_ALIVE_SECS", default_value_t = 30)]
    pub keep_alive_secs: u64,

    /// Origins allowed by CORS (repeat or comma-separate; `*` for any). Default: none.
    #[arg(long, env = "BIMLOC_CORS_ORIGINS", value_delimiter = ',')]
    pub cors_origins: Vec<String>,

    /// A demo directory (`keyframes/`, optional `model.onnx`) imported at start-up as the
    /// project `demo` when that project does not exist yet. `make run` passes `demo/`.
    #[arg(long, env = "BIMLOC_DEMO_DIR")]
    pub demo_dir: Option<PathBuf>,

    /// Most bytes a keyframe archive may expand to when unpacked (zip-bomb guard).
    #[arg(long, env = "BIMLOC_MAX_ARCHIVE_EXPANDED_BYTES", default_value_t = 8 << 30)]
    pub max_archive_expanded_bytes: u64,

    /// Where uploaded archives are kept and unpacked while they are imported. Default: the
    /// system's temporary directory.
    #[arg(long, env = "BIMLOC_WORK_DIR")]
    pub work_dir: Option<PathBuf>,

    /// Threads extracting features during an import. Default: the number of CPU cores.
    #[arg(long, env = "BIMLOC_IMPORT_THREADS")]
    pub import_threads: Option<usize>,

    /// Imports this replica runs at a time, each holding a CPU worker. 0: it accepts imports
    /// (validates them and queues them with their archive in the database) and leaves them to
    /// other replicas; only with PostgreSQL, where other replicas can run them.
    #[arg(long, env = "BIMLOC_IMPORT_WORKERS", default_value_t = 1)]
    pub import_workers: usize,

    /// Seconds a job is held without a renewal (renewed every third of it). Replicas sharing a
    /// database take back the jobs of a dead replica this long after its last renewal (they look
    /// every third of it): an import goes back to the queue to run again from its stored upload.
    #[arg(long, env = "BIMLOC_JOB_LEASE_SECS", default_value_t = 30)]
    pub job_lease_secs: u64,

    /// The ONNX Runtime shared library (libonnxruntime.so.1.NN, NN >= 24) to load at start-up.
    /// Default: `.ort/lib/libonnxruntime.so` (where scripts/setup.sh puts it) in the current
    /// directory, else under the directory bimloc was built in.
    #[arg(long, env = "ORT_DYLIB_PATH")]
    pub ort_dylib_path: Option<PathBuf>,

    /// Intra-op threads of each PoseNet session (ONNX Runtime). 1 suits small machines: more
    /// threads on few cores made latency worse, not better.
    #[arg(long, env = "BIMLOC_ONNX_THREADS", default_value_t = 1)]
    pub onnx_threads: usize,

    /// Feature kind of keyframe imports that do not name one (`features` field): `orb` or
    /// `sift` (RootSIFT).
    #[arg(long, env = "BIMLOC_FEATURES", default_value_t = FeatureKind::default_kind())]
    pub features: FeatureKind,

    /// Most bytes the keyframe indexes of localize may hold together in memory; the least
    /// recently used project's index is dropped first (and loaded again when it is needed).
    #[arg(long, env = "BIMLOC_INDEX_CACHE_BYTES", default_value_t = 1 << 30)]
    pub index_cache_bytes: usize,

    /// Most pixels of a photo sent to localize (6000 x 4000 by default); larger ones are
    /// refused (422 `image_too_large`) before they are decoded, however small the file.
    /// Decoding and feature extraction cost about 7 bytes a pixel, and at most `--cpu-workers`
    /// photos are worked on at once: that product bounds the photos' memory.
    #[arg(long, env = "BIMLOC_MAX_PHOTO_PIXELS", default_value_t = 24_000_000)]
    pub max_photo_pixels: u64,

    #[command(flatten)]
    pub localize: LocalizeArgs,
}

/// The documented knobs of localize (`LocalizeConfig`); each request's `options` may override
/// `top_k`, `retrieval_k` and `max_features`.
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct LocalizeArgs {
    /// Keyframes matched against, nearest to the coarse pose first.
    #[arg(long, env = "BIMLOC_TOP_K", default_value_t = 6)]
    pub top_k: usize,

    /// With a prior: keyframes that place recognition ranks first, matched besides those near
    /// the prior (0: the prior is trusted). Without one, place recognition always runs.
    #[arg(long, env = "BIMLOC_RETRIEVAL_K", default_value_t = 0)]
    pub retrieval_k: usize,

    /// With a prior whose nearest keyframes give no pose: place recognition among the keyframes
    /// within this many metres of it (0: off).
    #[arg(long, env = "BIMLOC_PRIOR_FALLBACK_M", default_value_t = 5.0)]
    pub prior_fallback_m: f64,

    /// ... and the places that search tries, at most (without a prior: --places-tried).
    #[arg(long, env = "BIMLOC_PRIOR_FALLBACK_PLACES", default_value_t = 1)]
    pub prior_fallback_places: usize,

    /// Shortlist score: this many degrees of viewing-angle difference weigh as much as 1 m.
    #[arg(long, env = "BIMLOC_DEGREES_PER_METRE", default_value_t = 30.0)]
    pub degrees_per_metre: f64,

    /// Shortlist: keyframes looking more than this away from the pose's direction are skipped,
    /// degrees.
    #[arg(long, env = "BIMLOC_MAX_VIEW_ANGLE_DEG", default_value_t = 100.0)]
    pub max_view_angle_deg: f64,

    /// Fewer pooled correspondences than this: `too_few_matches`.
    #[arg(long, env = "BIMLOC_MIN_MATCHES", default_value_t = 20)]
    pub min_matches: usize,

    /// Refuse a refined pose whose camera centre's standard deviation along its weakest
    /// direction (from the final fit) exceeds this, metres (`ill_conditioned`).
    #[arg(long, env = "BIMLOC_MAX_POSITION_STD_M", default_value_t = 0.1)]
    pub max_position_std_m: f64,

    /// Refuse a refined pose when the plane of its inliers admits another pose (25 cm or 5 deg
    /// away) that explains at least this share of its inlier count (`ambiguous_pose`; 0: off).
    #[arg(long, env = "BIMLOC_MAX_RIVAL_SHARE", default_value_t = crate::localize::AMBIGUOUS_SHARE)]
    pub max_rival_share: f64,

    /// Refuse a refined pose when the keyframes that gave at least a tenth of its inliers,
    /// refitted alone, move its camera centre by more than this many of their fit's standard
    /// deviations and more than 5 cm (`steered_by_few`; 0: off).
    #[arg(long, env = "BIMLOC_MAX_SUPPORT_SHIFT_SIGMAS", default_value_t = 3.0)]
    pub max_support_shift_sigmas: f64,

    /// Leave out of a pose's inliers those that the keyframe set's mesh hides from its camera
    /// (sets without a mesh are not checked).
    #[arg(long, env = "BIMLOC_DROP_HIDDEN_INLIERS", default_value_t = true, action = clap::ArgAction::Set)]
    pub drop_hidden_inliers: bool,

    /// Place recognition (photos without a prior): keyframes ranked and grouped into places.
    #[arg(long, env = "BIMLOC_PLACES_CANDIDATES", default_value_t = 100)]
    pub places_candidates: usize,

    /// Place recognition: ... and at least this share of the keyframes searched (0: the count
    /// alone; the vocabulary ranks a photo's place lower in larger sets).
    #[arg(long, env = "BIMLOC_PLACES_CANDIDATES_SHARE", default_value_t = 0.1)]
    pub places_candidates_share: f64,

    /// Place recognition: of the candidates, only this many (the best by distinct signature
    /// agreements) are re-ranked by matching (0: all).
    #[arg(long, env = "BIMLOC_PLACES_RERANKED", default_value_t = 0)]
    pub places_reranked: usize,

    /// Place recognition: the photo's strongest features that re-rank the candidates.
    #[arg(long, env = "BIMLOC_PLACES_RANK_FEATURES", default_value_t = 500)]
    pub places_rank_features: usize,

    /// Place recognition: samples of the PnP-RANSAC that checks each re-ranked candidate's
    /// matches; candidates rank by its inliers (0: by their matches, unchecked).
    #[arg(long, env = "BIMLOC_PLACES_VERIFY_SAMPLES", default_value_t = 200)]
    pub places_verify_samples: usize,

    /// Place recognition, with `--places-reranked` N > 0: the N are those whose distinct
    /// signature agreements one pose explains best, instead of those with the most agreements.
    #[arg(long, env = "BIMLOC_PLACES_VERIFY_SIGNATURES", default_value_t = false, action = clap::ArgAction::Set)]
    pub places_verify_signatures: bool,

    /// Place recognition: candidates are re-ranked 20 at a time, in the vocabulary's order,
    /// until one has this many verified inliers (0: all are re-ranked).
    #[arg(long, env = "BIMLOC_PLACES_RERANK_STOP_INLIERS", default_value_t = 15)]
    pub places_rerank_stop_inliers: usize,

    /// Place recognition: places matched and solved at most, best first.
    #[arg(long, env = "BIMLOC_PLACES_TRIED", default_value_t = 3)]
    pub places_tried: usize,

    /// Place recognition: a place refined with this many inliers ends the search.
    #[arg(long, env = "BIMLOC_PLACES_STOP_INLIERS", default_value_t = 60)]
    pub places_stop_inliers: usize,

    /// Shortlist distance: height differences count this many times (floors are opaque).
    #[arg(long, env = "BIMLOC_VERTICAL_WEIGHT", default_value_t = 3.0)]
    pub vertical_weight: f64,

    /// Resample each photo to the keyframes' median focal length before extracting features
    /// (`true` or `false`).
    #[arg(long, env = "BIMLOC_RESAMPLE_PHOTO", default_value_t = true, action = clap::ArgAction::Set)]
    pub resample_photo: bool,

    /// SIFT sets: describe a photo with at least 1.8 times the keyframes' focal length once, at
    /// twice it, from its own pixels, instead of resampled with OpenCV's doubled first octave
    /// and again at its own resolution (`true` or `false`).
    #[arg(long, env = "BIMLOC_SIFT_NATIVE_FIRST_OCTAVE", default_value_t = true, action = clap::ArgAction::Set)]
    pub sift_native_first_octave: bool,

    /// ... at this many times the keyframes' focal length (1 to 2; 2 is the keyframes' doubled
    /// first octave pixel for pixel, 1.5 describes 0.56 times the pixels).
    #[arg(long, env = "BIMLOC_SIFT_NATIVE_SCALE", default_value_t = LocalizeConfig::default().sift_native_scale)]
    pub sift_native_scale: f64,

    /// Features extracted from a photo, at most.
    #[arg(long, env = "BIMLOC_MAX_FEATURES", default_value_t = 2000)]
    pub max_features: usize,

    /// Lowe's ratio test of descriptor matching (best < ratio x second best).
    #[arg(long, env = "BIMLOC_MATCH_RATIO", default_value_t = 0.8)]
    pub match_ratio: f32,

    /// PnP-RANSAC inlier threshold, pixels (of the photo resampled to the keyframes' focal
    /// length).
    #[arg(long, env = "BIMLOC_PNP_THRESHOLD_PX", default_value_t = 2.0)]
    pub pnp_threshold_px: f32,

    /// PnP-RANSAC iterations at most.
    #[arg(long, env = "BIMLOC_PNP_ITERATIONS", default_value_t = 10_000)]
    pub pnp_iterations: i32,

    /// Inliers a refined pose needs (30: no correct refined pose measured had fewer than 37,
    /// a wrong one 26; docs/benchmarks.md section 0c).
    #[arg(long, env = "BIMLOC_MIN_INLIERS", default_value_t = 30)]
    pub min_inliers: usize,

    /// PnP minimal solver: `lambda_twist` (native), or OpenCV's `ap3p` or `p3p` (slower; for
    /// comparison).
    #[arg(long, env = "BIMLOC_PNP_SOLVER", default_value_t = PnpConfig::default().solver)]
    pub pnp_solver: PnpSolver,

    /// PnP-RANSAC draws its samples in order of match quality (PROSAC) (`true` or `false`).
    #[arg(long, env = "BIMLOC_PNP_PROSAC", default_value_t = true, action = clap::ArgAction::Set)]
    pub pnp_prosac: bool,

    /// PnP-RANSAC drops hypotheses by a sequential probability ratio test (`true` or `false`).
    #[arg(long, env = "BIMLOC_PNP_SPRT", default_value_t = true, action = clap::ArgAction::Set)]
    pub pnp_sprt: bool,

    /// PnP's final fit on the inliers: Cauchy loss with this scale, pixels (0: least squares).
    #[arg(long, env = "BIMLOC_PNP_FINAL_LOSS_SCALE_PX", default_value_t = PnpConfig::default().final_loss_scale_px.unwrap_or(0.0))]
    pub pnp_final_loss_scale_px: f64,

    /// PnP-RANSAC gives up after this many samples (0: never) when no hypothesis has reached
    /// `--pnp-give-up-fraction` of the inliers needed.
    #[arg(long, env = "BIMLOC_PNP_GIVE_UP_AFTER", default_value_t = LocalizeConfig::default().pnp.give_up_after)]
    pub pnp_give_up_after: usize,

    /// See `--pnp-give-up-after`.
    #[arg(long, env = "BIMLOC_PNP_GIVE_UP_FRACTION", default_value_t = PnpConfig::default().give_up_fraction)]
    pub pnp_give_up_fraction: f64,

    /// Guided re-matching after the first pose (`true` or `false`).
    #[arg(long, env = "BIMLOC_GUIDED", default_value_t = true, action = clap::ArgAction::Set)]
    pub guided: bool,

    /// Guided re-matching: search radius around each projected keyframe point, pixels.
    #[arg(long, env = "BIMLOC_GUIDED_RADIUS_PX", default_value_t = 4.0)]
    pub guided_radius_px: f64,

    /// Guided re-matching: keyframes near the first pose added to the candidates.
    #[arg(long, env = "BIMLOC_GUIDED_KEYFRAMES", default_value_t = 12)]
    pub guided_keyframes: usize,

    /// Guided re-matching against the photo's features at its own resolution when it was
    /// resampled down (`true` or `false`).
    #[arg(long, env = "BIMLOC_GUIDED_FULL_RESOLUTION", default_value_t = true, action = clap::ArgAction::Set)]
    pub guided_full_resolution: bool,

    /// Guided re-matching at the photo's own resolution: at most this many times the resampled
    /// photo's resolution.
    #[arg(
        long,
        env = "BIMLOC_GUIDED_FULL_RESOLUTION_SCALE",
        default_value_t = LocalizeConfig::default().guided.full_resolution_scale
    )]
    pub guided_full_resolution_scale: f64,

    /// Guided re-matching: rounds of re-matching and re-solving at most.
    #[arg(long, env = "BIMLOC_GUIDED_ROUNDS", default_value_t = 4)]
    pub guided_rounds: usize,

    /// Guided re-matching, ORB: largest Hamming distance of a re-match, bits.
    #[arg(long, env = "BIMLOC_GUIDED_MAX_DISTANCE_BITS", default_value_t = 50.0)]
    pub guided_max_distance_bits: f32,

    /// Guided re-matching, RootSIFT: largest Euclidean distance of a re-match.
    #[arg(long, env = "BIMLOC_GUIDED_MAX_L2", default_value_t = 0.6)]
    pub guided_max_l2: f32,

    /// Refined poses need inliers in at least this many cells of a 6 x 4 grid over the photo.
    #[arg(long, env = "BIMLOC_GUIDED_MIN_CELLS", default_value_t = 4)]
    pub guided_min_cells: usize,

    /// Refined re-matched poses need at least this share of the re-matched correspondences as
    /// inliers (`weak_support`).
    #[arg(long, env = "BIMLOC_GUIDED_MIN_INLIER_RATIO", default_value_t = 0.2)]
    pub guided_min_inlier_ratio: f64,

    /// Guided re-matching: inliers the first pose needs to start it.
    #[arg(long, env = "BIMLOC_GUIDED_MIN_FIRST_INLIERS", default_value_t = 12)]
    pub guided_min_first_inliers: usize,

    /// Guided re-matching: a photo without a first pose at the pixel threshold is tried again
    /// at this angle when it is wider (degrees; 0: not tried again). The pose must then be
    /// confirmed by re-matching at the pixel threshold.
    #[arg(
        long,
        env = "BIMLOC_GUIDED_FIRST_THRESHOLD_DEG",
        default_value_t = LocalizeConfig::default().guided.first_threshold_deg
    )]
    pub guided_first_threshold_deg: f64,
}

impl Default for LocalizeArgs {
    fn default() -> Self {
        let c = LocalizeConfig::default();
        Self {
            top_k: c.top_k,
            retrieval_k: c.retrieval_k,
            prior_fallback_m: c.prior_fallback_m,
            prior_fallback_places: c.prior_fallback_places,
            degrees_per_metre: c.degrees_per_metre,
            max_view_angle_deg: c.max_view_angle_deg,
            min_matches: c.min_matches,
            max_position_std_m: c.max_position_std_m,
            max_rival_share: c.max_rival_share,
            max_support_shift_sigmas: c.max_support_shift_sigmas,
            drop_hidden_inliers: c.drop_hidden_inliers,
            places_candidates: c.places.candidates,
            places_candidates_share: c.places.candidates_share,
            places_reranked: c.places.reranked,
            places_rank_features: c.places.rank_features,
            places_verify_samples: c.places.verify_samples,
            places_verify_signatures: c.places.verify_signatures,
            places_rerank_stop_inliers: c.places.rerank_stop_inliers,
            places_tried: c.places.tried,
            places_stop_inliers: c.places_stop_inliers,
            vertical_weight: c.vertical_weight,
            resample_photo: c.resample_photo,
            sift_native_first_octave: c.sift_native_first_octave,
            sift_native_scale: c.sift_native_scale,
            max_features: c.max_features,
            match_ratio: c.matching.ratio,
            pnp_threshold_px: c.pnp.reprojection_threshold_px,
            pnp_iterations: c.pnp.iterations,
            min_inliers: c.pnp.min_inliers,
            pnp_solver: c.pnp.solver,
            pnp_prosac: c.pnp.prosac,
            pnp_sprt: c.pnp.sprt,
            pnp_final_loss_scale_px: c.pnp.final_loss_scale_px.unwrap_or(0.0),
            pnp_give_up_after: c.pnp.give_up_after,
            pnp_give_up_fraction: c.pnp.give_up_fraction,
            guided: c.guided.enabled,
            guided_radius_px: c.guided.radius_px,
            guided_keyframes: c.guided.keyframes,
            guided_full_resolution: c.guided.full_resolution,
            guided_full_resolution_scale: c.guided.full_resolution_scale,
            guided_rounds: c.guided.rounds,
            guided_max_distance_bits: c.guided.max_distance,
            guided_max_l2: c.guided.max_l2,
            guided_min_cells: c.guided.min_cells,
            guided_min_inlier_ratio: c.guided.min_inlier_ratio,
            guided_min_first_inliers: c.guided.min_first_inliers,
            guided_first_threshold_deg: c.guided.first_threshold_deg,
        }
    }
}

impl LocalizeArgs {
    /// The localize configuration these flags give.
    pub fn config(&self) -> LocalizeConfig {
        let mut c = LocalizeConfig {
            top_k: self.top_k.clamp(1, 64),
            retrieval_k: self.retrieval_k.min(64),
            max_features: self.max_features.clamp(100, 10_000),
            vertical_weight: self.vertical_weight.clamp(0.0, 100.0),
            degrees_per_metre: self.degrees_per_metre.max(1e-3),
            max_view_angle_deg: self.max_view_angle_deg.clamp(0.0, 180.0),
            min_matches: self.min_matches.max(4),
            resample_photo: self.resample_photo,
            sift_native_first_octave: self.sift_native_first_octave,
            sift_native_scale: self.sift_native_scale.clamp(1.0, 2.0),
            max_position_std_m: self.max_position_std_m.max(0.0),
            max_rival_share: self.max_rival_share.clamp(0.0, 10.0),
            max_support_shift_sigmas: self.max_support_shift_sigmas.clamp(0.0, 1000.0),
            drop_hidden_inliers: self.drop_hidden_inliers,
            places_stop_inliers: self.places_stop_inliers,
            prior_fallback_m: self.prior_fallback_m.clamp(0.0, 1000.0),
            prior_fallback_places: self.prior_fallback_places.clamp(1, 20),
            ..LocalizeConfig::default()
        };
        c.places.candidates = self.places_candidates.clamp(1, 500);
        c.places.candidates_share = self.places_candidates_share.clamp(0.0, 1.0);
        c.places.reranked = self.places_reranked.min(c.places.candidates);
        c.places.tried = self.places_tried.clamp(1, 20);
        c.places.verify_samples = self.places_verify_samples.min(100_000);
        c.places.verify_signatures = self.places_verify_signatures;
        c.places.rerank_stop_inliers = self.places_rerank_stop_inliers;
        c.places.rank_features = self.places_rank_features.max(50);
        c.matching.ratio = self.match_ratio.clamp(0.1, 1.0);
        c.pnp.reprojection_threshold_px = self.pnp_threshold_px.clamp(0.1, 50.0);
        c.pnp.iterations = self.pnp_iterations.max(1);
        c.pnp.min_inliers = self.min_inliers.max(6);
        c.pnp.solver = self.pnp_solver;
        c.pnp.prosac = self.pnp_prosac;
        c.pnp.sprt = self.pnp_sprt;
        c.pnp.final_loss_scale_px =
            (self.pnp_final_loss_scale_px > 0.0).then(|| self.pnp_final_loss_scale_px.min(50.0));
        c.pnp.give_up_after = self.pnp_give_up_after;
        c.pnp.give_up_fraction = self.pnp_give_up_fraction.clamp(0.0, 1.0);
        c.guided.enabled = self.guided;
        c.guided.radius_px = self.guided_radius_px.clamp(0.5, 50.0);
        c.guided.keyframes = self.guided_keyframes.min(64);
        c.guided.full_resolution = self.guided_full_resolution;
        c.guided.full_resolution_scale = self.guided_full_resolution_scale.clamp(1.0, 8.0);
        c.guided.rounds = self.guided_rounds.min(20);
        c.guided.max_distance = self.guided_max_distance_bits.clamp(0.0, 256.0);
        c.guided.max_l2 = self.guided_max_l2.clamp(0.0, 2.0);
        c.guided.min_cells = self.guided_min_cells.min(24);
        c.guided.min_inlier_ratio = self.guided_min_inlier_ratio.clamp(0.0, 1.0);
        c.guided.min_first_inliers = self.guided_min_first_inliers.max(6);
        c.guided.first_threshold_deg = self.guided_first_threshold_deg.clamp(0.0, 5.0);
        c
    }
}

impl Config {
    /// The defaults, with `db` as given; no environment variables are read. Tests start here.
    pub fn with_db(db: impl Into<crate::store::Location>) -> Self {
        Config {
            bind: "127.0.0.1:8080".parse().expect("valid address"),
            db: db.into(),
            admin_token: None,
            client_token: None,
            tokens_file: None,
            insecure_open: false,
            log_format: LogFormat::Human,
            cpu_workers: None,
            max_json_bytes: 1 << 20,
            max_upload_bytes: 2 << 30,
            max_image_bytes: 32 << 20,
            request_timeout_secs: 120,
            upload_timeout_secs: 3600,
            shutdown_grace_secs: 30,
            max_connections: 1024,
            header_timeout_secs: 10,
            keep_alive_secs: 30,
            cors_origins: Vec::new(),
            demo_dir: None,
            max_archive_expanded_bytes: 8 << 30,
            work_dir: None,
            import_threads: None,
            import_workers: 1,
            job_lease_secs: 30,
            ort_dylib_path: None,
            onnx_threads: 1,
            features: FeatureKind::default_kind(),
            index_cache_bytes: 1 << 30,
            max_photo_pixels: 24_000_000,
            localize: LocalizeArgs::default(),
        }
    }

    /// Where imports unpack their archives.
    pub fn work_dir(&self) -> PathBuf {
        self.work_dir.clone().unwrap_or_else(std::env::temp_dir)
    }

    /// The import settings this configuration asks for, with features of `kind` (the
    /// configured default when `None`).
    pub fn import_options(
        &self,
        force: bool,
        kind: Option<FeatureKind>,
    ) -> crate::keyframes::import::ImportOptions {
        let mut options = crate::keyframes::import::ImportOptions {
            force,
            features: crate::keyframes::FeatureConfig::of_kind(kind.unwrap_or(self.features)),
            ..Default::default()
        };
        options.archive_limits.max_bytes = self.max_archive_expanded_bytes;
        if let Some(threads) = self.import_threads {
            options.threads = threads.max(1);
        }
        options.job_lease = self.job_lease();
        options
    }

    /// How long a job is held without a renewal (`--job-lease-secs`).
    pub fn job_lease(&self) -> std::time::Duration {
        std::time::Duration::from_secs(self.job_lease_secs.max(1))
    }

    /// Concurrent CPU-heavy requests: `cpu_workers`, or the number of cores.
    pub fn cpu_workers(&self) -> usize {
        self.cpu_workers
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()))
            .max(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The flags' defaults are `LocalizeConfig`'s documented defaults.
    #[test]
    fn localize_flags_default_to_the_documented_config() {
        assert_eq!(LocalizeArgs::default().config(), LocalizeConfig::default());
    }

    /// `with_db` and clap's defaults must agree.
    #[test]
    fn with_db_matches_clap_defaults() {
        let parsed = Config::try_parse_from(["serve", "--db", "x.db"]).unwrap();
        let built = Config::with_db("x.db");
        // Environment variables may be set where tests run; compare what they cannot touch here.
        assert_eq!(format!("{:?}", built.log_format), "Human");
        if std::env::vars().all(|(k, _)| !k.starts_with("BIMLOC_") && k != "ORT_DYLIB_PATH") {
            assert_eq!(format!("{parsed:?}"), format!("{built:?}"));
        }
    }
}
