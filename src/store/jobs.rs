//! Background jobs (keyframe imports, ...): the `job` table, as `GET /v1/jobs/{job}` shows it.
//!
//! A job goes `queued` -> `running` -> `succeeded` | `failed`. The replica that creates a job
//! owns it and holds it by a lease ([`Lease`]: renewed every third of its length while the job
//! is unfinished). A job whose lease has expired belongs to a replica that is gone: any replica
//! fails it with code `interrupted` ([`super::reap`]). On SQLite, start-up also fails every
//! unfinished job ([`fail_unfinished`]): one process owns the file.

use std::sync::Arc;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use sqlx::AssertSqlSafe;

use super::{Pool, now, now_ms};

/// This process's name as a job owner: host, pid and a random part (a restarted replica is a new
/// owner).
pub fn replica_id() -> &'static str {
    static ID: OnceLock<String> = OnceLock::new();
    ID.get_or_init(|| {
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_string())
            .unwrap_or_else(|_| "host".into());
        let random = uuid::Uuid::new_v4().simple().to_string();
        format!("{host}/{}/{}", std::process::id(), &random[..8])
    })
}

fn lease_ms(lease: Duration) -> i64 {
    i64::try_from(lease.as_millis()).unwrap_or(i64::MAX / 2)
}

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

/// Creates a `queued` job of `kind` (e.g. `keyframe_import`) for `project_id`, owned by this
/// replica with a lease of `lease` (keep it with [`Lease::hold`]).
pub async fn create(
    pool: &Pool,
    kind: &str,
    project_id: Option<&str>,
    lease: Duration,
) -> Result<Job, sqlx::Error> {
    let id = uuid::Uuid::new_v4().to_string();
    sqlx::query(
        "insert into job (id, project_id, kind, status, created_at, owner, lease_expires_ms) \
         values ($1, $2, $3, 'queued', $4, $5, $6)",
    )
    .bind(&id)
    .bind(project_id)
    .bind(kind)
    .bind(now())
    .bind(replica_id())
    .bind(now_ms().saturating_add(lease_ms(lease)))
    .execute(pool)
    .await?;
    Ok(get(pool, &id).await?.expect("the job just inserted exists"))
}

/// The job `id`, if it exists.
pub async fn get(pool: &Pool, id: &str) -> Result<Option<Job>, sqlx::Error> {
    let row: Option<JobRow> = sqlx::query_as(AssertSqlSafe(format!(
        "select {COLUMNS} from job where id = $1"
    )))
    .bind(id)
    .fetch_optional(pool)
    .await?;
    Ok(row.map(Job::from))
}

/// The jobs of a project, newest first.
pub async fn list_for_project(pool: &Pool, project_id: &str) -> Result<Vec<Job>, sqlx::Error> {
    let rows: Vec<JobRow> = sqlx::query_as(AssertSqlSafe(format!(
        "select {COLUMNS} from job where project_id = $1 order by created_at desc, id"
    )))
    .bind(project_id)
    .fetch_all(pool)
    .await?;
    Ok(rows.into_iter().map(Job::from).collect())
}

/// Marks a queued job `running` (and stamps `started_at`).
pub async fn set_running(pool: &Pool, id: &str) -> Result<(), sqlx::Error> {
    sqlx::query(
        "update job set status = 'running', started_at = $1 where id = $2 and status = 'queued'",
    )
    .bind(now())
    .bind(id)
    .execute(pool)
    .await
    .map(|_| ())
}

/// Records progress: `done` of `total` units in `phase`; `false` when the job is no longer
/// unfinished. Takes a transaction too.
pub async fn set_progress<'e, E>(
    executor: E,
    id: &str,
    phase: &str,
    done: u64,
    total: u64,
) -> Result<bool, sqlx::Error>
where
    E: sqlx::Executor<'e, Database = sqlx::Any>,
{
    let updated = sqlx::query(
        "update job set phase = $1, progress_done = $2, progress_total = $3 \
         where id = $4 and status in ('queued', 'running')",
    )
    .bind(phase)
    .bind(done as i64)
    .bind(total as i64)
    .bind(id)
    .execute(executor)
    .await?;
    Ok(updated.rows_affected() == 1)
}

/// Marks the job `succeeded` with a JSON summary; `false` when it was no longer unfinished
/// (e.g. failed as `interrupted` by another replica). Takes a transaction too (an import
/// succeeds in the transaction that activates its keyframe set).
pub async fn succeed<'e, E>(
    executor: E,
    id: &str,
    result: &serde_json::Value,
) -> Result<bool, sqlx::Error>
where
    E: sqlx::Executor<'e, Database = sqlx::Any>,
{
    let t = now();
    let done = sqlx::query(
        "update job set status = 'succeeded', result = $1, finished_at = $2, \
         started_at = coalesce(started_at, $3) where id = $4 and status in ('queued', 'running')",
    )
    .bind(result.to_string())
    .bind(&t)
    .bind(&t)
    .bind(id)
    .execute(executor)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// Marks the job `failed` with an error `code` (snake_case) and a human `message`.
pub async fn fail(pool: &Pool, id: &str, code: &str, message: &str) -> Result<(), sqlx::Error> {
    let error = serde_json::json!({ "code": code, "message": message }).to_string();
    sqlx::query(
        "update job set status = 'failed', error = $1, finished_at = $2 \
         where id = $3 and status in ('queued', 'running')",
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
        "update job set status = 'failed', error = $1, finished_at = $2 \
         where status in ('queued', 'running')",
    )
    .bind(error)
    .bind(now())
    .execute(pool)
    .await?;
    Ok(done.rows_affected())
}

/// Extends the lease of an unfinished job by `lease` from now; `false` when the job is no longer
/// unfinished (it ended, or another replica failed it: the lease is lost).
pub async fn renew(pool: &Pool, id: &str, lease: Duration) -> Result<bool, sqlx::Error> {
    let done = sqlx::query(
        "update job set lease_expires_ms = $1 where id = $2 and status in ('queued', 'running')",
    )
    .bind(now_ms().saturating_add(lease_ms(lease)))
    .bind(id)
    .execute(pool)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// The unfinished jobs whose lease has expired (their replica is gone), oldest first.
pub async fn expired(pool: &Pool) -> Result<Vec<String>, sqlx::Error> {
    sqlx::query_scalar(
        "select id from job where status in ('queued', 'running') \
         and (lease_expires_ms is null or lease_expires_ms < $1) order by created_at, id",
    )
    .bind(now_ms())
    .fetch_all(pool)
    .await
}

/// Fails the job `id` with code `interrupted` if it is unfinished and its lease has expired
/// (checked again here, so a lease renewed meanwhile wins); `true` when it did.
pub async fn fail_expired<'e, E>(executor: E, id: &str) -> Result<bool, sqlx::Error>
where
    E: sqlx::Executor<'e, Database = sqlx::Any>,
{
    let error = serde_json::json!({
        "code": "interrupted",
        "message": "the replica running this job stopped (its lease expired); start it again",
    })
    .to_string();
    let done = sqlx::query(
        "update job set status = 'failed', error = $1, finished_at = $2 \
         where id = $3 and status in ('queued', 'running') \
         and (lease_expires_ms is null or lease_expires_ms < $4)",
    )
    .bind(error)
    .bind(now())
    .bind(id)
    .bind(now_ms())
    .execute(executor)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// Holds a job's lease: renews it every third of its length until dropped. When a renewal finds
/// the job ended by someone else, the lease is lost ([`Lease::is_lost`]) and renewing stops.
pub struct Lease {
    lost: Arc<AtomicBool>,
    task: tokio::task::JoinHandle<()>,
}

impl Lease {
    /// Starts renewing the lease of job `id` (created with a lease of `lease`).
    pub fn hold(pool: Pool, id: String, lease: Duration) -> Lease {
        let lost = Arc::new(AtomicBool::new(false));
        let flag = lost.clone();
        let every = (lease / 3).max(Duration::from_millis(100));
        let task = tokio::spawn(async move {
            loop {
                tokio::time::sleep(every).await;
                match renew(&pool, &id, lease).await {
                    Ok(true) => {}
                    Ok(false) => {
                        flag.store(true, Ordering::SeqCst);
                        tracing::warn!(job_id = %id, "lost the lease of a job: another replica ended it");
                        return;
                    }
                    Err(e) => {
                        tracing::warn!(job_id = %id, error = %e, "could not renew a job's lease")
                    }
                }
            }
        });
        Lease { lost, task }
    }

    /// Whether another replica ended the job (its lease had expired).
    pub fn is_lost(&self) -> bool {
        self.lost.load(Ordering::SeqCst)
    }
}

impl Drop for Lease {
    fn drop(&mut self) {
        self.task.abort();
    }
}
