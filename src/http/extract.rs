//! Extractors whose rejections answer in the API's error shape (no axum default text reaches a
//! client): [`ApiJson`], [`ApiMultipart`], [`ApiQuery`], [`ApiPath`].

use axum::extract::multipart::{Field, MultipartError, MultipartRejection};
use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::extract::{FromRequest, FromRequestParts, Multipart, Path, Query, Request};
use axum::http::StatusCode;
use axum::http::request::Parts;
use bytes::{Bytes, BytesMut};
use serde::de::DeserializeOwned;

use super::error::ApiError;

/// The body limit of the route that took the request (a request extension, set by the router).
#[derive(Debug, Clone, Copy)]
pub struct BodyLimit(pub usize);

fn limit_of(extensions: &axum::http::Extensions) -> usize {
    extensions.get::<BodyLimit>().map_or(0, |l| l.0)
}

/// A JSON body (`Content-Type: application/json`). Rejections: 415 `unsupported_media_type`,
/// 400 `invalid_json` (syntax), 400 `missing_field` / `invalid_body` (shape), 413
/// `payload_too_large`.
#[derive(Debug, Clone, Copy, Default)]
pub struct ApiJson<T>(pub T);

impl<T, S> FromRequest<S> for ApiJson<T>
where
    T: DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let limit = limit_of(req.extensions());
        match axum::Json::<T>::from_request(req, state).await {
            Ok(axum::Json(value)) => Ok(ApiJson(value)),
            Err(rejection) => Err(json_rejection(rejection, limit)),
        }
    }
}

fn json_rejection(rejection: JsonRejection, limit: usize) -> ApiError {
    match rejection {
        JsonRejection::MissingJsonContentType(_) => ApiError::UnsupportedMediaType {
            code: "unsupported_media_type",
            message: "expected a JSON body with `Content-Type: application/json`".into(),
        },
        JsonRejection::JsonSyntaxError(e) => ApiError::invalid(
            "invalid_json",
            format!("the body is not valid JSON: {}", e.body_text()),
        ),
        JsonRejection::JsonDataError(e) => {
            let text = e.body_text();
            let code = if text.contains("missing field") {
                "missing_field"
            } else {
                "invalid_body"
            };
            ApiError::invalid(code, text)
        }
        other if other.status() == StatusCode::PAYLOAD_TOO_LARGE => {
            ApiError::PayloadTooLarge { limit }
        }
        other if other.status().is_client_error() => {
            ApiError::invalid("invalid_body", other.body_text())
        }
        other => ApiError::Internal(anyhow::anyhow!(
            "reading a JSON body: {}",
            other.body_text()
        )),
    }
}

/// A `multipart/form-data` body, read field by field. Rejections: 415 `unsupported_media_type`
/// (not multipart), 413 `payload_too_large`, 400 `invalid_multipart`.
pub struct ApiMultipart {
    inner: Multipart,
    limit: usize,
}

impl<S> FromRequest<S> for ApiMultipart
where
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let limit = limit_of(req.extensions());
        match Multipart::from_request(req, state).await {
            Ok(inner) => Ok(ApiMultipart { inner, limit }),
            Err(MultipartRejection::InvalidBoundary(_)) => Err(ApiError::UnsupportedMediaType {
                code: "unsupported_media_type",
                message: "expected a `multipart/form-data` body with a boundary".into(),
            }),
            Err(other) => Err(ApiError::invalid("invalid_multipart", other.body_text())),
        }
    }
}

impl ApiMultipart {
    /// The next field, or `None` after the last.
    pub async fn next_field(&mut self) -> Result<Option<ApiField<'_>>, ApiError> {
        let limit = self.limit;
        match self.inner.next_field().await {
            Ok(Some(field)) => Ok(Some(ApiField { field, limit })),
            Ok(None) => Ok(None),
            Err(e) => Err(multipart_error(e, limit)),
        }
    }

    /// The body limit of this route, bytes.
    /// Reads the whole form, keeping the file field `name` (at most `max` bytes) with its file
    /// name (`default_name` when it has none) and SHA-256; other fields are drained. `None`
    /// when the form has no such field.
    pub async fn file_field(
        &mut self,
        name: &str,
        default_name: &str,
        max: usize,
    ) -> Result<Option<UploadedFile>, ApiError> {
        let mut upload = None;
        while let Some(mut field) = self.next_field().await? {
            if field.name() != Some(name) {
                continue; // drained by the next next_field
            }
            let file_name = field.file_name().unwrap_or(default_name).to_owned();
            let mut content = Vec::new();
            let mut hasher = <sha2::Sha256 as sha2::Digest>::new();
            while let Some(chunk) = field.chunk().await? {
                if content.len() + chunk.len() > max {
                    return Err(ApiError::PayloadTooLarge { limit: max });
                }
                sha2::Digest::update(&mut hasher, &chunk);
                content.extend_from_slice(&chunk);
            }
            upload = Some(UploadedFile {
                file_name,
                content,
                sha256: hex::encode(sha2::Digest::finalize(hasher)),
            });
        }
        Ok(upload)
    }

    pub fn limit(&self) -> usize {
        self.limit
    }
}

/// One field of an [`ApiMultipart`] body; read it in chunks or whole.
pub struct ApiField<'a> {
    field: Field<'a>,
    limit: usize,
}

impl ApiField<'_> {
    /// The field's name (`name=` of its Content-Disposition).
    pub fn name(&self) -> Option<&str> {
        self.field.name()
    }

    /// The file name the client gave, if any.
    pub fn file_name(&self) -> Option<&str> {
        self.field.file_name()
    }

    /// The field's Content-Type, if given.
    pub fn content_type(&self) -> Option<&str> {
        self.field.content_type()
    }

    /// The next chunk, `None` at the end.
    pub async fn chunk(&mut self) -> Result<Option<Bytes>, ApiError> {
        self.field
            .chunk()
            .await
            .map_err(|e| multipart_error(e, self.limit))
    }

    /// Reads the whole field into memory; more than `max` bytes is 413 `payload_too_large`.
    pub async fn bytes(mut self, max: usize) -> Result<Bytes, ApiError> {
        let mut buf = BytesMut::new();
        while let Some(chunk) = self.chunk().await? {
            if buf.len() + chunk.len() > max {
                return Err(ApiError::PayloadTooLarge { limit: max });
            }
            buf.extend_from_slice(&chunk);
        }
        Ok(buf.freeze())
    }

    /// Reads the whole field as UTF-8 text (at most `max` bytes); 400 `invalid_field` if it is
    /// longer (a field's own limit, not the body's) or not UTF-8.
    pub async fn text(mut self, max: usize) -> Result<String, ApiError> {
        let name = self.name().unwrap_or("").to_owned();
        let mut bytes = Vec::new();
        while let Some(chunk) = self.chunk().await? {
            if bytes.len() + chunk.len() > max {
                return Err(ApiError::invalid(
                    "invalid_field",
                    format!("field `{name}` is longer than its limit of {max} bytes"),
                ));
            }
            bytes.extend_from_slice(&chunk);
        }
        String::from_utf8(bytes).map_err(|_| {
            ApiError::invalid("invalid_field", format!("field `{name}` is not UTF-8 text"))
        })
    }
}

/// A multipart error in the API's shape.
pub fn multipart_error(err: MultipartError, limit: usize) -> ApiError {
    if err.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::PayloadTooLarge { limit }
    } else {
        ApiError::invalid(
            "invalid_multipart",
            format!("malformed multipart body: {}", err.body_text()),
        )
    }
}

/// A file read from a multipart form by [`ApiMultipart::file_field`].
#[derive(Debug)]
pub struct UploadedFile {
    pub file_name: String,
    pub content: Vec<u8>,
    /// Lower-case hex SHA-256 of `content`.
    pub sha256: String,
}

/// Query parameters. Rejection: 400 `invalid_query`.
#[derive(Debug, Clone, Copy, Default)]
pub struct ApiQuery<T>(pub T);

impl<T, S> FromRequestParts<S> for ApiQuery<T>
where
    T: DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        Query::<T>::from_request_parts(parts, state)
            .await
            .map(|Query(v)| ApiQuery(v))
            .map_err(|e: QueryRejection| ApiError::invalid("invalid_query", e.body_text()))
    }
}

/// Path parameters. Rejection: 400 `invalid_path` (e.g. `{keyframe}` that is not a number).
#[derive(Debug, Clone, Copy, Default)]
pub struct ApiPath<T>(pub T);

impl<T, S> FromRequestParts<S> for ApiPath<T>
where
    T: DeserializeOwned + Send,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        Path::<T>::from_request_parts(parts, state)
            .await
            .map(|Path(v)| ApiPath(v))
            .map_err(|e: PathRejection| match e {
                PathRejection::FailedToDeserializePathParams(e) => {
                    ApiError::invalid("invalid_path", e.body_text())
                }
                other => {
                    ApiError::Internal(anyhow::anyhow!("path parameters: {}", other.body_text()))
                }
            })
    }
}
