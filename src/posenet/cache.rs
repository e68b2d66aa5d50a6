//! A small cache of loaded models, keyed by the ONNX file's sha256.

use std::sync::{Arc, Mutex};

use super::{ContractError, PoseNet};

/// Loaded [`PoseNet`]s keyed by sha256, at most `capacity` of them (the least recently used is
/// dropped first; a model still in use elsewhere lives on in its `Arc`). Cheap to clone: clones
/// share the cache.
#[derive(Clone)]
pub struct ModelCache {
    inner: Arc<Mutex<Inner>>,
    capacity: usize,
    intra_threads: usize,
}

struct Inner {
    /// `(sha256, model, last use)`.
    entries: Vec<(String, Arc<PoseNet>, u64)>,
    clock: u64,
}

impl std::fmt::Debug for ModelCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelCache")
            .field("capacity", &self.capacity)
            .field("intra_threads", &self.intra_threads)
            .field("cached", &self.cached())
            .finish()
    }
}

impl Default for ModelCache {
    fn default() -> Self {
        ModelCache::new(ModelCache::DEFAULT_CAPACITY, 1)
    }
}

impl ModelCache {
    /// Models kept by default.
    pub const DEFAULT_CAPACITY: usize = 4;

    /// A cache of at most `capacity` (at least 1) models, each session with `intra_threads`
    /// intra-op threads.
    pub fn new(capacity: usize, intra_threads: usize) -> Self {
        ModelCache {
            inner: Arc::new(Mutex::new(Inner {
                entries: Vec::new(),
                clock: 0,
            })),
            capacity: capacity.max(1),
            intra_threads: intra_threads.max(1),
        }
    }

    /// The model with this sha256, loading it from `onnx()` (called only on a miss) when it is
    /// not cached. Loading runs outside the cache's lock, so two threads missing the same model
    /// at once may both load it; the first to finish is kept.
    pub fn get_or_load(
        &self,
        sha256: &str,
        onnx: impl FnOnce() -> Vec<u8>,
    ) -> Result<Arc<PoseNet>, ContractError> {
        if let Some(model) = self.lookup(sha256) {
            return Ok(model);
        }
        let bytes = onnx();
        let loaded = Arc::new(PoseNet::load(&bytes, self.intra_threads)?);
        drop(bytes);
        let mut inner = self.lock();
        inner.clock += 1;
        let now = inner.clock;
        if let Some(entry) = inner.entries.iter_mut().find(|e| e.0 == sha256) {
            entry.2 = now;
            return Ok(entry.1.clone());
        }
        if inner.entries.len() >= self.capacity
            && let Some(oldest) = inner
                .entries
                .iter()
                .enumerate()
                .min_by_key(|(_, e)| e.2)
                .map(|(i, _)| i)
        {
            let (evicted, _, _) = inner.entries.swap_remove(oldest);
            tracing::debug!(sha256 = %evicted, "model evicted from the cache");
        }
        inner.entries.push((sha256.to_owned(), loaded.clone(), now));
        Ok(loaded)
    }

    /// The cached model with this sha256, if any (counts as a use).
    pub fn lookup(&self, sha256: &str) -> Option<Arc<PoseNet>> {
        let mut inner = self.lock();
        inner.clock += 1;
        let now = inner.clock;
        inner
            .entries
            .iter_mut()
            .find(|e| e.0 == sha256)
            .map(|entry| {
                entry.2 = now;
                entry.1.clone()
            })
    }

    /// Drops the model with this sha256 from the cache (a project that used it was deleted, or
    /// its model replaced, and no project uses it any more). Its session is freed once the
    /// localizations still holding it end; when the cache held the last handle, the freed
    /// memory goes back to the system now.
    pub fn forget(&self, sha256: &str) {
        let removed = {
            let mut inner = self.lock();
            let at = inner.entries.iter().position(|e| e.0 == sha256);
            at.map(|i| inner.entries.swap_remove(i))
        };
        if let Some((_, model, _)) = removed {
            crate::memory::drop_and_release(model);
            tracing::debug!(%sha256, "model dropped from the cache: no project uses it");
        }
    }

    /// The sha256s cached now, most recently used first.
    pub fn cached(&self) -> Vec<String> {
        let inner = self.lock();
        let mut entries: Vec<(&String, u64)> = inner.entries.iter().map(|e| (&e.0, e.2)).collect();
        entries.sort_by_key(|e| std::cmp::Reverse(e.1));
        entries.into_iter().map(|e| e.0.clone()).collect()
    }

    /// Intra-op threads per session.
    pub fn intra_threads(&self) -> usize {
        self.intra_threads
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }
}
