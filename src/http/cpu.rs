//! A bound on concurrent CPU-heavy work (imports, localize), run off the async threads.

use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::error::ApiError;

/// Seconds a client is told to wait (`Retry-After`) when every worker is taken.
pub const RETRY_AFTER_SECS: u32 = 2;

/// Bounds CPU-heavy requests to `workers` at a time; one more is answered 503 `busy` with
/// `Retry-After` at once rather than queued. The work runs in `spawn_blocking`, and a panic in
/// it becomes a 500, not a crash.
#[derive(Debug, Clone)]
pub struct CpuLimiter {
    permits: Arc<Semaphore>,
    workers: usize,
}

/// One CPU worker, held until dropped. Take it in the handler (so a saturated service answers
/// 503 before accepting work), then run the work with [`CpuPermit::run`], possibly later in a
/// background job.
#[derive(Debug)]
pub struct CpuPermit(#[allow(dead_code)] OwnedSemaphorePermit);

impl CpuLimiter {
    /// A limiter of `workers` (at least 1) workers.
    pub fn new(workers: usize) -> Self {
        let workers = workers.max(1);
        CpuLimiter {
            permits: Arc::new(Semaphore::new(workers)),
            workers,
        }
    }

    /// How many workers there are.
    pub fn workers(&self) -> usize {
        self.workers
    }

    /// How many workers are busy now.
    pub fn busy(&self) -> usize {
        self.workers - self.permits.available_permits()
    }

    /// Takes a worker, or answers [`ApiError::Busy`] when none is free.
    pub fn try_acquire(&self) -> Result<CpuPermit, ApiError> {
        self.permits
            .clone()
            .try_acquire_owned()
            .map(CpuPermit)
            .map_err(|_| ApiError::Busy {
                retry_after_secs: RETRY_AFTER_SECS,
            })
    }

    /// Waits for a worker (for background work that queues, such as imports).
    pub async fn acquire(&self) -> CpuPermit {
        CpuPermit(
            self.permits
                .clone()
                .acquire_owned()
                .await
                .expect("the CPU semaphore is never closed"),
        )
    }

    /// Runs `work` on a blocking thread with a worker taken for it: [`ApiError::Busy`] when none
    /// is free, [`ApiError::Internal`] when `work` panics.
    pub async fn run<T, F>(&self, work: F) -> Result<T, ApiError>
    where
        F: FnOnce() -> Result<T, ApiError> + Send + 'static,
        T: Send + 'static,
    {
        self.try_acquire()?.run(work).await
    }
}

impl CpuPermit {
    /// Runs `work` on a blocking thread, inside the caller's tracing span, and releases the
    /// worker when it ends. A panic becomes [`ApiError::Internal`].
    pub async fn run<T, F>(self, work: F) -> Result<T, ApiError>
    where
        F: FnOnce() -> Result<T, ApiError> + Send + 'static,
        T: Send + 'static,
    {
        let span = tracing::Span::current();
        let joined = tokio::task::spawn_blocking(move || {
            let _permit = self;
            span.in_scope(work)
        })
        .await;
        match joined {
            Ok(result) => result,
            Err(err) if err.is_panic() => {
                let payload = err.into_panic();
                let message = payload
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| payload.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "non-string panic payload".into());
                Err(ApiError::Internal(anyhow::anyhow!(
                    "CPU work panicked: {message}"
                )))
            }
            Err(err) => Err(ApiError::Internal(anyhow::anyhow!(
                "CPU work was cancelled: {err}"
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[tokio::test]
    async fn runs_work_and_returns_its_value() {
        let cpu = CpuLimiter::new(1);
        assert_eq!(cpu.run(|| Ok(6 * 7)).await.unwrap(), 42);
        assert_eq!(cpu.busy(), 0);
    }

    #[tokio::test]
    async fn saturated_answers_busy() {
        let cpu = CpuLimiter::new(1);
        let held = cpu.try_acquire().unwrap();
        let err = cpu.run(|| Ok(())).await.unwrap_err();
        assert_eq!(err.code(), "busy");
        assert_eq!(err.status_code(), 503);
        drop(held);
        cpu.run(|| Ok(())).await.unwrap();
    }

    #[tokio::test]
    async fn panic_becomes_internal_and_frees_the_worker() {
        let cpu = CpuLimiter::new(1);
        let err = cpu
            .run(|| -> Result<(), ApiError> { panic!("boom") })
            .await
            .unwrap_err();
        assert_eq!(err.code(), "internal");
        assert!(format!("{err:?}").contains("boom"));
        assert_eq!(cpu.busy(), 0);
    }

    #[tokio::test]
    async fn work_runs_off_the_async_thread() {
        let cpu = CpuLimiter::new(2);
        let a = cpu.run(|| {
            std::thread::sleep(Duration::from_millis(200));
            Ok(std::thread::current().id())
        });
        let b = cpu.run(|| {
            std::thread::sleep(Duration::from_millis(200));
            Ok(std::thread::current().id())
        });
        let (a, b) = tokio::join!(a, b);
        assert_ne!(
            a.unwrap(),
            b.unwrap(),
            "two workers run in parallel on their own threads"
        );
    }
}
