//! The in-memory keyframe index of each project: loaded on first use, reloaded when the
//! project's active keyframe set changes, forgotten when the project is deleted or its set
//! replaced, and bounded in bytes (the least recently used index goes first).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::vocabulary::{PlaceIndex, Vocabulary, VocabularyConfig};
use crate::keyframes::FeatureConfig;
use crate::store::{self, Pool, keyframes::IndexedKeyframe, keyframes::Space};
use crate::vision::{FeatureKind, MatchSet};

/// A project's keyframes with their features and its spaces.
#[derive(Debug)]
pub struct ProjectIndex {
    /// The keyframe set this was loaded from.
    pub set_id: String,
    pub keyframes: Vec<IndexedKeyframe>,
    /// The features' extraction settings (the photo gets the same kind and settings).
    pub feature_config: FeatureConfig,
    pub spaces: Vec<Space>,
    /// The set's visual vocabulary and inverted file (place recognition without a prior;
    /// `None` for a set without descriptors).
    pub places: Option<PlaceIndex>,
    /// Per keyframe: the grid cells its 3D points occupy (which keyframes see the same place,
    /// [`super::places`]).
    pub cells: Vec<Vec<u64>>,
    /// Milliseconds the vocabulary took to train and file (logged when the index loads).
    pub places_ms: f64,
    /// The median focal length of the keyframes, pixels: photos are resampled to it.
    pub median_fx: f64,
    /// Keyframe id -> position in `keyframes`.
    positions: HashMap<i64, usize>,
}

impl ProjectIndex {
    /// An index over `keyframes` (trains their vocabulary for place recognition).
    pub fn new(
        set_id: String,
        keyframes: Vec<IndexedKeyframe>,
        feature_config: FeatureConfig,
        spaces: Vec<Space>,
    ) -> Self {
        // The vocabulary from a seeded sample, then each keyframe's words; the RootSIFT vectors
        // of one keyframe at a time (512 bytes a feature: all of a large set's at once would
        // be hundreds of MB).
        let started = std::time::Instant::now();
        let total: usize = keyframes.iter().map(|kf| kf.features.len()).sum();
        let vocabulary = Vocabulary::train(
            keyframes
                .iter()
                .map(|kf| MatchSet::new(&kf.features.descriptors)),
            total,
            &VocabularyConfig::default(),
        );
        let cells = {
            use rayon::prelude::*;
            keyframes
                .par_iter()
                .map(|kf| super::places::cells(&kf.features.points_in_world))
                .collect()
        };
        let words: Vec<Vec<u32>> = match &vocabulary {
            Some(v) => {
                use rayon::prelude::*;
                keyframes
                    .par_iter()
                    .map(|kf| v.quantize(&MatchSet::new(&kf.features.descriptors)))
                    .collect()
            }
            None => Vec::new(),
        };
        let places = vocabulary.map(|v| PlaceIndex::new(v, &words));
        let places_ms = started.elapsed().as_secs_f64() * 1000.0;
        let mut focal: Vec<f64> = keyframes.iter().map(|kf| kf.intrinsics.fx).collect();
        focal.sort_by(f64::total_cmp);
        let median_fx = focal.get(focal.len() / 2).copied().unwrap_or(0.0);
        let positions = keyframes
            .iter()
            .enumerate()
            .map(|(i, kf)| (kf.id, i))
            .collect();
        Self {
            set_id,
            keyframes,
            feature_config,
            spaces,
            places,
            cells,
            places_ms,
            median_fx,
            positions,
        }
    }

    /// The feature kind of the set.
    pub fn kind(&self) -> FeatureKind {
        self.feature_config.kind
    }

    /// The position in `keyframes` of the keyframe with id `id`.
    pub fn position(&self, id: i64) -> Option<usize> {
        self.positions.get(&id).copied()
    }

    /// The keyframe with id `id`.
    pub fn keyframe(&self, id: i64) -> Option<&IndexedKeyframe> {
        self.positions.get(&id).map(|&i| &self.keyframes[i])
    }

    /// About how many bytes of memory the index holds: the keyframes' features, the vocabulary
    /// and its inverted file, and the keyframes' grid cells, not counting allocator overhead.
    pub fn approx_bytes(&self) -> usize {
        use std::mem::size_of;
        let per_keyframe: usize = self
            .keyframes
            .iter()
            .map(|kf| {
                let f = &kf.features;
                let descriptors = match &f.descriptors {
                    crate::vision::Descriptors::Orb(d) => std::mem::size_of_val(d.as_slice()),
                    crate::vision::Descriptors::Sift(d) => std::mem::size_of_val(d.as_slice()),
                };
                std::mem::size_of_val(f.keypoints.as_slice())
                    + descriptors
                    + std::mem::size_of_val(f.points_in_world.as_slice())
                    + kf.name.len()
                    + size_of::<IndexedKeyframe>()
            })
            .sum();
        per_keyframe
            + self.places.as_ref().map_or(0, PlaceIndex::approx_bytes)
            + self.cells.iter().map(|c| c.len() * 8).sum::<usize>()
    }
}

/// Why a project's index could not be had.
#[derive(Debug, thiserror::Error)]
pub enum IndexError {
    #[error(transparent)]
    Database(#[from] sqlx::Error),
    /// The active set's stored feature config does not parse: the set cannot be used.
    #[error(
        "the project's keyframe set {set_id} cannot be used: {reason}; import the keyframes again"
    )]
    Unreadable { set_id: String, reason: String },
}

/// Per-project indexes, shared by the handlers (cheap to clone).
#[derive(Clone)]
pub struct IndexCache {
    inner: Arc<Mutex<Cached>>,
    /// Serialises loads so that concurrent first requests load once.
    loading: Arc<tokio::sync::Mutex<()>>,
}

impl Default for IndexCache {
    /// A cache of at most [`IndexCache::DEFAULT_MAX_BYTES`].
    fn default() -> Self {
        Self::new(Self::DEFAULT_MAX_BYTES)
    }
}

#[derive(Default)]
struct Cached {
    entries: HashMap<String, Entry>,
    /// Most bytes the entries may hold together (the newest one is kept even when it alone is
    /// larger).
    max_bytes: usize,
    /// Bumped on every use: the entry with the smallest `used` is the least recently used.
    clock: u64,
}

struct Entry {
    index: Arc<ProjectIndex>,
    bytes: usize,
    used: u64,
}

impl Cached {
    fn bytes(&self) -> usize {
        self.entries.values().map(|e| e.bytes).sum()
    }

    /// Drops least recently used entries other than `keep` until the rest fit.
    fn shrink(&mut self, keep: &str) -> usize {
        let mut evicted = 0;
        while self.bytes() > self.max_bytes {
            let Some(oldest) = self
                .entries
                .iter()
                .filter(|(k, _)| k.as_str() != keep)
                .min_by_key(|(_, e)| e.used)
                .map(|(k, _)| k.clone())
            else {
                break;
            };
            self.entries.remove(&oldest);
            tracing::info!(project = %oldest, "keyframe index evicted (least recently used)");
            evicted += 1;
        }
        evicted
    }
}

impl IndexCache {
    /// The default bound: 1 GiB of indexes (a 288-keyframe RootSIFT set takes about 100 MB).
    pub const DEFAULT_MAX_BYTES: usize = 1 << 30;

    /// A cache whose indexes hold at most about `max_bytes` together.
    pub fn new(max_bytes: usize) -> Self {
        IndexCache {
            inner: Arc::new(Mutex::new(Cached {
                max_bytes,
                ..Cached::default()
            })),
            loading: Arc::default(),
        }
    }

    /// The project's index for its active set, or `None` when it has no keyframes.
    pub async fn get(
        &self,
        pool: &Pool,
        project_id: &str,
    ) -> Result<Option<Arc<ProjectIndex>>, IndexError> {
        let Some(set_id) = store::keyframes::active_set_id(pool, project_id).await? else {
            self.forget(project_id);
            return Ok(None);
        };
        if let Some(hit) = self.cached(project_id, &set_id) {
            return Ok(Some(hit));
        }
        let _loading = self.loading.lock().await;
        if let Some(hit) = self.cached(project_id, &set_id) {
            return Ok(Some(hit));
        }
        // A replaced set's index goes before the new one is built, not after.
        self.forget(project_id);
        let started = std::time::Instant::now();
        let feature_config = match store::keyframes::feature_config(pool, &set_id).await? {
            Some(Ok(config)) => config,
            Some(Err(reason)) => return Err(IndexError::Unreadable { set_id, reason }),
            // Replaced between the two reads: the next request sees the new set.
            None => return Ok(None),
        };
        let keyframes = store::keyframes::load_features(pool, &set_id, feature_config.kind).await?;
        let spaces = store::keyframes::spaces(pool, project_id).await?;
        let index = tokio::task::spawn_blocking(move || {
            ProjectIndex::new(set_id, keyframes, feature_config, spaces)
        })
        .await
        .map_err(|e| {
            IndexError::Database(sqlx::Error::Protocol(format!(
                "building the keyframe index: {e}"
            )))
        })?;
        let bytes = index.approx_bytes();
        tracing::info!(
            project = project_id,
            keyframes = index.keyframes.len(),
            kind = %index.kind(),
            features = index.keyframes.iter().map(|kf| kf.features.len()).sum::<usize>(),
            mb = bytes as f64 / 1e6,
            words = index.places.as_ref().map_or(0, |p| p.vocabulary.words()),
            places_ms = index.places_ms as u64,
            ms = started.elapsed().as_millis() as u64,
            "keyframe index loaded"
        );
        let index = Arc::new(index);
        let evicted = {
            let mut cached = self.inner.lock().expect("index cache lock");
            cached.clock += 1;
            let used = cached.clock;
            cached.entries.insert(
                project_id.to_string(),
                Entry {
                    index: index.clone(),
                    bytes,
                    used,
                },
            );
            cached.shrink(project_id)
        };
        if evicted > 0 {
            crate::memory::release_freed_memory();
        }
        Ok(Some(index))
    }

    /// Drops the project's index (the project was deleted, or its keyframe set replaced).
    /// Requests still using it keep it until they end.
    pub fn forget(&self, project_id: &str) {
        let removed = self
            .inner
            .lock()
            .expect("index cache lock")
            .entries
            .remove(project_id);
        release(removed);
    }

    /// Drops the project's index unless it is of the keyframe set `set_id` (the set just made
    /// active: an index of it, loaded meanwhile, stays).
    pub fn keep_only(&self, project_id: &str, set_id: &str) {
        let removed = {
            let mut cached = self.inner.lock().expect("index cache lock");
            let stale = cached
                .entries
                .get(project_id)
                .is_some_and(|e| e.index.set_id != set_id);
            if stale {
                cached.entries.remove(project_id)
            } else {
                None
            }
        };
        release(removed);
    }

    /// The projects whose indexes are cached, and about how many bytes they hold together.
    pub fn usage(&self) -> (usize, usize) {
        let cached = self.inner.lock().expect("index cache lock");
        (cached.entries.len(), cached.bytes())
    }

    fn cached(&self, project_id: &str, set_id: &str) -> Option<Arc<ProjectIndex>> {
        let mut cached = self.inner.lock().expect("index cache lock");
        cached.clock += 1;
        let now = cached.clock;
        let entry = cached
            .entries
            .get_mut(project_id)
            .filter(|e| e.index.set_id == set_id)?;
        entry.used = now;
        Some(entry.index.clone())
    }
}

/// Drops a removed entry; when no request holds its index any more, gives the memory back.
fn release(removed: Option<Entry>) {
    if let Some(entry) = removed {
        let last = Arc::strong_count(&entry.index) == 1;
        drop(entry);
        if last {
            crate::memory::release_freed_memory();
        }
    }
}
