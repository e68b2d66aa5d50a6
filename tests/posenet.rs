//! The PoseNet adapter with the real ONNX Runtime: parity with onnxruntime in Python on a small
//! real model (tests/fixtures/make_test_model.py), the contract checks, the model cache, and
//! the model endpoints over HTTP.

mod support;

use std::process::Command;

use bimloc::posenet::{self, ModelCache, PoseNet};
use sha2::{Digest, Sha256};
use support::{
    TestServer, assert_matches_schema, expect_error, expect_json, posenet_fixtures as fixtures,
};

fn model(name: &str) -> Vec<u8> {
    std::fs::read(fixtures().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn runtime() {
    posenet::init_runtime(None).unwrap_or_else(|e| panic!("ONNX Runtime: {e}"));
}

struct Parity {
    n: usize,
    input: Vec<f32>,
    position: Vec<[f32; 3]>,
    orientation: Vec<[f32; 4]>,
}

fn parity() -> Parity {
    let text = std::fs::read_to_string(fixtures().join("parity.json")).expect("parity.json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("parity.json is JSON");
    let floats = |v: &serde_json::Value| -> Vec<f32> {
        v.as_array()
            .expect("array")
            .iter()
            .map(|x| x.as_f64().expect("number") as f32)
            .collect()
    };
    let rows =
        |key: &str| -> Vec<Vec<f32>> { v[key].as_array().expect(key).iter().map(floats).collect() };
    Parity {
        n: v["n"].as_u64().expect("n") as usize,
        input: floats(&v["input"]),
        position: rows("position")
            .into_iter()
            .map(|r| r.try_into().expect("3 values"))
            .collect(),
        orientation: rows("orientation")
            .into_iter()
            .map(|r| r.try_into().expect("4 values"))
            .collect(),
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Parity: the same normalised batch gives onnxruntime-in-Python's outputs within 1e-4, and
/// those outputs differ between the inputs (a model that ignores its input proves nothing).
#[test]
fn run_tensor_matches_onnxruntime_in_python() {
    runtime();
    let p = parity();
    let net = PoseNet::load(&model("good.onnx"), 1).expect("load good.onnx");
    let (position, orientation) = net.run_tensor(&p.input, p.n).expect("run");
    assert_eq!(position.len(), p.n);
    for i in 0..p.n {
        let dp = max_abs_diff(&position[i], &p.position[i]);
        let dq = max_abs_diff(&orientation[i], &p.orientation[i]);
        assert!(
            dp <= 1e-4 && dq <= 1e-4,
            "row {i}: position {:?} vs python {:?} ({dp}), orientation {:?} vs {:?} ({dq})",
            position[i],
            p.position[i],
            orientation[i],
            p.orientation[i]
        );
    }
    // The outputs depend on the input: every pair of rows differs clearly.
    for i in 0..p.n {
        for j in i + 1..p.n {
            let dp = max_abs_diff(&position[i], &position[j]);
            let dq = max_abs_diff(&orientation[i], &orientation[j]);
            assert!(
                dp > 0.5 && dq > 0.05,
                "rows {i} and {j} barely differ: {dp} m, {dq}"
            );
        }
    }
    // One image at a time gives the batch's rows.
    let plane = 3 * 32 * 32;
    for i in 0..p.n {
        let (pi, qi) = net
            .run_tensor(&p.input[i * plane..(i + 1) * plane], 1)
            .expect("run one");
        assert!(max_abs_diff(&pi[0], &position[i]) <= 1e-5);
        assert!(max_abs_diff(&qi[0], &orientation[i]) <= 1e-5);
    }
    // A buffer of the wrong length is an error, not a crash.
    let err = net.run_tensor(&p.input[..plane - 1], 1).unwrap_err();
    assert_eq!(err.code(), "invalid_input", "{err}");
}

#[test]
fn inspect_reads_the_metadata_and_falls_back_to_the_defaults() {
    runtime();
    let info = posenet::inspect(&model("good.onnx")).expect("good.onnx");
    assert_eq!(info.contract, "posenet-v1");
    assert_eq!((info.input_width, info.input_height), (32, 32));
    assert_eq!(info.mean, [0.5, 0.4, 0.3]);
    assert_eq!(info.std, [0.25, 0.2, 0.3]);
    assert_eq!(info.metadata["bimloc.preset"], "test-tiny-32");
    assert_eq!(info.metadata["bimloc.input_size"], "32x32");

    let info = posenet::inspect(&model("defaults.onnx")).expect("defaults.onnx");
    assert_eq!((info.input_width, info.input_height), (224, 224));
    assert_eq!(info.mean, posenet::IMAGENET_MEAN);
    assert_eq!(info.std, posenet::IMAGENET_STD);
    assert!(info.metadata.is_empty(), "{:?}", info.metadata);
}

/// A test image: a colour gradient, or seeded noise.
fn test_image(w: u32, h: u32, noise_seed: Option<u64>) -> image::RgbImage {
    let mut state = noise_seed.unwrap_or(0).wrapping_mul(6364136223846793005) | 1;
    image::RgbImage::from_fn(w, h, |x, y| match noise_seed {
        None => image::Rgb([(x * 255 / w.max(1)) as u8, (y * 255 / h.max(1)) as u8, 128]),
        Some(_) => {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let b = state.to_le_bytes();
            image::Rgb([b[5], b[6], b[7]])
        }
    })
}

#[test]
fn predict_gives_a_unit_quaternion_that_depends_on_the_image() {
    runtime();
    let net = PoseNet::load(&model("good.onnx"), 1).expect("load");
    let gradient = test_image(64, 48, None);
    let noise = test_image(640, 480, Some(3));
    let (a, timing) = net.predict(&gradient).expect("predict gradient");
    let (b, _) = net.predict(&noise).expect("predict noise");
    for pose in [&a, &b] {
        let q = pose.orientation().into_inner();
        assert!((q.norm() - 1.0).abs() < 1e-9, "not unit: {q:?}");
        let p = pose.position();
        assert!(
            (1.0..=40.0).contains(&p.x) && (1.0..=40.0).contains(&p.y),
            "{p:?}"
        );
    }
    assert!(
        a.distance_to(&b) > 0.1 || a.angle_to_deg(&b) > 1.0,
        "two different images gave the same pose"
    );
    assert!(timing.inference_ms >= 0.0 && timing.preprocess_ms >= 0.0);
    // predict = preprocess + run_tensor + normalisation.
    let chw = net.preprocess(&gradient).expect("preprocess");
    assert_eq!(chw.len(), 3 * 32 * 32);
    let (pos, ori) = net.run_tensor(&chw, 1).expect("run");
    let again = posenet::to_pose(pos[0], ori[0]).expect("pose");
    assert!(again.distance_to(&a) < 1e-6 && again.angle_to_deg(&a) < 1e-6);
    // The input is normalised with the model's mean/std: a uniform image of the mean is zero.
    let mean_grey = image::RgbImage::from_pixel(32, 32, image::Rgb([128, 102, 77]));
    let chw = net.preprocess(&mean_grey).expect("preprocess");
    assert!(chw.iter().all(|v| v.abs() < 0.02), "{:?}", &chw[..4]);
    // An empty image is an error.
    assert_eq!(
        net.predict(&image::RgbImage::new(0, 0)).unwrap_err().code(),
        "invalid_input"
    );
}

#[test]
fn inspect_refuses_broken_models_saying_what_is_wrong() {
    runtime();
    let cases = [
        ("broken_pose.onnx", "\"position\""),
        ("broken_channels.onnx", "3 channels"),
        ("broken_dtype.onnx", "float32"),
        ("broken_size.onnx", "64x64"),
        ("ir14.onnx", "IR version"),
    ];
    for (name, needle) in cases {
        let err = posenet::inspect(&model(name)).expect_err(name);
        assert_eq!(err.code(), "contract_violation", "{name}: {err}");
        assert!(err.is_model_fault());
        let text = err.to_string();
        assert!(text.contains(needle), "{name}: {text:?} lacks {needle:?}");
        eprintln!("{name}: {text}");
    }
    let png = {
        let mut bytes = Vec::new();
        test_image(8, 8, None)
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .expect("png");
        bytes
    };
    let mut random = vec![0u8; 4096];
    let mut s = 0x1234_5678_u32;
    for b in &mut random {
        s ^= s << 13;
        s ^= s >> 17;
        s ^= s << 5;
        *b = s as u8;
    }
    for (what, bytes) in [
        ("empty", Vec::new()),
        ("text", b"this is not a model".to_vec()),
        ("png", png),
        ("random", random),
    ] {
        let err = posenet::inspect(&bytes).expect_err(what);
        assert_eq!(err.code(), "not_onnx", "{what}: {err}");
        assert!(PoseNet::load(&bytes, 1).is_err());
    }
}

#[test]
fn model_cache_is_keyed_by_sha256_and_bounded() {
    runtime();
    let bytes = model("good.onnx");
    let cache = ModelCache::new(2, 1);
    let a = cache.get_or_load("a", || bytes.clone()).expect("a");
    let a2 = cache
        .get_or_load("a", || panic!("a cache hit must not load"))
        .expect("a again");
    assert!(std::sync::Arc::ptr_eq(&a, &a2));
    cache.get_or_load("b", || bytes.clone()).expect("b");
    cache.get_or_load("a", || unreachable!()).expect("a used");
    cache.get_or_load("c", || bytes.clone()).expect("c");
    // b was the least recently used.
    assert_eq!(cache.cached(), vec!["c".to_owned(), "a".to_owned()]);
    assert!(cache.lookup("b").is_none());
    let err = cache
        .get_or_load("bad", || model("broken_pose.onnx"))
        .unwrap_err();
    assert_eq!(err.code(), "contract_violation");
    assert_eq!(cache.cached().len(), 2);
    // Shared between threads.
    let clone = cache.clone();
    std::thread::spawn(move || {
        let net = clone.lookup("a").expect("a");
        net.run_tensor(&vec![0.0; 3 * 32 * 32], 1).expect("run");
    })
    .join()
    .expect("thread");
}

/// `bimloc serve` with a library that is missing, or that is not a library, stops at start-up
/// with an error naming the path and the loader's reason (a fresh process: the runtime of this
/// one is loaded already).
#[test]
fn a_missing_runtime_is_a_clear_start_up_error() {
    let dir = tempfile::tempdir().expect("temp dir");
    let not_a_library = dir.path().join("libonnxruntime.so");
    std::fs::write(&not_a_library, b"not an ELF file. ".repeat(512)).expect("write");
    for (path, reason) in [
        (dir.path().join("missing/libonnxruntime.so"), "no such file"),
        (not_a_library, "invalid ELF header"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_bimloc"))
            .args(["serve", "--bind", "127.0.0.1:0", "--db"])
            .arg(dir.path().join("x.db"))
            .arg("--ort-dylib-path")
            .arg(&path)
            .env("RUST_LOG", "error")
            .output()
            .expect("run bimloc");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "served with {}", path.display());
        assert!(
            stderr.contains(&path.display().to_string()) && stderr.contains(reason),
            "{}: stderr lacks the path or {reason:?}:\n{stderr}",
            path.display()
        );
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
}

fn form(file_name: &str, bytes: Vec<u8>) -> reqwest::multipart::Form {
    reqwest::multipart::Form::new().part(
        "model",
        reqwest::multipart::Part::bytes(bytes).file_name(file_name.to_owned()),
    )
}

async fn put_model(
    s: &TestServer,
    project: &str,
    file_name: &str,
    bytes: Vec<u8>,
) -> reqwest::Response {
    s.admin(
        s.client
            .put(s.url(&format!("/v1/projects/{project}/model")))
            .multipart(form(file_name, bytes)),
    )
    .send()
    .await
    .expect("PUT model")
}

#[tokio::test]
async fn model_upload_get_and_project_summary() {
    let s = TestServer::start().await;
    s.create_project("house").await;
    let missing = s
        .admin(s.client.get(s.url("/v1/projects/house/model")))
        .send()
        .await
        .unwrap();
    expect_error(missing, 404, "model_not_found").await;

    let bytes = model("good.onnx");
    let sha = hex::encode(Sha256::digest(&bytes));
    let body = expect_json(
        put_model(&s, "house", "tiny.onnx", bytes.clone()).await,
        200,
    )
    .await;
    assert_eq!(body["sha256"], sha);
    assert_eq!(body["size_bytes"], bytes.len());
    assert_eq!(body["file_name"], "tiny.onnx");
    assert_eq!(body["contract"], "posenet-v1");
    assert_eq!(body["input_width"], 32);
    assert_eq!(body["input_height"], 32);
    let triplet = |v: &serde_json::Value| -> Vec<f64> {
        v.as_array()
            .expect("array")
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let close = |a: Vec<f64>, b: [f64; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
    assert!(close(triplet(&body["mean"]), [0.5, 0.4, 0.3]), "{body}");
    assert!(close(triplet(&body["std"]), [0.25, 0.2, 0.3]), "{body}");
    assert_eq!(body["metadata"]["bimloc.preset"], "test-tiny-32");
    assert_eq!(body["metadata"]["bimloc.contract"], "posenet-v1");
    assert!(body["uploaded_at"].as_str().unwrap().ends_with('Z'));
    assert_matches_schema(&body, "Model");

    // GET answers the same summary, to a client token too.
    let got = s
        .as_client(s.client.get(s.url("/v1/projects/house/model")))
        .send()
        .await
        .unwrap();
    assert_eq!(expect_json(got, 200).await, body);

    // The project shows the model.
    let project = s.get_json("/v1/projects/house", 200).await;
    assert_eq!(project["model"]["sha256"], sha);
    assert_eq!(project["model"]["contract"], "posenet-v1");
    assert_eq!(project["model"]["input_width"], 32);
    assert_eq!(project["model"]["uploaded_at"], body["uploaded_at"]);
    assert_matches_schema(&project["model"], "ModelSummary");

    // The model survives a restart (stored, not just cached).
    let s = s.restart().await;
    let again = s.get_json("/v1/projects/house/model", 200).await;
    assert_eq!(again, body);
}

#[tokio::test]
async fn refused_models_store_nothing() {
    let s = TestServer::start().await;
    s.create_project("house").await;
    let good = model("good.onnx");
    let sha = hex::encode(Sha256::digest(&good));
    expect_json(put_model(&s, "house", "good.onnx", good.clone()).await, 200).await;

    // A model that breaks the contract: 422, saying what is wrong; the stored one stays.
    let res = put_model(&s, "house", "pose7.onnx", model("broken_pose.onnx")).await;
    let err = expect_error(res, 422, "model_contract_violation").await;
    let message = err["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("pose7.onnx") && message.contains("\"position\""),
        "{message}"
    );
    let res = put_model(&s, "house", "grey.onnx", model("broken_channels.onnx")).await;
    let err = expect_error(res, 422, "model_contract_violation").await;
    assert!(
        err["error"]["message"]
            .as_str()
            .unwrap()
            .contains("3 channels"),
        "{err}"
    );

    // Not ONNX at all: 415 not_onnx.
    let res = put_model(
        &s,
        "house",
        "photo.jpg",
        b"\xff\xd8\xff\xe0 JFIF...".to_vec(),
    )
    .await;
    let err = expect_error(res, 415, "not_onnx").await;
    assert!(
        err["error"]["message"]
            .as_str()
            .unwrap()
            .contains("photo.jpg"),
        "{err}"
    );
    expect_error(
        put_model(&s, "house", "empty.onnx", Vec::new()).await,
        415,
        "not_onnx",
    )
    .await;

    let stored = s.get_json("/v1/projects/house/model", 200).await;
    assert_eq!(stored["sha256"], sha);
    assert_eq!(stored["file_name"], "good.onnx");

    // No `model` field.
    let res = s
        .admin(s.client.put(s.url("/v1/projects/house/model")).multipart(
            reqwest::multipart::Form::new().part(
                "onnx",
                reqwest::multipart::Part::bytes(good.clone()).file_name("good.onnx"),
            ),
        ))
        .send()
        .await
        .unwrap();
    expect_error(res, 400, "missing_field").await;

    // Unknown project.
    expect_error(
        put_model(&s, "nowhere", "good.onnx", good.clone()).await,
        404,
        "project_not_found",
    )
    .await;
    let res = s
        .admin(s.client.get(s.url("/v1/projects/nowhere/model")))
        .send()
        .await
        .unwrap();
    expect_error(res, 404, "project_not_found").await;

    // A client token may read but not upload; no token at all is 401.
    let res = s
        .as_client(
            s.client
                .put(s.url("/v1/projects/house/model"))
                .multipart(form("good.onnx", good.clone())),
        )
        .send()
        .await
        .unwrap();
    expect_error(res, 403, "forbidden").await;
    let res = s
        .client
        .put(s.url("/v1/projects/house/model"))
        .multipart(form("good.onnx", good))
        .send()
        .await
        .unwrap();
    expect_error(res, 401, "unauthorized").await;
    assert_eq!(
        s.get_json("/v1/projects/house/model", 200).await["sha256"],
        sha
    );
}

/// `bimloc_model_cache_models` from `/metrics`.
async fn cached_models(s: &TestServer) -> f64 {
    support::metric(s, "bimloc_model_cache_models").await
}

/// A deleted project's model session stayed in the cache until four others pushed it out. Now
/// it goes with the last project that uses it, and a replaced model with its replacement; a
/// model another project still uses stays.
#[tokio::test]
async fn the_model_cache_forgets_models_no_project_uses() {
    let s = TestServer::start().await;
    for project in ["one", "two", "three"] {
        s.create_project(project).await;
    }
    for project in ["one", "two"] {
        expect_json(
            put_model(&s, project, "tiny.onnx", model("good.onnx")).await,
            200,
        )
        .await;
    }
    expect_json(
        put_model(&s, "three", "defaults.onnx", model("defaults.onnx")).await,
        200,
    )
    .await;
    assert_eq!(cached_models(&s).await, 2.0);
    let delete = |project: &'static str| {
        let s = &s;
        async move {
            let res = s
                .admin(s.client.delete(s.url(&format!("/v1/projects/{project}"))))
                .send()
                .await
                .expect("DELETE project");
            assert_eq!(res.status(), 204, "deleting {project}");
        }
    };
    // "two" still uses good.onnx.
    delete("one").await;
    assert_eq!(cached_models(&s).await, 2.0);
    delete("two").await;
    assert_eq!(cached_models(&s).await, 1.0);
    // Replacing three's model drops the old one; the same model again keeps it.
    expect_json(
        put_model(&s, "three", "tiny.onnx", model("good.onnx")).await,
        200,
    )
    .await;
    assert_eq!(cached_models(&s).await, 1.0);
    expect_json(
        put_model(&s, "three", "tiny.onnx", model("good.onnx")).await,
        200,
    )
    .await;
    assert_eq!(cached_models(&s).await, 1.0);
    delete("three").await;
    assert_eq!(cached_models(&s).await, 0.0);
}
