//! The import queue that replicas share: an HTTP import's archive is stored in the database with
//! its job, so that any replica can run it, and a live replica can run it again when the one
//! running it dies.
//!
//! The replica that receives an upload validates it ([`super::import::prepare`]), then
//! [`ImportQueue::enqueue`]s it: it creates the job (`queued`, owned and held by its lease), writes
//! the archive into `job_upload` in chunks of [`jobs::UPLOAD_CHUNK_BYTES`] (one short transaction
//! each), and lets go of the job, which is then in the queue. Each replica runs
//! `--import-workers` loops ([`ImportQueue::work`]) that claim the oldest queued job
//! ([`jobs::claim`]: `for update skip locked` on PostgreSQL), read its archive back (or, on the
//! replica that received it, take the dataset it already unpacked), and import it.
//!
//! A replica that dies while writing an upload leaves an owned job without `params`: once its
//! lease expires another replica fails it as `interrupted` and deletes the chunks. One that dies
//! while running an import leaves a running job: once its lease expires it goes back to the
//! queue with its upload (at most [`jobs::MAX_ATTEMPTS`] runs), and the staging set it was
//! writing is deleted ([`crate::store::reap`]). Whatever ends a job deletes its upload.

use std::collections::HashMap;
use std::future::Future;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use super::import::{self, ImportError, ImportOptions, JOB_KIND, Prepared, ProgressFn};
use crate::store::{Pool, jobs};
use crate::vision::FeatureKind;

/// What an import's job records for any replica to run it (`job.params`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImportParams {
    /// Import despite a BIM mismatch.
    pub force: bool,
    /// Add to the active set instead of replacing it (absent in jobs queued before it existed).
    #[serde(default)]
    pub append: bool,
    /// The feature kind, as resolved by the replica that received the upload.
    pub features: FeatureKind,
    /// The archive's size in bytes, and in `job_upload` rows.
    pub upload_bytes: u64,
    pub upload_chunks: u64,
}

/// The settings a replica imports with, from a job's params (force, feature kind).
pub type OptionsFn = Arc<dyn Fn(bool, FeatureKind) -> ImportOptions + Send + Sync>;

/// Called when an import made a set active: project, set id.
pub type FinishedFn = Arc<dyn Fn(&str, &str) + Send + Sync>;

/// This replica's side of the queue (cheap to clone).
#[derive(Clone)]
pub struct ImportQueue {
    /// Loops of this replica running imports (0: it queues imports and never runs them).
    workers: usize,
    wake: Arc<tokio::sync::Notify>,
    /// Datasets this replica validated and unpacked for the jobs it queued: when it claims one
    /// of them itself it uses them instead of reading the upload back. Dropped (their files
    /// deleted) when another replica took the job.
    kept: Arc<Mutex<HashMap<String, Prepared>>>,
}

impl ImportQueue {
    /// A queue whose replica runs `workers` imports at a time.
    pub fn new(workers: usize) -> Self {
        ImportQueue {
            workers,
            wake: Arc::default(),
            kept: Arc::default(),
        }
    }

    /// How many imports this replica runs at a time.
    pub fn workers(&self) -> usize {
        self.workers
    }

    /// Queues an import of the archive at `archive` (validated as `prepared`) into `project_id`:
    /// creates the job, stores the archive with it, and lets go of it (see the module docs).
    /// Returns the queued job, or `None` when the project was deleted meanwhile. On an error the
    /// job is deleted again (the client never hears of it).
    #[allow(clippy::too_many_arguments)]
    pub async fn enqueue(
        &self,
        pool: &Pool,
        project_id: &str,
        archive: &Path,
        prepared: Prepared,
        force: bool,
        append: bool,
        features: FeatureKind,
        lease: Duration,
    ) -> Result<Option<jobs::Job>, sqlx::Error> {
        let job = jobs::create(pool, JOB_KIND, Some(project_id), lease).await?;
        let holding = jobs::Lease::hold(pool.clone(), job.id.clone(), lease);
        let started = std::time::Instant::now();
        let released = match store_archive(pool, &job.id, archive).await {
            Ok((upload_bytes, upload_chunks)) => {
                let params = ImportParams {
                    force,
                    append,
                    features,
                    upload_bytes,
                    upload_chunks,
                };
                tracing::info!(job_id = %job.id, bytes = upload_bytes, chunks = upload_chunks,
                    ms = started.elapsed().as_millis() as u64, "import upload stored");
                let params = serde_json::to_value(&params).expect("params serialize");
                jobs::release(pool, &job.id, &params).await
            }
            Err(e) => Err(e),
        };
        drop(holding);
        match released {
            Ok(true) => {}
            Ok(false) => return Ok(None),
            Err(e) => {
                if let Err(cleanup) = jobs::delete(pool, &job.id).await {
                    tracing::error!(job_id = %job.id, error = %cleanup, "could not delete the job of a failed upload");
                }
                return Err(e);
            }
        }
        if self.workers > 0 {
            self.kept
                .lock()
                .expect("kept imports")
                .insert(job.id.clone(), prepared);
        }
        // The job as queued, read before this replica's workers are woken: read after, the 202
        // answer raced them and could say `running` (tests/keyframe_import.rs failed so once).
        let queued = jobs::get(pool, &job.id).await?.unwrap_or(job);
        if self.workers > 0 {
            self.wake.notify_one();
        }
        Ok(Some(queued))
    }

    /// One import loop of this replica, for ever: claims the oldest queued import (waiting for a
    /// wake-up from [`Self::enqueue`] or a second while the queue is empty), waits for `gate`
    /// (a CPU worker, held until the import ends; the job stays `queued` meanwhile), marks it
    /// `running`, imports it with the settings `options` gives for its params, and calls
    /// `finished` when it made a set active.
    pub async fn work<G, F, P>(
        self,
        pool: Pool,
        lease: Duration,
        work_dir: std::path::PathBuf,
        options: OptionsFn,
        gate: G,
        finished: FinishedFn,
    ) where
        G: Fn() -> F + Send + Sync + 'static,
        F: Future<Output = P> + Send,
        P: Send,
    {
        let idle = Duration::from_secs(1);
        loop {
            let claimed = match jobs::claim(&pool, JOB_KIND, lease).await {
                Ok(Some(claimed)) => claimed,
                Ok(None) => {
                    self.prune(&pool).await;
                    tokio::select! {
                        () = self.wake.notified() => {}
                        () = tokio::time::sleep(idle) => {}
                    }
                    continue;
                }
                Err(e) => {
                    tracing::warn!(error = %e, "could not look for queued imports");
                    tokio::time::sleep(idle).await;
                    continue;
                }
            };
            let job_id = claimed.job.id.clone();
            let held = jobs::Lease::hold(pool.clone(), job_id.clone(), lease);
            tracing::info!(%job_id, runs_before = claimed.job.attempts, "import claimed");
            let turn = gate().await;
            let active = self
                .run_claimed(&pool, claimed, &held, &work_dir, &options)
                .await;
            drop(turn);
            drop(held);
            if let Some((project, set_id)) = active {
                finished(&project, &set_id);
            }
            // The import's photos, depth maps and features are freed: give them back now.
            tokio::task::spawn_blocking(crate::memory::release_freed_memory);
        }
    }

    /// Runs a claimed job to its end; the project and the set made active when it succeeded.
    async fn run_claimed(
        &self,
        pool: &Pool,
        claimed: jobs::Claimed,
        lease: &jobs::Lease,
        work_dir: &Path,
        options: &OptionsFn,
    ) -> Option<(String, String)> {
        let job_id = claimed.job.id;
        if let Err(e) = jobs::set_running(pool, &job_id).await {
            tracing::error!(%job_id, error = %e, "could not mark the import job running");
        }
        let kept = self.kept.lock().expect("kept imports").remove(&job_id);
        let ready = match (
            claimed.job.project,
            serde_json::from_value::<ImportParams>(claimed.params),
        ) {
            (Some(project), Ok(params)) => {
                let mut options = options(params.force, params.features);
                options.append = params.append;
                let prepared = match kept {
                    Some(prepared) => Ok(prepared),
                    None => fetch(pool, &job_id, &params, work_dir, &options).await,
                };
                prepared.map(|p| (project, options, p))
            }
            (None, _) => Err(ImportError::server("the import job names no project")),
            (_, Err(e)) => Err(ImportError::server(format!(
                "the job's params do not parse: {e}"
            ))),
        };
        let (project, options, prepared) = match ready {
            Ok(ready) => ready,
            Err(e) => {
                tracing::warn!(%job_id, code = e.code, error = %e.message, "queued import cannot run");
                if let Err(e) = jobs::fail(pool, &job_id, e.code, &e.message).await {
                    tracing::error!(%job_id, error = %e, "could not record the import job's failure");
                }
                return None;
            }
        };
        if lease.is_lost() {
            return None;
        }
        let quiet: ProgressFn = Arc::new(|_, _, _| {});
        let outcome =
            import::run_job(pool, &job_id, lease, &project, prepared, &options, quiet).await;
        outcome.ok().map(|s| (project, s.keyframe_set))
    }

    /// Drops the datasets kept for jobs that are no longer queued (another replica took them,
    /// or they ended).
    async fn prune(&self, pool: &Pool) {
        let ids: Vec<String> = self
            .kept
            .lock()
            .expect("kept imports")
            .keys()
            .cloned()
            .collect();
        for id in ids {
            if let Ok(status) = jobs::status(pool, &id).await
                && status != Some(jobs::JobStatus::Queued)
            {
                let gone = self.kept.lock().expect("kept imports").remove(&id);
                if gone.is_some() {
                    tracing::debug!(job_id = %id, "another replica took a queued import: its unpacked copy here is deleted");
                }
                drop(gone);
            }
        }
    }
}

/// Writes the file at `archive` into `job_upload` for job `id`; its size and chunk count.
async fn store_archive(pool: &Pool, id: &str, archive: &Path) -> Result<(u64, u64), sqlx::Error> {
    let mut file = tokio::fs::File::open(archive)
        .await
        .map_err(sqlx::Error::Io)?;
    let mut buffer = vec![0u8; jobs::UPLOAD_CHUNK_BYTES];
    let (mut bytes, mut seq) = (0u64, 0u64);
    loop {
        let mut filled = 0;
        while filled < buffer.len() {
            let n = file
                .read(&mut buffer[filled..])
                .await
                .map_err(sqlx::Error::Io)?;
            if n == 0 {
                break;
            }
            filled += n;
        }
        if filled == 0 {
            break;
        }
        jobs::store_upload_chunk(pool, id, seq, &buffer[..filled]).await?;
        bytes += filled as u64;
        seq += 1;
        if filled < buffer.len() {
            break;
        }
    }
    Ok((bytes, seq))
}

/// Reads the stored upload of job `id` back into a file in `work_dir` and prepares it (unpacks
/// and validates it, as the receiving replica did).
async fn fetch(
    pool: &Pool,
    id: &str,
    params: &ImportParams,
    work_dir: &Path,
    options: &ImportOptions,
) -> Result<Prepared, ImportError> {
    let started = std::time::Instant::now();
    jobs::set_progress(pool, id, "reading_upload", 0, params.upload_chunks).await?;
    std::fs::create_dir_all(work_dir).map_err(ImportError::server)?;
    let file = tempfile::Builder::new()
        .prefix(&import::temp_prefix(import::UPLOAD_PREFIX))
        .tempfile_in(work_dir)
        .map_err(ImportError::server)?;
    let mut out = tokio::fs::OpenOptions::new()
        .write(true)
        .open(file.path())
        .await
        .map_err(ImportError::server)?;
    let mut bytes = 0u64;
    for seq in 0..params.upload_chunks {
        let chunk = jobs::upload_chunk(pool, id, seq).await?.ok_or_else(|| {
            ImportError::server(format!(
                "the stored upload lacks chunk {seq} of {}",
                params.upload_chunks
            ))
        })?;
        bytes += chunk.len() as u64;
        out.write_all(&chunk).await.map_err(ImportError::server)?;
    }
    out.flush().await.map_err(ImportError::server)?;
    drop(out);
    if bytes != params.upload_bytes {
        return Err(ImportError::server(format!(
            "the stored upload has {bytes} bytes, not the {} uploaded",
            params.upload_bytes
        )));
    }
    tracing::info!(job_id = %id, bytes, ms = started.elapsed().as_millis() as u64, "import upload read back");
    let (work_dir, options) = (work_dir.to_path_buf(), options.clone());
    tokio::task::spawn_blocking(move || {
        let prepared = import::prepare(file.path(), &work_dir, &options);
        drop(file);
        prepared
    })
    .await
    .map_err(|e| ImportError::server(format!("preparing the import panicked: {e}")))?
}
