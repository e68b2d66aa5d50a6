//! `/v1/projects/{project}/bim`: the project's IFC file.

use axum::Json;
use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{HeaderValue, Method, header};
use axum::response::{IntoResponse, Response};

use super::auth::Access;
use super::error::{ApiError, ApiResult};
use super::extract::{ApiMultipart, UploadedFile};
use super::routes::{BodyKind, Route};
use super::state::AppState;
use crate::ifc;
use crate::store::projects::BimSummary;
use crate::store::{bim, projects};

pub fn routes() -> Vec<Route> {
    vec![
        Route::new(
            Method::PUT,
            "/v1/projects/{project}/bim",
            Access::Admin,
            BodyKind::Upload,
            put,
        ),
        Route::new(
            Method::GET,
            "/v1/projects/{project}/bim",
            Access::Read,
            BodyKind::Json,
            get,
        ),
    ]
}

/// SQLite's largest BLOB (SQLITE_MAX_LENGTH's default), bytes: the largest IFC file we can store.
pub const MAX_STORED_BYTES: usize = 1_000_000_000;

async fn put(
    State(state): State<AppState>,
    Path(project): Path<String>,
    mut form: ApiMultipart,
) -> ApiResult<Json<BimSummary>> {
    let UploadedFile {
        file_name,
        content,
        sha256,
    } = super::projects::read_upload(
        &state,
        &project,
        &mut form,
        "ifc",
        "model.ifc",
        MAX_STORED_BYTES,
    )
    .await?;
    let header = ifc::read_header(&content).map_err(|e| ApiError::UnsupportedMediaType {
        code: "not_ifc",
        message: format!("{file_name:?} is not an IFC file: {e}"),
    })?;
    bim::put(
        &state.pool,
        &project,
        &bim::NewBim {
            file_name: &file_name,
            sha256: &sha256,
            schema: &header.schema,
            originating_system: header.originating_system.as_deref(),
            content: &content,
        },
    )
    .await?;
    tracing::info!(%project, %sha256, size = content.len(), schema = %header.schema, "BIM model stored");
    let stored = projects::get(&state.pool, &project)
        .await?
        .and_then(|p| p.bim)
        .ok_or_else(|| ApiError::project_not_found(&project))?;
    Ok(Json(stored))
}

async fn get(State(state): State<AppState>, Path(project): Path<String>) -> ApiResult<Response> {
    let Some(file) = bim::get_file(&state.pool, &project).await? else {
        if projects::exists(&state.pool, &project).await? {
            return Err(ApiError::not_found(
                "bim_not_found",
                format!("project {project:?} has no BIM model"),
            ));
        }
        return Err(ApiError::project_not_found(&project));
    };
    let safe_name: String = file
        .file_name
        .chars()
        .map(|c| {
            if c.is_ascii_graphic() && c != '"' && c != '\\' || c == ' ' {
                c
            } else {
                '_'
            }
        })
        .collect();
    let mut response = Body::from(file.content).into_response();
    let headers = response.headers_mut();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/x-step"),
    );
    if let Ok(v) = HeaderValue::from_str(&format!("attachment; filename=\"{safe_name}\"")) {
        headers.insert(header::CONTENT_DISPOSITION, v);
    }
    if let Ok(v) = HeaderValue::from_str(&format!("\"{}\"", file.sha256)) {
        headers.insert(header::ETAG, v);
    }
    Ok(response)
}
