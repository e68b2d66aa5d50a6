//! The in-memory keyframe index of each project: loaded on first use, reloaded when the
//! project's active keyframe set changes.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::direct::{DirectConfig, DirectIndex};
use super::retrieval::{self, SiftHasher};
use crate::keyframes::FeatureConfig;
use crate::store::{self, Pool, keyframes::IndexedKeyframe, keyframes::Space};
use crate::vision::{FeatureKind, MatchSet, PackedDescriptor};

/// Seed of the RootSIFT hash directions (fixed: the same set always hashes the same way).
const SIFT_HASH_SEED: u64 = 0x5179_4a5b;

/// A project's keyframes with their features and its spaces.
#[derive(Debug)]
pub struct ProjectIndex {
    /// The keyframe set this was loaded from.
    pub set_id: String,
    pub keyframes: Vec<IndexedKeyframe>,
    /// The features' extraction settings (the photo gets the same kind and settings).
    pub feature_config: FeatureConfig,
    pub spaces: Vec<Space>,
    /// Every keyframe feature, hashed for retrieval (keyframe positions are into `keyframes`).
    pub direct: DirectIndex,
    /// Turns RootSIFT vectors into the codes `direct` holds (SIFT sets only).
    pub sift_hasher: Option<SiftHasher>,
    /// The median focal length of the keyframes, pixels: photos are resampled to it.
    pub median_fx: f64,
    /// Keyframe id -> position in `keyframes`.
    positions: HashMap<i64, usize>,
}

impl ProjectIndex {
    /// An index over `keyframes` (hashes their features for retrieval).
    pub fn new(
        set_id: String,
        keyframes: Vec<IndexedKeyframe>,
        feature_config: FeatureConfig,
        spaces: Vec<Space>,
    ) -> Self {
        // One keyframe's RootSIFT vectors at a time (512 bytes a feature: all of a large set's
        // at once would be hundreds of MB), once for the mean and once for the codes.
        let sift_hasher = (feature_config.kind == FeatureKind::Sift).then(|| {
            SiftHasher::new(
                keyframes
                    .iter()
                    .filter_map(|kf| match MatchSet::new(&kf.features.descriptors) {
                        MatchSet::Sift(v) => Some(v),
                        MatchSet::Orb(_) => None,
                    }),
                SIFT_HASH_SEED,
            )
        });
        let codes: Vec<Vec<PackedDescriptor>> = {
            use rayon::prelude::*;
            keyframes
                .par_iter()
                .map(|kf| {
                    let set = MatchSet::new(&kf.features.descriptors);
                    retrieval::codes(&set, sift_hasher.as_ref()).unwrap_or_default()
                })
                .collect()
        };
        let in_order: Vec<(&[PackedDescriptor], &[nalgebra::Point3<f64>])> = keyframes
            .iter()
            .zip(&codes)
            .map(|(kf, c)| (c.as_slice(), kf.features.points_in_world.as_slice()))
            .collect();
        let direct = DirectIndex::build(&in_order, DirectConfig::default());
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
            direct,
            sift_hasher,
            median_fx,
            positions,
        }
    }

    /// The feature kind of the set.
    pub fn kind(&self) -> FeatureKind {
        self.feature_config.kind
    }

    /// The keyframe with id `id`.
    pub fn keyframe(&self, id: i64) -> Option<&IndexedKeyframe> {
        self.positions.get(&id).map(|&i| &self.keyframes[i])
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
#[derive(Clone, Default)]
pub struct IndexCache {
    inner: Arc<Mutex<HashMap<String, Arc<ProjectIndex>>>>,
    /// Serialises loads so that concurrent first requests load once.
    loading: Arc<tokio::sync::Mutex<()>>,
}

impl IndexCache {
    /// The project's index for its active set, or `None` when it has no keyframes.
    pub async fn get(
        &self,
        pool: &Pool,
        project_id: &str,
    ) -> Result<Option<Arc<ProjectIndex>>, IndexError> {
        let Some(set_id) = store::keyframes::active_set_id(pool, project_id).await? else {
            self.inner
                .lock()
                .expect("index cache lock")
                .remove(project_id);
            return Ok(None);
        };
        if let Some(hit) = self.cached(project_id, &set_id) {
            return Ok(Some(hit));
        }
        let _loading = self.loading.lock().await;
        if let Some(hit) = self.cached(project_id, &set_id) {
            return Ok(Some(hit));
        }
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
        tracing::info!(
            project = project_id,
            keyframes = index.keyframes.len(),
            kind = %index.kind(),
            features = index.direct.len(),
            ms = started.elapsed().as_millis() as u64,
            "keyframe index loaded"
        );
        let index = Arc::new(index);
        self.inner
            .lock()
            .expect("index cache lock")
            .insert(project_id.to_string(), index.clone());
        Ok(Some(index))
    }

    fn cached(&self, project_id: &str, set_id: &str) -> Option<Arc<ProjectIndex>> {
        let map = self.inner.lock().expect("index cache lock");
        map.get(project_id).filter(|i| i.set_id == set_id).cloned()
    }
}
