//! Seeded synthetic ground truth for the refinement: keyframes of a textured box room are
//! imported; query photos are rendered at poses between the keyframes (other positions, yaw,
//! pitch, roll, and other intrinsics and resolution), with a prior perturbed by up to 1 m and
//! 20 degrees. At least 95 % of the queries must refine to within 5 cm and 1 degree, with each
//! feature kind (ORB and RootSIFT), guided re-matching included.

use bimloc::geometry::{Intrinsics, Point3};
use bimloc::keyframes::import::{self, ImportOptions};
use bimloc::localize::{self, IndexCache, LocalizeConfig, Options, Request};
use bimloc::store;
use bimloc::synthetic::{BoxRoom, Rng, perturb, ring_keyframes, write_dataset};
use bimloc::vision::FeatureKind;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn orb_refined_poses_are_within_5_cm_and_1_degree() {
    refined_poses_are_within_5_cm_and_1_degree(FeatureKind::Orb).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sift_refined_poses_are_within_5_cm_and_1_degree() {
    refined_poses_are_within_5_cm_and_1_degree(FeatureKind::Sift).await;
}

async fn refined_poses_are_within_5_cm_and_1_degree(kind: FeatureKind) {
    let dir = tempfile::tempdir().unwrap();
    let room = BoxRoom::standard(11);
    let keyframe_k = Intrinsics {
        fx: 260.0,
        fy: 260.0,
        cx: 159.5,
        cy: 119.5,
    };
    let frames = ring_keyframes(&room, 8, 6, keyframe_k);
    write_dataset(
        &dir.path().join("set"),
        &room,
        &frames,
        320,
        240,
        "keyframes",
    )
    .unwrap();
    let pool = store::open(&dir.path().join("bimloc.db").into())
        .await
        .unwrap();
    store::projects::create(
        &pool,
        &store::projects::NewProject {
            id: "box",
            name: "Box",
            description: "",
        },
    )
    .await
    .unwrap();
    import::import_path(
        &pool,
        "box",
        &dir.path().join("set"),
        dir.path(),
        &ImportOptions {
            features: bimloc::keyframes::FeatureConfig::of_kind(kind),
            ..ImportOptions::default()
        },
    )
    .await
    .unwrap();
    let index = IndexCache::default()
        .get(&pool, "box")
        .await
        .unwrap()
        .unwrap();
    assert_eq!(index.kind(), kind);

    // Photos: 400x300 with a longer lens than the keyframes, at poses off the keyframe ring.
    let photo_k = Intrinsics {
        fx: 330.0,
        fy: 330.0,
        cx: 199.5,
        cy: 149.5,
    };
    let mut rng = Rng::new(2026);
    let queries = 40;
    let mut good = 0;
    let mut timings = Vec::new();
    let mut errors = Vec::new();
    for q in 0..queries {
        let position = Point3::new(
            rng.range(1.2, 4.8),
            rng.range(1.0, 3.0),
            rng.range(1.2, 1.9),
        );
        let truth = BoxRoom::look(
            position,
            rng.range(0.0, std::f64::consts::TAU),
            rng.range(-0.25, 0.25),
            rng.range(-0.1, 0.1),
        );
        let rendered = room.render(&truth, &photo_k, 400, 300, 2);
        let mut png = Vec::new();
        image::RgbImage::from_raw(400, 300, rendered.rgb)
            .unwrap()
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let prior = perturb(&truth, &mut rng, 1.0, 20.0);
        let request = Request {
            image: &png,
            intrinsics: Some(photo_k),
            prior: Some(prior),
            options: Options::default(),
            max_pixels: 50_000_000,
            model_sha256: None,
        };
        let (answer, _) =
            localize::localize(Some(&index), &request, None, &LocalizeConfig::default()).unwrap();
        assert_eq!(answer.feature_kind, Some(kind));
        let estimate = answer.pose.to_pose();
        let (dt, dr) = (estimate.distance_to(&truth), estimate.angle_to_deg(&truth));
        timings.push(answer.timings_ms.total);
        errors.push((q, answer.refined, answer.reason, answer.inliers, dt, dr));
        if answer.refined && dt <= 0.05 && dr <= 1.0 {
            good += 1;
        }
    }
    let mut dts: Vec<f64> = errors.iter().filter(|e| e.1).map(|e| e.4).collect();
    dts.sort_by(f64::total_cmp);
    let median = dts.get(dts.len() / 2).copied().unwrap_or(f64::NAN);
    timings.sort_by(f64::total_cmp);
    eprintln!(
        "median localize time {:.1} ms (test build)",
        timings[timings.len() / 2]
    );
    eprintln!(
        "{kind}: refined within 5 cm / 1 deg: {good}/{queries}; median translation error {:.4} m",
        median
    );
    for e in errors
        .iter()
        .filter(|e| !(e.1 && e.4 <= 0.05 && e.5 <= 1.0))
    {
        eprintln!(
            "  miss: query {} refined {} reason {:?} inliers {} error {:.3} m {:.2} deg",
            e.0, e.1, e.2, e.3, e.4, e.5
        );
    }
    assert!(
        good * 100 >= queries * 95,
        "{kind}: only {good} of {queries} queries within 5 cm and 1 degree"
    );
}
