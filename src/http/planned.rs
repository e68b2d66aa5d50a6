//! Routes of the planned v1 API that this build does not serve yet: each answers 501
//! `not_implemented` (after auth). Replace them route by route as the issues land; the spec test
//! keeps `openapi.yaml` and the route table in step meanwhile.

use axum::extract::MatchedPath;
use axum::http::Method;

use super::auth::Access;
use super::error::ApiError;
use super::routes::{BodyKind, Route};

async fn not_implemented(method: Method, path: MatchedPath) -> ApiError {
    ApiError::NotImplemented(format!("{method} {}", path.as_str()))
}

/// The planned routes.
pub fn routes() -> Vec<Route> {
    use Access::*;
    use BodyKind::*;
    let planned = [
        // Localize and its history (issues 4 and 8).
        (
            Method::POST,
            "/v1/projects/{project}/localize",
            Localize,
            Image,
        ),
        (
            Method::GET,
            "/v1/projects/{project}/localizations",
            Read,
            Json,
        ),
        (
            Method::GET,
            "/v1/projects/{project}/localizations/{localization}",
            Read,
            Json,
        ),
        (
            Method::GET,
            "/v1/projects/{project}/localizations/{localization}/thumbnail",
            Read,
            Json,
        ),
    ];
    planned
        .into_iter()
        .map(|(method, path, access, body)| Route::new(method, path, access, body, not_implemented))
        .collect()
}
