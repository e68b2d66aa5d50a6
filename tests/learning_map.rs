//! The map that learns: the set's mesh imported with it, photos kept as keyframes with depth
//! ray-cast from the mesh, wrong poses refused, and a place that the renders cannot localize
//! refined once a photo of it was kept (over real HTTP).

mod support;

use bimloc::geometry::{Point3, WorldFromCamera};
use bimloc::keyframes::import::{self, ImportOptions};
use bimloc::localize::keep::{self, KeepConfig};
use bimloc::localize::{self, IndexCache, LocalizeConfig, Options, Request};
use bimloc::store::keyframes::PoseJson;
use bimloc::synthetic::BoxRoom;
use serde_json::{Value, json};
use support::{TestServer, expect_error, expect_json};

use support::BOX_PHOTO_K as PHOTO_K;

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

/// Distance from `p` to the nearest face of the box room.
fn off_surface(room: &BoxRoom, p: &Point3<f64>) -> f64 {
    (0..3)
        .flat_map(|a| [(p[a] - room.min[a]).abs(), (p[a] - room.max[a]).abs()])
        .fold(f64::INFINITY, f64::min)
}

/// The largest reprojection error (pixels, at `world_from_camera`) and distance from the room's
/// faces (metres) of a keyframe's lifted points.
fn worst_lift_errors(
    room: &BoxRoom,
    world_from_camera: &WorldFromCamera,
    intrinsics: &bimloc::geometry::Intrinsics,
    features: &bimloc::keyframes::KeyframeFeatures,
) -> (f64, f64) {
    let camera_from_world = world_from_camera.inverse();
    let (mut worst_px, mut worst_m) = (0.0f64, 0.0f64);
    for (k, p) in features.keypoints.iter().zip(&features.points_in_world) {
        let uv = intrinsics
            .project(&camera_from_world.point_in_camera(p))
            .unwrap();
        let e = ((uv.x - k.uv_in_image[0] as f64).powi(2)
            + (uv.y - k.uv_in_image[1] as f64).powi(2))
        .sqrt();
        worst_px = worst_px.max(e);
        worst_m = worst_m.max(off_surface(room, p));
    }
    (worst_px, worst_m)
}

/// The keyframe set of `room` (48 keyframes, 320x240) with its mesh, written to `dir`.
fn keyframe_set(dir: &std::path::Path, room: &BoxRoom, with_mesh: bool) {
    support::write_box_renders(dir, room);
    if with_mesh {
        room.write_mesh(dir).unwrap();
    }
}

async fn index_of(
    room: &BoxRoom,
    with_mesh: bool,
) -> (tempfile::TempDir, std::sync::Arc<localize::ProjectIndex>) {
    let dir = tempfile::tempdir().unwrap();
    keyframe_set(&dir.path().join("set"), room, with_mesh);
    let pool = support::database_with_project(dir.path(), "box").await;
    let summary = import::import_path(
        &pool,
        "box",
        &dir.path().join("set"),
        dir.path(),
        &ImportOptions::default(),
    )
    .await
    .unwrap();
    if with_mesh {
        let mesh = summary.mesh.expect("the import's mesh");
        assert_eq!(mesh.triangles, 12);
        assert!(mesh.depth_agreement > 0.99, "{mesh:?}");
    }
    let index = IndexCache::default()
        .get(&pool, "box")
        .await
        .unwrap()
        .unwrap();
    assert_eq!(index.raycaster.is_some(), with_mesh);
    (dir, index)
}

fn localize_with_prior(
    index: &localize::ProjectIndex,
    image: &[u8],
    prior: WorldFromCamera,
) -> (localize::Answer, localize::Photo) {
    let request = Request {
        image,
        intrinsics: Some(PHOTO_K),
        prior: Some(prior),
        options: Options::default(),
        max_pixels: 40_000_000,
        model_sha256: None,
    };
    localize::localize(Some(index), &request, None, &LocalizeConfig::default()).unwrap()
}

fn nudged(pose: &WorldFromCamera) -> WorldFromCamera {
    WorldFromCamera::new(
        pose.position() + nalgebra::Vector3::new(0.3, -0.2, 0.1),
        pose.orientation()
            * nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::y_axis(), 0.08),
    )
}

/// Posed photos without depth (a phone's AR session registered to the BIM, no depth sensor),
/// appended to a set with a mesh: each frame's depth is ray-cast at its pose, so every lifted
/// point lies on the room's surface and reprojects within 1 px at the frame's pose.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn posed_photos_appended_without_depth_lift_their_points_onto_the_mesh() {
    let room = BoxRoom::standard(21);
    let real = room.with_faces_of(&BoxRoom::standard(977), &[0, 1, 2, 3, 4, 5]);
    let dir = tempfile::tempdir().unwrap();
    keyframe_set(&dir.path().join("set"), &room, true);
    let pool = support::database_with_project(dir.path(), "box").await;
    let set = import::import_path(
        &pool,
        "box",
        &dir.path().join("set"),
        dir.path(),
        &ImportOptions::default(),
    )
    .await
    .unwrap();
    assert_eq!(set.depth_from_mesh, None, "the renders bring their depth");
    let photos = dir.path().join("photos");
    support::write_posed_photos(&photos, &real);
    let appended = import::import_path(
        &pool,
        "box",
        &photos,
        dir.path(),
        &ImportOptions {
            append: true,
            ..ImportOptions::default()
        },
    )
    .await
    .unwrap();
    assert_eq!(appended.depth_from_mesh, Some(48));
    assert_eq!((appended.keyframes, appended.set_keyframes), (48, 96));
    let keyframes =
        bimloc::store::keyframes::load_features(&pool, &set.keyframe_set, set.feature_kind)
            .await
            .unwrap();
    let photos: Vec<_> = keyframes
        .iter()
        .filter(|k| k.name.starts_with("photo_"))
        .collect();
    assert_eq!(photos.len(), 48);
    let (mut worst_px, mut worst_m, mut points) = (0.0f64, 0.0f64, 0usize);
    for kf in &photos {
        let (px, m) = worst_lift_errors(&room, &kf.world_from_camera, &kf.intrinsics, &kf.features);
        (worst_px, worst_m) = (worst_px.max(px), worst_m.max(m));
        points += kf.features.len();
    }
    assert!(points >= 48 * 100, "{points} points lifted from 48 photos");
    assert!(worst_px < 1.0, "a point reprojects {worst_px:.2} px off");
    assert!(
        worst_m < 0.01,
        "a point lies {worst_m:.4} m off the surface"
    );
}

/// A photo kept as a keyframe: every lifted point lies on the room's surface and reprojects
/// within 1 px at the photo's true pose.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_kept_photo_keyframe_has_points_that_reproject_within_1_px() {
    let room = BoxRoom::standard(21);
    let (_dir, index) = index_of(&room, true).await;
    let truth = BoxRoom::look(Point3::new(2.6, 1.7, 1.5), 0.6, -0.1, 0.03);
    let (answer, photo) = localize_with_prior(&index, &png(&room, &truth), nudged(&truth));
    assert!(answer.refined, "{:?}", answer.reason);
    let kept = keep::photo_keyframe(
        &index,
        &photo,
        &answer,
        &LocalizeConfig::default(),
        &KeepConfig::default(),
    )
    .unwrap_or_else(|r| panic!("not kept: {r:?}"));
    let kf = &kept.keyframe;
    assert!(kept.visible_share > 0.95, "{}", kept.visible_share);
    assert!(kf.features.len() >= 200, "{} features", kf.features.len());
    assert_eq!((kf.width, kf.height), (320, 240), "at the keyframes' scale");
    let (worst_px, worst_m) = worst_lift_errors(&room, &truth, &kf.intrinsics, &kf.features);
    assert!(
        worst_px < 1.0,
        "a kept point reprojects {worst_px:.2} px off at the true pose"
    );
    assert!(
        worst_m < 0.01,
        "a kept point lies {worst_m:.4} m off the room's surface"
    );
}

/// Poses that are wrong, or not sure enough, are never kept; nor is anything without a mesh.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_or_uncertain_pose_is_never_kept() {
    let room = BoxRoom::standard(22);
    let (_dir, index) = index_of(&room, true).await;
    let truth = BoxRoom::look(Point3::new(3.4, 2.2, 1.6), 2.5, 0.05, 0.0);
    let (answer, photo) = localize_with_prior(&index, &png(&room, &truth), nudged(&truth));
    assert!(answer.refined, "{:?}", answer.reason);
    let config = LocalizeConfig::default();
    let keep_of = |a: &localize::Answer| {
        keep::photo_keyframe(&index, &photo, a, &config, &KeepConfig::default())
            .err()
            .map(|r| r.reason)
    };
    assert_eq!(keep_of(&answer), None, "the right pose qualifies");
    let with_pose = |pose: WorldFromCamera| {
        let mut a = answer.clone();
        a.pose = PoseJson::from_pose(&pose);
        a
    };
    // 30 cm and 5 degrees off, with the inliers of the right pose: they do not reproject.
    assert_eq!(keep_of(&with_pose(nudged(&truth))), Some("inconsistent"));
    // A pose behind a wall (in the room beyond it) that the inliers fit cannot be made from
    // these correspondences, so the visibility check is tested directly: from outside the room
    // the mesh shows the wall's back before the points.
    let raycaster = index.raycaster.as_deref().unwrap();
    let points: Vec<Point3<f64>> = answer
        .matches
        .iter()
        .flat_map(|m| m.inliers.iter().map(|i| Point3::from(i.point_in_world)))
        .collect();
    let inside = keep::visible_share(raycaster, &truth.position(), &points, 0.05);
    let outside = keep::visible_share(raycaster, &Point3::new(-1.5, 2.0, 1.5), &points, 0.05);
    assert!(
        inside > 0.95 && outside < 0.5,
        "visible from inside {inside}, outside {outside}"
    );
    // Not sure enough.
    let mut uncertain = answer.clone();
    uncertain.position_std_m = Some(0.2);
    assert_eq!(keep_of(&uncertain), Some("uncertain"));
    let mut few = answer.clone();
    few.inliers = 10;
    assert_eq!(keep_of(&few), Some("few_inliers"));
    let mut unrefined = answer.clone();
    unrefined.refined = false;
    assert_eq!(keep_of(&unrefined), Some("not_refined"));
    // A set without a mesh keeps nothing.
    let (_dir2, bare) = index_of(&room, false).await;
    let (answer, photo) = localize_with_prior(&bare, &png(&room, &truth), nudged(&truth));
    assert!(answer.refined);
    let refusal = keep::photo_keyframe(&bare, &photo, &answer, &config, &KeepConfig::default())
        .err()
        .map(|r| r.reason);
    assert_eq!(refusal, Some("no_mesh"));
}

async fn localize_http(
    server: &TestServer,
    image: Vec<u8>,
    prior: &WorldFromCamera,
    options: Value,
    token: &str,
) -> reqwest::Response {
    support::localize_photo(server, "box", image, &PHOTO_K, prior, options, token).await
}

fn error_m(answer: &Value, truth: &WorldFromCamera) -> f64 {
    let p = &answer["pose"]["position"];
    let f = |v: &Value| v.as_f64().unwrap();
    (Point3::new(f(&p["x"]), f(&p["y"]), f(&p["z"])) - truth.position()).norm()
}

/// The building's surfaces partly do not look like its renders: three walls, the floor and the
/// ceiling carry other textures than the keyframes; one wall (-y) is as rendered. A photo that
/// sees only re-textured walls does not refine against the renders; a photo that sees the
/// rendered wall and the re-textured one beside it refines and is kept (`keep`, an admin's
/// call); then the first photo refines through the kept keyframe, and no longer once that
/// keyframe is removed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_place_the_renders_cannot_localize_refines_after_a_photo_of_it_was_kept() {
    let server = TestServer::start().await;
    server.create_project("box").await;
    let rendered = BoxRoom::standard(31);
    let real = rendered.with_faces_of(&BoxRoom::standard(977), &[0, 1, 3, 4, 5]);
    let work = tempfile::tempdir().unwrap();
    let set = work.path().join("set");
    keyframe_set(&set, &rendered, true);
    let job = support::import_dir(&server, "box", &set, None).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["result"]["mesh"]["triangles"], 12, "{job}");

    // Towards the +x wall, just short of the corner with the -y wall: re-textured surfaces only
    // (its view spans -37 to +26 degrees of yaw; the corner is at -41).
    let hard = BoxRoom::look(Point3::new(3.2, 2.4, 1.5), -0.1, -0.05, 0.0);
    // Towards the same corner from beside it: the -y wall (as rendered) over the left third of
    // the view, the part of the +x wall that `hard` sees over the rest.
    let teacher = BoxRoom::look(Point3::new(3.0, 2.6, 1.5), -0.6, -0.05, 0.0);
    let admin = "test-admin-token";
    let before = expect_json(
        localize_http(&server, png(&real, &hard), &nudged(&hard), json!({}), admin).await,
        200,
    )
    .await;
    assert_eq!(
        before["refined"], false,
        "the re-textured wall must not match the renders: {before}"
    );
    assert!(before["kept"].is_null());

    // A client token may localize but not keep.
    expect_error(
        localize_http(
            &server,
            png(&real, &teacher),
            &nudged(&teacher),
            json!({"keep": true}),
            &server.client_token,
        )
        .await,
        403,
        "forbidden",
    )
    .await;
    let taught = expect_json(
        localize_http(
            &server,
            png(&real, &teacher),
            &nudged(&teacher),
            json!({"keep": true, "store": true}),
            admin,
        )
        .await,
        200,
    )
    .await;
    assert_eq!(taught["refined"], true, "{taught}");
    assert!(error_m(&taught, &teacher) < 0.05, "{taught}");
    let kept_id = taught["kept"]["keyframe_id"]
        .as_i64()
        .unwrap_or_else(|| panic!("not kept: {}", taught["kept"]));

    let listed = server
        .get_json(&format!("/v1/projects/box/keyframes/{kept_id}"), 200)
        .await;
    assert_eq!(listed["origin"], "photo");
    assert_eq!(listed["localization_id"], taught["id"]);
    let imported = server
        .get_json("/v1/projects/box/keyframes?limit=1", 200)
        .await;
    assert_eq!(imported["keyframes"][0]["origin"], "render");

    let after = expect_json(
        localize_http(&server, png(&real, &hard), &nudged(&hard), json!({}), admin).await,
        200,
    )
    .await;
    assert_eq!(
        after["refined"], true,
        "the kept photo must teach the place: {after}"
    );
    assert!(error_m(&after, &hard) < 0.05, "{after}");
    assert!(
        after["keyframes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|k| k["id"] == kept_id && k["inliers"].as_u64().unwrap_or(0) > 0),
        "the kept keyframe gave inliers: {after}"
    );

    // Render keyframes are not removed one by one; photo keyframes are.
    let render_id = imported["keyframes"][0]["id"].as_i64().unwrap();
    let delete = |id: i64| {
        server
            .admin(
                server
                    .client
                    .delete(server.url(&format!("/v1/projects/box/keyframes/{id}"))),
            )
            .send()
    };
    expect_error(delete(render_id).await.unwrap(), 409, "keyframe_not_photo").await;
    assert_eq!(delete(kept_id).await.unwrap().status(), 204);
    expect_error(delete(kept_id).await.unwrap(), 404, "keyframe_not_found").await;
    let again = expect_json(
        localize_http(&server, png(&real, &hard), &nudged(&hard), json!({}), admin).await,
        200,
    )
    .await;
    assert_eq!(again["refined"], false, "removed means removed: {again}");
}
