//! Background jobs (keyframe imports, ...): the `job` table, as `GET /v1/jobs/{job}` shows it.
//!
//! A job goes `queued` -> `running` -> `succeeded` | `failed`. Jobs do not survive a restart:
//! [`fail_unfinished`] (run at start-up) fails the unfinished ones with code `interrupted`.

use serde::{Deserialize, Serialize};
use sqlx::AssertSqlSafe;

use super::{Pool, now};

/// Where a job is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
}

impl JobStatus {
    fn parse(s: &str) -> JobStatus {
        match s {
            "queued" => JobStatus::Queued,
            "running" => JobStatus::Running,
            "succeeded" => JobStatus::Succeeded,
            _ => JobStatus::Failed,
        }
    }
}

/// How far a job got: `done` of `total` units (`total` 0: not known yet) in `phase`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct JobProgress {
    pub phase: Option<String>,
    pub done: u64,
    pub total: u64,
}

/// Why a job failed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct JobError {
    pub code: String,
    pub message: String,
}

/// A job, in the shape the API answers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Job {
    pub id: String,
    pub kind: String,
    /// The project it works on, if any.
    pub project: Option<String>,
    pub status: JobStatus,
    pub progress: JobProgress,
    pub error: Option<JobError>,
    /// Summary when succeeded (kind-specific JSON).
    pub result: Option<serde_json::Value>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
}

#[derive(sqlx::FromRow)]
struct JobRow {
    id: String,
    project_id: Option<String>,
    kind: String,
    status: String,
    phase: Option<String>,
    progress_done: i64,
    progress_total: i64,
    error: Option<String>,
    result: Option<String>,
    created_at: String,
    started_at: Option<String>,
    finished_at: Option<String>,
}

impl From<JobRow> for Job {
    fn from(r: JobRow) -> Job {
        Job {
            id: r.id,
            kind: r.kind,
            project: r.project_id,
            status: JobStatus::parse(&r.status),
            progress: JobProgress {
                phase: r.phase,
                done: r.progress_done.max(0) as u64,
                total: r.progress_total.max(0) as u64,
            },
            error: r.error.and_then(|e| serde_json::from_str(&e).ok()),
            result: r.result.and_then(|e| serde_json::from_str(&e).ok()),
            created_at: r.created_at,
            started_at: r.started_at,
            finished_at: r.finished_at,
        }
    }
}

const COLUMNS: &str = "id, project_id, kind, status, phase, progress_done, progress_total, error, \
                       result, created_at, started_at, finished_at";

/// Creates a `queued` job of `kind` (e.g. `keyframe_import`) for `project_id`.
pub async fn create(pool: &Pool, kind: &str, project_id: Option<&str>) -> Result<Job, sqlx::Error> {
    let id = uuid::Uuid::new_v4().to_string();
    sqlx::query(
        "insert into job (id, project_id, kind, status, created_at) values (?, ?, ?, 'queued', ?)",
    )
    .bind(&id)
    .bind(project_id)
    .bind(kind)
    .bind(now())
    .execute(pool)
    .await?;
    Ok(get(pool, &id).await?.expect("the job just inserted exists"))
}

/// The job `id`, if it exists.
pub async fn get(pool: &Pool, id: &str) -> Result<Option<Job>, sqlx::Error> {
    let row: Option<JobRow> = sqlx::query_as(AssertSqlSafe(format!(
        "select {COLUMNS} from job where id = ?"
    )))
    .bind(id)
    .fetch_optional(pool)
    .await?;
    Ok(row.map(Job::from))
}

/// The jobs of a project, newest first.
pub async fn list_for_project(pool: &Pool, project_id: &str) -> Result<Vec<Job>, sqlx::Error> {
    let rows: Vec<JobRow> = sqlx::query_as(AssertSqlSafe(format!(
        "select {COLUMNS} from job where project_id = ? order by created_at desc, id"
    )))
    .bind(project_id)
    .fetch_all(pool)
    .await?;
    Ok(rows.into_iter().map(Job::from).collect())
}

/// Marks a queued job `running` (and stamps `started_at`).
pub async fn set_running(pool: &Pool, id: &str) -> Result<(), sqlx::Error> {
    sqlx::query(
        "update job set status = 'running', started_at = ? where id = ? and status = 'queued'",
    )
    .bind(now())
    .bind(id)
    .execute(pool)
    .await
    .map(|_| ())
}

/// Records progress: `done` of `total` units in `phase`.
pub async fn set_progress(
    pool: &Pool,
    id: &str,
    phase: &str,
    done: u64,
    total: u64,
) -> Result<(), sqlx::Error> {
    sqlx::query(
        "update job set phase = ?, progress_done = ?, progress_total = ? \
         where id = ? and status in ('queued', 'running')",
    )
    .bind(phase)
    .bind(done as i64)
    .bind(total as i64)
    .bind(id)
    .execute(pool)
    .await
    .map(|_| ())
}

/// Marks the job `succeeded` with a JSON summary.
pub async fn succeed(pool: &Pool, id: &str, result: &serde_json::Value) -> Result<(), sqlx::Error> {
    sqlx::query(
        "update job set status = 'succeeded', result = ?, finished_at = ?, \
         started_at = coalesce(started_at, ?) where id = ? and status in ('queued', 'running')",
    )
    .bind(result.to_string())
    .bind(now())
    .bind(now())
    .bind(id)
    .execute(pool)
    .await
    .map(|_| ())
}

/// Marks the job `failed` with an error `code` (snake_case) and a human `message`.
pub async fn fail(pool: &Pool, id: &str, code: &str, message: &str) -> Result<(), sqlx::Error> {
    let error = serde_json::json!({ "code": code, "message": message }).to_string();
    sqlx::query(
        "update job set status = 'failed', error = ?, finished_at = ? \
         where id = ? and status in ('queued', 'running')",
    )
    .bind(error)
    .bind(now())
    .bind(id)
    .execute(pool)
    .await
    .map(|_| ())
}

/// Fails every `queued` / `running` job with code `interrupted` (start-up recovery). Returns how
/// many there were.
pub async fn fail_unfinished(pool: &Pool) -> Result<u64, sqlx::Error> {
    let error = serde_json::json!({
        "code": "interrupted",
        "message": "the service stopped while this job was unfinished; start it again",
    })
    .to_string();
    let done = sqlx::query(
        "update job set status = 'failed', error = ?, finished_at = ? \
         where status in ('queued', 'running')",
    )
    .bind(error)
    .bind(now())
    .execute(pool)
    .await?;
    Ok(done.rows_affected())
}
