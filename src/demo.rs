//! The demo project: a directory imported at start-up as the project `demo` when it is missing.
//!
//! Layout: `keyframes/` (a dataset in format v1), optionally `model.onnx` (posenet-v1) and
//! `queries/` (example photos with true poses: with a model, they are localized without a
//! prior and kept in the demo's history, so the viewer shows localized photos at once). `scripts/build-demo.sh` rebuilds
//! it from the IFC file. Seeding never stops the service: a failure is logged, and the
//! half-made project is removed so that the next start tries again.

use std::path::Path;

use sha2::Digest;

use crate::http::localize::{LocalizeJob, ModelRef, localize_and_store};
use crate::http::state::AppState;
use crate::keyframes::import;
use crate::store;

/// The demo project's id.
pub const PROJECT: &str = "demo";

/// Imports `dir` as the project `demo` unless it exists already.
pub async fn seed(state: &AppState, dir: &Path) {
    let pool = &state.pool;
    match seed_inner(state, dir).await {
        Ok(true) => tracing::info!(dir = %dir.display(), "demo project imported"),
        Ok(false) => {}
        Err(e) => {
            tracing::error!(dir = %dir.display(), error = %e, "demo project not imported");
            if let Err(cleanup) = store::projects::delete(pool, PROJECT).await {
                tracing::error!(error = %cleanup, "could not remove the half-made demo project");
            }
        }
    }
}

async fn seed_inner(state: &AppState, dir: &Path) -> anyhow::Result<bool> {
    let (pool, config, models) = (&state.pool, &state.config, &state.models);
    let keyframes = dir.join("keyframes");
    if !keyframes.is_dir() {
        tracing::warn!(dir = %dir.display(), "no keyframes/ in the demo directory: no demo project");
        return Ok(false);
    }
    if store::projects::exists(pool, PROJECT).await? {
        return Ok(false);
    }
    let new = store::projects::NewProject {
        id: PROJECT,
        name: "Demo: FZK-Haus",
        description: "KIT's FZK-Haus, rendered by bimloc-pipeline (preset demo); see demo/",
    };
    store::projects::create(pool, &new).await?;
    let options = config.import_options(false, None);
    let summary = import::import_path(pool, PROJECT, &keyframes, &config.work_dir(), &options)
        .await
        .map_err(|e| anyhow::anyhow!("{} ({})", e.message, e.code))?;
    tracing::info!(
        keyframes = summary.keyframes,
        seconds = summary.seconds,
        "demo keyframes imported"
    );
    let model = dir.join("model.onnx");
    if model.is_file() {
        let onnx = std::fs::read(&model)?;
        let sha256 = hex::encode(sha2::Sha256::digest(&onnx));
        // Loading checks the contract and leaves the model warm in the service's cache.
        let (cache, key, bytes) = (models.clone(), sha256.clone(), onnx.clone());
        let net = tokio::task::spawn_blocking(move || cache.get_or_load(&key, || bytes))
            .await?
            .map_err(|e| anyhow::anyhow!("the demo model: {e}"))?;
        let info = net.info();
        let new = store::models::NewModel {
            file_name: "model.onnx",
            sha256: &sha256,
            contract: &info.contract,
            input_width: info.input_width,
            input_height: info.input_height,
            mean: info.mean,
            std: info.std,
            properties: &info.metadata,
            onnx: &onnx,
        };
        store::models::put(pool, PROJECT, &new).await?;
        drop(net);
        let stored = localize_examples(state, dir, &sha256).await?;
        tracing::info!(photos = stored, "demo example photos localized");
    }
    Ok(true)
}

/// Localizes the example photos of `queries/` (if any) without a prior, as an app would, and
/// keeps them in the demo's history, so the viewer shows localized photos from the start.
async fn localize_examples(
    state: &AppState,
    dir: &Path,
    model_sha256: &str,
) -> anyhow::Result<usize> {
    let queries = dir.join("queries");
    if !queries.join("manifest.json").is_file() {
        return Ok(0);
    }
    let set = crate::keyframes::open(&queries).map_err(|e| anyhow::anyhow!("{e}"))?;
    let index = state
        .index
        .get(&state.pool, PROJECT)
        .await?
        .ok_or_else(|| anyhow::anyhow!("the demo has no keyframes"))?;
    let mut stored = 0;
    for frame in &set.frames {
        let job = LocalizeJob {
            project: PROJECT.to_string(),
            index: Some(index.clone()),
            image: std::fs::read(&frame.rgb)?,
            intrinsics: Some(frame.intrinsics),
            prior: None,
            options: crate::localize::Options {
                store: true,
                ..Default::default()
            },
            // Loaded above: the cache has it.
            model: Some(ModelRef {
                sha256: model_sha256.to_string(),
                bytes: None,
            }),
        };
        localize_and_store(state, job)
            .await
            .map_err(|e| anyhow::anyhow!("localizing {}: {e}", frame.rgb.display()))?;
        stored += 1;
    }
    Ok(stored)
}
