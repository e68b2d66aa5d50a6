//! Benchmarks that report numbers (not tests): keyframe import throughput and per-stage
//! localize latency, on seeded synthetic ground truth, or import throughput on a real dataset.
//!
//! ```text
//! cargo run --release --example bench -- synthetic [--frames 60] [--queries 30] [--threads 2]
//! cargo run --release --example bench -- import DATASET_DIR [--threads 2] [--repeat 3]
//! cargo run --release --example bench -- queries KEYFRAMES_DIR QUERIES_DIR [--prior-m 1] [--prior-deg 20]
//! cargo run --release --example bench -- correspondences KEYFRAMES_DIR QUERIES_DIR --out FILE [--prior-m 1] [--prior-deg 20] [--repeat 5]
//! cargo run --release --example bench -- correspondences --synthetic --out FILE [--frames 60] [--queries 20] [--variant-points 1000] [--fractions 0,30,60,80,90] [--noise-px 1] [--repeat 5]
//! cargo run --release --example bench -- floor KEYFRAMES_DIR QUERIES_DIR [--query 0] [--model demo/model.onnx] [--repeat 50] [--out FILE]
//! cargo run --release --example bench -- floor --synthetic [--frames 60] [--model demo/model.onnx] [--repeat 50] [--out FILE]
//! cargo run --release --example bench -- places KEYFRAMES_DIR QUERIES_DIR
//! cargo run --release --example bench -- probe KEYFRAMES_DIR QUERIES_DIR ACCURACY.json [--only NAME] [--inliers]
//! cargo run --release --example bench -- probe --synthetic [--queries 4] [--inliers]
//! ```
//! `queries` imports a keyframe set, then localizes every photo of a query set (role `queries`,
//! ground-truth poses) with a prior that is the truth moved by up to `--prior-m` metres and
//! turned by up to `--prior-deg` degrees (seeded), and reports errors, recalls and failures.
//! `correspondences` dumps, for every query photo, the first pooled 2D-3D correspondences
//! exactly as `localize` builds them (shortlist, resampling, features, matching, pooling; before
//! guided re-matching), the intrinsics after
//! resampling, the true pose and our solver's answer and time, for `bench/pnp/compare.py` to run
//! other PnP solvers on. `--synthetic` does the same on the seeded box room, and adds variants
//! of each synthetic photo with known outlier fractions. `floor` times each stage alone on one
//! photo: PoseNet (with `--model`; ORT_DYLIB_PATH), ORB, matching against the shortlist, PnP.
//! `probe` asks what the keyframes support at each photo's true pose and at its answer in a
//! `bench/accuracy` report (or, with `--synthetic`, of the box room's photos localized here).
//! Prints one JSON object; medians over repeats (the machines are noisy). `BENCH_FEATURES=orb`
//! or `sift` chooses the keyframe set's feature kind (default: the service's default);
//! the `BIMLOC_*` variables of `serve`'s localize flags apply (`BIMLOC_PNP_SPRT=false`, ...);
//! `BENCH_CLAHE=3` imports (and so localizes) ORB with CLAHE (`OrbConfig::clahe_clip`).
//! Every mode calls the service's own stages (`bimloc::localize::{shortlist, correspondences,
//! solve}`), not copies of them.

use std::path::{Path, PathBuf};
use std::time::Instant;

use bimloc::geometry::{Intrinsics, Point2, Point3, WorldFromCamera};
use bimloc::keyframes::import::{self, ImportOptions};
use bimloc::localize::correspondences::{
    self, Candidate, Correspondences, KeyframeSource, PhotoFeatures,
};
use bimloc::localize::{self, IndexCache, LocalizeConfig, Options, Photo, ProjectIndex, Request};
use bimloc::store;
use bimloc::synthetic::{BoxRoom, Rng, perturb, ring_keyframes, write_dataset};
use bimloc::vision;
use serde_json::json;

/// The service's localize configuration, with the `BIMLOC_*` variables that `serve` reads
/// (e.g. `BIMLOC_PNP_SPRT=false`), so a benchmark measures any configuration the service can run.
fn localize_config() -> LocalizeConfig {
    #[derive(clap::Parser)]
    struct FromEnvironment {
        #[command(flatten)]
        localize: bimloc::config::LocalizeArgs,
    }
    <FromEnvironment as clap::Parser>::parse_from(["bench"])
        .localize
        .config()
}

fn arg(args: &[String], name: &str, default: usize) -> usize {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The mode's two positional paths (a keyframe set and a query set), or `usage` as the error.
fn dataset_pair(args: &[String], usage: &str) -> anyhow::Result<(PathBuf, PathBuf)> {
    match (args.get(1), args.get(2)) {
        (Some(keyframes), Some(queries)) => Ok((PathBuf::from(keyframes), PathBuf::from(queries))),
        _ => Err(anyhow::anyhow!("usage: {usage}")),
    }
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
    let pool = store::open(&dir.join("bench.db").into()).await?;
    store::projects::create(
        &pool,
        &store::projects::NewProject {
            id,
            name: id,
            description: "",
        },
    )
    .await?;
    let kind = match std::env::var("BENCH_FEATURES") {
        Ok(k) => k.parse().map_err(|e: String| anyhow::anyhow!(e))?,
        Err(_) => bimloc::vision::FeatureKind::default_kind(),
    };
    let mut options = ImportOptions {
        threads,
        features: bimloc::keyframes::FeatureConfig::of_kind(kind),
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

/// Image size of the synthetic keyframes and photos.
const SYNTHETIC_SIZE: (u32, u32) = (640, 480);
const KEYFRAME_K: Intrinsics = Intrinsics {
    fx: 520.0,
    fy: 520.0,
    cx: 319.5,
    cy: 239.5,
};
/// Photos come at another focal length than the keyframes, so `localize` resamples them.
const PHOTO_K: Intrinsics = Intrinsics {
    fx: 600.0,
    fy: 600.0,
    cx: 319.5,
    cy: 239.5,
};

/// Writes `frames` keyframes of `room` (a ring of positions, 6 views each) as a dataset in `dir`.
fn synthetic_keyframes(room: &BoxRoom, dir: &Path, frames: usize) -> anyhow::Result<()> {
    let positions = frames.div_ceil(6).max(1);
    let keyframes: Vec<_> = ring_keyframes(room, positions, 6, KEYFRAME_K)
        .into_iter()
        .take(frames)
        .collect();
    let (w, h) = SYNTHETIC_SIZE;
    write_dataset(dir, room, &keyframes, w, h, "keyframes")
}

/// One synthetic photo: JPEG bytes, its true pose and the prior it is sent with.
struct SyntheticQuery {
    jpeg: Vec<u8>,
    truth: bimloc::geometry::WorldFromCamera,
    prior: bimloc::geometry::WorldFromCamera,
}

/// `n` seeded photos inside `room` (seed 77), with priors 0.5 m / 10 deg off.
fn synthetic_queries(room: &BoxRoom, n: usize) -> anyhow::Result<Vec<SyntheticQuery>> {
    let (w, h) = SYNTHETIC_SIZE;
    let mut rng = Rng::new(77);
    let mut out = Vec::new();
    for _ in 0..n {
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
        let rendered = room.render(&truth, &PHOTO_K, w, h, 2);
        let mut jpeg = Vec::new();
        image::RgbImage::from_raw(w, h, rendered.rgb)
            .expect("size")
            .write_with_encoder(image::codecs::jpeg::JpegEncoder::new_with_quality(
                &mut jpeg, 90,
            ))?;
        let prior = WorldFromCamera::new(
            truth.position() + nalgebra::Vector3::new(0.3, -0.3, 0.2),
            nalgebra::UnitQuaternion::from_euler_angles(0.1, 0.05, -0.12) * truth.orientation(),
        );
        out.push(SyntheticQuery { jpeg, truth, prior });
    }
    Ok(out)
}

async fn synthetic(args: &[String]) -> anyhow::Result<serde_json::Value> {
    let frames = arg(args, "--frames", 60);
    let queries = arg(args, "--queries", 30);
    let threads = arg(args, "--threads", 2);
    let work = tempfile::tempdir()?;
    let room = BoxRoom::standard(5);
    let (w, h) = SYNTHETIC_SIZE;
    let data = work.path().join("set");
    synthetic_keyframes(&room, &data, frames)?;
    let (mut rates, imported_count, median_features) = import_rates(&data, threads, 3).await?;

    // Localize 640x480 photos (another focal length) with priors 0.5 m / 10 deg off.
    let (pool, _) = imported(work.path(), "box", &data, threads).await?;
    let index = IndexCache::default()
        .get(&pool, "box")
        .await?
        .expect("index");
    let photo_k = PHOTO_K;
    let mut stages: std::collections::BTreeMap<&str, Vec<f64>> = Default::default();
    let (mut refined, mut errors_m, mut errors_deg) = (0, Vec::new(), Vec::new());
    for SyntheticQuery { jpeg, truth, prior } in synthetic_queries(&room, queries)? {
        let request = Request {
            image: &jpeg,
            intrinsics: Some(photo_k),
            prior: Some(prior),
            options: Options::default(),
            max_pixels: 80_000_000,
            model_sha256: None,
        };
        let (answer, _) = localize::localize(Some(&index), &request, None, &localize_config())?;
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
    let (keyframes, query_dir) = dataset_pair(args, "queries KEYFRAMES_DIR QUERIES_DIR")?;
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
        let (answer, _) = localize::localize(Some(&index), &request, None, &localize_config())?;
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
    let (keyframes, query_dir) = dataset_pair(args, "diagnose KEYFRAMES QUERIES")?;
    let work = tempfile::tempdir()?;
    let (pool, _) = imported(work.path(), "q", &keyframes, 2).await?;
    let index = IndexCache::default().get(&pool, "q").await?.expect("index");
    let set = bimloc::keyframes::open(&query_dir).map_err(|e| anyhow::anyhow!(e.to_string()))?;
    let config = localize_config();
    let mut rows = Vec::new();
    for frame in &set.frames {
        let bytes = std::fs::read(&frame.rgb)?;
        // The photo at the keyframes' focal length, as localize sees it.
        let photo = localize::photo::decode(&bytes, Some(frame.intrinsics), 80_000_000)?;
        let photo = PhotoFeatures::extract(&index, &photo, &config)?;
        let features = &photo.features;
        let camera_from_world = frame.world_from_camera.inverse();
        let mut per_keyframe = Vec::new();
        for kf in localize::shortlist(
            &index.keyframes,
            &frame.world_from_camera,
            &config,
            config.top_k,
        ) {
            let matches = vision::match_sets(
                &photo.set,
                &vision::MatchSet::new(&kf.features.descriptors),
                &config.matching,
            );
            let consistent = matches
                .iter()
                .filter(|m| {
                    let [u, v] = features.keypoints[m.query].uv_in_image;
                    photo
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
                    photo
                        .intrinsics
                        .project(&camera_from_world.point_in_camera(p))
                        .is_some_and(|uv| {
                            uv.x >= 0.0
                                && uv.y >= 0.0
                                && uv.x < photo.width as f64
                                && uv.y < photo.height as f64
                        })
                })
                .count();
            per_keyframe.push(json!({"keyframe": kf.name, "features": kf.features.len(), "visible_in_query": visible,
                                     "matches": matches.len(), "consistent": consistent,
                                     "distance_m": kf.world_from_camera.distance_to(&frame.world_from_camera),
                                     "angle_deg": kf.world_from_camera.angle_to_deg(&frame.world_from_camera)}));
        }
        // Guided matching at the true pose (what a perfect first pose would start from), and at
        // the truth moved 1 m sideways (a control: matches a wrong pose gets by chance).
        let candidates = localize::candidates(&index, &photo, &frame.world_from_camera, &config);
        let guided_at = |pose: &WorldFromCamera| {
            localize::correspondences::guided(
                &photo,
                &candidates,
                &pose.inverse(),
                config.guided.radius_px,
                &config,
            )
            .len()
        };
        let moved = WorldFromCamera::new(
            frame.world_from_camera.position()
                + frame.world_from_camera.orientation()
                    * bimloc::geometry::Vector3::new(1.0, 0.0, 0.0),
            frame.world_from_camera.orientation(),
        );
        rows.push(
            json!({"query": frame.name, "features": features.len(), "keyframes": per_keyframe,
                         "guided_at_truth": guided_at(&frame.world_from_camera),
                         "guided_at_1m_off": guided_at(&moved)}),
        );
    }
    Ok(json!({"benchmark": "diagnose", "queries": rows}))
}

/// Support of poses by guided re-matching: for each photo of an accuracy report
/// (`bench/accuracy` JSON: `queries_detail` with `pose`), the guided matches at the final
/// radius, those within the PnP threshold, and the inliers and pose of one PnP on them, at the
/// true pose and at the answered one; and what the solve stage answers when its first
/// correspondences are the guided ones at the truth (4x the radius). A wrong answer that the
/// truth out-supports is a convergence problem; one supported as well as the truth is not
/// determined by these matches, and only a check can refuse it. `--inliers` adds each PnP's
/// inliers (pixel, point, depth, where the truth projects the point, keyframe) for offline
/// checks (`bench/probe/stability.py`). It uses the photo's features as they are matched
/// first (the resampled photo): what an ORB set's guided rounds use, not a SIFT set's
/// full-resolution ones.
async fn probe(args: &[String]) -> anyhow::Result<serde_json::Value> {
    let usage = "probe KEYFRAMES QUERIES ANSWERS.json [--only NAME] [--inliers] | probe --synthetic [--queries 4] [--inliers]";
    let only = args
        .iter()
        .position(|a| a == "--only")
        .and_then(|i| args.get(i + 1))
        .cloned();
    let with_inliers = args.iter().any(|a| a == "--inliers");
    let work = tempfile::tempdir()?;
    let config = localize_config();
    let (index, query_dir, answers) = if args.iter().any(|a| a == "--synthetic") {
        synthetic_probe_inputs(work.path(), arg(args, "--queries", 4), &config).await?
    } else {
        let (keyframes, query_dir) = dataset_pair(args, usage)?;
        let answers: serde_json::Value = serde_json::from_slice(&std::fs::read(
            args.get(3)
                .ok_or_else(|| anyhow::anyhow!("usage: {usage}"))?,
        )?)?;
        let (pool, _) = imported(work.path(), "q", &keyframes, 2).await?;
        let index = IndexCache::default().get(&pool, "q").await?.expect("index");
        (index, query_dir, answers)
    };
    let set = bimloc::keyframes::open(&query_dir).map_err(|e| anyhow::anyhow!(e.to_string()))?;
    let threshold_px = config.pnp.reprojection_threshold_px as f64;
    let mut rows = Vec::new();
    for q in answers["queries_detail"].as_array().into_iter().flatten() {
        let name = q["name"].as_str().unwrap_or_default();
        if only.as_deref().is_some_and(|o| o != name) {
            continue;
        }
        let Some(frame) = set.frames.iter().find(|f| f.name == name) else {
            continue;
        };
        let bytes = std::fs::read(&frame.rgb)?;
        let photo = localize::photo::decode(&bytes, Some(frame.intrinsics), 80_000_000)?;
        let features = PhotoFeatures::extract(&index, &photo, &config)?;
        let truth = frame.world_from_camera;
        let k = &features.intrinsics;
        let support = |pose: &WorldFromCamera| {
            let camera_from_world = pose.inverse();
            let mut around = localize::candidates(&index, &features, pose, &config);
            correspondences::add_candidates(
                &mut around,
                localize::shortlist(&index.keyframes, pose, &config, config.guided.keyframes),
                KeyframeSource::Guided,
            );
            let found = correspondences::guided(
                &features,
                &around,
                &camera_from_world,
                config.guided.radius_px,
                &config,
            );
            let consistent = (0..found.len())
                .filter(|&i| {
                    k.project(&camera_from_world.point_in_camera(&found.points_in_world[i]))
                        .is_some_and(|uv| (uv - found.uv_in_image[i]).norm() < threshold_px)
                })
                .count();
            let solved = vision::solve_pnp_ranked(
                &found.points_in_world,
                &found.uv_in_image,
                Some(&found.quality),
                k,
                &config.pnp,
            )
            .ok()
            .flatten();
            let mut out = json!({"guided": found.len(), "consistent": consistent,
                "pnp_inliers": solved.as_ref().map(|s| s.inliers.len()),
                "pnp_error_m": solved.as_ref().map(|s| s.camera_from_world.inverse().distance_to(&truth)),
                "pnp_error_deg": solved.as_ref().map(|s| s.camera_from_world.inverse().angle_to_deg(&truth))});
            if let Some(s) = solved.as_ref().filter(|_| with_inliers) {
                let truth_from = truth.inverse();
                out["inliers"] = s
                    .inliers
                    .iter()
                    .map(|&i| {
                        let p = found.points_in_world[i];
                        let uv = found.uv_in_image[i];
                        json!({"uv": [uv.x, uv.y], "point_in_world": [p.x, p.y, p.z],
                            "depth_m": s.camera_from_world.point_in_camera(&p).z,
                            "uv_at_truth": k.project(&truth_from.point_in_camera(&p)).map(|t| [t.x, t.y]),
                            "keyframe": around[found.origin[i].candidate].keyframe.name})
                    })
                    .collect();
            }
            out
        };
        let mut row = json!({"query": name, "refined": q["refined"], "error_m": q["error_m"],
            "error_deg": q["error_deg"], "intrinsics": [k.fx, k.fy, k.cx, k.cy],
            "world_from_camera_truth": matrix4(&truth), "at_truth": support(&truth)});
        if let Ok(answer) =
            serde_json::from_value::<bimloc::store::keyframes::PoseJson>(q["pose"].clone())
        {
            row["at_answer"] = support(&answer.to_pose());
        }
        let around = localize::candidates(&index, &features, &truth, &config);
        let first = correspondences::guided(
            &features,
            &around,
            &truth.inverse(),
            4.0 * config.guided.radius_px,
            &config,
        );
        let r = localize::solve::solve(
            &index,
            &features,
            || None::<PhotoFeatures>,
            around,
            first,
            &config,
        );
        row["from_truth"] = json!({"refined": r.pose.is_some(), "reason": r.reason, "inliers": r.inliers,
            "error_m": r.solved.map(|p| p.distance_to(&truth)),
            "error_deg": r.solved.map(|p| p.angle_to_deg(&truth))});
        rows.push(row);
    }
    Ok(json!({"benchmark": "probe", "queries": rows}))
}

/// For `probe --synthetic`: the seeded box room's 60 keyframes imported, `n` of its photos
/// written as a query set (their true poses), and an accuracy report of them localized with
/// priors 0.5 m / 10 deg off, as `bench/accuracy` writes its `queries_detail`.
async fn synthetic_probe_inputs(
    work: &Path,
    n: usize,
    config: &LocalizeConfig,
) -> anyhow::Result<(std::sync::Arc<ProjectIndex>, PathBuf, serde_json::Value)> {
    let room = BoxRoom::standard(5);
    let keyframes = work.join("set");
    synthetic_keyframes(&room, &keyframes, 60)?;
    let (pool, _) = imported(work, "box", &keyframes, 2).await?;
    let index = IndexCache::default()
        .get(&pool, "box")
        .await?
        .expect("index");
    let photos = synthetic_queries(&room, n)?;
    let frames: Vec<_> = photos
        .iter()
        .enumerate()
        .map(|(i, p)| bimloc::synthetic::SyntheticFrame {
            name: format!("q_{i:03}"),
            world_from_camera: p.truth,
            intrinsics: PHOTO_K,
        })
        .collect();
    let query_dir = work.join("queries");
    let (w, h) = SYNTHETIC_SIZE;
    write_dataset(&query_dir, &room, &frames, w, h, "queries")?;
    let mut detail = Vec::new();
    for (frame, photo) in frames.iter().zip(&photos) {
        let request = Request {
            image: &photo.jpeg,
            intrinsics: Some(PHOTO_K),
            prior: Some(photo.prior),
            options: Options::default(),
            max_pixels: 80_000_000,
            model_sha256: None,
        };
        let (answer, _) = localize::localize(Some(&index), &request, None, config)?;
        let pose = answer.pose.to_pose();
        detail.push(json!({"name": frame.name, "refined": answer.refined,
            "error_m": pose.distance_to(&photo.truth), "error_deg": pose.angle_to_deg(&photo.truth),
            "pose": answer.pose}));
    }
    Ok((index, query_dir, json!({"queries_detail": detail})))
}

/// Place recall: per query photo, whether a keyframe within 2 m and 45 deg of the truth is among
/// the first 1 / 5 / 10 / 50 keyframes that each ranking puts first, and how long ranking took:
/// `tfidf` (the vocabulary alone), `service` (`localize::rank_places`: the vocabulary's best
/// re-ranked by ratio-test matches; `BIMLOC_PLACES_CANDIDATES` of them), `ratio_all` (every
/// keyframe ranked by its ratio-test matches: the exhaustive reference, slow; with
/// `BENCH_RATIO_ALL=1`).
async fn places(args: &[String]) -> anyhow::Result<serde_json::Value> {
    let (keyframes, query_dir) = dataset_pair(args, "places KEYFRAMES QUERIES")?;
    let work = tempfile::tempdir()?;
    let started = Instant::now();
    let (pool, summary) = imported(work.path(), "q", &keyframes, 2).await?;
    let import_s = started.elapsed().as_secs_f64();
    let started = Instant::now();
    let index = IndexCache::default().get(&pool, "q").await?.expect("index");
    let load_s = started.elapsed().as_secs_f64();
    let set = bimloc::keyframes::open(&query_dir).map_err(|e| anyhow::anyhow!(e.to_string()))?;
    let config = localize_config();
    let cutoffs = [1usize, 5, 10, 50];
    let near = |kf: &bimloc::store::keyframes::IndexedKeyframe, truth: &WorldFromCamera| {
        kf.world_from_camera.distance_to(truth) <= 2.0
            && kf.world_from_camera.angle_to_deg(truth) <= 45.0
    };
    // The exhaustive reference matches every keyframe: minutes on a large set, so on request.
    let names: &[&str] = if std::env::var_os("BENCH_RATIO_ALL").is_some() {
        &["tfidf", "service", "ratio_all"]
    } else {
        &["tfidf", "service", "signatures"]
    };
    // The vocabulary's 100 best re-ranked by distinct signature agreements (no descriptor
    // matching): within BENCH_SIG_BITS bits, BENCH_SIG_MARGIN bits nearer than the second.
    let env_u32 = |name: &str, default: u32| {
        std::env::var(name)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let (sig_bits, sig_margin) = (
        env_u32("BENCH_SIG_BITS", 16),
        env_u32("BENCH_SIG_MARGIN", 4),
    );
    let mut methods: Vec<(&str, Vec<usize>, Vec<f64>)> = names
        .iter()
        .map(|n| (*n, vec![0; cutoffs.len()], Vec::new()))
        .collect();
    let (mut reachable, mut rows) = (0usize, Vec::new());
    for frame in &set.frames {
        let truth = frame.world_from_camera;
        let bytes = std::fs::read(&frame.rgb)?;
        let photo = localize::photo::decode(&bytes, Some(frame.intrinsics), 80_000_000)?;
        let photo = PhotoFeatures::extract(&index, &photo, &config)?;
        let any = index.keyframes.iter().any(|kf| near(kf, &truth));
        reachable += any as usize;
        let mut row =
            json!({"query": frame.name, "features": photo.features.len(), "reachable": any});
        // Ratio-test matches with `keyframes` (positions), most first.
        let by_ratio = |keyframes: Vec<usize>| -> Vec<usize> {
            use rayon::prelude::*;
            let mut counted: Vec<(usize, usize)> = keyframes
                .into_par_iter()
                .map(|k| {
                    let train = vision::MatchSet::new(&index.keyframes[k].features.descriptors);
                    (
                        k,
                        vision::match_sets(&photo.set, &train, &config.matching).len(),
                    )
                })
                .collect();
            counted.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
            counted.into_iter().map(|(k, _)| k).collect()
        };
        for (name, hits, times) in methods.iter_mut() {
            let started = Instant::now();
            let tfidf = || {
                index
                    .places
                    .as_ref()
                    .map(|p| {
                        p.rank(&photo.set, 50)
                            .into_iter()
                            .map(|(k, _)| k)
                            .collect::<Vec<_>>()
                    })
                    .unwrap_or_default()
            };
            let ranked: Vec<usize> = match *name {
                "tfidf" => tfidf(),
                "service" => localize::rank_places(&index, &photo, &config)
                    .into_iter()
                    .map(|(k, _)| k)
                    .collect(),
                "signatures" => {
                    let p = index.places.as_ref().expect("a vocabulary");
                    let words = p.embed(&photo.set);
                    let first =
                        localize::vocabulary::ranked(&p.scores(&words), config.places.candidates);
                    let keys: Vec<usize> = first.iter().map(|&(k, _)| k).collect();
                    let counts = p.distinct_agreements(&words, &keys, sig_bits, sig_margin);
                    let mut order: Vec<(usize, u32, f32)> = first
                        .iter()
                        .zip(&counts)
                        .map(|(&(k, s), &c)| (k, c, s))
                        .collect();
                    order.sort_by(|a, b| {
                        b.1.cmp(&a.1).then(b.2.total_cmp(&a.2)).then(a.0.cmp(&b.0))
                    });
                    order.into_iter().map(|(k, _, _)| k).collect()
                }
                _ => by_ratio((0..index.keyframes.len()).collect())
                    .into_iter()
                    .take(50)
                    .collect(),
            };
            times.push(started.elapsed().as_secs_f64() * 1000.0);
            let first = ranked
                .iter()
                .position(|&k| near(&index.keyframes[k], &truth));
            for (slot, &n) in cutoffs.iter().enumerate() {
                if first.is_some_and(|r| r < n) {
                    hits[slot] += 1;
                }
            }
            row[*name] = json!(first);
        }
        rows.push(row);
    }
    let n = set.frames.len().max(1) as f64;
    let mut out = json!({
        "benchmark": "places",
        "keyframes": {"dataset": keyframes, "count": summary.keyframes, "import_seconds": import_s,
                       "index_load_seconds": load_s, "places_ms": index.places_ms,
                       "words": index.places.as_ref().map_or(0, |p| p.vocabulary.words())},
        "queries": {"dataset": query_dir, "count": set.frames.len(), "with_a_keyframe_within_2m_45deg": reachable},
        "per_query": rows,
    });
    for (name, hits, times) in methods.iter_mut() {
        out[*name] = json!({
            "place_recall": cutoffs.iter().zip(hits.iter()).map(|(c, h)| (format!("@{c}"), json!(*h as f64 / n))).collect::<serde_json::Map<_, _>>(),
            "rank_ms_p50": percentile(times, 0.5),
        });
    }
    Ok(out)
}

// --- correspondences and floor: the service's own localize steps, one at a time ---------------

fn arg_f64(args: &[String], name: &str, default: f64) -> f64 {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn arg_str<'a>(args: &'a [String], name: &str) -> Option<&'a str> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(String::as_str)
}

fn flag(args: &[String], name: &str) -> bool {
    args.iter().any(|a| a == name)
}

/// Runs `f` once to warm up, then `repeat` times; the wall times (ms) and the last result.
fn timed<T>(
    repeat: usize,
    mut f: impl FnMut() -> anyhow::Result<T>,
) -> anyhow::Result<(Vec<f64>, T)> {
    let mut last = f()?;
    let mut times = Vec::with_capacity(repeat);
    for _ in 0..repeat.max(1) {
        let started = Instant::now();
        last = f()?;
        times.push(started.elapsed().as_secs_f64() * 1e3);
    }
    Ok((times, last))
}

/// The machine's load (the 1, 5 and 15 minute load averages, Linux) and its cores: timings on
/// a shared machine mean little without them.
fn machine() -> serde_json::Value {
    let load: Option<Vec<f64>> = std::fs::read_to_string("/proc/loadavg").ok().map(|s| {
        s.split_whitespace()
            .take(3)
            .filter_map(|v| v.parse().ok())
            .collect()
    });
    json!({"loadavg": load, "cpus": std::thread::available_parallelism().map(|n| n.get()).ok()})
}

fn stats(times: &[f64]) -> serde_json::Value {
    let mut t = times.to_vec();
    json!({"median_ms": percentile(&mut t, 0.5), "p10_ms": percentile(&mut t, 0.1),
           "p90_ms": percentile(&mut t, 0.9), "runs": t.len()})
}

/// The keyframes `localize` matched the photo against first, in its order: taken from its
/// answer (which lists every candidate with why it was chosen), so that the bench follows
/// however the service picks them (shortlist around the coarse pose, retrieval). Keyframes that
/// guided re-matching added are left out: they are not part of the first correspondences.
fn candidates<'a>(index: &'a ProjectIndex, answer: &localize::Answer) -> Vec<Candidate<'a>> {
    answer
        .keyframes
        .iter()
        .filter(|used| used.source != KeyframeSource::Guided)
        .filter_map(|used| {
            index
                .keyframe(used.id)
                .map(|keyframe| Candidate::new(keyframe, used.source))
        })
        .collect()
}

/// The service's answer for a photo sent with `prior` (and the decoded photo).
fn service_answer(
    index: &ProjectIndex,
    bytes: &[u8],
    given: Intrinsics,
    prior: WorldFromCamera,
    config: &LocalizeConfig,
) -> anyhow::Result<(localize::Answer, Photo)> {
    let request = Request {
        image: bytes,
        intrinsics: Some(given),
        prior: Some(prior),
        options: Options::default(),
        max_pixels: 80_000_000,
        model_sha256: None,
    };
    Ok(localize::localize(Some(index), &request, None, config)?)
}

/// The first correspondences as localize builds them (`parallel`: over keyframes with rayon,
/// as the service does; else on one thread).
fn first_correspondences(
    photo: &PhotoFeatures,
    candidates: &[Candidate<'_>],
    config: &LocalizeConfig,
    parallel: bool,
) -> anyhow::Result<Correspondences> {
    if parallel {
        return Ok(correspondences::match_keyframes(photo, candidates, config));
    }
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    Ok(one.install(|| correspondences::match_keyframes(photo, candidates, config)))
}

/// `candidates` as a new request sees them: a candidate keeps its prepared descriptors and its
/// matches once computed (and clones share them), so a stage timed more than once on the same
/// candidates times the cache after its first run.
fn fresh<'a>(candidates: &[Candidate<'a>]) -> Vec<Candidate<'a>> {
    candidates
        .iter()
        .map(|c| Candidate::new(c.keyframe, c.source))
        .collect()
}

/// A pose as a row-major 4x4 matrix.
fn matrix4(pose: &WorldFromCamera) -> [[f64; 4]; 4] {
    let m = pose.0.to_homogeneous();
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

fn round_to(x: f64, decimals: i32) -> f64 {
    let f = 10f64.powi(decimals);
    (x * f).round() / f
}

/// One PnP problem of the dump.
struct Case {
    name: String,
    /// Cases of one group are summarised together by compare.py.
    group: String,
    /// The image PnP sees (after resampling) and its intrinsics.
    image_size: [u32; 2],
    intrinsics: Intrinsics,
    truth: WorldFromCamera,
    uv_in_image: Vec<Point2<f64>>,
    points_in_world: Vec<Point3<f64>>,
    /// Known outliers (injected variants only).
    is_outlier: Option<Vec<bool>>,
    /// Where the case came from (photo, keyframes, the service's own answer).
    meta: serde_json::Value,
}

/// How many correspondences agree with the true pose within `threshold_px`.
fn truth_inliers(case: &Case, threshold_px: f64) -> usize {
    vision::reprojection_errors(
        &case.truth.inverse(),
        &case.intrinsics,
        &case.points_in_world,
        &case.uv_in_image,
    )
    .iter()
    .filter(|e| **e <= threshold_px)
    .count()
}

/// The case as JSON, with our solver's answer and its median time over `repeat` runs. The
/// coordinates are rounded first (0.1 mpx, 1 um) and our solver runs on the rounded values, so
/// every solver sees the same numbers.
fn case_json(
    case: &Case,
    config: &LocalizeConfig,
    repeat: usize,
) -> anyhow::Result<serde_json::Value> {
    let uv: Vec<Point2<f64>> = case
        .uv_in_image
        .iter()
        .map(|p| Point2::new(round_to(p.x, 4), round_to(p.y, 4)))
        .collect();
    let points: Vec<Point3<f64>> = case
        .points_in_world
        .iter()
        .map(|p| Point3::new(round_to(p.x, 6), round_to(p.y, 6), round_to(p.z, 6)))
        .collect();
    let ours = if uv.len() < config.min_matches {
        json!({"solved": false, "reason": "too_few_matches", "world_from_camera": null, "inliers": 0,
               "time_ms": null, "times_ms": []})
    } else {
        let (times, solution) = timed(repeat, || {
            Ok(vision::solve_pnp_ransac(
                &points,
                &uv,
                &case.intrinsics,
                &config.pnp,
            )?)
        })?;
        let mut t = times.clone();
        match solution {
            Some(s) => {
                let estimate = s.camera_from_world.inverse();
                json!({"solved": true, "reason": null, "world_from_camera": matrix4(&estimate),
                       "inliers": s.inliers.len(), "iterations": s.iterations,
                       "median_reprojection_error_px": s.median_reprojection_error_px,
                       "error_m": estimate.distance_to(&case.truth), "error_deg": estimate.angle_to_deg(&case.truth),
                       "time_ms": percentile(&mut t, 0.5), "times_ms": times})
            }
            None => {
                json!({"solved": false, "reason": "too_few_inliers", "world_from_camera": null, "inliers": 0,
                       "time_ms": percentile(&mut t, 0.5), "times_ms": times})
            }
        }
    };
    let k = case.intrinsics;
    Ok(json!({
        "name": case.name, "group": case.group, "image_size": case.image_size,
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
        "world_from_camera_truth": matrix4(&case.truth),
        "count": uv.len(),
        "truth_inliers": truth_inliers(case, config.pnp.reprojection_threshold_px as f64),
        "uv_in_image": uv.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
        "point_in_world": points.iter().map(|p| [p.x, p.y, p.z]).collect::<Vec<_>>(),
        "is_outlier": case.is_outlier,
        "ours": ours,
        "meta": case.meta,
    }))
}

/// A photo to localize, with its truth and the prior it is sent with.
struct PhotoQuery<'a> {
    name: &'a str,
    group: &'a str,
    bytes: &'a [u8],
    /// The intrinsics sent with it.
    given: Intrinsics,
    truth: WorldFromCamera,
    prior: WorldFromCamera,
}

/// A localize photo's case: the service's steps up to PnP, plus the service's own answer to
/// check that the steps are reproduced (same correspondences, same inliers).
fn photo_case(
    index: &ProjectIndex,
    query: &PhotoQuery<'_>,
    config: &LocalizeConfig,
) -> anyhow::Result<Case> {
    let PhotoQuery {
        name,
        group,
        bytes,
        given,
        truth,
        prior,
    } = *query;
    let (answer, photo) = service_answer(index, bytes, given, prior, config)?;
    let features = PhotoFeatures::extract(index, &photo, config)?;
    let chosen = candidates(index, &answer);
    let pooled = first_correspondences(&features, &chosen, config, true)?;
    // The service's own solve stage on the same correspondences must give its answer.
    let full =
        PhotoFeatures::extract_full_resolution(index, &photo, &features, config).transpose()?;
    let solved = localize::solve::solve(
        index,
        &features,
        || full.as_ref(),
        chosen.clone(),
        pooled.clone(),
        config,
    );
    let reproduces = answer.correspondences == solved.correspondences
        && answer.inliers == solved.inliers
        && answer.refined == solved.pose.is_some();
    if !reproduces {
        eprintln!(
            "warning: {name}: the service answered {} correspondences with {} inliers, the bench's stages {} with {}",
            answer.correspondences, answer.inliers, solved.correspondences, solved.inliers
        );
    }
    let keyframes: Vec<_> = chosen
        .iter()
        .zip(&pooled.matches_per_candidate)
        .map(|(c, m)| json!({"name": c.keyframe.name, "source": c.source, "matches": m}))
        .collect();
    let (w, h) = (features.width, features.height);
    Ok(Case {
        name: name.to_string(),
        group: group.to_string(),
        image_size: [w, h],
        intrinsics: features.intrinsics,
        truth,
        uv_in_image: pooled.uv_in_image,
        points_in_world: pooled.points_in_world,
        is_outlier: None,
        meta: json!({
            "photo": {"size": photo.rgb.dimensions(), "intrinsics": {"fx": given.fx, "fy": given.fy, "cx": given.cx, "cy": given.cy},
                      "resample_scale": features.scale, "features": features.features.len(),
                      "feature_kind": index.kind()},
            "prior_world_from_camera": matrix4(&prior),
            "keyframes": keyframes,
            "service": {"refined": answer.refined, "reason": answer.reason, "correspondences": answer.correspondences,
                        "inliers": answer.inliers, "guided_rounds": answer.guided_rounds, "reproduced": reproduces},
        }),
    })
}

/// Variants of a synthetic photo's case with a known outlier fraction: up to `points` of its
/// correspondences that agree with the truth (within 1 px), reprojected exactly by the true pose
/// plus `noise_px` Gaussian noise, then a fraction of them moved anywhere in the image.
fn outlier_variants(
    case: &Case,
    fractions: &[u32],
    points: usize,
    noise_px: f64,
    seed: u64,
) -> Vec<Case> {
    let camera_from_world = case.truth.inverse();
    let errors = vision::reprojection_errors(
        &camera_from_world,
        &case.intrinsics,
        &case.points_in_world,
        &case.uv_in_image,
    );
    let mut good: Vec<Point3<f64>> = case
        .points_in_world
        .iter()
        .zip(&errors)
        .filter(|(_, e)| **e <= 1.0)
        .map(|(p, _)| *p)
        .collect();
    let mut rng = Rng::new(seed);
    shuffle(&mut good, &mut rng);
    good.truncate(points);
    let [w, h] = case.image_size;
    fractions
        .iter()
        .map(|&percent| {
            let mut rng = Rng::new(seed ^ (u64::from(percent) << 32));
            let mut order: Vec<usize> = (0..good.len()).collect();
            shuffle(&mut order, &mut rng);
            let outliers = (good.len() as f64 * f64::from(percent) / 100.0).round() as usize;
            let mut is_outlier = vec![false; good.len()];
            for &i in &order[..outliers] {
                is_outlier[i] = true;
            }
            let uv = good
                .iter()
                .zip(&is_outlier)
                .map(|(p, &out)| {
                    if out {
                        Point2::new(
                            rng.range(-0.5, w as f64 - 0.5),
                            rng.range(-0.5, h as f64 - 0.5),
                        )
                    } else {
                        let exact = case
                            .intrinsics
                            .project(&camera_from_world.point_in_camera(p))
                            .expect("in front of the camera");
                        Point2::new(
                            exact.x + noise_px * rng.normal(),
                            exact.y + noise_px * rng.normal(),
                        )
                    }
                })
                .collect();
            Case {
                name: format!("{}-out{percent}", case.name),
                group: format!("synthetic-out{percent}"),
                image_size: case.image_size,
                intrinsics: case.intrinsics,
                truth: case.truth,
                uv_in_image: uv,
                points_in_world: good.clone(),
                is_outlier: Some(is_outlier),
                meta: json!({"from": case.name, "outlier_percent": percent, "noise_px": noise_px, "seed": seed}),
            }
        })
        .collect()
}

/// Fisher-Yates, seeded.
fn shuffle<T>(items: &mut [T], rng: &mut Rng) {
    for i in (1..items.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        items.swap(i, j);
    }
}

/// `correspondences`: the dump compare.py reads (see the module doc).
async fn correspondences(args: &[String]) -> anyhow::Result<serde_json::Value> {
    let out = PathBuf::from(
        arg_str(args, "--out")
            .ok_or_else(|| anyhow::anyhow!("correspondences needs --out FILE"))?,
    );
    let repeat = arg(args, "--repeat", 5).max(1);
    let threads = arg(args, "--threads", 2);
    let config = localize_config();
    let work = tempfile::tempdir()?;
    let mut cases = Vec::new();
    let source;
    if flag(args, "--synthetic") {
        let frames = arg(args, "--frames", 60);
        let queries = arg(args, "--queries", 20);
        let points = arg(args, "--variant-points", 1000);
        let noise_px = arg_f64(args, "--noise-px", 1.0);
        let fractions: Vec<u32> = arg_str(args, "--fractions")
            .unwrap_or("0,30,60,80,90")
            .split(',')
            .map(|f| f.trim().parse())
            .collect::<Result<_, _>>()
            .map_err(|e| anyhow::anyhow!("--fractions: percentages, comma-separated: {e}"))?;
        let room = BoxRoom::standard(5);
        let data = work.path().join("set");
        synthetic_keyframes(&room, &data, frames)?;
        let (pool, _) = imported(work.path(), "box", &data, threads).await?;
        let index = IndexCache::default()
            .get(&pool, "box")
            .await?
            .expect("index");
        let mut variants = Vec::new();
        for (i, q) in synthetic_queries(&room, queries)?.into_iter().enumerate() {
            let name = format!("synthetic-q{i:03}");
            let query = PhotoQuery {
                name: &name,
                group: "synthetic",
                bytes: &q.jpeg,
                given: PHOTO_K,
                truth: q.truth,
                prior: q.prior,
            };
            let case = photo_case(&index, &query, &config)?;
            variants.extend(outlier_variants(
                &case,
                &fractions,
                points,
                noise_px,
                1000 + i as u64,
            ));
            cases.push(case);
        }
        cases.extend(variants);
        source = json!({"synthetic": {"room_seed": 5, "keyframes": frames, "queries": queries, "photo_seed": 77,
                                      "variant_points": points, "noise_px": noise_px, "outlier_percent": fractions}});
    } else {
        let usage = "correspondences KEYFRAMES_DIR QUERIES_DIR --out FILE";
        let (keyframes, query_dir) = dataset_pair(args, usage)?;
        let prior_m = arg_f64(args, "--prior-m", 1.0);
        let prior_deg = arg_f64(args, "--prior-deg", 20.0);
        let group = arg_str(args, "--group").unwrap_or("queries").to_string();
        let (pool, _) = imported(work.path(), "q", &keyframes, threads).await?;
        let index = IndexCache::default().get(&pool, "q").await?.expect("index");
        let set =
            bimloc::keyframes::open(&query_dir).map_err(|e| anyhow::anyhow!(e.to_string()))?;
        // The same priors as the `queries` mode.
        let mut rng = Rng::new(7);
        for frame in set.frames.iter().step_by(arg(args, "--stride", 1).max(1)) {
            let prior = perturb(&frame.world_from_camera, &mut rng, prior_m, prior_deg);
            let bytes = std::fs::read(&frame.rgb)?;
            let query = PhotoQuery {
                name: &frame.name,
                group: &group,
                bytes: &bytes,
                given: frame.intrinsics,
                truth: frame.world_from_camera,
                prior,
            };
            cases.push(photo_case(&index, &query, &config)?);
        }
        source = json!({"keyframes": keyframes, "queries": query_dir,
                        "prior": {"max_m": prior_m, "max_deg": prior_deg, "seed": 7}});
    }
    let cases_json = cases
        .iter()
        .map(|c| case_json(c, &config, repeat))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut groups: std::collections::BTreeMap<String, (usize, usize, usize)> = Default::default();
    for c in &cases_json {
        let g = groups
            .entry(c["group"].as_str().unwrap_or("").to_string())
            .or_default();
        g.0 += 1;
        g.1 += usize::from(c["ours"]["solved"] == true);
        g.2 += usize::from(c["meta"]["service"]["reproduced"] == false);
    }
    let dump = json!({
        "format": "bimloc-pnp-correspondences", "version": 1,
        "conventions": "uv_in_image: pixels of the image PnP sees (the photo after resampling), OpenCV convention (pixel centres at integers, origin top-left); point_in_world: metres; intrinsics: pinhole, no distortion, of that image; poses: world_from_camera as row-major 4x4 (camera axes +x right, +y down, +z forward); PnP solvers return camera_from_world, its inverse",
        "source": source,
        "localize_config": config,
        "repeat": repeat,
        "machine_at_end": machine(),
        "cases": cases_json,
    });
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(&out, serde_json::to_vec(&dump)?)?;
    Ok(json!({
        "benchmark": "correspondences", "out": out, "cases": cases_json.len(),
        "groups": groups.iter().map(|(k, (n, solved, mismatched))| (k.clone(), json!({"cases": n, "ours_solved": solved, "not_reproduced": mismatched}))).collect::<serde_json::Map<_, _>>(),
    }))
}

/// `floor`: each stage of one photo's way alone, medians over `--repeat` runs.
async fn floor(args: &[String]) -> anyhow::Result<serde_json::Value> {
    let started_on = machine();
    let repeat = arg(args, "--repeat", 50).max(1);
    let threads = arg(args, "--threads", 2);
    let config = localize_config();
    let work = tempfile::tempdir()?;
    let (pool, project, bytes, given, truth, prior, source) = if flag(args, "--synthetic") {
        let frames = arg(args, "--frames", 60);
        let room = BoxRoom::standard(5);
        let data = work.path().join("set");
        synthetic_keyframes(&room, &data, frames)?;
        let (pool, _) = imported(work.path(), "box", &data, threads).await?;
        let q = synthetic_queries(&room, 1)?.remove(0);
        let source = json!({"synthetic": {"room_seed": 5, "keyframes": frames, "photo_seed": 77}});
        (pool, "box", q.jpeg, PHOTO_K, q.truth, q.prior, source)
    } else {
        let usage = "floor KEYFRAMES_DIR QUERIES_DIR [--query N]";
        let (keyframes, query_dir) = dataset_pair(args, usage)?;
        let (pool, _) = imported(work.path(), "q", &keyframes, threads).await?;
        let set =
            bimloc::keyframes::open(&query_dir).map_err(|e| anyhow::anyhow!(e.to_string()))?;
        let i = arg(args, "--query", 0);
        let frame = set
            .frames
            .get(i)
            .ok_or_else(|| anyhow::anyhow!("the query set has {} photos", set.frames.len()))?;
        let (prior_m, prior_deg) = (
            arg_f64(args, "--prior-m", 1.0),
            arg_f64(args, "--prior-deg", 20.0),
        );
        let prior = perturb(
            &frame.world_from_camera,
            &mut Rng::new(7),
            prior_m,
            prior_deg,
        );
        let source = json!({"keyframes": keyframes, "queries": query_dir, "photo": frame.name,
                            "prior": {"max_m": prior_m, "max_deg": prior_deg, "seed": 7}});
        (
            pool,
            "q",
            std::fs::read(&frame.rgb)?,
            frame.intrinsics,
            frame.world_from_camera,
            prior,
            source,
        )
    };
    let index = IndexCache::default()
        .get(&pool, project)
        .await?
        .expect("index");
    let mut stages = serde_json::Map::new();

    let (times, photo) = timed(repeat, || {
        Ok(localize::photo::decode(&bytes, Some(given), 80_000_000)?)
    })?;
    stages.insert("decode".into(), stats(&times));
    let mut floor_ms = 0.0;
    if let Some(model) = arg_str(args, "--model") {
        bimloc::posenet::init_runtime(None)?;
        let net = bimloc::posenet::PoseNet::load(&std::fs::read(model)?, 1)?;
        let (mut pre, mut inference) = (Vec::new(), Vec::new());
        let (times, _) = timed(repeat, || {
            let (pose, t) = net.predict(&photo.rgb)?;
            pre.push(t.preprocess_ms);
            inference.push(t.inference_ms);
            Ok(pose)
        })?;
        // The warm-up run is the first of each.
        let info = net.info();
        stages.insert("posenet_preprocess".into(), stats(&pre[1..]));
        stages.insert("posenet_inference".into(), stats(&inference[1..]));
        stages.insert("posenet_predict".into(), stats(&times));
        stages.insert(
            "posenet_model".into(),
            json!({"file": model, "input": [info.input_width, info.input_height], "intra_threads": 1}),
        );
        floor_ms += percentile(&mut times.clone(), 0.5);
    }
    let (answer, _) = service_answer(&index, &bytes, given, prior, &config)?;
    let chosen = candidates(&index, &answer);
    let (times, (gray, _, _)) = timed(repeat, || {
        Ok(localize::resampled_gray(&index, &photo, &config))
    })?;
    stages.insert("resample_gray".into(), stats(&times));
    floor_ms += percentile(&mut times.clone(), 0.5);
    let (times, _) = timed(repeat, || {
        Ok(index
            .feature_config
            .extract(&gray, Some(config.max_features))?)
    })?;
    stages.insert(index.kind().as_str().into(), stats(&times));
    floor_ms += percentile(&mut times.clone(), 0.5);
    // The photo's description as the service makes it (natively at `sift_native_scale` times
    // the keyframes' focal length where the photo has those pixels, else the resampled image's
    // above).
    let (times, features) = timed(repeat, || {
        Ok(PhotoFeatures::extract(&index, &photo, &config)?)
    })?;
    stages.insert("photo_features".into(), stats(&times));
    let (times, full) = timed(repeat, || {
        Ok(
            PhotoFeatures::extract_full_resolution(&index, &photo, &features, &config)
                .transpose()?,
        )
    })?;
    stages.insert("features_full_resolution".into(), stats(&times));
    // Fresh candidates each run: the service prepares and matches them once per request.
    let (times, pooled) = timed(repeat, || {
        first_correspondences(&features, &fresh(&chosen), &config, true)
    })?;
    stages.insert("matching".into(), stats(&times));
    floor_ms += percentile(&mut times.clone(), 0.5);
    let (times, _) = timed(repeat, || {
        first_correspondences(&features, &fresh(&chosen), &config, false)
    })?;
    stages.insert("matching_one_thread".into(), stats(&times));
    // The solve stage: PnP, guided re-matching and the checks, as the service runs them (the
    // first matching's candidates, whose descriptors it has prepared, as in the service; the
    // keyframes guided re-matching adds are prepared in the first run only).
    let (times, solved) = timed(repeat, || {
        Ok(localize::solve::solve(
            &index,
            &features,
            || full.as_ref(),
            chosen.clone(),
            pooled.clone(),
            &config,
        ))
    })?;
    stages.insert("solve".into(), stats(&times));
    floor_ms += percentile(&mut times.clone(), 0.5);
    let pnp = match &solved.pose {
        Some(estimate) => {
            json!({"solved": true, "inliers": solved.inliers, "guided_rounds": solved.guided_rounds,
                   "pnp_ms": solved.pnp_ms, "guided_ms": solved.guided_ms,
                   "error_m": estimate.distance_to(&truth), "error_deg": estimate.angle_to_deg(&truth)})
        }
        None => json!({"solved": false, "reason": solved.reason}),
    };
    let name = arg_str(args, "--name").unwrap_or(if flag(args, "--synthetic") {
        "synthetic"
    } else {
        "dataset"
    });
    let report = json!({
        "benchmark": "floor", "name": name, "source": source, "repeat": repeat,
        "machine_at_start": started_on, "machine_at_end": machine(),
        "photo": {"size": photo.rgb.dimensions(), "resampled_to": [features.width, features.height],
                  "feature_kind": index.kind(), "features": features.features.len(),
                  "keyframes_matched": chosen.len(),
                  "correspondences": pooled.len(), "pnp": pnp},
        "rayon_threads": rayon::current_num_threads(),
        "stages_ms": stages,
        "floor_ms": floor_ms,
        "floor_note": "sum of the medians of posenet_predict (when --model), resample_gray, features (orb or sift), matching and solve (PnP + guided re-matching); decode and choosing the keyframes excluded",
    });
    if let Some(out) = arg_str(args, "--out") {
        let out = Path::new(out);
        if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        std::fs::write(out, serde_json::to_vec_pretty(&report)?)?;
    }
    Ok(report)
}

/// FNV-1a over the keypoints' positions, sizes and angles and the descriptors' bytes: equal
/// digests before and after a change to the description mean the same features, to the bit.
fn features_digest(f: &vision::Features) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
        }
    };
    for k in &f.keypoints {
        for v in [k.uv_in_image[0], k.uv_in_image[1], k.size, k.angle] {
            eat(&v.to_le_bytes());
        }
    }
    match &f.descriptors {
        vision::Descriptors::Sift(d) => d.iter().for_each(|d| eat(d)),
        vision::Descriptors::Orb(d) => d.iter().for_each(|d| eat(d)),
    }
    format!("{h:016x}")
}

/// The photo's SIFT description alone, repeated: natively at the photo's own pixels (what the
/// service did for a photo with twice the keyframes' focal length before `sift_native_scale`
/// became 1.5; resample the photo to 0.75 first for today's) and by OpenCV on the photo halved
/// (what the peer does), with as many features as each keeps. For profiling the stage
/// (`perf record ... bench features PHOTO`) without an import in the samples.
fn features(args: &[String]) -> anyhow::Result<serde_json::Value> {
    let started_on = machine();
    let path = args
        .get(1)
        .ok_or_else(|| anyhow::anyhow!("features PHOTO [--repeat N] [--only native|opencv]"))?;
    let repeat = arg(args, "--repeat", 50).max(1);
    let only = arg_str(args, "--only");
    let gray = vision::to_gray(&image::open(path)?.to_rgb8());
    let (w, h) = gray.dimensions();
    let half = image::imageops::resize(&gray, w / 2, h / 2, image::imageops::FilterType::Triangle);
    let mut config = vision::SiftConfig::default();
    let mut stages = serde_json::Map::new();
    if only != Some("opencv") {
        // As many as the service keeps (BIMLOC_* settings apply, as for the other benchmarks).
        config.max_features = correspondences::native_max_features(&localize_config());
        let (times, f) = timed(repeat, || Ok(vision::extract_sift_native(&gray, &config)?))?;
        stages.insert(
            "native".into(),
            json!({"ms": stats(&times), "features": f.len(), "image": [w, h],
                   "digest": features_digest(&f)}),
        );
    }
    if only != Some("native") {
        // The peer's 2000.
        config.max_features = arg(args, "--opencv-features", 2000);
        let (times, f) = timed(repeat, || Ok(vision::extract_sift(&half, &config)?))?;
        stages.insert(
            "opencv_halved".into(),
            json!({"ms": stats(&times), "features": f.len(), "image": [w / 2, h / 2]}),
        );
    }
    Ok(
        json!({"benchmark": "features", "photo": path, "repeat": repeat,
              "rayon_threads": rayon::current_num_threads(),
              "machine_at_start": started_on, "machine_at_end": machine(), "stages": stages}),
    )
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let report = match args.first().map(String::as_str) {
        Some("synthetic") => synthetic(&args).await?,
        Some("queries") => queries(&args).await?,
        Some("diagnose") => diagnose(&args).await?,
        Some("probe") => probe(&args).await?,
        Some("correspondences") => correspondences(&args).await?,
        Some("floor") => floor(&args).await?,
        Some("places") => places(&args).await?,
        Some("features") => features(&args)?,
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
            "usage: bench synthetic [--frames N] [--queries N] [--threads N] | bench import DIR [--threads N] [--repeat N] | bench queries KEYFRAMES QUERIES [--prior-m M] [--prior-deg D] | bench correspondences (KEYFRAMES QUERIES | --synthetic) --out FILE | bench floor (KEYFRAMES QUERIES | --synthetic) [--model FILE] [--out FILE] | bench places KEYFRAMES QUERIES | bench features PHOTO [--repeat N] [--only native|opencv]"
        ),
    };
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
