//! The route table: every route the service has, with what it needs. The router is built from
//! this list and nothing else, and the spec test compares it with `openapi.yaml`.

use axum::handler::Handler;
use axum::http::Method;
use axum::routing::{MethodFilter, MethodRouter};

use super::auth::Access;
use super::state::AppState;

/// What a route's request body is; it sets the route's body limit and timeout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BodyKind {
    /// No body, or a small JSON one: `--max-json-bytes`, `--request-timeout-secs`.
    Json,
    /// A large upload (archive, IFC, ONNX): `--max-upload-bytes`, `--upload-timeout-secs`.
    Upload,
    /// A photo to localize: `--max-image-bytes` (plus 1 MiB for the other form fields),
    /// `--request-timeout-secs`.
    Image,
}

/// One route.
pub struct Route {
    pub method: Method,
    /// The path template, in axum's and OpenAPI's syntax alike (`/v1/projects/{project}`).
    pub path: &'static str,
    pub access: Access,
    pub body: BodyKind,
    /// Whether `openapi.yaml` documents it (false only for the Swagger UI's and the viewer's
    /// own pages).
    pub in_spec: bool,
    pub(crate) handler: MethodRouter<AppState>,
}

impl Route {
    /// A documented route: `handler` answers `method` on `path`.
    pub fn new<H, T>(
        method: Method,
        path: &'static str,
        access: Access,
        body: BodyKind,
        handler: H,
    ) -> Route
    where
        H: Handler<T, AppState>,
        T: 'static,
    {
        let filter = MethodFilter::try_from(method.clone()).expect("a standard HTTP method");
        Route {
            method,
            path,
            access,
            body,
            in_spec: true,
            handler: axum::routing::on(filter, handler),
        }
    }

    /// The same route, left out of `openapi.yaml`.
    pub fn undocumented(mut self) -> Route {
        self.in_spec = false;
        self
    }
}

/// Every route of the service.
pub fn table() -> Vec<Route> {
    let mut routes = Vec::new();
    routes.extend(super::system::routes());
    routes.extend(super::projects::routes());
    routes.extend(super::bim::routes());
    routes.extend(super::jobs::routes());
    routes.extend(super::keyframes::routes());
    routes.extend(super::model::routes());
    routes.extend(super::localize::routes());
    routes.extend(super::viewer::routes());
    routes
}
