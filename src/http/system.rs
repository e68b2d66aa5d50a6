//! Process-level routes: health, readiness, metrics, the spec and its Swagger UI.

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderValue, Method, header};
use axum::response::{IntoResponse, Redirect, Response};
use serde_json::json;

use super::auth::Access;
use super::error::{ApiError, ApiResult};
use super::routes::{BodyKind, Route};
use super::state::AppState;
use crate::store;

/// The committed API contract, served at `/openapi.yaml`.
pub const OPENAPI_YAML: &str = include_str!("../../openapi.yaml");

pub fn routes() -> Vec<Route> {
    use Access::Public;
    use BodyKind::Json;
    vec![
        Route::new(Method::GET, "/healthz", Public, Json, healthz),
        Route::new(Method::GET, "/readyz", Public, Json, readyz),
        Route::new(Method::GET, "/metrics", Public, Json, metrics),
        Route::new(Method::GET, "/openapi.yaml", Public, Json, openapi),
        Route::new(Method::GET, "/docs", Public, Json, docs_redirect).undocumented(),
        Route::new(Method::GET, "/docs/", Public, Json, docs_index).undocumented(),
        Route::new(Method::GET, "/docs/{*file}", Public, Json, docs_file).undocumented(),
    ]
}

/// The process is alive.
async fn healthz() -> Json<serde_json::Value> {
    Json(json!({ "status": "ok", "version": env!("CARGO_PKG_VERSION") }))
}

/// The database answers.
async fn readyz(State(state): State<AppState>) -> ApiResult<Json<serde_json::Value>> {
    match tokio::time::timeout(Duration::from_secs(2), store::ping(&state.pool)).await {
        Ok(Ok(())) => Ok(Json(json!({ "status": "ready" }))),
        Ok(Err(err)) => {
            tracing::warn!(error = %err, "database ping failed");
            Err(ApiError::NotReady)
        }
        Err(_) => {
            tracing::warn!("database ping timed out");
            Err(ApiError::NotReady)
        }
    }
}

async fn metrics(State(state): State<AppState>) -> Response {
    let mut text = state.metrics.render(state.cpu.workers(), state.cpu.busy());
    let (projects, bytes) = state.index.usage();
    text.push_str(&format!(
        "# HELP bimloc_index_cache_projects Projects whose keyframe index is held in memory.\n\
         # TYPE bimloc_index_cache_projects gauge\n\
         bimloc_index_cache_projects {projects}\n\
         # HELP bimloc_index_cache_bytes About how many bytes the held keyframe indexes take.\n\
         # TYPE bimloc_index_cache_bytes gauge\n\
         bimloc_index_cache_bytes {bytes}\n\
         # HELP bimloc_model_cache_models PoseNet models whose session is held in memory.\n\
         # TYPE bimloc_model_cache_models gauge\n\
         bimloc_model_cache_models {models}\n",
        models = state.models.cached().len()
    ));
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response()
}

async fn openapi() -> Response {
    (
        [(header::CONTENT_TYPE, "application/yaml; charset=utf-8")],
        OPENAPI_YAML,
    )
        .into_response()
}

async fn docs_redirect() -> Redirect {
    Redirect::permanent("/docs/")
}

async fn docs_index() -> Response {
    swagger_file("")
}

async fn docs_file(Path(file): Path<String>) -> Response {
    swagger_file(&file)
}

/// The Swagger UI's Content-Security-Policy: its own files only, no inline scripts (Swagger UI
/// sets inline styles and draws its icons from data: URLs), and requests to this service only.
pub const DOCS_CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; \
                            img-src 'self' data:; font-src 'self' data:; connect-src 'self'; \
                            object-src 'none'; base-uri 'none'; form-action 'none'; \
                            frame-ancestors 'none'";

/// Serves a file of the vendored Swagger UI (no CDN), configured to show `/openapi.yaml`. A
/// token typed into its Authorize dialog stays in the page: it is not persisted in the
/// browser's storage, where any script of the origin could read it later.
fn swagger_file(file: &str) -> Response {
    static CONFIG: OnceLock<Arc<utoipa_swagger_ui::Config<'static>>> = OnceLock::new();
    let config = CONFIG
        .get_or_init(|| {
            Arc::new(utoipa_swagger_ui::Config::from("/openapi.yaml").persist_authorization(false))
        })
        .clone();
    match utoipa_swagger_ui::serve(file, config) {
        Ok(Some(found)) => {
            let mut response = found.bytes.into_owned().into_response();
            let headers = response.headers_mut();
            if let Ok(v) = HeaderValue::from_str(&found.content_type) {
                headers.insert(header::CONTENT_TYPE, v);
            }
            if found.gzpipped {
                headers.insert(header::CONTENT_ENCODING, HeaderValue::from_static("gzip"));
            }
            headers.insert(
                header::CONTENT_SECURITY_POLICY,
                HeaderValue::from_static(DOCS_CSP),
            );
            headers.insert(
                header::X_CONTENT_TYPE_OPTIONS,
                HeaderValue::from_static("nosniff"),
            );
            response
        }
        Ok(None) => {
            ApiError::not_found("route_not_found", format!("no file /docs/{file}")).into_response()
        }
        Err(err) => ApiError::Internal(anyhow::anyhow!("swagger ui: {err}")).into_response(),
    }
}
