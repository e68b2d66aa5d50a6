//! `/v1/projects`: create, list, get, delete.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderValue, Method, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};

use super::auth::Access;
use super::error::{ApiError, ApiResult};
use super::extract::{ApiJson, ApiMultipart, UploadedFile};
use super::routes::{BodyKind, Route};
use super::state::AppState;
use crate::store::projects::{self, NewProject, Project};

pub fn routes() -> Vec<Route> {
    use Access::*;
    use BodyKind::Json;
    vec![
        Route::new(Method::POST, "/v1/projects", Admin, Json, create),
        Route::new(Method::GET, "/v1/projects", Read, Json, list),
        Route::new(Method::GET, "/v1/projects/{project}", Read, Json, get),
        Route::new(
            Method::DELETE,
            "/v1/projects/{project}",
            Admin,
            Json,
            delete,
        ),
    ]
}

/// The longest project name, characters.
const MAX_NAME_CHARS: usize = 200;
/// The longest description, characters.
const MAX_DESCRIPTION_CHARS: usize = 10_000;
/// The longest project id, characters.
const MAX_ID_CHARS: usize = 63;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CreateProject {
    name: String,
    #[serde(default)]
    description: Option<String>,
    #[serde(default)]
    id: Option<String>,
}

#[derive(Debug, Serialize)]
struct ProjectList {
    projects: Vec<Project>,
}

/// Whether `id` is a project id: `[a-z0-9][a-z0-9_-]{0,62}`.
pub fn is_valid_id(id: &str) -> bool {
    let bytes = id.as_bytes();
    !bytes.is_empty()
        && bytes.len() <= MAX_ID_CHARS
        && (bytes[0].is_ascii_lowercase() || bytes[0].is_ascii_digit())
        && bytes
            .iter()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || *b == b'_' || *b == b'-')
}

/// The id a name gives: lower-case ASCII letters and digits, German umlauts transliterated,
/// every other run of characters one `-`, at most 63 characters. Empty when the name has no
/// letter or digit.
pub fn slug(name: &str) -> String {
    let mut out = String::new();
    let mut dash = false;
    for c in name.chars().flat_map(char::to_lowercase) {
        let piece: &str = match c {
            'ä' => "ae",
            'ö' => "oe",
            'ü' => "ue",
            'ß' => "ss",
            c if c.is_ascii_alphanumeric() => {
                if dash && !out.is_empty() {
                    out.push('-');
                }
                dash = false;
                out.push(c);
                continue;
            }
            _ => {
                dash = true;
                continue;
            }
        };
        if dash && !out.is_empty() {
            out.push('-');
        }
        dash = false;
        out.push_str(piece);
    }
    out.truncate(MAX_ID_CHARS);
    out.trim_end_matches('-').to_owned()
}

async fn create(
    State(state): State<AppState>,
    ApiJson(body): ApiJson<CreateProject>,
) -> ApiResult<Response> {
    let name = body.name.trim();
    if name.is_empty() {
        return Err(ApiError::invalid("invalid_name", "`name` may not be empty"));
    }
    if name.chars().count() > MAX_NAME_CHARS {
        return Err(ApiError::invalid(
            "invalid_name",
            format!("`name` is longer than {MAX_NAME_CHARS} characters"),
        ));
    }
    let description = body.description.unwrap_or_default();
    if description.chars().count() > MAX_DESCRIPTION_CHARS {
        return Err(ApiError::invalid(
            "invalid_description",
            format!("`description` is longer than {MAX_DESCRIPTION_CHARS} characters"),
        ));
    }
    let id = match body.id {
        Some(id) if is_valid_id(&id) => id,
        Some(id) => {
            return Err(ApiError::invalid(
                "invalid_project_id",
                format!("project id {id:?} must match [a-z0-9][a-z0-9_-]{{0,62}}"),
            ));
        }
        None => {
            let id = slug(name);
            if !is_valid_id(&id) {
                return Err(ApiError::invalid(
                    "invalid_project_id",
                    format!("the name {name:?} gives no usable id; give one in `id`"),
                ));
            }
            id
        }
    };
    let new = NewProject {
        id: &id,
        name,
        description: &description,
    };
    let Some(project) = projects::create(&state.pool, &new).await? else {
        return Err(ApiError::conflict(
            "project_exists",
            format!("a project with id {id:?} exists"),
        ));
    };
    tracing::info!(project = %project.id, "project created");
    let mut response = (StatusCode::CREATED, Json(&project)).into_response();
    if let Ok(location) = HeaderValue::from_str(&format!("/v1/projects/{}", project.id)) {
        response.headers_mut().insert(header::LOCATION, location);
    }
    Ok(response)
}

async fn list(State(state): State<AppState>) -> ApiResult<Json<ProjectList>> {
    Ok(Json(ProjectList {
        projects: projects::list(&state.pool).await?,
    }))
}

async fn get(State(state): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<Project>> {
    projects::get(&state.pool, &id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::project_not_found(&id))
}

async fn delete(State(state): State<AppState>, Path(id): Path<String>) -> ApiResult<StatusCode> {
    let model = crate::store::models::sha256(&state.pool, &id).await?;
    if projects::delete(&state.pool, &id).await? {
        state.index.forget(&id);
        if let Some(sha256) = model {
            super::model::forget_unused(&state, &sha256).await;
        }
        tracing::info!(project = %id, "project deleted");
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::project_not_found(&id))
    }
}

/// Reads the file field `field` of an upload to `project` (at most `max` bytes): the whole body
/// first, so that the client reads the answer and not a reset; then 404 `project_not_found`,
/// then 400 `missing_field`.
pub(super) async fn read_upload(
    state: &AppState,
    project: &str,
    form: &mut ApiMultipart,
    field: &str,
    default_name: &str,
    max: usize,
) -> ApiResult<UploadedFile> {
    let upload = form
        .file_field(field, default_name, max.min(form.limit()))
        .await?;
    if !projects::exists(&state.pool, project).await? {
        return Err(ApiError::project_not_found(project));
    }
    upload.ok_or_else(|| {
        ApiError::invalid(
            "missing_field",
            format!("the multipart form has no `{field}` field"),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slugs() {
        assert_eq!(slug("FZK Haus"), "fzk-haus");
        assert_eq!(slug("  Büro -- Gebäude 2 "), "buero-gebaeude-2");
        assert_eq!(slug("Straße"), "strasse");
        assert_eq!(slug("___"), "");
        assert_eq!(slug(&"a".repeat(100)).len(), 63);
        assert!(is_valid_id("demo") && is_valid_id("0a_b-c"));
        assert!(!is_valid_id("") && !is_valid_id("-a") && !is_valid_id("A") && !is_valid_id("a/b"));
        assert!(!is_valid_id(&"a".repeat(64)));
    }
}
