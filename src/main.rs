//! The `bimloc` binary: parse the configuration, set up logging, serve until SIGTERM / Ctrl-C.

use anyhow::Context;
use clap::Parser;

use bimloc::config::{Cli, Command};

fn main() -> anyhow::Result<()> {
    // Before any thread starts (the runtime's): glibc fixes its arena limit then.
    bimloc::memory::configure_allocator();
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?
        .block_on(run())
}

async fn run() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(config) => {
            bimloc::init_tracing(config.log_format);
            let listener = tokio::net::TcpListener::bind(config.bind)
                .await
                .with_context(|| format!("binding {}", config.bind))?;
            bimloc::serve(*config, listener, shutdown_signal()).await
        }
        Command::Import(args) => {
            bimloc::init_tracing(bimloc::config::LogFormat::Human);
            bimloc::cli::import(args).await
        }
    }
}

/// Completes on Ctrl-C or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(err) = tokio::signal::ctrl_c().await {
            tracing::error!(%err, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(err) => {
                tracing::error!(%err, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {},
        () = terminate => {},
    }
}
