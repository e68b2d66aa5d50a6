//! What every handler can reach.

use std::sync::Arc;

use crate::config::Config;
use crate::store::Pool;

use super::auth::Tokens;
use super::cpu::CpuLimiter;
use super::metrics::Metrics;

/// The handlers' shared state (cheap to clone).
#[derive(Clone)]
pub struct AppState {
    /// The database pool (SQLite or PostgreSQL).
    pub pool: Pool,
    /// The configuration the service started with.
    pub config: Arc<Config>,
    /// The bound on CPU-heavy work (imports, localize).
    pub cpu: CpuLimiter,
    /// Request counters and latency histograms for `/metrics`.
    pub metrics: Arc<Metrics>,
    /// The configured bearer tokens.
    pub tokens: Arc<Tokens>,
    /// The import queue replicas share: uploads are stored with their jobs, and this replica's
    /// `--import-workers` loops claim queued imports.
    pub imports: crate::keyframes::queue::ImportQueue,
    /// Loaded PoseNet models, keyed by the ONNX file's sha256.
    pub models: crate::posenet::ModelCache,
    /// Per-project keyframe indexes for localize, reloaded when the active set changes.
    pub index: crate::localize::IndexCache,
    /// How photos are localized (from the configuration's localize flags).
    pub localize: Arc<crate::localize::LocalizeConfig>,
}
