//! The HTTP edge: the router, its state and middleware, the error type, extractors, and one
//! module per resource. Nothing below this module knows about HTTP.
//!
//! A request passes, outside in: CORS (when configured) -> [`observe`] (request id, span,
//! metrics, the JSON shape of any stray error) -> routing -> per route: auth, body limit,
//! timeout -> the handler.

pub mod auth;
pub mod bim;
pub mod conn;
pub mod cpu;
pub mod error;
pub mod extract;
pub mod jobs;
pub mod keyframes;
pub mod localize;
pub mod metrics;
pub mod model;
pub mod projects;
pub mod routes;
pub mod state;
pub mod system;
pub mod viewer;

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{HeaderName, HeaderValue, Method, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use tower_http::cors::{AllowOrigin, CorsLayer};
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::timeout::TimeoutLayer;
use tracing::Instrument;

pub use error::{ApiError, ApiResult};
pub use state::AppState;

use extract::BodyLimit;
use routes::BodyKind;

/// The request id header: taken from the request when it has a sane one, else generated; always
/// echoed in the response.
pub const REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

/// The whole application: every route of [`routes::table`], with its layers.
pub fn router(state: AppState) -> Router {
    let config = state.config.clone();
    let mut router = Router::new();
    for route in routes::table() {
        let (limit, timeout) = match route.body {
            BodyKind::Json => (config.max_json_bytes, config.request_timeout_secs),
            BodyKind::Upload => (config.max_upload_bytes, config.upload_timeout_secs),
            BodyKind::Image => (
                config.max_image_bytes.saturating_add(1 << 20),
                config.request_timeout_secs,
            ),
        };
        let tokens = state.tokens.clone();
        let access = route.access;
        let handler = route
            .handler
            .route_layer(TimeoutLayer::with_status_code(
                StatusCode::REQUEST_TIMEOUT,
                Duration::from_secs(timeout),
            ))
            .route_layer(DefaultBodyLimit::max(limit))
            .route_layer(RequestBodyLimitLayer::new(limit))
            .route_layer(axum::Extension(BodyLimit(limit)))
            .route_layer(middleware::from_fn(
                move |req: Request, next: Next| async move {
                    json_errors(next.run(req).await, limit, timeout)
                },
            ))
            .route_layer(middleware::from_fn(move |req: Request, next: Next| {
                auth::authorize(tokens.clone(), access, req, next)
            }));
        router = router.route(route.path, handler);
    }
    let router = router
        .fallback(|| async { ApiError::not_found("route_not_found", "no such route") })
        .method_not_allowed_fallback(|| async { ApiError::MethodNotAllowed })
        .layer(middleware::from_fn_with_state(state.clone(), observe))
        .with_state(state);
    match cors_layer(&config.cors_origins) {
        Some(cors) => router.layer(cors),
        None => router,
    }
}

fn cors_layer(origins: &[String]) -> Option<CorsLayer> {
    if origins.is_empty() {
        return None;
    }
    let allow = if origins.iter().any(|o| o == "*") {
        AllowOrigin::any()
    } else {
        AllowOrigin::list(origins.iter().filter_map(|o| HeaderValue::from_str(o).ok()))
    };
    Some(
        CorsLayer::new()
            .allow_origin(allow)
            .allow_methods([
                Method::GET,
                Method::POST,
                Method::PUT,
                Method::PATCH,
                Method::DELETE,
            ])
            // Listed, not `*`: the Fetch standard does not let `*` cover Authorization.
            .allow_headers([header::AUTHORIZATION, header::CONTENT_TYPE, REQUEST_ID])
            .expose_headers([REQUEST_ID]),
    )
}

fn request_id(req: &Request) -> String {
    req.headers()
        .get(&REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .filter(|v| !v.is_empty() && v.len() <= 64 && v.bytes().all(|b| b.is_ascii_graphic()))
        .map(str::to_owned)
        .unwrap_or_else(|| uuid::Uuid::new_v4().to_string())
}

/// Per request: a request id, the `request` span (method, matched route, id) the handler runs
/// in, a log line with status and latency, the metrics, and the API's JSON error shape for any
/// error that a layer answered without it (e.g. 408 from the timeout, 413 from the body limit).
async fn observe(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let start = Instant::now();
    let method = req.method().clone();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |p| p.as_str().to_owned());
    let id = request_id(&req);
    let span = tracing::info_span!("request", method = %method, route = %route, request_id = %id);
    let response = next.run(req).instrument(span.clone()).await;
    let mut response = json_errors(
        response,
        state.config.max_json_bytes,
        state.config.request_timeout_secs,
    );
    let status = response.status();
    let elapsed = start.elapsed();
    let method_label = match method.as_str() {
        m @ ("GET" | "POST" | "PUT" | "DELETE" | "PATCH" | "HEAD" | "OPTIONS") => m,
        _ => "other",
    };
    state
        .metrics
        .record(method_label, &route, status.as_u16(), elapsed);
    span.in_scope(|| {
        tracing::info!(
            status = status.as_u16(),
            latency_ms = elapsed.as_secs_f64() * 1e3,
            "answered"
        )
    });
    if let Ok(v) = HeaderValue::from_str(&id) {
        response.headers_mut().insert(REQUEST_ID, v);
    }
    response
}

/// Gives error responses that lack the API's JSON body one.
/// `limit` and `timeout_secs` are the route's, for the messages.
fn json_errors(response: Response, limit: usize, timeout_secs: u64) -> Response {
    let status = response.status();
    if !(status.is_client_error() || status.is_server_error()) {
        return response;
    }
    let is_json = response
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if is_json {
        return response;
    }
    let error = match status {
        StatusCode::PAYLOAD_TOO_LARGE => ApiError::PayloadTooLarge { limit },
        StatusCode::REQUEST_TIMEOUT => ApiError::Timeout(timeout_secs),
        StatusCode::NOT_FOUND => ApiError::not_found("route_not_found", "no such route"),
        StatusCode::METHOD_NOT_ALLOWED => ApiError::MethodNotAllowed,
        StatusCode::UNSUPPORTED_MEDIA_TYPE => ApiError::UnsupportedMediaType {
            code: "unsupported_media_type",
            message: "unsupported content type".into(),
        },
        s if s.is_client_error() => {
            ApiError::invalid("bad_request", "the request could not be read")
        }
        s => ApiError::Internal(anyhow::anyhow!("a layer answered {s} without a body")),
    };
    let mut rewritten = error.into_response();
    *rewritten.status_mut() = status;
    rewritten
}

/// Builds the state from a configuration and an open pool.
pub fn state(
    config: crate::config::Config,
    pool: crate::store::Pool,
    tokens: auth::Tokens,
) -> AppState {
    let cpu = cpu::CpuLimiter::new(config.cpu_workers());
    let config_onnx_threads = config.onnx_threads;
    let index = crate::localize::IndexCache::new(config.index_cache_bytes);
    let localize = Arc::new(config.localize.config());
    let imports = crate::keyframes::queue::ImportQueue::new(config.import_workers);
    AppState {
        pool,
        config: Arc::new(config),
        cpu,
        metrics: Arc::new(metrics::Metrics::default()),
        tokens: Arc::new(tokens),
        imports,
        index,
        models: crate::posenet::ModelCache::new(
            crate::posenet::ModelCache::DEFAULT_CAPACITY,
            config_onnx_threads,
        ),
        localize,
    }
}
