//! The web viewer: a hand-written page (no framework, no CDN, no build step) built into the
//! binary, at `/viewer` (`/viewer?project=ID` opens a project). The page holds no data: it reads
//! everything from the JSON API with the caller's token, so its own files are public.

use axum::extract::Path;
use axum::http::{HeaderValue, Method, header};
use axum::response::{IntoResponse, Response};

use super::auth::Access;
use super::error::ApiError;
use super::routes::{BodyKind, Route};

/// The viewer's files: name under `/viewer/`, content type, bytes.
const FILES: &[(&str, &str, &[u8])] = &[
    (
        "index.html",
        "text/html; charset=utf-8",
        include_bytes!("../../viewer/index.html"),
    ),
    (
        "viewer.css",
        "text/css; charset=utf-8",
        include_bytes!("../../viewer/viewer.css"),
    ),
    (
        "viewer.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../viewer/viewer.js"),
    ),
    (
        "icon.svg",
        "image/svg+xml",
        include_bytes!("../../viewer/icon.svg"),
    ),
];

/// Only the service itself: scripts, styles and API calls from this origin; images also from
/// `blob:` (keyframe images and thumbnails, fetched with the token) and `data:`.
const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self'; \
                   img-src 'self' blob: data:; connect-src 'self'; object-src 'none'; \
                   base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

pub fn routes() -> Vec<Route> {
    use Access::Public;
    use BodyKind::Json;
    vec![
        Route::new(Method::GET, "/viewer", Public, Json, index).undocumented(),
        Route::new(Method::GET, "/viewer/{file}", Public, Json, file).undocumented(),
    ]
}

async fn index() -> Response {
    serve("index.html")
}

async fn file(Path(file): Path<String>) -> Response {
    serve(&file)
}

fn serve(name: &str) -> Response {
    let Some((_, content_type, bytes)) = FILES.iter().find(|(n, _, _)| *n == name) else {
        return ApiError::not_found("route_not_found", format!("no file /viewer/{name}"))
            .into_response();
    };
    let mut response = bytes.into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    headers.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CSP),
    );
    headers.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    headers.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    // Small files that change with the binary: revalidate rather than cache stale ones.
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    response
}
