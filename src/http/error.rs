//! The one error type of the HTTP edge.
//!
//! Every error leaves the service as `{"error": {"code": "snake_case", "message": "..."}}` with a
//! stable `code` that clients may match on. 5xx answers carry a generic message; the detail is
//! logged inside the request's span.

use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

/// An error answered to the client. Each variant's doc says its status.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// 400: the request is malformed (bad JSON, missing field, bad parameter). `code` is specific,
    /// e.g. `invalid_json`, `missing_field`, `invalid_project_id`.
    #[error("{message}")]
    Invalid { code: &'static str, message: String },

    /// 401 `unauthorized`: no token, or one that is not configured.
    #[error("a valid bearer token is required")]
    Unauthorized,

    /// 403 `forbidden`: the token is valid but may not do this (e.g. a client token writing).
    #[error("this token may not do that: {0}")]
    Forbidden(&'static str),

    /// 404: what the path names does not exist, e.g. `project_not_found`, `route_not_found`.
    #[error("{message}")]
    NotFound { code: &'static str, message: String },

    /// 405 `method_not_allowed`.
    #[error("method not allowed on this route")]
    MethodNotAllowed,

    /// 408 `request_timeout`: the request took longer than the configured limit.
    #[error("the request took longer than {0} s")]
    Timeout(u64),

    /// 409: the request conflicts with what exists, e.g. `project_exists`.
    #[error("{message}")]
    Conflict { code: &'static str, message: String },

    /// 413 `payload_too_large`: the body is over the route's limit (bytes).
    #[error("the request body is larger than this route's limit of {limit} bytes")]
    PayloadTooLarge { limit: usize },

    /// 415: the body's type is not what the route takes: `unsupported_media_type`, or a more
    /// specific code such as `not_ifc`.
    #[error("{message}")]
    UnsupportedMediaType { code: &'static str, message: String },

    /// 422: well-formed but unusable content, e.g. a model that breaks its contract.
    #[error("{message}")]
    Unprocessable { code: &'static str, message: String },

    /// 503 `busy` with `Retry-After`: every CPU worker is taken.
    #[error("the service is busy; retry in {retry_after_secs} s")]
    Busy { retry_after_secs: u32 },

    /// 503 `database_busy` with `Retry-After`: another writer held the database's lock for
    /// longer than the busy timeout (or no connection came free in time).
    #[error("the database is busy; retry in {retry_after_secs} s")]
    DatabaseBusy { retry_after_secs: u32 },

    /// 503 `not_ready`: the database cannot be reached.
    #[error("the service is not ready")]
    NotReady,

    /// 500 `internal`: anything unexpected (database, runtime, panic). The client sees a generic
    /// message; the detail is logged.
    #[error("internal error")]
    Internal(#[from] anyhow::Error),
}

#[derive(Serialize)]
struct Body<'a> {
    error: Inner<'a>,
}

#[derive(Serialize)]
struct Inner<'a> {
    code: &'a str,
    message: String,
}

impl ApiError {
    /// 400 with a specific code.
    pub fn invalid(code: &'static str, message: impl Into<String>) -> Self {
        ApiError::Invalid {
            code,
            message: message.into(),
        }
    }

    /// 404 with a specific code.
    pub fn not_found(code: &'static str, message: impl Into<String>) -> Self {
        ApiError::NotFound {
            code,
            message: message.into(),
        }
    }

    /// 409 with a specific code.
    pub fn conflict(code: &'static str, message: impl Into<String>) -> Self {
        ApiError::Conflict {
            code,
            message: message.into(),
        }
    }

    /// 422 with a specific code.
    pub fn unprocessable(code: &'static str, message: impl Into<String>) -> Self {
        ApiError::Unprocessable {
            code,
            message: message.into(),
        }
    }

    /// 404 `project_not_found`.
    pub fn project_not_found(id: &str) -> Self {
        Self::not_found("project_not_found", format!("no project with id {id:?}"))
    }

    /// Wraps any error as a 500.
    pub fn internal(err: impl Into<anyhow::Error>) -> Self {
        ApiError::Internal(err.into())
    }

    /// The HTTP status.
    pub fn status_code(&self) -> StatusCode {
        match self {
            ApiError::Invalid { .. } => StatusCode::BAD_REQUEST,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::NotFound { .. } => StatusCode::NOT_FOUND,
            ApiError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::Timeout(_) => StatusCode::REQUEST_TIMEOUT,
            ApiError::Conflict { .. } => StatusCode::CONFLICT,
            ApiError::PayloadTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType { .. } => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Unprocessable { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::Busy { .. } | ApiError::DatabaseBusy { .. } | ApiError::NotReady => {
                StatusCode::SERVICE_UNAVAILABLE
            }
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The stable snake_case code clients match on.
    pub fn code(&self) -> &'static str {
        match self {
            ApiError::Invalid { code, .. }
            | ApiError::NotFound { code, .. }
            | ApiError::Conflict { code, .. }
            | ApiError::UnsupportedMediaType { code, .. }
            | ApiError::Unprocessable { code, .. } => code,
            ApiError::Unauthorized => "unauthorized",
            ApiError::Forbidden(_) => "forbidden",
            ApiError::MethodNotAllowed => "method_not_allowed",
            ApiError::Timeout(_) => "request_timeout",
            ApiError::PayloadTooLarge { .. } => "payload_too_large",
            ApiError::Busy { .. } => "busy",
            ApiError::DatabaseBusy { .. } => "database_busy",
            ApiError::NotReady => "not_ready",
            ApiError::Internal(_) => "internal",
        }
    }
}

/// Seconds a client is told to wait (`Retry-After`) when the database was locked.
pub const DATABASE_RETRY_AFTER_SECS: u32 = 5;

impl From<sqlx::Error> for ApiError {
    /// A lock held past the busy timeout, or no pooled connection in time: 503
    /// `database_busy`. A foreign key that no longer holds (what the request writes under was
    /// deleted meanwhile): 409 `conflict`. Anything else: 500.
    fn from(err: sqlx::Error) -> Self {
        if crate::store::is_busy(&err) {
            return ApiError::DatabaseBusy {
                retry_after_secs: DATABASE_RETRY_AFTER_SECS,
            };
        }
        if crate::store::is_foreign_key_violation(&err) {
            return ApiError::conflict(
                "conflict",
                "what this request refers to was deleted while it ran",
            );
        }
        ApiError::Internal(err.into())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status_code();
        match &self {
            ApiError::Internal(err) => tracing::error!(error = ?err, "internal error"),
            ApiError::NotReady => tracing::warn!("not ready"),
            _ if status.is_server_error() => tracing::warn!(code = self.code(), "{self}"),
            _ => tracing::debug!(code = self.code(), "{self}"),
        }
        let body = Body {
            error: Inner {
                code: self.code(),
                message: self.to_string(),
            },
        };
        let mut response = (status, Json(body)).into_response();
        match &self {
            ApiError::Busy { retry_after_secs } | ApiError::DatabaseBusy { retry_after_secs } => {
                response
                    .headers_mut()
                    .insert(header::RETRY_AFTER, HeaderValue::from(*retry_after_secs));
            }
            ApiError::Unauthorized => {
                response
                    .headers_mut()
                    .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            _ => {}
        }
        response
    }
}

/// The handlers' result type.
pub type ApiResult<T> = Result<T, ApiError>;
