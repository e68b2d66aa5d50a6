//! `/v1/jobs/{job}`: background work's status.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::Method;

use super::auth::Access;
use super::error::{ApiError, ApiResult};
use super::routes::{BodyKind, Route};
use super::state::AppState;
use crate::store::jobs::{self, Job};

pub fn routes() -> Vec<Route> {
    vec![Route::new(
        Method::GET,
        "/v1/jobs/{job}",
        Access::Read,
        BodyKind::Json,
        get,
    )]
}

async fn get(State(state): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<Job>> {
    jobs::get(&state.pool, &id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::not_found("job_not_found", format!("no job with id {id:?}")))
}
