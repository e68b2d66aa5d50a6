//! Command-line work besides `serve`.

use std::sync::Arc;

use anyhow::{Context, bail};

use crate::config::ImportArgs;
use crate::keyframes::import::{self, ImportOptions};
use crate::store;

/// `bimloc import`: the same import as `POST /v1/projects/{project}/keyframes`, run locally
/// with a progress bar.
pub async fn import(args: ImportArgs) -> anyhow::Result<()> {
    let pool = store::open(&args.db).await?;
    store::recover(&pool).await.context("start-up recovery")?;
    if !store::projects::exists(&pool, &args.project).await? {
        if !args.create {
            bail!(
                "no project {:?} in {} (pass --create to make it)",
                args.project,
                args.db
            );
        }
        let new = store::projects::NewProject {
            id: &args.project,
            name: &args.project,
            description: "",
        };
        store::projects::create(&pool, &new).await?;
    }
    let mut options = ImportOptions {
        force: args.force,
        append: args.append,
        features: crate::keyframes::FeatureConfig::of_kind(args.features),
        ..Default::default()
    };
    options.archive_limits.max_bytes = args.max_archive_expanded_bytes;
    if let Some(threads) = args.threads {
        options.threads = threads.max(1);
    }
    let work_dir = std::env::temp_dir();
    let (path, prepare_options) = (args.path.clone(), options.clone());
    let prepared =
        tokio::task::spawn_blocking(move || import::prepare(&path, &work_dir, &prepare_options))
            .await?
            .map_err(|e| anyhow::anyhow!("{} ({})", e.message, e.code))?;
    let bar = indicatif::ProgressBar::new(prepared.dataset.frames.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg:22} [{bar:40}] {pos}/{len} keyframes, {per_sec}, eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let bar_c = bar.clone();
    let progress: import::ProgressFn = Arc::new(move |phase, done, total| {
        bar_c.set_message(phase);
        bar_c.set_length(total);
        bar_c.set_position(done);
    });
    let summary = import::run(&pool, &args.project, prepared, &options, progress)
        .await
        .map_err(|e| anyhow::anyhow!("{} ({})", e.message, e.code))?;
    bar.finish_and_clear();
    println!("{}", serde_json::to_string_pretty(&summary)?);
    pool.close().await;
    Ok(())
}
