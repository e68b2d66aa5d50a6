//! Benchmarks that report numbers (not tests): keyframe import throughput and per-stage
//! localize latency, on seeded synthetic ground truth, or import throughput on a real dataset.
//!
//! ```text
//! cargo run --release --example bench -- synthetic [--frames 60] [--queries 30] [--threads 2]
//! cargo run --release --example bench -- import DATASET_DIR [--threads 2] [--repeat 3]
//! cargo run --release --example bench -- queries KEYFRAMES_DIR QUERIES_DIR [--prior-m 1] [--prior-deg 20]
//! ```
//! `queries` imports a keyframe set, then localizes every photo of a query set (role `queries`,
//! ground-truth poses) with a prior that is the truth moved by up to `--prior-m` metres and
//! turned by up to `--prior-deg` degrees (seeded), and reports errors, recalls and failures.
//! Prints one JSON object; medians over repeats (the machines are noisy). `BENCH_CLAHE=3`
//! imports (and so localizes) with CLAHE before ORB (`OrbConfig::clahe_clip`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use bimloc::geometry::{Intrinsics, Point3};
use bimloc::keyframes::import::{self, ImportOptions};
use bimloc::localize::{self, IndexCache, LocalizeConfig, Options, Request};
use bimloc::store;
use bimloc::synthetic::{BoxRoom, Rng, perturb, ring_keyframes, write_dataset};
use serde_json::json;

fn arg(args: &[String], name: &str, default: usize) -> usize {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn percentile(values: &mut [f64], p: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let rank = ((values.len() - 1) as f64 * p).round() as usize;
    values[rank]
}

/// A fresh database in `dir` with project `id`, and `dataset` imported into it.
async fn imported(
    dir: &Path,
    id: &str,
    dataset: &Path,
    threads: usize,
) -> anyhow::Result<(store::Pool, import::ImportSummary)> {
    let pool = store::open(&dir.join("bench.db")).await?;
    store::projects::create(
        &pool,
        &store::projects::NewProject {
            id,
            name: id,
            description: "",
        },
    )
    .await?;
    let mut options = ImportOptions {
        threads,
        ..Default::default()
    };
    options.features.orb.clahe_clip = std::env::var("BENCH_CLAHE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    let summary = import::import_path(&pool, id, dataset, dir, &options)
        .await
        .map_err(|e| anyhow::anyhow!(e.message))?;
    Ok((pool, summary))
}

/// Imports `dataset` into a fresh database `repeat` times; keyframes per second of each run.
async fn import_rates(
    dataset: &Path,
    threads: usize,
    repeat: usize,
) -> anyhow::Result<(Vec<f64>, u64, u64)> {
    let mut rates = Vec::new();
    let (mut frames, mut median_features) = (0, 0);
    for _ in 0..repeat {
        let dir = tempfile::tempdir()?;
        let started = Instant::now();
        let (pool, summary) = imported(dir.path(), "bench", dataset, threads).await?;
        rates.push(summary.keyframes as f64 / started.elapsed().as_secs_f64());
        frames = summary.keyframes;
        median_features = summary.features_median;
        pool.close().await;
    }
    Ok((rates, frames, median_features))
}

async fn synthetic(args: &[String]) -> anyhow::Result<serde_json::Value> {
    let frames = arg(args, "--frames", 60);
    let queries = arg(args, "--queries", 30);
    let threads = arg(args, "--threads", 2);
    let work = tempfile::tempdir()?;
    let room = BoxRoom::standard(5);
    let (w, h) = (640u32, 480u32);
    let k = Intrinsics {
        fx: 520.0,
        fy: 520.0,
        cx: 319.5,
        cy: 239.5,
    };
    let positions = frames.div_ceil(6).max(1);
    let keyframes: Vec<_> = ring_keyframes(&room, positions, 6, k)
        .into_iter()
        .take(frames)
        .collect();
    let data = work.path().join("set");
    write_dataset(&data, &room, &keyframes, w, h, "keyframes")?;
    let (mut rates, imported_count, median_features) = import_rates(&data, threads, 3).await?;

    // Localize 640x480 photos (another focal length) with priors 0.5 m / 10 deg off.
    let (pool, _) = imported(work.path(), "box", &data, threads).await?;
    let index = IndexCache::default()
        .get(&pool, "box")
        .await?
        .expect("index");
    let photo_k = Intrinsics {
        fx: 600.0,
        fy: 600.0,
        cx: 319.5,
        cy: 239.5,
    };
    let mut rng = Rng::new(77);
    let mut stages: std::collections::BTreeMap<&str, Vec<f64>> = Default::default();
    let (mut refined, mut errors_m, mut errors_deg) = (0, Vec::new(), Vec::new());
    for _ in 0..queries {
        let position = Point3::new(
            rng.range(1.5, 4.5),
            rng.range(1.2, 2.8),
            rng.range(1.3, 1.8),
        );
        let truth = BoxRoom::look(
            position,
            rng.range(0.0, std::f64::consts::TAU),
            rng.range(-0.2, 0.2),
            0.0,
        );
        let rendered = room.render(&truth, &photo_k, w, h, 2);
        let mut jpeg = Vec::new();
        image::RgbImage::from_raw(w, h, rendered.rgb)
            .expect("size")
            .write_with_encoder(image::codecs::jpeg::JpegEncoder::new_with_quality(
                &mut jpeg, 90,
            ))?;
        let prior = bimloc::geometry::WorldFromCamera::new(
            truth.position() + nalgebra::Vector3::new(0.3, -0.3, 0.2),
            nalgebra::UnitQuaternion::from_euler_angles(0.1, 0.05, -0.12) * truth.orientation(),
        );
        let request = Request {
            image: &jpeg,
            intrinsics: Some(photo_k),
            prior: Some(prior),
            options: Options::default(),
            max_pixels: 80_000_000,
            model_sha256: None,
        };
        let (answer, _) =
            localize::localize(Some(&index), &request, None, &LocalizeConfig::default())?;
        let t = answer.timings_ms;
        for (name, v) in [
            ("decode", t.decode),
            ("features", t.features),
            ("matching", t.matching),
            ("pnp", t.pnp),
            ("total", t.total),
        ] {
            stages.entry(name).or_default().push(v);
        }
        if answer.refined {
            refined += 1;
            let estimate = answer.pose.to_pose();
            errors_m.push(estimate.distance_to(&truth));
            errors_deg.push(estimate.angle_to_deg(&truth));
        }
    }
    let latency: serde_json::Map<String, serde_json::Value> = stages
        .iter_mut()
        .map(|(k, v)| {
            (
                k.to_string(),
                json!({"p50": percentile(v, 0.5), "p95": percentile(v, 0.95)}),
            )
        })
        .collect();
    Ok(json!({
        "benchmark": "synthetic",
        "keyframes": {"count": imported_count, "size": [w, h], "median_features": median_features, "threads": threads,
                       "import_keyframes_per_s": {"median": percentile(&mut rates, 0.5), "runs": rates}},
        "localize": {"queries": queries, "photo_size": [w, h], "refined": refined,
                     "median_error_m": percentile(&mut errors_m, 0.5), "median_error_deg": percentile(&mut errors_deg, 0.5),
                     "latency_ms": latency},
    }))
}

async fn queries(args: &[String]) -> anyhow::Result<serde_json::Value> {
    let keyframes = PathBuf::from(
        args.get(1)
            .ok_or_else(|| anyhow::anyhow!("queries KEYFRAMES_DIR QUERIES_DIR"))?,
    );
    let query_dir = PathBuf::from(
        args.get(2)
            .ok_or_else(|| anyhow::anyhow!("queries KEYFRAMES_DIR QUERIES_DIR"))?,
    );
    let prior_m = arg(args, "--prior-m", 1) as f64;
    let prior_deg = arg(args, "--prior-deg", 20) as f64;
    let work = tempfile::tempdir()?;
    let started = Instant::now();
    let (pool, summary) = imported(work.path(), "q", &keyframes, arg(args, "--threads", 2)).await?;
    let import_s = started.elapsed().as_secs_f64();
    let index = IndexCache::default().get(&pool, "q").await?.expect("index");
    let set = bimloc::keyframes::open(&query_dir).map_err(|e| anyhow::anyhow!(e.to_string()))?;
    let mut rng = Rng::new(7);
    let (mut errors_m, mut errors_deg, mut totals) = (Vec::new(), Vec::new(), Vec::new());
    let mut reasons: std::collections::BTreeMap<String, usize> = Default::default();
    let mut recall = [0usize; 3]; // (5 cm, 5 deg), (25 cm, 2 deg), (1 m, 10 deg)
    let stride = arg(args, "--stride", 1).max(1);
    for frame in set.frames.iter().step_by(stride) {
        let truth = frame.world_from_camera;
        let prior = perturb(&truth, &mut rng, prior_m, prior_deg);
        let image = std::fs::read(&frame.rgb)?;
        let request = Request {
            image: &image,
            intrinsics: Some(frame.intrinsics),
            prior: Some(prior),
            options: Options::default(),
            max_pixels: 80_000_000,
            model_sha256: None,
        };
        let (answer, _) =
            localize::localize(Some(&index), &request, None, &LocalizeConfig::default())?;
        totals.push(answer.timings_ms.total);
        let estimate = answer.pose.to_pose();
        let (dt, dr) = (estimate.distance_to(&truth), estimate.angle_to_deg(&truth));
        *reasons
            .entry(answer.reason.unwrap_or("refined").to_string())
            .or_default() += 1;
        for (slot, (m, deg)) in [(0.05, 5.0), (0.25, 2.0), (1.0, 10.0)]
            .into_iter()
            .enumerate()
        {
            if answer.refined && dt <= m && dr <= deg {
                recall[slot] += 1;
            }
        }
        errors_m.push(dt);
        errors_deg.push(dr);
    }
    let n = set.frames.len().div_ceil(stride).max(1) as f64;
    Ok(json!({
        "benchmark": "queries",
        "keyframes": {"dataset": keyframes, "count": summary.keyframes, "median_features": summary.features_median,
                       "import_seconds": import_s, "import_keyframes_per_s": summary.keyframes as f64 / import_s},
        "queries": {"dataset": query_dir, "count": n as usize, "prior": {"max_m": prior_m, "max_deg": prior_deg}},
        "outcomes": reasons,
        "median_error_m": percentile(&mut errors_m.clone(), 0.5),
        "median_error_deg": percentile(&mut errors_deg.clone(), 0.5),
        "recall": {"5cm_5deg": recall[0] as f64 / n, "25cm_2deg": recall[1] as f64 / n, "1m_10deg": recall[2] as f64 / n},
        "latency_ms_p50": percentile(&mut totals, 0.5),
    }))
}

/// Where matching fails on a query set: per query, with the truth as the prior, how many
/// photo features, matches and matches consistent with the true pose (within 3 px) there are.
async fn diagnose(args: &[String]) -> anyhow::Result<serde_json::Value> {
    let keyframes = PathBuf::from(
        args.get(1)
            .ok_or_else(|| anyhow::anyhow!("diagnose KEYFRAMES QUERIES"))?,
    );
    let query_dir = PathBuf::from(
        args.get(2)
            .ok_or_else(|| anyhow::anyhow!("diagnose KEYFRAMES QUERIES"))?,
    );
    let work = tempfile::tempdir()?;
    let (pool, _) = imported(work.path(), "q", &keyframes, 2).await?;
    let index = IndexCache::default().get(&pool, "q").await?.expect("index");
    let set = bimloc::keyframes::open(&query_dir).map_err(|e| anyhow::anyhow!(e.to_string()))?;
    let config = LocalizeConfig::default();
    let mut rows = Vec::new();
    for frame in &set.frames {
        let rgb = bimloc::keyframes::read_rgb(&frame.rgb).map_err(|e| anyhow::anyhow!(e))?;
        let mut orb = index.feature_config.orb;
        orb.max_features = config.max_features;
        let features = bimloc::vision::extract_orb(&bimloc::vision::to_gray(&rgb), &orb)?;
        let packed = bimloc::vision::pack(&features.descriptors);
        let camera_from_world = frame.world_from_camera.inverse();
        let mut per_keyframe = Vec::new();
        for kf in localize::shortlist(
            &index.keyframes,
            &frame.world_from_camera,
            &config,
            config.top_k,
        ) {
            let matches = bimloc::vision::match_packed(
                &packed,
                index.packed(kf.id).unwrap_or(&[]),
                &config.matching,
            );
            let consistent = matches
                .iter()
                .filter(|m| {
                    let [u, v] = features.keypoints[m.query].uv_in_image;
                    frame
                        .intrinsics
                        .project(
                            &camera_from_world
                                .point_in_camera(&kf.features.points_in_world[m.train]),
                        )
                        .is_some_and(|uv| {
                            ((uv.x - u as f64).powi(2) + (uv.y - v as f64).powi(2)).sqrt() < 3.0
                        })
                })
                .count();
            // How many of the keyframe's 3D points the query camera sees at all.
            let visible = kf
                .features
                .points_in_world
                .iter()
                .filter(|p| {
                    frame
                        .intrinsics
                        .project(&camera_from_world.point_in_camera(p))
                        .is_some_and(|uv| {
                            uv.x >= 0.0
                                && uv.y >= 0.0
                                && uv.x < frame.width as f64
                                && uv.y < frame.height as f64
                        })
                })
                .count();
            per_keyframe.push(json!({"keyframe": kf.name, "features": kf.features.len(), "visible_in_query": visible,
                                     "matches": matches.len(), "consistent": consistent,
                                     "distance_m": kf.world_from_camera.distance_to(&frame.world_from_camera),
                                     "angle_deg": kf.world_from_camera.angle_to_deg(&frame.world_from_camera)}));
        }
        rows.push(
            json!({"query": frame.name, "features": features.len(), "keyframes": per_keyframe}),
        );
    }
    Ok(json!({"benchmark": "diagnose", "queries": rows}))
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let report = match args.first().map(String::as_str) {
        Some("synthetic") => synthetic(&args).await?,
        Some("queries") => queries(&args).await?,
        Some("diagnose") => diagnose(&args).await?,
        Some("import") => {
            let dataset = PathBuf::from(
                args.get(1)
                    .ok_or_else(|| anyhow::anyhow!("import DATASET_DIR"))?,
            );
            let threads = arg(&args, "--threads", 2);
            let (mut rates, frames, median_features) =
                import_rates(&dataset, threads, arg(&args, "--repeat", 3)).await?;
            json!({"benchmark": "import", "dataset": dataset, "keyframes": frames, "median_features": median_features,
                   "threads": threads, "import_keyframes_per_s": {"median": percentile(&mut rates, 0.5), "runs": rates}})
        }
        _ => anyhow::bail!(
            "usage: bench synthetic [--frames N] [--queries N] [--threads N] | bench import DIR [--threads N] [--repeat N] | bench queries KEYFRAMES QUERIES [--prior-m M] [--prior-deg D]"
        ),
    };
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
