//! Projects: the `project` table, with the counts and model summaries the API shows.

use serde::Serialize;
use sqlx::AssertSqlSafe;

use super::{Pool, now};

/// How much a project holds.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Counts {
    /// Keyframes in the active keyframe set.
    pub keyframes: u64,
    /// Rooms (IfcSpace).
    pub spaces: u64,
    /// Stored localizations.
    pub localizations: u64,
}

/// The project's BIM model, without its bytes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct BimSummary {
    pub file_name: String,
    pub sha256: String,
    pub size_bytes: u64,
    /// FILE_SCHEMA of the STEP header, e.g. `IFC4`.
    pub schema: String,
    /// FILE_NAME's originating_system from the STEP header.
    pub originating_system: Option<String>,
    pub uploaded_at: String,
}

/// The project's PoseNet model, without its bytes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ModelSummary {
    pub sha256: String,
    pub size_bytes: u64,
    pub contract: String,
    pub input_width: u32,
    pub input_height: u32,
    pub uploaded_at: String,
}

/// A project as the API shows it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Project {
    pub id: String,
    pub name: String,
    pub description: String,
    pub created_at: String,
    pub updated_at: String,
    pub counts: Counts,
    /// The feature kind of the active keyframe set (`orb` or `sift`); null without one.
    pub feature_kind: Option<String>,
    pub bim: Option<BimSummary>,
    pub model: Option<ModelSummary>,
}

#[derive(sqlx::FromRow)]
struct ProjectRow {
    id: String,
    name: String,
    description: String,
    created_at: String,
    updated_at: String,
    keyframes: i64,
    spaces: i64,
    localizations: i64,
    feature_kind: Option<String>,
    bim_file_name: Option<String>,
    bim_sha256: Option<String>,
    bim_size_bytes: Option<i64>,
    bim_schema: Option<String>,
    bim_originating_system: Option<String>,
    bim_uploaded_at: Option<String>,
    model_sha256: Option<String>,
    model_size_bytes: Option<i64>,
    model_contract: Option<String>,
    model_input_width: Option<i64>,
    model_input_height: Option<i64>,
    model_uploaded_at: Option<String>,
}

impl From<ProjectRow> for Project {
    fn from(r: ProjectRow) -> Project {
        let bim = match (r.bim_sha256, r.bim_uploaded_at) {
            (Some(sha256), Some(uploaded_at)) => Some(BimSummary {
                file_name: r.bim_file_name.unwrap_or_default(),
                sha256,
                size_bytes: r.bim_size_bytes.unwrap_or(0).max(0) as u64,
                schema: r.bim_schema.unwrap_or_default(),
                originating_system: r.bim_originating_system,
                uploaded_at,
            }),
            _ => None,
        };
        let model = match (r.model_sha256, r.model_uploaded_at) {
            (Some(sha256), Some(uploaded_at)) => Some(ModelSummary {
                sha256,
                size_bytes: r.model_size_bytes.unwrap_or(0).max(0) as u64,
                contract: r.model_contract.unwrap_or_default(),
                input_width: r.model_input_width.unwrap_or(0).clamp(0, u32::MAX as i64) as u32,
                input_height: r.model_input_height.unwrap_or(0).clamp(0, u32::MAX as i64) as u32,
                uploaded_at,
            }),
            _ => None,
        };
        Project {
            id: r.id,
            name: r.name,
            description: r.description,
            created_at: r.created_at,
            updated_at: r.updated_at,
            counts: Counts {
                keyframes: r.keyframes.max(0) as u64,
                spaces: r.spaces.max(0) as u64,
                localizations: r.localizations.max(0) as u64,
            },
            feature_kind: r.feature_kind,
            bim,
            model,
        }
    }
}

const SELECT: &str = "
select p.id, p.name, p.description, p.created_at, p.updated_at,
       coalesce((select ks.keyframe_count from keyframe_set ks
                 where ks.project_id = p.id and ks.state = 'active'), 0) as keyframes,
       (select ks.feature_kind from keyframe_set ks
         where ks.project_id = p.id and ks.state = 'active') as feature_kind,
       (select count(*) from space s where s.project_id = p.id) as spaces,
       (select count(*) from localization l where l.project_id = p.id) as localizations,
       b.file_name as bim_file_name, b.sha256 as bim_sha256, b.size_bytes as bim_size_bytes,
       b.schema_name as bim_schema, b.originating_system as bim_originating_system,
       b.uploaded_at as bim_uploaded_at,
       m.sha256 as model_sha256, m.size_bytes as model_size_bytes, m.contract as model_contract,
       m.input_width as model_input_width, m.input_height as model_input_height,
       m.uploaded_at as model_uploaded_at
from project p
left join bim_model b on b.project_id = p.id
left join model m on m.project_id = p.id";

/// A new project's fields.
#[derive(Debug, Clone)]
pub struct NewProject<'a> {
    pub id: &'a str,
    pub name: &'a str,
    pub description: &'a str,
}

/// Inserts a project. `Ok(None)` when the id is taken.
pub async fn create(pool: &Pool, new: &NewProject<'_>) -> Result<Option<Project>, sqlx::Error> {
    let t = now();
    let inserted = sqlx::query(
        "insert into project (id, name, description, created_at, updated_at) values ($1, $2, $3, $4, $5) \
         on conflict (id) do nothing",
    )
    .bind(new.id)
    .bind(new.name)
    .bind(new.description)
    .bind(&t)
    .bind(&t)
    .execute(pool)
    .await?
    .rows_affected();
    if inserted == 0 {
        return Ok(None);
    }
    get(pool, new.id).await
}

/// The project `id`, if it exists.
pub async fn get(pool: &Pool, id: &str) -> Result<Option<Project>, sqlx::Error> {
    let row: Option<ProjectRow> =
        sqlx::query_as(AssertSqlSafe(format!("{SELECT} where p.id = $1")))
            .bind(id)
            .fetch_optional(pool)
            .await?;
    Ok(row.map(Project::from))
}

/// Whether the project `id` exists.
pub async fn exists(pool: &Pool, id: &str) -> Result<bool, sqlx::Error> {
    let found: Option<(i64,)> = sqlx::query_as("select 1 from project where id = $1")
        .bind(id)
        .fetch_optional(pool)
        .await?;
    Ok(found.is_some())
}

/// Every project, oldest first (insertion order breaks ties: SQLite's rowid, PostgreSQL's `seq`).
pub async fn list(pool: &Pool) -> Result<Vec<Project>, sqlx::Error> {
    let insertion = match super::engine(pool) {
        super::Engine::Sqlite => "p.rowid",
        super::Engine::Postgres => "p.seq",
    };
    let rows: Vec<ProjectRow> = sqlx::query_as(AssertSqlSafe(format!(
        "{SELECT} order by p.created_at, {insertion}"
    )))
    .fetch_all(pool)
    .await?;
    Ok(rows.into_iter().map(Project::from).collect())
}

/// Deletes the project and everything it owns (keyframe sets, keyframes, features, spaces, BIM,
/// model, localizations, jobs: the foreign keys cascade) in one transaction. `false` when there
/// was no such project.
pub async fn delete(pool: &Pool, id: &str) -> Result<bool, sqlx::Error> {
    let mut tx = super::begin(pool).await?;
    let deleted = sqlx::query("delete from project where id = $1")
        .bind(id)
        .execute(&mut *tx)
        .await?
        .rows_affected();
    tx.commit().await?;
    Ok(deleted > 0)
}

/// Stamps `updated_at` (anything the project owns changed).
pub async fn touch<'e, E>(executor: E, id: &str) -> Result<(), sqlx::Error>
where
    E: sqlx::Executor<'e, Database = sqlx::Any>,
{
    sqlx::query("update project set updated_at = $1 where id = $2")
        .bind(now())
        .bind(id)
        .execute(executor)
        .await
        .map(|_| ())
}
