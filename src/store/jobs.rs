//! Background jobs (keyframe imports, ...): the `job` table, as `GET /v1/jobs/{job}` shows it.
//!
//! A job goes `queued` -> `running` -> `succeeded` | `failed`. A job with an `owner` is held by
//! that replica's lease ([`Lease`]: renewed every third of its length while the job is
//! unfinished); a `queued` job without one is in the queue, and any replica may [`claim`] it.
//!
//! - An HTTP import is created owned ([`create`]) while its archive is written into
//!   `job_upload` ([`store_upload_chunk`]), then let go ([`release`]): queued for any replica.
//! - A replica claims the oldest queued job (`for update skip locked` on PostgreSQL), which makes
//!   it its own; once it has a CPU worker for it, it marks it `running` and counts an attempt.
//! - A job whose lease expired belongs to a replica that is gone ([`super::reap`]): if its
//!   upload is stored and it has run fewer than [`MAX_ATTEMPTS`] times it goes back to the
//!   queue ([`requeue_expired`]); otherwise it fails with code `interrupted`
//!   ([`fail_expired`]). On SQLite, start-up does this for every unfinished job: one process
//!   owns the file.
//! - Whatever ends a job deletes its upload in the same transaction.
//!
//! Only the owner moves its job on (progress, success, failure): a replica that lost its lease
//! (the job was put back in the queue, or failed) changes nothing any more.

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
    /// How many times a replica started running it (more than 1: a replica running it stopped,
    /// and another ran it again from its stored upload).
    pub attempts: u32,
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
    attempts: i64,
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
            attempts: u32::try_from(r.attempts.max(0)).unwrap_or(u32::MAX),
        }
    }
}

const COLUMNS: &str = "id, project_id, kind, status, phase, progress_done, progress_total, error, \
                       result, created_at, started_at, finished_at, attempts";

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

/// Marks a queued job of this replica `running` (stamps `started_at` the first time, counts an
/// attempt).
pub async fn set_running(pool: &Pool, id: &str) -> Result<(), sqlx::Error> {
    sqlx::query(
        "update job set status = 'running', started_at = coalesce(started_at, $1), \
         attempts = attempts + 1 \
         where id = $2 and status = 'queued' and owner = $3",
    )
    .bind(now())
    .bind(id)
    .bind(replica_id())
    .execute(pool)
    .await
    .map(|_| ())
}

/// Records progress: `done` of `total` units in `phase`; `false` when the job is no longer
/// unfinished or no longer this replica's. Takes a transaction too.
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
         where id = $4 and status in ('queued', 'running') and owner = $5",
    )
    .bind(phase)
    .bind(done as i64)
    .bind(total as i64)
    .bind(id)
    .bind(replica_id())
    .execute(executor)
    .await?;
    Ok(updated.rows_affected() == 1)
}

/// Marks the job `succeeded` with a JSON summary and deletes its stored upload; `false` when it
/// was no longer unfinished or no longer this replica's (e.g. put back in the queue by another
/// replica after its lease expired). Takes a transaction (an import succeeds in the transaction
/// that activates its keyframe set).
pub async fn succeed(
    tx: &mut sqlx::AnyConnection,
    id: &str,
    result: &serde_json::Value,
) -> Result<bool, sqlx::Error> {
    let t = now();
    let done = sqlx::query(
        "update job set status = 'succeeded', result = $1, finished_at = $2, \
         started_at = coalesce(started_at, $3) \
         where id = $4 and status in ('queued', 'running') and owner = $5",
    )
    .bind(result.to_string())
    .bind(&t)
    .bind(&t)
    .bind(id)
    .bind(replica_id())
    .execute(&mut *tx)
    .await?;
    ended(tx, id, done).await
}

/// Marks the job `failed` with an error `code` (snake_case) and a human `message`, and deletes
/// its stored upload, in one transaction; nothing when the job is no longer unfinished or no
/// longer this replica's.
pub async fn fail(pool: &Pool, id: &str, code: &str, message: &str) -> Result<(), sqlx::Error> {
    let error = serde_json::json!({ "code": code, "message": message }).to_string();
    let mut tx = super::begin(pool).await?;
    let done = sqlx::query(
        "update job set status = 'failed', error = $1, finished_at = $2 \
         where id = $3 and status in ('queued', 'running') and owner = $4",
    )
    .bind(error)
    .bind(now())
    .bind(id)
    .bind(replica_id())
    .execute(&mut *tx)
    .await?;
    ended(&mut tx, id, done).await?;
    tx.commit().await
}

/// Extends the lease of an unfinished job of this replica by `lease` from now; `false` when the
/// job is no longer unfinished or no longer this replica's (it ended, or another replica put it
/// back in the queue or failed it: the lease is lost).
pub async fn renew(pool: &Pool, id: &str, lease: Duration) -> Result<bool, sqlx::Error> {
    let done = sqlx::query(
        "update job set lease_expires_ms = $1 \
         where id = $2 and status in ('queued', 'running') and owner = $3",
    )
    .bind(now_ms().saturating_add(lease_ms(lease)))
    .bind(id)
    .bind(replica_id())
    .execute(pool)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// The unfinished owned jobs whose lease ended before `cutoff_ms` (Unix ms; their replica is
/// gone), oldest first. Queued jobs without an owner wait in the queue and are not listed.
pub async fn expired(pool: &Pool, cutoff_ms: i64) -> Result<Vec<String>, sqlx::Error> {
    sqlx::query_scalar(
        "select id from job where status in ('queued', 'running') and owner is not null \
         and (lease_expires_ms is null or lease_expires_ms < $1) order by created_at, id",
    )
    .bind(cutoff_ms)
    .fetch_all(pool)
    .await
}

/// Most runs of one job: a job whose replica died this many times while running it fails as
/// `interrupted` rather than going back to the queue (an archive that kills its importer must
/// not kill every replica in turn).
pub const MAX_ATTEMPTS: i64 = 3;

/// Puts the job `id` back in the queue (`queued`, no owner, no progress) if it is unfinished, its
/// lease ended before `cutoff_ms` (checked again here, so a lease renewed meanwhile wins), its
/// upload is complete (`params` set) and it has run fewer than [`MAX_ATTEMPTS`] times; `true`
/// when it did. The caller deletes the staging set it was writing, in the same transaction.
pub async fn requeue_expired(
    tx: &mut sqlx::AnyConnection,
    id: &str,
    cutoff_ms: i64,
) -> Result<bool, sqlx::Error> {
    let done = sqlx::query(
        "update job set status = 'queued', owner = null, lease_expires_ms = null, phase = null, \
         progress_done = 0, progress_total = 0 \
         where id = $1 and status in ('queued', 'running') and owner is not null \
         and (lease_expires_ms is null or lease_expires_ms < $2) \
         and params is not null and attempts < $3",
    )
    .bind(id)
    .bind(cutoff_ms)
    .bind(MAX_ATTEMPTS)
    .execute(&mut *tx)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// Fails the job `id` with code `interrupted` if it is unfinished, owned and its lease ended
/// before `cutoff_ms` (checked again here, so a lease renewed meanwhile wins), and deletes its
/// stored upload; `true` when it did.
pub async fn fail_expired(
    tx: &mut sqlx::AnyConnection,
    id: &str,
    cutoff_ms: i64,
) -> Result<bool, sqlx::Error> {
    let error = serde_json::json!({
        "code": "interrupted",
        "message": "the replica running this job stopped (its lease expired), and the job cannot \
                    be run again (no complete stored upload, or it was tried too often); start it again",
    })
    .to_string();
    let done = sqlx::query(
        "update job set status = 'failed', error = $1, finished_at = $2 \
         where id = $3 and status in ('queued', 'running') and owner is not null \
         and (lease_expires_ms is null or lease_expires_ms < $4)",
    )
    .bind(error)
    .bind(now())
    .bind(id)
    .bind(cutoff_ms)
    .execute(&mut *tx)
    .await?;
    ended(tx, id, done).await
}

/// After `update`, the statement that ends job `id` in `tx`: when it took (one row), deletes the
/// job's stored upload in the same transaction; whether it took.
async fn ended(
    tx: &mut sqlx::AnyConnection,
    id: &str,
    update: sqlx::any::AnyQueryResult,
) -> Result<bool, sqlx::Error> {
    let took = update.rows_affected() == 1;
    if took {
        sqlx::query("delete from job_upload where job_id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
    }
    Ok(took)
}

/// Bytes of an upload per `job_upload` row.
pub const UPLOAD_CHUNK_BYTES: usize = 4 << 20;

/// Writes chunk `seq` of the upload of job `id` (created by this replica, not yet released).
pub async fn store_upload_chunk(
    pool: &Pool,
    id: &str,
    seq: u64,
    data: &[u8],
) -> Result<(), sqlx::Error> {
    sqlx::query("insert into job_upload (job_id, seq, data) values ($1, $2, $3)")
        .bind(id)
        .bind(seq as i64)
        .bind(data)
        .execute(pool)
        .await
        .map(|_| ())
}

/// Chunk `seq` of the stored upload of job `id`, if there is one.
pub async fn upload_chunk(pool: &Pool, id: &str, seq: u64) -> Result<Option<Vec<u8>>, sqlx::Error> {
    sqlx::query_scalar("select data from job_upload where job_id = $1 and seq = $2")
        .bind(id)
        .bind(seq as i64)
        .fetch_optional(pool)
        .await
}

/// Lets go of the queued job `id` whose upload this replica has written: records `params` (what
/// any replica needs to run it) and leaves it in the queue without an owner. `false` when the
/// job is gone (its project was deleted) or no longer this replica's.
pub async fn release(
    pool: &Pool,
    id: &str,
    params: &serde_json::Value,
) -> Result<bool, sqlx::Error> {
    let done = sqlx::query(
        "update job set params = $1, owner = null, lease_expires_ms = null \
         where id = $2 and status = 'queued' and owner = $3",
    )
    .bind(params.to_string())
    .bind(id)
    .bind(replica_id())
    .execute(pool)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// Deletes the job `id` and its upload (the request that was creating it failed before the job
/// was let go: the client never heard of it).
pub async fn delete(pool: &Pool, id: &str) -> Result<(), sqlx::Error> {
    sqlx::query("delete from job where id = $1")
        .bind(id)
        .execute(pool)
        .await
        .map(|_| ())
}

/// A job this replica claimed from the queue.
#[derive(Debug, Clone)]
pub struct Claimed {
    pub job: Job,
    /// What the job's creator recorded for running it ([`release`]).
    pub params: serde_json::Value,
}

/// Claims the oldest queued job of `kind` without an owner: makes it this replica's, still
/// `queued`, with a lease of `lease` (keep it with [`Lease::hold`]; [`set_running`] once it
/// runs).
/// On PostgreSQL the row is picked `for update skip locked`, so replicas claiming at once take
/// different jobs; on SQLite the transaction holds the write lock. `None` when the queue is
/// empty.
pub async fn claim(
    pool: &Pool,
    kind: &str,
    lease: Duration,
) -> Result<Option<Claimed>, sqlx::Error> {
    const QUEUED: &str = "from job where status = 'queued' and owner is null \
                          and params is not null and kind = $1";
    // A plain read first: an empty queue (the common case, asked every second by every import
    // worker) costs no transaction and, on SQLite, no write lock.
    let any: Option<String> =
        sqlx::query_scalar(AssertSqlSafe(format!("select id {QUEUED} limit 1")))
            .bind(kind)
            .fetch_optional(pool)
            .await?;
    if any.is_none() {
        return Ok(None);
    }
    let lock = match super::engine(pool) {
        super::Engine::Postgres => " for update skip locked",
        super::Engine::Sqlite => "",
    };
    let mut tx = super::begin(pool).await?;
    let picked: Option<(String, String)> = sqlx::query_as(AssertSqlSafe(format!(
        "select id, params {QUEUED} order by created_at, id limit 1{lock}"
    )))
    .bind(kind)
    .fetch_optional(&mut *tx)
    .await?;
    let Some((id, params)) = picked else {
        tx.rollback().await?;
        return Ok(None);
    };
    sqlx::query(
        "update job set owner = $1, lease_expires_ms = $2 \
         where id = $3 and status = 'queued' and owner is null",
    )
    .bind(replica_id())
    .bind(now_ms().saturating_add(lease_ms(lease)))
    .bind(&id)
    .execute(&mut *tx)
    .await?;
    let row: JobRow = sqlx::query_as(AssertSqlSafe(format!(
        "select {COLUMNS} from job where id = $1"
    )))
    .bind(&id)
    .fetch_one(&mut *tx)
    .await?;
    tx.commit().await?;
    let params = serde_json::from_str(&params).unwrap_or(serde_json::Value::Null);
    Ok(Some(Claimed {
        job: Job::from(row),
        params,
    }))
}

/// The status of the job `id`, if it exists.
pub async fn status(pool: &Pool, id: &str) -> Result<Option<JobStatus>, sqlx::Error> {
    let s: Option<String> = sqlx::query_scalar("select status from job where id = $1")
        .bind(id)
        .fetch_optional(pool)
        .await?;
    Ok(s.as_deref().map(JobStatus::parse))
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
