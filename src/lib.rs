//! bimloc: visual localization of photos in a building's BIM model.
//!
//! Frames used everywhere (see `geometry`): world = the IFC project's coordinates, metres, Z up;
//! camera = OpenCV axes, +x right, +y down, +z forward; a pose is `world_from_camera`.
//!
//! The service: [`serve`] takes a [`config::Config`], a bound listener and a shutdown future;
//! `main` passes a real socket and SIGTERM / Ctrl-C, tests pass `127.0.0.1:0` and a oneshot.

pub mod cli;
pub mod config;
pub mod demo;
pub mod geometry;
pub mod http;
pub mod ifc;
pub mod jpeg;
pub mod keyframes;
pub mod localize;
pub mod memory;
pub mod posenet;
pub mod store;
pub mod synthetic;
pub mod vision;

use std::future::Future;
use std::time::Duration;

use anyhow::{Context, bail};
use tokio::net::TcpListener;

use crate::config::{Config, LogFormat};

/// Runs the service on `listener` until `shutdown` completes, then lets in-flight requests
/// finish for at most `--shutdown-grace-secs`.
///
/// Before serving: reads the tokens, refuses an open (token-less) service on a non-loopback
/// address unless `--insecure-open`, loads ONNX Runtime (`--ort-dylib-path`; a missing library
/// is an error naming the path tried), opens and migrates the database, and recovers from a crash
/// (unfinished jobs go back to the queue when their upload is stored, else fail as
/// `interrupted`, and their staging keyframe sets are deleted: on SQLite all of them, on
/// PostgreSQL those of replicas whose job leases expired, which every replica goes on looking
/// for while it serves; the temporary uploads and unpacked archives of a stopped process are
/// removed from the work directory). Then it starts its `--import-workers` loops on the queue.
pub async fn serve<F>(config: Config, listener: TcpListener, shutdown: F) -> anyhow::Result<()>
where
    F: Future<Output = ()> + Send + 'static,
{
    let tokens = http::auth::Tokens::from_config(&config)?;
    let addr = listener
        .local_addr()
        .context("reading the listener's address")?;
    if tokens.is_empty() {
        if !addr.ip().is_loopback() && !config.insecure_open {
            bail!(
                "refusing to serve without tokens on {addr}, which is not loopback: set \
                 --admin-token / --client-token / --tokens-file, or pass --insecure-open"
            );
        }
        tracing::warn!(%addr, "no tokens configured: everyone may read and write");
    }
    posenet::init_runtime(config.ort_dylib_path.as_deref())
        .context("loading ONNX Runtime (needed for PoseNet models)")?;
    if config.import_workers == 0 && config.db.engine() == store::Engine::Sqlite {
        bail!(
            "--import-workers 0 leaves imports to other replicas, and a SQLite database has none: \
             use it with a PostgreSQL database that replicas share"
        );
    }
    let pool = store::open(&config.db).await?;
    let recovered = store::recover(&pool).await.context("start-up recovery")?;
    if recovered != store::Recovered::default() {
        tracing::warn!(
            interrupted_jobs = recovered.interrupted_jobs,
            requeued_jobs = recovered.requeued_jobs,
            staging_sets = recovered.staging_sets,
            "recovered from an unclean stop"
        );
    }
    // Replicas sharing the database end the jobs of replicas that died; this one looks every
    // third of a lease.
    let reaper = tokio::spawn(reap_forever(pool.clone(), config.job_lease()));
    let work_dir = config.work_dir();
    let leftovers =
        tokio::task::spawn_blocking(move || keyframes::import::remove_leftovers(&work_dir))
            .await
            .unwrap_or(0);
    if leftovers > 0 {
        tracing::warn!(
            removed = leftovers,
            "removed temporary uploads and unpacked archives of a stopped process"
        );
    }
    let grace = Duration::from_secs(config.shutdown_grace_secs);
    let state = http::state(config, pool.clone(), tokens);
    if let Some(dir) = &state.config.demo_dir {
        // Seeding localizes the example photos: with the service's own index and model caches,
        // which then serve the first requests warm.
        demo::seed(&state, dir).await;
    }
    let workers = import_workers(&state);
    let config = &state.config;
    tracing::info!(%addr, db = %config.db, cpu_workers = config.cpu_workers(), import_workers = config.import_workers, "serving");
    let limits = http::conn::ConnLimits::from_config(config);
    let app = http::router(state);

    let (stopping_tx, stopping_rx) = tokio::sync::oneshot::channel::<()>();
    let signal = async move {
        shutdown.await;
        tracing::info!("shutting down: finishing in-flight requests");
        let _ = stopping_tx.send(());
    };
    let server = http::conn::serve(listener, app, limits, signal);
    let bound = async move {
        match stopping_rx.await {
            Ok(()) => tokio::time::sleep(grace).await,
            Err(_) => std::future::pending().await,
        }
    };
    tokio::select! {
        () = server => {},
        () = bound => tracing::warn!(grace_secs = grace.as_secs(), "grace period over: dropping the remaining connections"),
    }
    reaper.abort();
    for worker in workers {
        worker.abort();
    }
    pool.close().await;
    tracing::info!("stopped");
    Ok(())
}

/// Starts this replica's `--import-workers` loops on the shared import queue
/// ([`keyframes::queue`]); each holds a CPU worker while it imports, and a set it makes active
/// replaces the project's cached index.
fn import_workers(state: &http::AppState) -> Vec<tokio::task::JoinHandle<()>> {
    let config = state.config.clone();
    let options: keyframes::queue::OptionsFn =
        std::sync::Arc::new(move |force, kind| config.import_options(force, Some(kind)));
    let index = state.index.clone();
    let finished: keyframes::queue::FinishedFn =
        std::sync::Arc::new(move |project, set_id| index.keep_only(project, set_id));
    (0..state.imports.workers())
        .map(|_| {
            let cpu = state.cpu.clone();
            let gate = move || {
                let cpu = cpu.clone();
                async move { cpu.acquire().await }
            };
            tokio::spawn(state.imports.clone().work(
                state.pool.clone(),
                state.config.job_lease(),
                state.config.work_dir(),
                options.clone(),
                gate,
                finished.clone(),
            ))
        })
        .collect()
}

/// Runs [`store::reap`] every third of `lease`, for ever.
async fn reap_forever(pool: store::Pool, lease: Duration) {
    let mut every = tokio::time::interval((lease / 3).max(Duration::from_millis(100)));
    every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        every.tick().await;
        match store::reap(&pool).await {
            Ok(r) if r != store::Recovered::default() => tracing::warn!(
                interrupted_jobs = r.interrupted_jobs,
                requeued_jobs = r.requeued_jobs,
                staging_sets = r.staging_sets,
                "took back the jobs of a replica that stopped"
            ),
            Ok(_) => {}
            Err(e) => tracing::warn!(error = %e, "could not look for the jobs of stopped replicas"),
        }
    }
}

/// Sets up logging to stderr: `RUST_LOG` filters (default `info`), in the chosen format.
pub fn init_tracing(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info,sqlx=warn"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Human => builder.init(),
        LogFormat::Json => builder
            .json()
            .flatten_event(true)
            .with_current_span(true)
            .init(),
    }
}
