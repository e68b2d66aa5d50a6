//! Seeded synthetic ground truth for the keyframe database: a textured box room rendered with
//! exact depth -> dataset v1 on disk -> import into a real SQLite file -> every stored
//! `point_in_world` reprojects into its keyframe within 0.5 px and lies on the room's walls
//! within a few millimetres.

use std::sync::Arc;

use bimloc::geometry::{Intrinsics, Point3};
use bimloc::keyframes::import::{self, ImportOptions};
use bimloc::store;
use bimloc::synthetic::{BoxRoom, ring_keyframes, write_dataset};

/// Distance from a point to the nearest face of the room, metres.
fn distance_to_walls(room: &BoxRoom, p: &Point3<f64>) -> f64 {
    (0..3)
        .flat_map(|a| [(p[a] - room.min[a]).abs(), (p[a] - room.max[a]).abs()])
        .fold(f64::INFINITY, f64::min)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stored_points_reproject_and_lie_on_the_walls() {
    let dir = tempfile::tempdir().unwrap();
    let room = BoxRoom::standard(42);
    let (width, height) = (320, 240);
    let k = Intrinsics {
        fx: 260.0,
        fy: 260.0,
        cx: 159.5,
        cy: 119.5,
    };
    let frames = ring_keyframes(&room, 4, 3, k);
    let data = dir.path().join("set");
    write_dataset(&data, &room, &frames, width, height, "keyframes").unwrap();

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
    .unwrap()
    .unwrap();
    // ORB: the test's thresholds (>= 300 lifted features per 320x240 keyframe) are ORB's.
    let options = ImportOptions {
        features: bimloc::keyframes::FeatureConfig::of_kind(bimloc::vision::FeatureKind::Orb),
        ..ImportOptions::default()
    };
    let prepared = import::prepare(&data, dir.path(), &options).unwrap();
    let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
    let seen_c = seen.clone();
    let progress: import::ProgressFn =
        Arc::new(move |phase, done, total| seen_c.lock().unwrap().push((phase, done, total)));
    let summary = import::run(&pool, "box", prepared, &options, progress)
        .await
        .unwrap();
    assert_eq!(summary.keyframes, 12);
    let seen = seen.lock().unwrap().clone();
    assert_eq!(seen.first(), Some(&("extracting_features", 0, 12)));
    assert!(seen.contains(&("extracting_features", 12, 12)));

    let set = store::keyframes::active_set_id(&pool, "box")
        .await
        .unwrap()
        .unwrap();
    let keyframes = store::keyframes::load_features(&pool, &set, options.features.kind)
        .await
        .unwrap();
    assert_eq!(keyframes.len(), 12);
    let mut worst_px: f64 = 0.0;
    let mut worst_m: f64 = 0.0;
    for kf in &keyframes {
        assert!(
            kf.features.len() >= 300,
            "keyframe {} has only {} lifted features",
            kf.name,
            kf.features.len()
        );
        let camera_from_world = kf.world_from_camera.inverse();
        for (keypoint, point_in_world) in kf
            .features
            .keypoints
            .iter()
            .zip(&kf.features.points_in_world)
        {
            let uv = kf
                .intrinsics
                .project(&camera_from_world.point_in_camera(point_in_world))
                .unwrap();
            let du = uv.x - keypoint.uv_in_image[0] as f64;
            let dv = uv.y - keypoint.uv_in_image[1] as f64;
            worst_px = worst_px.max((du * du + dv * dv).sqrt());
            worst_m = worst_m.max(distance_to_walls(&room, point_in_world));
        }
    }
    assert!(worst_px < 0.5, "worst reprojection {worst_px} px");
    // png16 quantises depth to 1 mm; interpolation across a room corner adds a little.
    assert!(worst_m < 0.005, "worst distance to the walls {worst_m} m");
}
