//! Keyframes from a capture of the real building (a phone's or a scanner's RGB-D frames with
//! poses registered to the BIM's coordinates): depth smaller than the image, noisy, with holes,
//! its noise declared as `depth.sigma_m`. Imported as the project's set over HTTP, such a capture
//! localizes photos whose surfaces the BIM's renders do not show.

mod support;

use bimloc::geometry::{Intrinsics, Point3, WorldFromCamera};
use bimloc::synthetic::{BoxRoom, Rng, ring_keyframes, write_dataset};
use serde_json::{Value, json};
use support::{BOX_KEYFRAME_K as KEYFRAME_K, BOX_PHOTO_K as PHOTO_K};
use support::{TestServer, expect_error, expect_json};

/// The capture's depth: 128x96 beside its 320x240 colour (a phone's 2.5x), 1 cm of noise, 5 % of
/// the pixels lost in 3x3 blobs.
const DEPTH_W: u32 = 128;
const DEPTH_H: u32 = 96;
const SIGMA_M: f64 = 0.01;

fn png(room: &BoxRoom, pose: &WorldFromCamera) -> Vec<u8> {
    let r = room.render(pose, &PHOTO_K, 640, 480, 2);
    let mut bytes = Vec::new();
    image::RgbImage::from_raw(640, 480, r.rgb)
        .unwrap()
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
    bytes
}

/// A capture of `room` at 6 positions x 8 directions (not the renders' ring): colour as the room
/// looks, depth as a phone measures it. `declare_sigma` writes `depth.sigma_m` into the manifest.
fn capture(dir: &std::path::Path, room: &BoxRoom, declare_sigma: bool) {
    let frames = ring_keyframes(room, 6, 8, KEYFRAME_K);
    write_dataset(dir, room, &frames, 320, 240, "keyframes").unwrap();
    let s = DEPTH_W as f64 / 320.0;
    let depth_k = Intrinsics {
        fx: KEYFRAME_K.fx * s,
        fy: KEYFRAME_K.fy * s,
        cx: (KEYFRAME_K.cx + 0.5) * s - 0.5,
        cy: (KEYFRAME_K.cy + 0.5) * s - 0.5,
    };
    let mut rng = Rng::new(2026);
    for frame in &frames {
        let exact = room.render(&frame.world_from_camera, &depth_k, DEPTH_W, DEPTH_H, 1);
        let mut mm: Vec<u16> = exact
            .depth_m
            .iter()
            .map(|&d| ((d as f64 + SIGMA_M * rng.normal()) * 1000.0).round() as u16)
            .collect();
        for _ in 0..(DEPTH_W * DEPTH_H) as usize * 5 / 100 / 9 {
            let (u, v) = (
                rng.range(0.0, DEPTH_W as f64 - 3.0) as usize,
                rng.range(0.0, DEPTH_H as f64 - 3.0) as usize,
            );
            for dv in 0..3 {
                for du in 0..3 {
                    mm[(v + dv) * DEPTH_W as usize + u + du] = 0;
                }
            }
        }
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(DEPTH_W, DEPTH_H, mm)
            .unwrap()
            .save(dir.join("depth").join(format!("{}.png", frame.name)))
            .unwrap();
    }
    let path = dir.join("manifest.json");
    let mut manifest: Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    if declare_sigma {
        manifest["depth"]["sigma_m"] = json!(SIGMA_M);
    }
    manifest["source"] = json!({"capture": "synthetic phone: 128x96 depth, 1 cm noise, holes"});
    std::fs::write(&path, serde_json::to_vec_pretty(&manifest).unwrap()).unwrap();
}

fn nudged(pose: &WorldFromCamera) -> WorldFromCamera {
    WorldFromCamera::new(
        pose.position() + nalgebra::Vector3::new(0.3, -0.2, 0.1),
        pose.orientation()
            * nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::y_axis(), 0.08),
    )
}

/// Position (metres) and rotation (degrees) errors of an answer's pose.
fn errors(answer: &Value, truth: &WorldFromCamera) -> (f64, f64) {
    let pose: bimloc::store::keyframes::PoseJson =
        serde_json::from_value(answer["pose"].clone()).unwrap();
    let pose = pose.to_pose();
    let dp = (pose.position() - truth.position()).norm();
    let dr = pose
        .orientation()
        .angle_to(&truth.orientation())
        .to_degrees();
    (dp, dr)
}

/// The renders' textures are not the building's: photos of it do not refine against them. A
/// capture of the building (sensor depth, declared) refines them within 5 cm / 1 deg; the same
/// capture read as if its depth were rendered keeps a fraction of the points.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_capture_of_the_building_localizes_photos_that_its_renders_cannot() {
    let server = TestServer::start().await;
    server.create_project("box").await;
    let rendered = BoxRoom::standard(31);
    let real = rendered.with_faces_of(&BoxRoom::standard(977), &[0, 1, 2, 3, 4, 5]);
    let photos = [
        BoxRoom::look(Point3::new(3.2, 2.4, 1.5), -0.1, -0.05, 0.0),
        BoxRoom::look(Point3::new(2.5, 1.8, 1.4), 2.0, 0.05, 0.0),
        BoxRoom::look(Point3::new(3.6, 2.2, 1.7), 3.6, -0.1, 0.0),
        BoxRoom::look(Point3::new(2.9, 2.0, 1.5), 4.8, 0.0, 0.05),
    ];
    let work = tempfile::tempdir().unwrap();

    let renders = work.path().join("renders");
    support::write_box_renders(&renders, &rendered);
    let job = support::import_dir(&server, "box", &renders, None).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    for truth in &photos {
        let answer = localize(&server, &real, truth).await;
        assert_eq!(
            answer["refined"], false,
            "the building's textures must not match its renders: {answer}"
        );
    }

    // The capture, its depth read as if rendered: the exact depth tests refuse most of it.
    let undeclared = work.path().join("undeclared");
    capture(&undeclared, &real, false);
    let job = support::import_dir(&server, "box", &undeclared, None).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let undeclared_median = job["result"]["features_median"].as_u64().unwrap();

    let declared = work.path().join("capture");
    capture(&declared, &real, true);
    let job = support::import_dir(&server, "box", &declared, None).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["result"]["keyframes"], 48, "{job}");
    let declared_median = job["result"]["features_median"].as_u64().unwrap();
    assert!(
        declared_median >= 100 && declared_median >= 4 * undeclared_median,
        "lifted features per keyframe: {declared_median} with sigma_m, {undeclared_median} without"
    );

    for truth in &photos {
        let answer = localize(&server, &real, truth).await;
        assert_eq!(answer["refined"], true, "{answer}");
        let (dp, dr) = errors(&answer, truth);
        assert!(dp < 0.05 && dr < 1.0, "{dp} m, {dr} deg: {answer}");
    }
}

/// Did a keyframe whose name starts with `prefix` give inliers to `answer`?
fn gave_inliers(answer: &Value, prefix: &str) -> bool {
    answer["keyframes"].as_array().unwrap().iter().any(|k| {
        k["name"].as_str().unwrap().starts_with(prefix) && k["inliers"].as_u64().unwrap_or(0) > 0
    })
}

async fn localize(server: &TestServer, room: &BoxRoom, truth: &WorldFromCamera) -> Value {
    expect_json(
        support::localize_photo(
            server,
            "box",
            png(room, truth),
            &PHOTO_K,
            &nudged(truth),
            json!({}),
            "test-admin-token",
        )
        .await,
        200,
    )
    .await
}

/// A capture appended to the renders (`mode` `append`): one set with both, the renders' photos
/// and the building's refine; appending is refused with a clear 409 when there is no set, when
/// a name is taken, or when another feature kind is asked for; a failed append changes nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_capture_appended_to_the_renders_keeps_both() {
    let server = TestServer::start().await;
    server.create_project("box").await;
    let rendered = BoxRoom::standard(31);
    let real = rendered.with_faces_of(&BoxRoom::standard(977), &[0, 1, 2, 3, 4, 5]);
    let work = tempfile::tempdir().unwrap();
    let renders = work.path().join("renders");
    support::write_box_renders(&renders, &rendered);
    let captured = work.path().join("capture");
    capture(&captured, &real, true);
    // The capture's frames are named cap_* (the renders' are kf_*).
    let poses = std::fs::read_to_string(captured.join("poses.csv")).unwrap();
    std::fs::write(captured.join("poses.csv"), poses.replace("kf_", "cap_")).unwrap();
    for folder in ["rgb", "depth"] {
        for entry in std::fs::read_dir(captured.join(folder)).unwrap() {
            let path = entry.unwrap().path();
            let name = path
                .file_name()
                .unwrap()
                .to_str()
                .unwrap()
                .replace("kf_", "cap_");
            std::fs::rename(&path, captured.join(folder).join(name)).unwrap();
        }
    }

    let append = [("mode", "append")];
    let body = expect_error(
        support::post_dataset(&server, "box", &captured, &append).await,
        409,
        "no_keyframe_set",
    )
    .await;
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("import one first")
    );
    expect_error(
        support::post_dataset(&server, "box", &captured, &[("mode", "merge")]).await,
        400,
        "invalid_field",
    )
    .await;

    let job = support::import_dir(&server, "box", &renders, None).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let set_id = job["result"]["keyframe_set"].clone();
    let kind = job["result"]["feature_kind"].as_str().unwrap().to_string();
    let other = if kind == "sift" { "orb" } else { "sift" };
    expect_error(
        support::post_dataset(
            &server,
            "box",
            &captured,
            &[("mode", "append"), ("features", other)],
        )
        .await,
        409,
        "feature_kind_mismatch",
    )
    .await;
    // The renders again, appended: every name is taken.
    expect_error(
        support::post_dataset(&server, "box", &renders, &append).await,
        409,
        "keyframe_name_taken",
    )
    .await;

    let job = support::import_dir_with(&server, "box", &captured, &append).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let result = &job["result"];
    assert_eq!(result["mode"], "append", "{job}");
    assert_eq!(result["keyframe_set"], set_id, "{job}");
    assert_eq!(result["feature_kind"], kind.as_str(), "{job}");
    assert_eq!(
        (
            result["keyframes"].as_u64(),
            result["set_keyframes"].as_u64()
        ),
        (Some(48), Some(96)),
        "{job}"
    );
    let listed = server
        .get_json("/v1/projects/box/keyframes?limit=1000", 200)
        .await;
    assert_eq!(listed["keyframes"].as_array().unwrap().len(), 96);

    let in_the_building = BoxRoom::look(Point3::new(3.2, 2.4, 1.5), -0.1, -0.05, 0.0);
    let answer = localize(&server, &real, &in_the_building).await;
    assert_eq!(answer["refined"], true, "{answer}");
    let (dp, dr) = errors(&answer, &in_the_building);
    assert!(dp < 0.05 && dr < 1.0, "{dp} m, {dr} deg: {answer}");
    assert!(
        gave_inliers(&answer, "cap_"),
        "the capture gave the inliers: {answer}"
    );
    // The renders are still there for what looks like them.
    let as_rendered = BoxRoom::look(Point3::new(2.5, 1.8, 1.4), 2.0, 0.05, 0.0);
    let answer = localize(&server, &rendered, &as_rendered).await;
    assert_eq!(answer["refined"], true, "{answer}");

    // Appending the capture twice: refused, and the set keeps its 96.
    expect_error(
        support::post_dataset(&server, "box", &captured, &append).await,
        409,
        "keyframe_name_taken",
    )
    .await;
    let listed = server
        .get_json("/v1/projects/box/keyframes?limit=1000", 200)
        .await;
    assert_eq!(listed["keyframes"].as_array().unwrap().len(), 96);
}

/// Posed photos without depth (a phone's AR session registered to the BIM, no depth sensor)
/// over HTTP: refused as a set of their own (422 `depth_missing`) and appended to a set without a
/// mesh (409 `no_mesh`); appended to a set with its mesh, each takes its depth from the mesh at its
/// pose, and photos of the building that the renders cannot localize refine through them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn posed_photos_without_depth_take_it_from_the_mesh() {
    let server = TestServer::start().await;
    server.create_project("box").await;
    let rendered = BoxRoom::standard(31);
    let real = rendered.with_faces_of(&BoxRoom::standard(977), &[0, 1, 2, 3, 4, 5]);
    let work = tempfile::tempdir().unwrap();
    let photos = work.path().join("photos");
    support::write_posed_photos(&photos, &real);
    let append = [("mode", "append")];

    let body = expect_error(
        support::post_dataset(&server, "box", &photos, &[]).await,
        422,
        "depth_missing",
    )
    .await;
    assert!(
        body["error"]["message"].as_str().unwrap().contains("mesh"),
        "{body}"
    );
    let plain = work.path().join("plain");
    support::write_box_renders(&plain, &rendered);
    let job = support::import_dir(&server, "box", &plain, None).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    expect_error(
        support::post_dataset(&server, "box", &photos, &append).await,
        409,
        "no_mesh",
    )
    .await;

    let renders = work.path().join("renders");
    support::write_box_renders(&renders, &rendered);
    rendered.write_mesh(&renders).unwrap();
    let job = support::import_dir(&server, "box", &renders, None).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let in_the_building = [
        BoxRoom::look(Point3::new(3.2, 2.4, 1.5), -0.1, -0.05, 0.0),
        BoxRoom::look(Point3::new(2.5, 1.8, 1.4), 2.0, 0.05, 0.0),
        BoxRoom::look(Point3::new(3.6, 2.2, 1.7), 3.6, -0.1, 0.0),
    ];
    let answer = localize(&server, &real, &in_the_building[0]).await;
    assert_eq!(answer["refined"], false, "{answer}");

    let job = support::import_dir_with(&server, "box", &photos, &append).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let result = &job["result"];
    assert_eq!(result["mode"], "append", "{job}");
    assert_eq!(result["depth_from_mesh"], 48, "{job}");
    assert_eq!(
        (
            result["keyframes"].as_u64(),
            result["set_keyframes"].as_u64()
        ),
        (Some(48), Some(96)),
        "{job}"
    );
    for truth in &in_the_building {
        let answer = localize(&server, &real, truth).await;
        assert_eq!(answer["refined"], true, "{answer}");
        let (dp, dr) = errors(&answer, truth);
        assert!(dp < 0.05 && dr < 1.0, "{dp} m, {dr} deg: {answer}");
        assert!(
            gave_inliers(&answer, "photo_"),
            "the posed photos gave the inliers: {answer}"
        );
    }
}
