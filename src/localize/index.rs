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
    /// The set's revision when it was loaded (bumped when photo keyframes are kept or removed).
    pub revision: i64,
    /// The set's mesh, ready to ray-cast (`None` when the set has none).
    pub raycaster: Option<Arc<crate::geometry::RayCaster>>,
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
        let words: Vec<(Vec<u32>, Vec<u64>)> = match &vocabulary {
            Some(v) => {
                use rayon::prelude::*;
                keyframes
                    .par_iter()
                    .map(|kf| v.embed(&MatchSet::new(&kf.features.descriptors)))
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
            revision: 0,
            raycaster: None,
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
            + self.raycaster.as_ref().map_or(0, |r| r.approx_bytes())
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
    /// Tests: where the next load waits, once: between reading the set's feature config and
    /// its keyframes.
    #[cfg(test)]
    after_reads: Arc<Mutex<Option<Arc<Pause>>>>,
}

/// A point where a test holds a load: `reached` is signalled, then the load waits for
/// `proceed`.
#[cfg(test)]
#[derive(Default)]
struct Pause {
    reached: tokio::sync::Notify,
    proceed: tokio::sync::Notify,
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
            #[cfg(test)]
            after_reads: Arc::default(),
        }
    }

    /// The project's index for its active set, or `None` when it has no keyframes.
    ///
    /// A set replaced while its index loads is deleted under the load: the reads (feature
    /// config, keyframes, spaces) can then find it gone, or find the new set's spaces. So once
    /// they are done the set must still be active, else they are thrown away and the new set is
    /// loaded. That check suffices because a set that stops being active is deleted and never
    /// becomes active again: active after the reads means active during all of them.
    pub async fn get(
        &self,
        pool: &Pool,
        project_id: &str,
    ) -> Result<Option<Arc<ProjectIndex>>, IndexError> {
        for _ in 0..Self::LOAD_TRIES {
            let Some((set_id, revision)) = store::keyframes::active_set(pool, project_id).await?
            else {
                self.forget(project_id);
                return Ok(None);
            };
            if let Some(hit) = self.cached(project_id, &set_id, revision) {
                return Ok(Some(hit));
            }
            let _loading = self.loading.lock().await;
            if let Some(hit) = self.cached(project_id, &set_id, revision) {
                return Ok(Some(hit));
            }
            // A replaced set's index goes before the new one is built, not after.
            self.forget(project_id);
            if let Some(index) = self.load(pool, project_id, set_id, revision).await? {
                return Ok(Some(index));
            }
            tracing::info!(
                project = project_id,
                "keyframe set replaced while its index loaded: loading the new one"
            );
        }
        Err(IndexError::Database(sqlx::Error::Protocol(format!(
            "the keyframe set of project {project_id} was replaced {} times while its index loaded",
            Self::LOAD_TRIES
        ))))
    }

    /// Times [`Self::get`] loads before it gives up on a set replaced under each load.
    const LOAD_TRIES: usize = 4;

    /// Loads and caches the index of set `set_id` at `revision`; `None` when the set was no
    /// longer active at that revision once everything was read (nothing is cached then).
    async fn load(
        &self,
        pool: &Pool,
        project_id: &str,
        set_id: String,
        revision: i64,
    ) -> Result<Option<Arc<ProjectIndex>>, IndexError> {
        let started = std::time::Instant::now();
        let feature_config = match store::keyframes::feature_config(pool, &set_id).await? {
            Some(Ok(config)) => config,
            Some(Err(reason)) => return Err(IndexError::Unreadable { set_id, reason }),
            None => return Ok(None),
        };
        #[cfg(test)]
        {
            let pause = self.after_reads.lock().expect("test hook").take();
            if let Some(pause) = pause {
                pause.reached.notify_one();
                pause.proceed.notified().await;
            }
        }
        let keyframes = store::keyframes::load_features(pool, &set_id, feature_config.kind).await?;
        let spaces = store::keyframes::spaces(pool, project_id).await?;
        let mesh = store::keyframes::mesh(pool, &set_id).await?;
        if store::keyframes::active_set(pool, project_id).await? != Some((set_id.clone(), revision))
        {
            return Ok(None);
        }
        let index = tokio::task::spawn_blocking(move || {
            // Checked at import; a stored mesh that no longer parses only loses the ray caster.
            let raycaster = mesh.and_then(|bytes| match crate::geometry::Mesh::from_ply(&bytes) {
                Ok(mesh) => Some(Arc::new(crate::geometry::RayCaster::new(&mesh))),
                Err(e) => {
                    tracing::error!(set = %set_id, error = %e, "the set's stored mesh does not parse");
                    None
                }
            });
            let mut index = ProjectIndex::new(set_id, keyframes, feature_config, spaces);
            index.revision = revision;
            index.raycaster = raycaster;
            index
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
            revision = index.revision,
            mesh_triangles = index.raycaster.as_ref().map_or(0, |r| r.triangles()),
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

    fn cached(&self, project_id: &str, set_id: &str, revision: i64) -> Option<Arc<ProjectIndex>> {
        let mut cached = self.inner.lock().expect("index cache lock");
        cached.clock += 1;
        let now = cached.clock;
        let entry = cached
            .entries
            .get_mut(project_id)
            .filter(|e| e.index.set_id == set_id && e.index.revision == revision)?;
        entry.used = now;
        Some(entry.index.clone())
    }
}

/// Drops a removed entry; when no request holds its index any more, gives the memory back.
fn release(removed: Option<Entry>) {
    if let Some(entry) = removed {
        crate::memory::drop_and_release(entry.index);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Intrinsics;
    use crate::keyframes::import::{ImportOptions, import_path};
    use crate::synthetic::{BoxRoom, ring_keyframes, write_dataset};

    /// Imports a small ORB set of the room into `project`; the set's id.
    async fn import_set(
        pool: &Pool,
        project: &str,
        dir: &std::path::Path,
        positions: usize,
    ) -> String {
        let room = BoxRoom::standard(21);
        let k = Intrinsics {
            fx: 260.0,
            fy: 260.0,
            cx: 159.5,
            cy: 119.5,
        };
        let frames = ring_keyframes(&room, positions, 3, k);
        write_dataset(dir, &room, &frames, 320, 240, "keyframes").unwrap();
        let options = ImportOptions {
            features: FeatureConfig::of_kind(FeatureKind::Orb),
            threads: 1,
            ..Default::default()
        };
        import_path(pool, project, dir, dir.parent().unwrap(), &options)
            .await
            .unwrap()
            .keyframe_set
    }

    /// The race of a set replaced while its index loads: the load has read the old set's feature
    /// config, then the set is replaced (and deleted) before its keyframes are read, which then
    /// finds none. Before the fix that request was answered from an empty index; now it is
    /// answered from the new set, whole, and that is what stays cached.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_set_replaced_while_its_index_loads_is_not_served() {
        let work = tempfile::tempdir().unwrap();
        let pool = store::open(&store::Location::Sqlite(work.path().join("db.sqlite")))
            .await
            .unwrap();
        store::projects::create(
            &pool,
            &store::projects::NewProject {
                id: "p",
                name: "p",
                description: "",
            },
        )
        .await
        .unwrap()
        .unwrap();
        let old = import_set(&pool, "p", &work.path().join("old"), 2).await;

        let cache = IndexCache::default();
        let pause = Arc::new(Pause::default());
        *cache.after_reads.lock().unwrap() = Some(pause.clone());
        let loading = {
            let (cache, pool) = (cache.clone(), pool.clone());
            tokio::spawn(async move { cache.get(&pool, "p").await })
        };
        pause.reached.notified().await;
        // The old set's config is read; now it is replaced (and deleted) before its keyframes are.
        let new = import_set(&pool, "p", &work.path().join("new"), 3).await;
        assert_ne!(old, new);
        pause.proceed.notify_one();
        let index = loading
            .await
            .unwrap()
            .unwrap()
            .expect("the project has keyframes");
        assert_eq!(index.set_id, new);
        assert_eq!(index.keyframes.len(), 9);
        assert!(index.keyframes.iter().all(|kf| !kf.features.is_empty()));
        assert_eq!(cache.usage().0, 1);
        let again = cache.get(&pool, "p").await.unwrap().unwrap();
        assert!(
            Arc::ptr_eq(&index, &again),
            "the new set's index is the cached one"
        );
        pool.close().await;
    }
}
