//! `POST /v1/projects/{project}/localize` and the localization history.

use std::sync::Arc;

use axum::Json;
use axum::body::Body;
use axum::extract::State;
use axum::http::{HeaderValue, Method, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};

use super::auth::Access;
use super::error::{ApiError, ApiResult};
use super::extract::{ApiMultipart, ApiPath, ApiQuery};
use super::routes::{BodyKind, Route};
use super::state::AppState;
use crate::geometry::{Intrinsics, Point3, Quaternion, WorldFromCamera};
use crate::localize::{self, LocalizeConfig, LocalizeError, Options, PhotoError, Request};
use crate::store::keyframes::PositionJson;
use crate::store::{localizations, models, projects};

pub fn routes() -> Vec<Route> {
    use Access::*;
    use BodyKind::*;
    vec![
        Route::new(
            Method::POST,
            "/v1/projects/{project}/localize",
            Localize,
            Image,
            localize_photo,
        ),
        Route::new(
            Method::GET,
            "/v1/projects/{project}/localizations",
            Read,
            Json,
            list,
        ),
        Route::new(
            Method::GET,
            "/v1/projects/{project}/localizations/{localization}",
            Read,
            Json,
            get,
        ),
        Route::new(
            Method::GET,
            "/v1/projects/{project}/localizations/{localization}/thumbnail",
            Read,
            Json,
            thumbnail,
        ),
    ]
}

/// The `prior` field.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PriorJson {
    position: PositionJson,
    orientation: Quaternion,
}

fn parse_json<T: serde::de::DeserializeOwned>(field: &str, text: &str) -> ApiResult<T> {
    serde_json::from_str(text)
        .map_err(|e| ApiError::invalid("invalid_field", format!("{field}: {e}")))
}

fn photo_error(e: PhotoError) -> ApiError {
    let code = e.code();
    let message = e.to_string();
    match e {
        PhotoError::Empty => ApiError::invalid(code, message),
        PhotoError::UnsupportedFormat => ApiError::UnsupportedMediaType { code, message },
        _ => ApiError::unprocessable(code, message),
    }
}

async fn localize_photo(
    State(state): State<AppState>,
    ApiPath(project): ApiPath<String>,
    axum::Extension(caller): axum::Extension<super::auth::Caller>,
    mut form: ApiMultipart,
) -> ApiResult<Response> {
    let max_image = state.config.max_image_bytes;
    let (mut image, mut intrinsics, mut prior, mut options) =
        (None, None, None, Options::default());
    while let Some(field) = form.next_field().await? {
        let name = field.name().map(str::to_owned);
        match name.as_deref() {
            Some("image") => image = Some(field.bytes(max_image).await?),
            Some("intrinsics") => {
                let k: Intrinsics = parse_json("intrinsics", &field.text(4096).await?)?;
                intrinsics = Some(k);
            }
            Some("prior") => {
                let p: PriorJson = parse_json("prior", &field.text(4096).await?)?;
                let q = p
                    .orientation
                    .to_unit(0.05)
                    .map_err(|e| ApiError::invalid("invalid_field", format!("prior: {e}")))?;
                let position = Point3::new(p.position.x, p.position.y, p.position.z);
                if !position.coords.iter().all(|v| v.is_finite()) {
                    return Err(ApiError::invalid(
                        "invalid_field",
                        "prior: position must be finite",
                    ));
                }
                prior = Some(WorldFromCamera::new(position, q));
            }
            Some("options") => options = parse_json("options", &field.text(4096).await?)?,
            _ => {}
        }
    }
    // Keeping a photo changes the project's map: with tokens configured, an admin's call.
    if options.keep && caller.0 == Some(super::auth::Role::Client) {
        return Err(ApiError::Forbidden(
            "options.keep adds a keyframe to the project: it needs an admin token",
        ));
    }
    if !projects::exists(&state.pool, &project).await? {
        return Err(ApiError::project_not_found(&project));
    }
    let image = image.ok_or_else(|| {
        ApiError::invalid("missing_field", "the multipart form has no `image` field")
    })?;
    let index = state
        .index
        .get(&state.pool, &project)
        .await
        .map_err(index_error)?;
    // The coarse stage: the client's prior, else the project's model (when it has one), else
    // place recognition alone.
    let model = match prior {
        Some(_) => None,
        None => match models::sha256(&state.pool, &project).await? {
            None => None,
            Some(sha256) => {
                let bytes = match state.models.lookup(&sha256) {
                    Some(_) => None,
                    None => models::get_bytes(&state.pool, &project)
                        .await?
                        .map(|m| m.onnx),
                };
                Some(ModelRef { sha256, bytes })
            }
        },
    };
    let job = LocalizeJob {
        project,
        index,
        image: image.to_vec(),
        intrinsics,
        prior,
        options,
        model,
    };
    let (_, body) = localize_and_store(&state, job).await?;
    Ok(Json(body).into_response())
}

/// The answer to an index that could not be had.
pub(crate) fn index_error(e: localize::IndexError) -> ApiError {
    match e {
        localize::IndexError::Database(e) => e.into(),
        e @ localize::IndexError::Unreadable { .. } => {
            ApiError::conflict("keyframe_set_unreadable", e.to_string())
        }
    }
}

/// The project's PoseNet model: its sha256, and its bytes unless the cache has it.
pub struct ModelRef {
    pub sha256: String,
    pub bytes: Option<Vec<u8>>,
}

/// One photo to localize in a project, with everything the work needs.
pub struct LocalizeJob {
    pub project: String,
    pub index: Option<Arc<localize::ProjectIndex>>,
    pub image: Vec<u8>,
    pub intrinsics: Option<Intrinsics>,
    pub prior: Option<WorldFromCamera>,
    pub options: Options,
    /// The coarse stage when there is no prior.
    pub model: Option<ModelRef>,
}

/// Localizes a photo on a CPU worker with the service's localize configuration and, when its
/// options say `store`, keeps the answer with a thumbnail in the project's history: the answer
/// and its JSON as returned to clients. The localize route and the demo's seeding both go
/// through here.
pub async fn localize_and_store(
    state: &AppState,
    job: LocalizeJob,
) -> ApiResult<(localize::Answer, serde_json::Value)> {
    let cache = state.models.clone();
    let config: LocalizeConfig = *state.localize;
    let max_pixels = state.config.max_photo_pixels;
    let LocalizeJob {
        project,
        index,
        image,
        intrinsics,
        prior,
        options,
        model,
    } = job;
    let store = options.store;
    let keep = options.keep;
    let result = state
        .cpu
        .run(move || {
            let (model_sha256, net) = match model {
                Some(ModelRef { sha256, bytes }) => {
                    let net = cache
                        .get_or_load(&sha256, || bytes.unwrap_or_default())
                        .map_err(|e| {
                            ApiError::internal(anyhow::anyhow!("loading the project's model: {e}"))
                        })?;
                    (Some(sha256), Some(net))
                }
                None => (None, None),
            };
            let coarse = net.as_ref().map(|net| {
                move |rgb: &image::RgbImage| {
                    net.predict(rgb)
                        .map(|(pose, _)| pose)
                        .map_err(|e| e.to_string())
                }
            });
            // A truncated or corrupt JPEG is refused by the decode (`photo::decode`, strict).
            let request = Request {
                image: &image,
                intrinsics,
                prior,
                options,
                max_pixels,
                model_sha256,
            };
            let posenet: Option<localize::CoarseFn<'_>> =
                coarse.as_ref().map(|f| f as localize::CoarseFn<'_>);
            let (answer, photo) = localize::localize(index.as_deref(), &request, posenet, &config)
                .map_err(|e| match e {
                    LocalizeError::Photo(p) => photo_error(p),
                    LocalizeError::NoCoarsePose => {
                        ApiError::unprocessable("no_coarse_pose", e.to_string())
                    }
                    LocalizeError::PlaceNotFound => {
                        ApiError::unprocessable("place_not_found", e.to_string())
                    }
                    LocalizeError::Model(m) => ApiError::internal(anyhow::anyhow!("PoseNet: {m}")),
                })?;
            let thumbnail = store.then(|| thumbnail_jpeg(&photo.rgb)).flatten();
            // Stage 7, on request: the photo as a keyframe of its set.
            let kept = keep.then(|| match index.as_deref() {
                None => Err(localize::keep::Refusal {
                    reason: "no_keyframes",
                    visible_share: None,
                }),
                Some(index) => {
                    localize::keep::photo_keyframe(index, &photo, &answer, &config, &config.keep)
                }
            });
            Ok((answer, thumbnail, kept))
        })
        .await;
    // The photo's pixels, features and matches are freed: the accept loop gives them back.
    crate::memory::note_freed();
    let (mut answer, thumbnail, kept) = result?;
    tracing::info!(
        %project,
        refined = answer.refined,
        reason = answer.reason,
        inliers = answer.inliers,
        guided_rounds = answer.guided_rounds,
        keyframes = ?answer.keyframes.iter().map(|k| (k.id, k.matches, k.inliers)).collect::<Vec<_>>(),
        total_ms = answer.timings_ms.total,
        "localized"
    );
    let id = uuid::Uuid::new_v4().to_string();
    if let Some(kept) = kept {
        answer.kept = Some(keep_photo(state, &project, kept, store.then_some(&id)).await?);
    }
    let (body, stored) = records(&id, &answer, store).map_err(ApiError::internal)?;
    if let Some(stored) = stored {
        localizations::insert(
            &state.pool,
            &id,
            &project,
            answer.refined,
            &stored,
            thumbnail.as_deref(),
        )
        .await
        .map_err(|e| {
            // The project was deleted while its photo was being localized.
            if crate::store::is_foreign_key_violation(&e) {
                ApiError::project_not_found(&project)
            } else {
                e.into()
            }
        })?;
    }
    Ok((answer, body))
}

/// Stores a photo keyframe that qualified, in the set the photo was localized against (not
/// when that set was replaced meanwhile); the answer's `kept` report.
async fn keep_photo(
    state: &AppState,
    project: &str,
    kept: Result<localize::keep::PhotoKeyframe, localize::keep::Refusal>,
    localization_id: Option<&String>,
) -> ApiResult<localize::keep::KeptReport> {
    use crate::store::keyframes::{Kept, PhotoOrigin, add_photo_keyframe};
    use localize::keep::KeptReport;
    let photo = match kept {
        Err(refusal) => return Ok(KeptReport::refused(refusal.reason, refusal.visible_share)),
        Ok(photo) => photo,
    };
    let origin = PhotoOrigin {
        localization_id: localization_id.map(String::as_str),
    };
    match add_photo_keyframe(
        &state.pool,
        project,
        &photo.set_id,
        &photo.keyframe,
        &origin,
    )
    .await?
    {
        Kept::Stored { id, revision } => {
            tracing::info!(
                %project,
                keyframe = id,
                revision,
                features = photo.keyframe.features.len(),
                visible_share = photo.visible_share,
                "photo kept as a keyframe"
            );
            Ok(KeptReport {
                keyframe_id: Some(id),
                reason: None,
                visible_share: Some(photo.visible_share),
                features: Some(photo.keyframe.features.len()),
            })
        }
        Kept::SetGone => Ok(KeptReport::refused(
            "set_replaced",
            Some(photo.visible_share),
        )),
    }
}

/// The answer's JSON with the localization's `id`, and with `store` the JSON kept in the
/// history (the answer plus the image size, the thumbnail's scale and the inlier matches).
pub(crate) fn records(
    id: &str,
    answer: &localize::Answer,
    store: bool,
) -> Result<(serde_json::Value, Option<serde_json::Value>), serde_json::Error> {
    let mut body = serde_json::to_value(answer)?;
    body["id"] = id.into();
    body["created_at"] = crate::store::now().into();
    body["stored"] = store.into();
    let stored = if store {
        let mut stored = body.clone();
        let [w, h] = answer.image_size;
        stored["image_width"] = w.into();
        stored["image_height"] = h.into();
        stored["thumbnail_scale"] = thumbnail_scale(w, h).into();
        stored["matches"] = serde_json::to_value(&answer.matches)?;
        Some(stored)
    } else {
        None
    };
    Ok((body, stored))
}

/// Thumbnail pixels per photo pixel: the thumbnail's longer side is at most 640 pixels.
fn thumbnail_scale(width: u32, height: u32) -> f64 {
    (640.0 / width.max(height) as f64).min(1.0)
}

/// The photo as a JPEG whose longer side is at most 640 pixels.
pub(crate) fn thumbnail_jpeg(rgb: &image::RgbImage) -> Option<Vec<u8>> {
    let (w, h) = rgb.dimensions();
    let scale = thumbnail_scale(w, h);
    let small = if scale < 1.0 {
        let (nw, nh) = (
            ((w as f64) * scale).round().max(1.0) as u32,
            ((h as f64) * scale).round().max(1.0) as u32,
        );
        image::imageops::resize(rgb, nw, nh, image::imageops::FilterType::Triangle)
    } else {
        rgb.clone()
    };
    let mut bytes = Vec::new();
    let encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 85);
    small.write_with_encoder(encoder).ok()?;
    Some(bytes)
}

#[derive(Debug, Deserialize)]
struct ListQuery {
    /// 1..=1000, default 100.
    limit: Option<i64>,
    /// The `next_cursor` of the previous page.
    cursor: Option<String>,
}

#[derive(Debug, Serialize)]
struct LocalizationPage {
    /// Stored answers, newest first, without their match details.
    localizations: Vec<serde_json::Value>,
    next_cursor: Option<String>,
}

fn without_matches(mut l: serde_json::Value) -> serde_json::Value {
    if let Some(obj) = l.as_object_mut() {
        for detail in ["matches", "image_width", "image_height", "thumbnail_scale"] {
            obj.remove(detail);
        }
    }
    l
}

async fn list(
    State(state): State<AppState>,
    ApiPath(project): ApiPath<String>,
    ApiQuery(query): ApiQuery<ListQuery>,
) -> ApiResult<Json<LocalizationPage>> {
    if !projects::exists(&state.pool, &project).await? {
        return Err(ApiError::project_not_found(&project));
    }
    let limit = query.limit.unwrap_or(100);
    if !(1..=1000).contains(&limit) {
        return Err(ApiError::invalid(
            "invalid_query",
            "limit must be between 1 and 1000",
        ));
    }
    let cursor = query.cursor.filter(|c| !c.is_empty());
    let mut items =
        localizations::list(&state.pool, &project, cursor.as_deref(), limit + 1).await?;
    let more = items.len() as i64 > limit;
    items.truncate(limit as usize);
    let next_cursor = more
        .then(|| {
            items
                .last()
                .and_then(|l| l["id"].as_str().map(str::to_owned))
        })
        .flatten();
    Ok(Json(LocalizationPage {
        localizations: items.into_iter().map(without_matches).collect(),
        next_cursor,
    }))
}

fn not_found(id: &str) -> ApiError {
    ApiError::not_found(
        "localization_not_found",
        format!("no localization {id:?} in this project"),
    )
}

/// One stored localization with its inlier matches per keyframe (`LocalizationDetail`).
async fn get(
    State(state): State<AppState>,
    ApiPath((project, id)): ApiPath<(String, String)>,
) -> ApiResult<Json<serde_json::Value>> {
    if !projects::exists(&state.pool, &project).await? {
        return Err(ApiError::project_not_found(&project));
    }
    localizations::get(&state.pool, &project, &id)
        .await?
        .map(Json)
        .ok_or_else(|| not_found(&id))
}

async fn thumbnail(
    State(state): State<AppState>,
    ApiPath((project, id)): ApiPath<(String, String)>,
) -> ApiResult<Response> {
    if !projects::exists(&state.pool, &project).await? {
        return Err(ApiError::project_not_found(&project));
    }
    let bytes = localizations::thumbnail(&state.pool, &project, &id)
        .await?
        .ok_or_else(|| not_found(&id))?;
    let mut response = Body::from(bytes).into_response();
    response
        .headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static("image/jpeg"));
    Ok(response)
}
