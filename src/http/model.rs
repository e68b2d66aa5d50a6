//! `/v1/projects/{project}/model`: the project's PoseNet model (ONNX, contract `posenet-v1`).

use axum::Json;
use axum::extract::State;
use axum::http::Method;

use super::auth::Access;
use super::error::{ApiError, ApiResult};
use super::extract::{ApiMultipart, ApiPath, UploadedFile};
use super::routes::{BodyKind, Route};
use super::state::AppState;
use crate::posenet::ContractError;
use crate::store::models::{self, Model};
use crate::store::projects;

pub fn routes() -> Vec<Route> {
    vec![
        Route::new(
            Method::PUT,
            "/v1/projects/{project}/model",
            Access::Admin,
            BodyKind::Upload,
            put,
        ),
        Route::new(
            Method::GET,
            "/v1/projects/{project}/model",
            Access::Read,
            BodyKind::Json,
            get,
        ),
    ]
}

/// SQLite's largest BLOB (SQLITE_MAX_LENGTH's default), bytes: the largest model we can store.
pub const MAX_STORED_BYTES: usize = 1_000_000_000;

/// A refused model as the API answers it: 415 `not_onnx`, 422 `model_contract_violation`; a
/// runtime fault is a 500.
fn refused(file_name: &str, err: ContractError) -> ApiError {
    match err {
        ContractError::NotOnnx(reason) => ApiError::UnsupportedMediaType {
            code: "not_onnx",
            message: format!("{file_name:?} is not an ONNX model: {reason}"),
        },
        ContractError::ContractViolation(reason) => ApiError::unprocessable(
            "model_contract_violation",
            format!("{file_name:?} breaks contract posenet-v1: {reason}"),
        ),
        ContractError::Runtime(e) => ApiError::internal(e),
    }
}

/// Drops the model with this sha256 from the cache when no project uses it any more (its
/// project was deleted, or given another model), so that its session's memory goes back. A
/// database error only leaves it cached (least recently used out, as before): it is logged.
pub(super) async fn forget_unused(state: &AppState, sha256: &str) {
    match models::in_use(&state.pool, sha256).await {
        Ok(false) => state.models.forget(sha256),
        Ok(true) => {}
        Err(e) => {
            tracing::warn!(%sha256, error = %e, "could not tell whether a model is still used; it stays cached")
        }
    }
}

async fn put(
    State(state): State<AppState>,
    ApiPath(project): ApiPath<String>,
    mut form: ApiMultipart,
) -> ApiResult<Json<Model>> {
    let UploadedFile {
        file_name,
        content,
        sha256,
    } = super::projects::read_upload(
        &state,
        &project,
        &mut form,
        "model",
        "model.onnx",
        MAX_STORED_BYTES,
    )
    .await?;
    // Loading the model checks its contract and leaves it warm in the cache for localize.
    let models_cache = state.models.clone();
    let key = sha256.clone();
    let name = file_name.clone();
    let (content, info) = state
        .cpu
        .run(move || {
            let model = models_cache
                .get_or_load(&key, || content.clone())
                .map_err(|e| refused(&name, e))?;
            Ok((content, model.info().clone()))
        })
        .await?;
    let replaced = models::sha256(&state.pool, &project).await?;
    models::put(
        &state.pool,
        &project,
        &models::NewModel {
            file_name: &file_name,
            sha256: &sha256,
            contract: &info.contract,
            input_width: info.input_width,
            input_height: info.input_height,
            mean: info.mean,
            std: info.std,
            properties: &info.metadata,
            onnx: &content,
        },
    )
    .await?;
    tracing::info!(
        %project, %sha256, size = content.len(), contract = %info.contract,
        input = %format!("{}x{}", info.input_width, info.input_height),
        "PoseNet model stored"
    );
    if let Some(old) = replaced.filter(|old| *old != sha256) {
        forget_unused(&state, &old).await;
    }
    let stored = models::get(&state.pool, &project)
        .await?
        .ok_or_else(|| ApiError::project_not_found(&project))?;
    Ok(Json(stored))
}

async fn get(
    State(state): State<AppState>,
    ApiPath(project): ApiPath<String>,
) -> ApiResult<Json<Model>> {
    match models::get(&state.pool, &project).await? {
        Some(model) => Ok(Json(model)),
        None if projects::exists(&state.pool, &project).await? => Err(ApiError::not_found(
            "model_not_found",
            format!("project {project:?} has no PoseNet model"),
        )),
        None => Err(ApiError::project_not_found(&project)),
    }
}
