//! `/v1/projects/{project}/keyframes` and `/spaces`: importing and reading the keyframe database.

use std::io::Write;

use axum::Json;
use axum::body::Body;
use axum::extract::State;
use axum::http::{HeaderValue, Method, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};

use super::auth::Access;
use super::error::{ApiError, ApiResult};
use super::extract::{ApiMultipart, ApiPath, ApiQuery};
use super::routes::{BodyKind, Route};
use super::state::AppState;
use crate::keyframes::import::{self, ImportError};
use crate::store::keyframes::{self as kf_store, KeyframeSummary, Space};
use crate::store::projects;

pub fn routes() -> Vec<Route> {
    use Access::*;
    use BodyKind::*;
    vec![
        Route::new(
            Method::POST,
            "/v1/projects/{project}/keyframes",
            Admin,
            Upload,
            import_archive,
        ),
        Route::new(
            Method::GET,
            "/v1/projects/{project}/keyframes",
            Read,
            Json,
            list,
        ),
        Route::new(
            Method::GET,
            "/v1/projects/{project}/keyframes/{keyframe}",
            Read,
            Json,
            get,
        ),
        Route::new(
            Method::DELETE,
            "/v1/projects/{project}/keyframes/{keyframe}",
            Admin,
            Json,
            delete_photo_keyframe,
        ),
        Route::new(
            Method::GET,
            "/v1/projects/{project}/keyframes/{keyframe}/image",
            Read,
            Json,
            image,
        ),
        Route::new(
            Method::GET,
            "/v1/projects/{project}/spaces",
            Read,
            Json,
            spaces,
        ),
    ]
}

/// Maps an import error to the HTTP answer: bad input is 4xx with its code, the rest 500.
pub fn import_error(e: ImportError) -> ApiError {
    if !e.client {
        return ApiError::internal(anyhow::anyhow!(e.message));
    }
    match e.code {
        "archive_format_unknown" => ApiError::UnsupportedMediaType {
            code: e.code,
            message: e.message,
        },
        code if ImportError::CONFLICTS.contains(&code) => ApiError::conflict(e.code, e.message),
        "archive_too_large" => ApiError::Unprocessable {
            code: e.code,
            message: e.message,
        },
        _ => ApiError::unprocessable(e.code, e.message),
    }
}

async fn require_project(state: &AppState, project: &str) -> ApiResult<()> {
    if projects::exists(&state.pool, project).await? {
        Ok(())
    } else {
        Err(ApiError::project_not_found(project))
    }
}

/// Streams the `archive` field to a temporary file, validates the dataset, stores the archive
/// with a new import job in the queue that replicas share, and answers 202 with the job. Field
/// `force` (`true`) imports despite a BIM mismatch; field `features` (`orb` or `sift`) chooses
/// the feature kind (default: the service's `--features`); field `mode` `append` adds the frames
/// to the active set (with its feature kind) instead of replacing it.
async fn import_archive(
    State(state): State<AppState>,
    ApiPath(project): ApiPath<String>,
    mut form: ApiMultipart,
) -> ApiResult<Response> {
    let work_dir = state.config.work_dir();
    std::fs::create_dir_all(&work_dir).map_err(ApiError::internal)?;
    let mut archive: Option<tempfile::NamedTempFile> = None;
    let mut force = false;
    let mut append = false;
    let mut features = None;
    let limit = form.limit();
    while let Some(mut field) = form.next_field().await? {
        let name = field.name().map(str::to_owned);
        match name.as_deref() {
            Some("archive") => {
                let mut file = tempfile::Builder::new()
                    .prefix(&import::temp_prefix(import::UPLOAD_PREFIX))
                    .tempfile_in(&work_dir)
                    .map_err(ApiError::internal)?;
                let mut written = 0usize;
                while let Some(chunk) = field.chunk().await? {
                    written += chunk.len();
                    if written > limit {
                        return Err(ApiError::PayloadTooLarge { limit });
                    }
                    file.write_all(&chunk).map_err(ApiError::internal)?;
                }
                file.flush().map_err(ApiError::internal)?;
                archive = Some(file);
            }
            Some("features") => {
                let text = field.text(64).await?;
                features = Some(text.parse::<crate::vision::FeatureKind>().map_err(|_| {
                    ApiError::invalid(
                        "invalid_field",
                        format!("features must be orb or sift, not {:?}", text.trim()),
                    )
                })?);
            }
            Some("mode") => {
                let text = field.text(64).await?;
                append = match text.trim() {
                    "replace" | "" => false,
                    "append" => true,
                    other => {
                        return Err(ApiError::invalid(
                            "invalid_field",
                            format!("mode must be replace or append, not {other:?}"),
                        ));
                    }
                };
            }
            Some("force") => {
                let text = field.text(64).await?;
                force = match text.trim().to_ascii_lowercase().as_str() {
                    "true" | "1" | "yes" => true,
                    "false" | "0" | "no" | "" => false,
                    other => {
                        return Err(ApiError::invalid(
                            "invalid_field",
                            format!("force must be true or false, not {other:?}"),
                        ));
                    }
                };
            }
            _ => {}
        }
    }
    require_project(&state, &project).await?;
    let archive = archive.ok_or_else(|| {
        ApiError::invalid("missing_field", "the multipart form has no `archive` field")
    })?;
    let mut options = state.config.import_options(force, features);
    let target = match append {
        true => Some(
            import::append_target(&state.pool, &project)
                .await
                .map_err(import_error)?,
        ),
        false => None,
    };
    if let Some(target) = &target {
        // Appended frames are described with the set's own feature config.
        if let Some(kind) = features
            && kind != target.features.kind
        {
            return Err(ApiError::conflict(
                "feature_kind_mismatch",
                format!(
                    "features {kind} asked for, but the keyframe set appended to has {}",
                    target.features.kind
                ),
            ));
        }
        options.features = target.features;
        options.append = true;
    }
    let prepare_options = options.clone();
    let archive = std::sync::Arc::new(archive);
    let unpack = archive.clone();
    let prepared = state
        .cpu
        .run(move || {
            import::prepare(unpack.path(), &work_dir, &prepare_options).map_err(import_error)
        })
        .await?;
    import::check(
        &state.pool,
        &project,
        &prepared.dataset,
        force,
        target.as_ref(),
    )
    .await
    .map_err(import_error)?;
    let frames = prepared.dataset.frames.len();
    // The archive goes into the database with its job, so that any replica can run the import
    // (this one's import workers use the dataset it just unpacked when they claim it first).
    let job = state
        .imports
        .enqueue(
            &state.pool,
            &project,
            archive.path(),
            prepared,
            force,
            append,
            options.features.kind,
            state.config.job_lease(),
        )
        .await?
        .ok_or_else(|| ApiError::project_not_found(&project))?;
    drop(archive);
    tracing::info!(%project, frames, job_id = %job.id, "keyframe import accepted and queued");
    let location = format!("/v1/jobs/{}", job.id);
    let mut response = (StatusCode::ACCEPTED, Json(job)).into_response();
    if let Ok(value) = HeaderValue::from_str(&location) {
        response.headers_mut().insert(header::LOCATION, value);
    }
    Ok(response)
}

#[derive(Debug, Deserialize)]
struct ListQuery {
    /// Page size, 1..=1000 (default 100).
    limit: Option<i64>,
    /// The `next_cursor` of the previous page.
    cursor: Option<String>,
}

#[derive(Debug, Serialize)]
struct KeyframePage {
    /// The feature kind of the active set (`orb` or `sift`); null without one.
    feature_kind: Option<String>,
    keyframes: Vec<KeyframeSummary>,
    /// Pass as `cursor` for the next page; null on the last page.
    next_cursor: Option<String>,
}

async fn list(
    State(state): State<AppState>,
    ApiPath(project): ApiPath<String>,
    ApiQuery(query): ApiQuery<ListQuery>,
) -> ApiResult<Json<KeyframePage>> {
    require_project(&state, &project).await?;
    let limit = query.limit.unwrap_or(100);
    if !(1..=1000).contains(&limit) {
        return Err(ApiError::invalid(
            "invalid_query",
            "limit must be between 1 and 1000",
        ));
    }
    let after = match query.cursor.as_deref() {
        None | Some("") => 0,
        Some(c) => c.parse::<i64>().map_err(|_| {
            ApiError::invalid(
                "invalid_cursor",
                format!("cursor {c:?} is not one this service gave"),
            )
        })?,
    };
    let keyframes = kf_store::list(&state.pool, &project, after, limit + 1).await?;
    let more = keyframes.len() as i64 > limit;
    let mut keyframes = keyframes;
    keyframes.truncate(limit as usize);
    let next_cursor = more
        .then(|| keyframes.last().map(|k| k.id.to_string()))
        .flatten();
    let feature_kind = kf_store::active_feature_kind(&state.pool, &project).await?;
    Ok(Json(KeyframePage {
        feature_kind,
        keyframes,
        next_cursor,
    }))
}

fn keyframe_not_found(id: &str) -> ApiError {
    ApiError::not_found(
        "keyframe_not_found",
        format!("no keyframe {id:?} in this project's keyframe set"),
    )
}

async fn get(
    State(state): State<AppState>,
    ApiPath((project, keyframe)): ApiPath<(String, String)>,
) -> ApiResult<Json<KeyframeSummary>> {
    require_project(&state, &project).await?;
    let id: i64 = keyframe
        .parse()
        .map_err(|_| keyframe_not_found(&keyframe))?;
    kf_store::get(&state.pool, &project, id)
        .await?
        .map(Json)
        .ok_or_else(|| keyframe_not_found(&keyframe))
}

/// Removes a keyframe kept from a photo (those imported with the set go with it, by a new
/// import).
async fn delete_photo_keyframe(
    State(state): State<AppState>,
    ApiPath((project, keyframe)): ApiPath<(String, String)>,
) -> ApiResult<StatusCode> {
    require_project(&state, &project).await?;
    let id: i64 = keyframe
        .parse()
        .map_err(|_| keyframe_not_found(&keyframe))?;
    match kf_store::delete_photo_keyframe(&state.pool, &project, id).await? {
        kf_store::Removed::Deleted => Ok(StatusCode::NO_CONTENT),
        kf_store::Removed::NotFound => Err(keyframe_not_found(&keyframe)),
        kf_store::Removed::NotPhoto => Err(ApiError::conflict(
            "keyframe_not_photo",
            format!(
                "keyframe {id} was imported with the set: only keyframes kept from photos are removed one by one (import the set again to change the others)"
            ),
        )),
    }
}

async fn image(
    State(state): State<AppState>,
    ApiPath((project, keyframe)): ApiPath<(String, String)>,
) -> ApiResult<Response> {
    require_project(&state, &project).await?;
    let id: i64 = keyframe
        .parse()
        .map_err(|_| keyframe_not_found(&keyframe))?;
    let (format, bytes) = kf_store::image(&state.pool, &project, id)
        .await?
        .ok_or_else(|| keyframe_not_found(&keyframe))?;
    let content_type = if format == "jpeg" {
        "image/jpeg"
    } else {
        "image/png"
    };
    let mut response = Body::from(bytes).into_response();
    response
        .headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    response.headers_mut().insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static("private, max-age=3600"),
    );
    Ok(response)
}

#[derive(Debug, Serialize)]
struct SpaceList {
    spaces: Vec<Space>,
}

async fn spaces(
    State(state): State<AppState>,
    ApiPath(project): ApiPath<String>,
) -> ApiResult<Json<SpaceList>> {
    require_project(&state, &project).await?;
    Ok(Json(SpaceList {
        spaces: kf_store::spaces(&state.pool, &project).await?,
    }))
}
