//! The in-memory keyframe index of each project: loaded on first use, reloaded when the
//! project's active keyframe set changes.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::direct::{DirectConfig, DirectIndex};
use crate::keyframes::FeatureConfig;
use crate::store::{self, Pool, keyframes::IndexedKeyframe, keyframes::Space};
use crate::vision::{self, PackedDescriptor};

/// A project's keyframes with their features and its spaces.
#[derive(Debug)]
pub struct ProjectIndex {
    /// The keyframe set this was loaded from.
    pub set_id: String,
    pub keyframes: Vec<IndexedKeyframe>,
    /// The features' extraction settings (the photo gets the same ORB settings).
    pub feature_config: FeatureConfig,
    pub spaces: Vec<Space>,
    /// Each keyframe's descriptors packed for the matcher, by keyframe id.
    packed: HashMap<i64, Vec<PackedDescriptor>>,
    /// Every keyframe feature, hashed for direct 2D-3D matching (keyframe positions are into
    /// `keyframes`).
    pub direct: DirectIndex,
    /// The median focal length of the keyframes, pixels: photos are resampled to it.
    pub median_fx: f64,
}

impl ProjectIndex {
    /// An index over `keyframes` (packs their descriptors).
    pub fn new(
        set_id: String,
        keyframes: Vec<IndexedKeyframe>,
        feature_config: FeatureConfig,
        spaces: Vec<Space>,
    ) -> Self {
        let packed: HashMap<i64, Vec<PackedDescriptor>> = keyframes
            .iter()
            .map(|kf| (kf.id, vision::pack(&kf.features.descriptors)))
            .collect();
        let in_order: Vec<(&[PackedDescriptor], &[nalgebra::Point3<f64>])> = keyframes
            .iter()
            .map(|kf| {
                (
                    packed[&kf.id].as_slice(),
                    kf.features.points_in_world.as_slice(),
                )
            })
            .collect();
        let direct = DirectIndex::build(&in_order, DirectConfig::default());
        let mut focal: Vec<f64> = keyframes.iter().map(|kf| kf.intrinsics.fx).collect();
        focal.sort_by(f64::total_cmp);
        let median_fx = focal.get(focal.len() / 2).copied().unwrap_or(0.0);
        Self {
            set_id,
            keyframes,
            feature_config,
            spaces,
            packed,
            direct,
            median_fx,
        }
    }

    /// The packed descriptors of keyframe `id`.
    pub fn packed(&self, id: i64) -> Option<&[PackedDescriptor]> {
        self.packed.get(&id).map(Vec::as_slice)
    }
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
    ) -> Result<Option<Arc<ProjectIndex>>, sqlx::Error> {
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
        let keyframes = store::keyframes::load_features(pool, &set_id).await?;
        let feature_config: FeatureConfig =
            sqlx::query_scalar::<_, String>("select feature_config from keyframe_set where id = ?")
                .bind(&set_id)
                .fetch_optional(pool)
                .await?
                .and_then(|json| serde_json::from_str(&json).ok())
                .unwrap_or_default();
        let spaces = store::keyframes::spaces(pool, project_id).await?;
        let index = tokio::task::spawn_blocking(move || {
            ProjectIndex::new(set_id, keyframes, feature_config, spaces)
        })
        .await
        .map_err(|e| sqlx::Error::Protocol(format!("building the keyframe index: {e}")))?;
        tracing::info!(
            project = project_id,
            keyframes = index.keyframes.len(),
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
