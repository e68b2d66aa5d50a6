//! `POST /v1/projects/{project}/localize` over real HTTP: refinement with a prior, the stored
//! history with its inlier matches and thumbnail, the PoseNet path with a real ONNX model, and
//! the failure paths with their codes.

mod support;

use bimloc::geometry::{Intrinsics, Point3, UnitQuaternion, WorldFromCamera};
use bimloc::synthetic::BoxRoom;
use serde_json::{Value, json};
use support::{TestServer, assert_matches_schema, expect_error, expect_json, posenet_fixtures};

/// A project `box` with 48 keyframes (320x240) of the standard room and its space, with the
/// service's default feature kind.
async fn project_with_keyframes(server: &TestServer, room: &BoxRoom) {
    project_with_keyframes_of(server, room, None).await;
}

/// [`project_with_keyframes`] with features of `kind` (`orb`, `sift`); the import job.
async fn project_with_keyframes_of(
    server: &TestServer,
    room: &BoxRoom,
    kind: Option<&str>,
) -> Value {
    server.create_project("box").await;
    let spaces = json!({"spaces": [{"number": "R1", "name": "Box room", "storey": "EG", "elevation": 0.0,
        "z_min": 0.0, "z_max": 3.0, "footprint": [[0, 0], [6, 0], [6, 4], [0, 4]]}]});
    support::import_box_room_with(server, "box", room, &spaces, kind).await
}

fn png(rgb: &image::RgbImage) -> Vec<u8> {
    let mut bytes = Vec::new();
    rgb.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .unwrap();
    bytes
}

/// A 640x480 photo of the room at `truth` with the given intrinsics.
fn photo(room: &BoxRoom, truth: &WorldFromCamera, k: &Intrinsics) -> Vec<u8> {
    let r = room.render(truth, k, 640, 480, 2);
    png(&image::RgbImage::from_raw(640, 480, r.rgb).unwrap())
}

/// The photos' camera: 640x480 at a focal length of 560 pixels.
const PHOTO_K: Intrinsics = Intrinsics {
    fx: 560.0,
    fy: 560.0,
    cx: 319.5,
    cy: 239.5,
};

/// The `intrinsics` and `prior` form fields of a localize request.
fn intrinsics_and_prior(k: &Intrinsics, prior: &WorldFromCamera) -> Vec<(&'static str, String)> {
    vec![
        (
            "intrinsics",
            json!({"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}).to_string(),
        ),
        ("prior", pose_json(prior).to_string()),
    ]
}

fn pose_json(p: &WorldFromCamera) -> Value {
    let q = p.orientation();
    let c = p.position();
    json!({"position": {"x": c.x, "y": c.y, "z": c.z}, "orientation": {"qw": q.w, "qx": q.i, "qy": q.j, "qz": q.k}})
}

fn pose_of(v: &Value) -> WorldFromCamera {
    let p = &v["position"];
    let o = &v["orientation"];
    let f = |v: &Value| v.as_f64().unwrap();
    WorldFromCamera::new(
        Point3::new(f(&p["x"]), f(&p["y"]), f(&p["z"])),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            f(&o["qw"]),
            f(&o["qx"]),
            f(&o["qy"]),
            f(&o["qz"]),
        )),
    )
}

async fn localize(
    server: &TestServer,
    image: Vec<u8>,
    fields: &[(&str, String)],
    token: Option<&str>,
) -> reqwest::Response {
    let mut form = reqwest::multipart::Form::new().part(
        "image",
        reqwest::multipart::Part::bytes(image).file_name("photo.png"),
    );
    for (name, value) in fields {
        form = form.text(name.to_string(), value.clone());
    }
    let mut req = server
        .client
        .post(server.url("/v1/projects/box/localize"))
        .multipart(form);
    if let Some(token) = token {
        req = req.bearer_auth(token);
    }
    req.send().await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_photo_with_a_prior_is_refined_stored_and_listed() {
    let server = TestServer::start().await;
    let room = BoxRoom::standard(21);
    project_with_keyframes(&server, &room).await;

    let k = PHOTO_K;
    let truth = BoxRoom::look(Point3::new(2.4, 1.7, 1.45), 0.9, 0.1, 0.03);
    let prior = WorldFromCamera::new(
        truth.position() + nalgebra::Vector3::new(0.5, -0.4, 0.2),
        UnitQuaternion::from_euler_angles(0.1, -0.15, 0.2) * truth.orientation(),
    );
    let mut fields = intrinsics_and_prior(&k, &prior);
    fields.push(("options", json!({"store": true}).to_string()));
    // A client token may localize.
    let client = server.client_token.clone();
    let answer = expect_json(
        localize(&server, photo(&room, &truth, &k), &fields, Some(&client)).await,
        200,
    )
    .await;
    assert_eq!(answer["refined"], true, "{answer}");
    assert_matches_schema(&answer, "Localization");
    assert_eq!(answer["frame"], "world_from_camera");
    assert_eq!(answer["coarse_source"], "prior");
    assert_eq!(answer["reason"], Value::Null);
    assert_eq!(answer["intrinsics"]["source"], "request");
    assert_eq!(answer["space"]["number"], "R1");
    assert_eq!(answer["stored"], true);
    assert!(answer["inliers"].as_u64().unwrap() >= 100, "{answer}");
    let estimate = pose_of(&answer["pose"]);
    assert!(
        estimate.distance_to(&truth) < 0.05,
        "{} m",
        estimate.distance_to(&truth)
    );
    assert!(estimate.angle_to_deg(&truth) < 1.0);
    assert!(pose_of(&answer["coarse_pose"]).distance_to(&prior) < 1e-9);
    assert_eq!(answer["feature_kind"], "sift", "the service's default kind");
    for stage in [
        "decode", "coarse", "features", "matching", "pnp", "guided", "total",
    ] {
        assert!(answer["timings_ms"][stage].as_f64().unwrap() >= 0.0);
    }
    let used: u64 = answer["keyframes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k["inliers"].as_u64().unwrap())
        .sum();
    assert_eq!(used, answer["inliers"].as_u64().unwrap());

    // The history: listed, with details (inlier matches that reproject) and a thumbnail.
    let id = answer["id"].as_str().unwrap();
    let page = server.get_json("/v1/projects/box/localizations", 200).await;
    assert_eq!(page["localizations"].as_array().unwrap().len(), 1);
    assert_eq!(page["localizations"][0]["id"], id);
    assert!(page["localizations"][0].get("matches").is_none());
    let detail = server
        .get_json(&format!("/v1/projects/box/localizations/{id}"), 200)
        .await;
    assert_eq!(detail["image_width"], 640);
    let best = &detail["matches"][0];
    let inliers = best["inliers"].as_array().unwrap();
    assert!(!inliers.is_empty());
    let camera_from_world = estimate.inverse();
    for m in inliers {
        let p = &m["point_in_world"];
        let point = Point3::new(
            p[0].as_f64().unwrap(),
            p[1].as_f64().unwrap(),
            p[2].as_f64().unwrap(),
        );
        let uv = k
            .project(&camera_from_world.point_in_camera(&point))
            .unwrap();
        let du = uv.x - m["uv_in_photo"][0].as_f64().unwrap();
        let dv = uv.y - m["uv_in_photo"][1].as_f64().unwrap();
        assert!(
            (du * du + dv * dv).sqrt() < 6.0,
            "inlier off by ({du}, {dv}) px"
        );
    }
    let thumb = server
        .admin(
            server
                .client
                .get(server.url(&format!("/v1/projects/box/localizations/{id}/thumbnail"))),
        )
        .send()
        .await
        .unwrap();
    assert_eq!(thumb.status(), 200);
    assert_eq!(thumb.headers()["content-type"], "image/jpeg");
    let thumb = image::load_from_memory(&thumb.bytes().await.unwrap()).unwrap();
    assert_eq!((thumb.width(), thumb.height()), (640, 480));
    assert_eq!(
        server.get_json("/v1/projects/box", 200).await["counts"]["localizations"],
        1
    );
    expect_error(
        server
            .admin(
                server
                    .client
                    .get(server.url("/v1/projects/box/localizations/nope")),
            )
            .send()
            .await
            .unwrap(),
        404,
        "localization_not_found",
    )
    .await;
}

/// Each feature kind, chosen at import: shown in the job's result, the project and the keyframe
/// listing, and used for the photo (a refined pose within 5 cm / 1 deg).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_feature_kind_imports_and_localizes_over_http() {
    for kind in ["orb", "sift"] {
        let server = TestServer::start().await;
        let room = BoxRoom::standard(23);
        let job = project_with_keyframes_of(&server, &room, Some(kind)).await;
        assert_eq!(job["result"]["feature_kind"], kind, "{job}");
        assert!(
            job["result"]["feature_config"]
                .as_str()
                .unwrap()
                .starts_with(kind),
            "{job}"
        );
        let project = server.get_json("/v1/projects/box", 200).await;
        assert_eq!(project["feature_kind"], kind);
        assert_matches_schema(&project, "Project");
        let page = server
            .get_json("/v1/projects/box/keyframes?limit=2", 200)
            .await;
        assert_eq!(page["feature_kind"], kind);
        assert_matches_schema(&page, "KeyframePage");

        let k = PHOTO_K;
        let truth = BoxRoom::look(Point3::new(3.1, 2.2, 1.6), 2.3, -0.1, 0.02);
        let prior = WorldFromCamera::new(
            truth.position() + nalgebra::Vector3::new(-0.4, 0.3, 0.1),
            UnitQuaternion::from_euler_angles(-0.1, 0.1, -0.12) * truth.orientation(),
        );
        let fields = intrinsics_and_prior(&k, &prior);
        let client = server.client_token.clone();
        let answer = expect_json(
            localize(&server, photo(&room, &truth, &k), &fields, Some(&client)).await,
            200,
        )
        .await;
        assert_matches_schema(&answer, "Localization");
        assert_eq!(answer["feature_kind"], kind);
        assert_eq!(answer["refined"], true, "{kind}: {answer}");
        let estimate = pose_of(&answer["pose"]);
        let (dt, dr) = (estimate.distance_to(&truth), estimate.angle_to_deg(&truth));
        assert!(dt < 0.05 && dr < 1.0, "{kind}: {dt} m, {dr} deg");
    }
}

/// The `features` field takes `orb` or `sift`, nothing else; a stored feature config that does
/// not parse makes the set unusable with a clear error (never a silent default).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_feature_kind_and_an_unreadable_stored_config_answer_clear_errors() {
    let server = TestServer::start().await;
    server.create_project("box").await;
    let form = reqwest::multipart::Form::new()
        .part(
            "archive",
            reqwest::multipart::Part::bytes(vec![0u8; 16]).file_name("set.tar.gz"),
        )
        .text("features", "surf");
    let res = server
        .admin(server.client.post(server.url("/v1/projects/box/keyframes")))
        .multipart(form)
        .send()
        .await
        .unwrap();
    let error = expect_error(res, 400, "invalid_field").await;
    assert!(
        error["error"]["message"].as_str().unwrap().contains("surf"),
        "{error}"
    );

    let room = BoxRoom::standard(21);
    support::import_box_room_with(&server, "box", &room, &json!({"spaces": []}), Some("orb")).await;
    // Spoil the stored config before the first localize loads the set.
    let pool = bimloc::store::open(&server.database()).await.unwrap();
    sqlx::query("update keyframe_set set feature_config = '{\"kind\": \"surf\"}'")
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;
    let k = PHOTO_K;
    let truth = BoxRoom::look(Point3::new(2.4, 1.7, 1.45), 0.9, 0.1, 0.03);
    let fields = intrinsics_and_prior(&k, &truth);
    let client = server.client_token.clone();
    let res = localize(&server, photo(&room, &truth, &k), &fields, Some(&client)).await;
    let error = expect_error(res, 409, "keyframe_set_unreadable").await;
    assert!(
        error["error"]["message"]
            .as_str()
            .unwrap()
            .contains("import the keyframes again"),
        "{error}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn failures_answer_with_codes_and_unrefinable_photos_get_the_coarse_pose() {
    let server = TestServer::start().await;
    let room = BoxRoom::standard(22);
    project_with_keyframes(&server, &room).await;
    let admin = server.admin_token.clone();
    let prior = pose_json(&BoxRoom::look(Point3::new(3.0, 2.0, 1.5), 0.0, 0.0, 0.0)).to_string();
    let with_prior = [("prior", prior.clone())];

    // A blank photo: 200, coarse pose, refined false, with a reason.
    let blank = png(&image::RgbImage::from_pixel(
        640,
        480,
        image::Rgb([128, 128, 128]),
    ));
    let answer = expect_json(
        localize(&server, blank.clone(), &with_prior, Some(&admin)).await,
        200,
    )
    .await;
    assert_eq!(answer["refined"], false);
    assert_eq!(answer["reason"], "too_few_matches");
    assert_eq!(answer["intrinsics"]["source"], "default");
    assert!(pose_of(&answer["pose"]).distance_to(&pose_of(&answer["coarse_pose"])) < 1e-12);
    // refine: false answers the coarse pose.
    let answer = expect_json(
        localize(
            &server,
            blank.clone(),
            &[
                ("prior", prior.clone()),
                ("options", r#"{"refine": false}"#.into()),
            ],
            Some(&admin),
        )
        .await,
        200,
    )
    .await;
    assert_eq!(answer["reason"], "refine_disabled");

    expect_error(
        localize(
            &server,
            b"\x00garbage bytes".to_vec(),
            &with_prior,
            Some(&admin),
        )
        .await,
        415,
        "unsupported_image_format",
    )
    .await;
    expect_error(
        localize(&server, Vec::new(), &with_prior, Some(&admin)).await,
        400,
        "empty_image",
    )
    .await;
    expect_error(
        localize(
            &server,
            blank[..blank.len() / 2].to_vec(),
            &with_prior,
            Some(&admin),
        )
        .await,
        422,
        "image_invalid",
    )
    .await;
    // A decompression bomb: a tiny PNG whose header declares 30000 x 30000 pixels.
    let mut bomb = png(&image::RgbImage::new(8, 8));
    bomb[16..20].copy_from_slice(&30_000u32.to_be_bytes());
    bomb[20..24].copy_from_slice(&30_000u32.to_be_bytes());
    let mut crc = flate2::Crc::new();
    crc.update(&bomb[12..29]);
    bomb[29..33].copy_from_slice(&crc.sum().to_be_bytes());
    expect_error(
        localize(&server, bomb, &with_prior, Some(&admin)).await,
        422,
        "image_too_large",
    )
    .await;
    // No model and no prior: place recognition alone, which finds nothing like a blank photo.
    expect_error(
        localize(&server, blank.clone(), &[], Some(&admin)).await,
        422,
        "place_not_found",
    )
    .await;
    // ... and with refinement turned off there is nothing to answer with.
    expect_error(
        localize(
            &server,
            blank.clone(),
            &[("options", r#"{"refine": false}"#.into())],
            Some(&admin),
        )
        .await,
        422,
        "no_coarse_pose",
    )
    .await;
    // Bad JSON fields.
    expect_error(
        localize(
            &server,
            blank.clone(),
            &[("prior", "{not json".into())],
            Some(&admin),
        )
        .await,
        400,
        "invalid_field",
    )
    .await;
    expect_error(
        localize(
            &server,
            blank.clone(),
            &[
                ("prior", prior.clone()),
                ("options", r#"{"bogus": 1}"#.into()),
            ],
            Some(&admin),
        )
        .await,
        400,
        "invalid_field",
    )
    .await;
    let bad_k = json!({"fx": -5, "fy": 500, "cx": 320, "cy": 240}).to_string();
    expect_error(
        localize(
            &server,
            blank.clone(),
            &[("prior", prior.clone()), ("intrinsics", bad_k)],
            Some(&admin),
        )
        .await,
        422,
        "intrinsics_invalid",
    )
    .await;
    // Auth.
    expect_error(
        localize(&server, blank.clone(), &with_prior, None).await,
        401,
        "unauthorized",
    )
    .await;
    // Nothing was stored by any of this.
    assert_eq!(
        server.get_json("/v1/projects/box", 200).await["counts"]["localizations"],
        0
    );
}

/// The coarse stage with a real ONNX model: the answer's coarse pose is the model's output for
/// the decoded photo.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_prior_the_model_gives_the_coarse_pose() {
    let server = TestServer::start().await;
    let room = BoxRoom::standard(23);
    project_with_keyframes(&server, &room).await;
    let onnx = std::fs::read(posenet_fixtures().join("good.onnx")).unwrap();
    let form = reqwest::multipart::Form::new().part(
        "model",
        reqwest::multipart::Part::bytes(onnx.clone()).file_name("posenet.onnx"),
    );
    let model = expect_json(
        server
            .admin(server.client.put(server.url("/v1/projects/box/model")))
            .multipart(form)
            .send()
            .await
            .unwrap(),
        200,
    )
    .await;

    let k = PHOTO_K;
    let truth = BoxRoom::look(Point3::new(3.1, 2.2, 1.5), -2.0, 0.0, 0.0);
    let bytes = photo(&room, &truth, &k);
    let admin = server.admin_token.clone();
    let answer = expect_json(
        localize(&server, bytes.clone(), &[], Some(&admin)).await,
        200,
    )
    .await;
    assert_eq!(answer["coarse_source"], "posenet");
    assert_eq!(answer["model_sha256"], model["sha256"]);
    bimloc::posenet::init_runtime(None).unwrap();
    let net = bimloc::posenet::PoseNet::load(&onnx, 1).unwrap();
    let rgb = image::load_from_memory(&bytes).unwrap().into_rgb8();
    let (expected, _) = net.predict(&rgb).unwrap();
    let coarse = pose_of(&answer["coarse_pose"]);
    assert!(
        coarse.distance_to(&expected) < 1e-4,
        "{:?} vs {:?}",
        coarse.position(),
        expected.position()
    );
    assert!(coarse.angle_to_deg(&expected) < 1e-3);
}

/// Without a prior and without a model, place recognition finds the keyframes: the photo is
/// refined, the coarse pose is the first ranked keyframe's, and the answer says what was ranked
/// and tried.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_prior_or_a_model_place_recognition_finds_the_photo() {
    let server = TestServer::start().await;
    let room = BoxRoom::standard(24);
    project_with_keyframes(&server, &room).await;
    let truth = BoxRoom::look(Point3::new(3.1, 2.2, 1.5), -2.0, 0.0, 0.0);
    let k = PHOTO_K;
    let bytes = photo(&room, &truth, &k);
    let admin = server.admin_token.clone();
    let intrinsics = [(
        "intrinsics",
        json!({"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}).to_string(),
    )];
    let answer = expect_json(
        localize(&server, bytes, &intrinsics, Some(&admin)).await,
        200,
    )
    .await;
    assert_eq!(answer["coarse_source"], "retrieval", "{answer}");
    assert_eq!(answer["model_sha256"], serde_json::Value::Null);
    assert_eq!(answer["refined"], true, "{answer}");
    let pose = pose_of(&answer["pose"]);
    assert!(
        pose.distance_to(&truth) < 0.05,
        "{:?} {}",
        pose.position(),
        serde_json::json!({"retrieval": answer["retrieval"], "inliers": answer["inliers"], "keyframes": answer["keyframes"], "std": answer["position_std_m"]})
    );
    assert!(pose.angle_to_deg(&truth) < 1.0);
    assert!(answer["position_std_m"].as_f64().unwrap() < 0.05);
    let retrieval = &answer["retrieval"];
    assert!(!retrieval["ranked"].as_array().unwrap().is_empty());
    let tried = retrieval["places"].as_array().unwrap();
    assert!(
        tried.iter().any(|p| p["outcome"] == "refined"),
        "{retrieval}"
    );
    let first = retrieval["ranked"][0].as_i64().unwrap();
    let listed = expect_json(
        server
            .admin(
                server
                    .client
                    .get(server.url("/v1/projects/box/keyframes?limit=1000")),
            )
            .send()
            .await
            .unwrap(),
        200,
    )
    .await;
    let first = listed["keyframes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|k| k["id"] == first)
        .expect("the first ranked keyframe is listed");
    assert!(pose_of(&answer["coarse_pose"]).distance_to(&pose_of(&first["pose"])) < 1e-9);
}

/// Re-ranking stops at the first batch of candidates in which one has enough verified
/// inliers: the box room's 48 keyframes are re-ranked in batches of 20, so with the stop the
/// ranking holds the first 20 only, without it all 48; the photo refines to the same pose
/// either way.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn re_ranking_stops_once_a_candidate_is_confirmed() {
    let truth = BoxRoom::look(Point3::new(3.1, 2.2, 1.5), -2.0, 0.0, 0.0);
    let k = PHOTO_K;
    let intrinsics = [(
        "intrinsics",
        json!({"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}).to_string(),
    )];
    let mut poses = Vec::new();
    for stop in [0usize, 20] {
        let server = TestServer::start_with(|c| c.localize.places_rerank_stop_inliers = stop).await;
        let room = BoxRoom::standard(24);
        project_with_keyframes(&server, &room).await;
        let admin = server.admin_token.clone();
        let bytes = photo(&room, &truth, &k);
        let answer = expect_json(
            localize(&server, bytes, &intrinsics, Some(&admin)).await,
            200,
        )
        .await;
        assert_eq!(answer["refined"], true, "{answer}");
        let ranked = answer["retrieval"]["ranked"].as_array().unwrap().len();
        // Without a stop every keyframe the vocabulary scores is re-ranked (46 of the 48 share
        // a word with the photo described at 1.5 times their focal length); with one, the first
        // batch confirms.
        let batch = bimloc::localize::places::RERANK_BATCH;
        if stop == 0 {
            assert!(ranked > 2 * batch, "stop 0: {}", answer["retrieval"]);
        } else {
            assert_eq!(ranked, batch, "stop {stop}: {}", answer["retrieval"]);
        }
        poses.push(pose_of(&answer["pose"]));
    }
    assert!(poses[0].distance_to(&truth) < 0.05 && poses[1].distance_to(&truth) < 0.05);
}

/// A phone photo: stored sideways with EXIF orientation 6 and its 35 mm equivalent focal length
/// in EXIF, sent without intrinsics. The answer is the pose of the upright camera.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn exif_orientation_and_focal_length_of_a_phone_photo() {
    let server = TestServer::start().await;
    let room = BoxRoom::standard(24);
    project_with_keyframes(&server, &room).await;
    // 30 mm equivalent on a 640x480 image: f = 30 / 43.2666 * 800 px.
    let f = 30.0 / 43.266_615 * 800.0;
    let k = Intrinsics {
        fx: f,
        fy: f,
        cx: 319.5,
        cy: 239.5,
    };
    let truth = BoxRoom::look(Point3::new(3.3, 2.1, 1.55), 2.5, -0.1, 0.02);
    let rendered = room.render(&truth, &k, 640, 480, 2);
    let upright = image::RgbImage::from_raw(640, 480, rendered.rgb).unwrap();
    let stored = image::imageops::rotate270(&upright);
    let mut jpeg = Vec::new();
    let mut encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 92);
    image::ImageEncoder::set_exif_metadata(&mut encoder, bimloc::localize::photo::exif_with(6, 30))
        .unwrap();
    stored.write_with_encoder(encoder).unwrap();
    let prior = bimloc::synthetic::perturb(&truth, &mut bimloc::synthetic::Rng::new(3), 0.5, 10.0);
    let admin = server.admin_token.clone();
    let answer = expect_json(
        localize(
            &server,
            jpeg,
            &[("prior", pose_json(&prior).to_string())],
            Some(&admin),
        )
        .await,
        200,
    )
    .await;
    assert_eq!(answer["intrinsics"]["source"], "exif");
    assert_eq!(answer["image_size"], json!([640, 480]));
    assert!((answer["intrinsics"]["fx"].as_f64().unwrap() - f).abs() < 1e-6);
    assert_eq!(answer["refined"], true, "{answer}");
    let estimate = pose_of(&answer["pose"]);
    assert!(
        estimate.distance_to(&truth) < 0.05,
        "{} m",
        estimate.distance_to(&truth)
    );
    assert!(
        estimate.angle_to_deg(&truth) < 1.0,
        "{} deg",
        estimate.angle_to_deg(&truth)
    );
}
