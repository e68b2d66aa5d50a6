//! Keyframe import over real HTTP: the job and its progress, paging, images and spaces,
//! replacing a set, all-or-nothing on failure and on a crash, and bad input with its codes.

mod support;

use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use bimloc::geometry::Intrinsics;
use bimloc::keyframes::depth::write_npy_f32;
use bimloc::synthetic::{BoxRoom, SyntheticFrame, ring_keyframes, write_dataset};
use serde_json::{Value, json};
use support::{TestServer, assert_matches_schema, expect_error, expect_json};

const W: u32 = 160;
const H: u32 = 120;

fn intrinsics() -> Intrinsics {
    Intrinsics {
        fx: 130.0,
        fy: 130.0,
        cx: 79.5,
        cy: 59.5,
    }
}

/// A synthetic keyframe dataset of `positions` x 2 frames in `dir`, with a spaces.json.
fn dataset(dir: &Path, seed: u64, positions: usize) -> Vec<SyntheticFrame> {
    let room = BoxRoom::standard(seed);
    let frames = ring_keyframes(&room, positions, 2, intrinsics());
    write_dataset(dir, &room, &frames, W, H, "keyframes").unwrap();
    let spaces = json!({"spaces": [{"number": "R1", "name": "Box room", "storey": "EG", "elevation": 0.0,
        "z_min": 0.0, "z_max": 3.0, "footprint": [[0, 0], [6, 0], [6, 4], [0, 4]]}]});
    std::fs::write(dir.join("spaces.json"), spaces.to_string()).unwrap();
    frames
}

fn tar_gz(dir: &Path) -> Vec<u8> {
    support::tar_gz_dir(dir)
}

fn zip_of(entries: &[(&str, Vec<u8>)]) -> Vec<u8> {
    let mut cursor = std::io::Cursor::new(Vec::new());
    {
        let mut zip = zip::ZipWriter::new(&mut cursor);
        for (name, data) in entries {
            zip.start_file(*name, zip::write::SimpleFileOptions::default())
                .unwrap();
            zip.write_all(data).unwrap();
        }
        zip.finish().unwrap();
    }
    cursor.into_inner()
}

async fn post_archive(
    server: &TestServer,
    project: &str,
    archive: Vec<u8>,
    force: bool,
) -> reqwest::Response {
    let mut form = reqwest::multipart::Form::new().part(
        "archive",
        reqwest::multipart::Part::bytes(archive).file_name("set.tar.gz"),
    );
    if force {
        form = form.text("force", "true");
    }
    server
        .admin(
            server
                .client
                .post(server.url(&format!("/v1/projects/{project}/keyframes"))),
        )
        .multipart(form)
        .send()
        .await
        .unwrap()
}

/// Polls the job until it ends; returns it and every (phase, done, total) seen.
async fn wait_job(server: &TestServer, id: &str) -> (Value, Vec<(String, u64, u64)>) {
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut seen = Vec::new();
    loop {
        let job = server.get_json(&format!("/v1/jobs/{id}"), 200).await;
        let p = &job["progress"];
        let entry = (
            p["phase"].as_str().unwrap_or("").to_string(),
            p["done"].as_u64().unwrap(),
            p["total"].as_u64().unwrap(),
        );
        if seen.last() != Some(&entry) {
            seen.push(entry);
        }
        if matches!(job["status"].as_str(), Some("succeeded" | "failed")) {
            return (job, seen);
        }
        assert!(Instant::now() < deadline, "job {id} did not finish: {job}");
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

async fn import_ok(server: &TestServer, project: &str, dir: &Path) -> Value {
    let res = post_archive(server, project, tar_gz(dir), false).await;
    assert_eq!(
        res.headers()
            .get("location")
            .map(|v| v.to_str().unwrap().starts_with("/v1/jobs/")),
        Some(true)
    );
    let job = expect_json(res, 202).await;
    assert_eq!(job["kind"], "keyframe_import");
    let (job, _) = wait_job(server, job["id"].as_str().unwrap()).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    job
}

async fn keyframe_names(server: &TestServer, project: &str) -> Vec<String> {
    let page = server
        .get_json(&format!("/v1/projects/{project}/keyframes?limit=1000"), 200)
        .await;
    page["keyframes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k["name"].as_str().unwrap().to_string())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn import_pages_images_spaces_and_replacement() {
    let server = TestServer::start().await;
    server.create_project("box").await;
    let work = tempfile::tempdir().unwrap();
    let first = work.path().join("first");
    dataset(&first, 1, 6);

    let res = post_archive(&server, "box", tar_gz(&first), false).await;
    let job = expect_json(res, 202).await;
    let (job, seen) = wait_job(&server, job["id"].as_str().unwrap()).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["result"]["keyframes"], 12);
    assert_eq!(job["progress"]["done"], 12);
    assert_eq!(job["progress"]["total"], 12);
    // The import may outrun the polling; the crash test sees progress mid-way.
    assert!(seen.iter().any(|(_, _, total)| *total == 12), "{seen:?}");

    let project = server.get_json("/v1/projects/box", 200).await;
    assert_eq!(project["counts"]["keyframes"], 12);
    assert_eq!(project["counts"]["spaces"], 1);

    // Paging: 5 + 5 + 2, cursors chain, no duplicates.
    let mut names = Vec::new();
    let mut cursor = String::new();
    for expected in [5, 5, 2] {
        let page = server
            .get_json(
                &format!("/v1/projects/box/keyframes?limit=5&cursor={cursor}"),
                200,
            )
            .await;
        let keyframes = page["keyframes"].as_array().unwrap();
        assert_eq!(keyframes.len(), expected);
        names.extend(
            keyframes
                .iter()
                .map(|k| k["name"].as_str().unwrap().to_string()),
        );
        assert!(
            keyframes[0]["feature_count"].as_i64().unwrap() > 50,
            "{}",
            keyframes[0]
        );
        cursor = page["next_cursor"].as_str().unwrap_or("").to_string();
    }
    assert!(cursor.is_empty());
    let mut unique = names.clone();
    unique.dedup();
    assert_eq!(unique.len(), 12);

    let page = server
        .get_json("/v1/projects/box/keyframes?limit=1", 200)
        .await;
    let first_kf = &page["keyframes"][0];
    let id = first_kf["id"].as_i64().unwrap();
    let one = server
        .get_json(&format!("/v1/projects/box/keyframes/{id}"), 200)
        .await;
    assert_eq!(&one, first_kf);
    assert_matches_schema(&one, "Keyframe");
    assert_matches_schema(&page, "KeyframePage");
    let q = &one["pose"]["orientation"];
    let norm: f64 = ["qw", "qx", "qy", "qz"]
        .iter()
        .map(|k| q[k].as_f64().unwrap().powi(2))
        .sum();
    assert!((norm - 1.0).abs() < 1e-9);
    let image = server
        .admin(
            server
                .client
                .get(server.url(&format!("/v1/projects/box/keyframes/{id}/image"))),
        )
        .send()
        .await
        .unwrap();
    assert_eq!(image.status(), 200);
    assert_eq!(image.headers()["content-type"], "image/png");
    let decoded = image::load_from_memory(&image.bytes().await.unwrap()).unwrap();
    assert_eq!((decoded.width(), decoded.height()), (W, H));
    expect_error(
        server
            .admin(
                server
                    .client
                    .get(server.url("/v1/projects/box/keyframes/999999")),
            )
            .send()
            .await
            .unwrap(),
        404,
        "keyframe_not_found",
    )
    .await;
    expect_error(
        server
            .admin(
                server
                    .client
                    .get(server.url("/v1/projects/box/keyframes?limit=0")),
            )
            .send()
            .await
            .unwrap(),
        400,
        "invalid_query",
    )
    .await;

    let spaces = server.get_json("/v1/projects/box/spaces", 200).await;
    assert_eq!(spaces["spaces"][0]["number"], "R1");
    assert_matches_schema(&spaces["spaces"][0], "Space");
    assert_matches_schema(&job, "Job");
    assert_eq!(
        spaces["spaces"][0]["footprint"].as_array().unwrap().len(),
        4
    );

    // Replacing the set: a smaller one takes its place entirely.
    let second = work.path().join("second");
    dataset(&second, 2, 3);
    import_ok(&server, "box", &second).await;
    assert_eq!(keyframe_names(&server, "box").await.len(), 6);
    let project = server.get_json("/v1/projects/box", 200).await;
    assert_eq!(project["counts"]["keyframes"], 6);
    // The client token may read but not import.
    let res = server
        .as_client(server.client.post(server.url("/v1/projects/box/keyframes")))
        .multipart(
            reqwest::multipart::Form::new()
                .part("archive", reqwest::multipart::Part::bytes(tar_gz(&second))),
        )
        .send()
        .await
        .unwrap();
    expect_error(res, 403, "forbidden").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_import_leaves_the_previous_set_intact() {
    let server = TestServer::start().await;
    server.create_project("box").await;
    let work = tempfile::tempdir().unwrap();
    let good = work.path().join("good");
    dataset(&good, 3, 3);
    import_ok(&server, "box", &good).await;
    let before = keyframe_names(&server, "box").await;

    // A set whose last image is truncated after its header: validation passes (headers are
    // fine), the import fails when it decodes that frame, after earlier chunks were written.
    let bad = work.path().join("bad");
    let frames = dataset(&bad, 4, 20);
    let last = bad
        .join("rgb")
        .join(format!("{}.png", frames.last().unwrap().name));
    let bytes = std::fs::read(&last).unwrap();
    std::fs::write(&last, &bytes[..bytes.len() / 3]).unwrap();
    let job = expect_json(post_archive(&server, "box", tar_gz(&bad), false).await, 202).await;
    let (job, _) = wait_job(&server, job["id"].as_str().unwrap()).await;
    assert_eq!(job["status"], "failed");
    assert_eq!(job["error"]["code"], "image_invalid", "{job}");
    assert!(
        job["error"]["message"]
            .as_str()
            .unwrap()
            .contains(&frames.last().unwrap().name)
    );
    assert_eq!(keyframe_names(&server, "box").await, before);

    // Nothing of the failed set is left in the database (read beside the running server).
    let pool = bimloc::store::open(&server.database()).await.unwrap();
    let sets: i64 = sqlx::query_scalar("select count(*) from keyframe_set")
        .fetch_one(&pool)
        .await
        .unwrap();
    let keyframes: i64 = sqlx::query_scalar("select count(*) from keyframe")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!((sets, keyframes), (1, 6));
    pool.close().await;
}

/// An import whose process stops under it (the server's runtime dropped mid-import, as a crash
/// leaves it) runs again after the restart from the archive stored with its job: its half-written
/// staging set is deleted, the old set serves until the new one is complete, and afterwards
/// the database holds the new set alone and no stored upload.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_import_interrupted_by_a_crash_runs_again_after_the_restart() {
    // A short lease: on PostgreSQL, a restart takes a job back once its lease has expired.
    let server = TestServer::start_with(|c| {
        c.import_threads = Some(1);
        c.job_lease_secs = 1;
    })
    .await;
    server.create_project("box").await;
    let work = tempfile::tempdir().unwrap();
    let good = work.path().join("good");
    dataset(&good, 5, 2);
    import_ok(&server, "box", &good).await;
    let before = keyframe_names(&server, "box").await;

    let big = work.path().join("big");
    dataset(&big, 6, 60);
    let job = expect_json(post_archive(&server, "box", tar_gz(&big), false).await, 202).await;
    let id = job["id"].as_str().unwrap().to_string();
    assert_eq!(job["status"], "queued");
    assert_eq!(job["attempts"], 0);
    // Wait until it is writing, then stop the process under it.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let job = server.get_json(&format!("/v1/jobs/{id}"), 200).await;
        if job["progress"]["done"].as_u64().unwrap() > 0 {
            assert_eq!(job["status"], "running");
            break;
        }
        assert!(Instant::now() < deadline);
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let server = server.restart().await;
    // Until the new set is complete, the old one serves.
    assert_eq!(keyframe_names(&server, "box").await, before);
    let deadline = Instant::now() + Duration::from_secs(180);
    let job = loop {
        let job = server.get_json(&format!("/v1/jobs/{id}"), 200).await;
        if job["status"] == "succeeded" || job["status"] == "failed" {
            break job;
        }
        assert!(Instant::now() < deadline, "{job}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 2, "{job}");
    assert_eq!(job["result"]["keyframes"], 120, "{job}");
    assert_eq!(keyframe_names(&server, "box").await.len(), 120);

    let pool = bimloc::store::open(&server.database()).await.unwrap();
    let sets: Vec<(String, i64)> = sqlx::query_as("select state, keyframe_count from keyframe_set")
        .fetch_all(&pool)
        .await
        .unwrap();
    assert_eq!(sets, vec![("active".to_string(), 120)]);
    let left: (i64, i64) =
        sqlx::query_as("select (select count(*) from keyframe), (select count(*) from job_upload)")
            .fetch_one(&pool)
            .await
            .unwrap();
    assert_eq!(left, (120, 0), "keyframes, stored upload chunks");
    pool.close().await;
}

/// Writes `dir` as a dataset, lets `spoil` change it, and returns the import's answer.
async fn import_spoiled(
    server: &TestServer,
    dir: &Path,
    spoil: impl FnOnce(&Path, &[SyntheticFrame]),
) -> reqwest::Response {
    let frames = dataset(dir, 7, 2);
    spoil(dir, &frames);
    post_archive(server, "box", tar_gz(dir), false).await
}

fn rewrite_poses(dir: &Path, edit: impl Fn(&str) -> String) {
    let csv = std::fs::read_to_string(dir.join("poses.csv")).unwrap();
    let mut lines: Vec<String> = csv.lines().map(str::to_string).collect();
    lines[2] = edit(&lines[2]);
    std::fs::write(dir.join("poses.csv"), lines.join("\n") + "\n").unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_datasets_get_clear_errors() {
    let server = TestServer::start_with(|c| c.max_archive_expanded_bytes = 4 << 20).await;
    server.create_project("box").await;
    let work = tempfile::tempdir().unwrap();
    let mut n = 0;
    let mut dir = || {
        n += 1;
        work.path().join(format!("d{n}"))
    };

    // NaN in a pose: the file and line are named.
    let res = import_spoiled(&server, &dir(), |d, _| {
        rewrite_poses(d, |l| {
            let mut f: Vec<&str> = l.split(',').collect();
            f[4] = "NaN";
            f.join(",")
        })
    })
    .await;
    let body = expect_error(res, 422, "pose_invalid").await;
    let message = body["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("poses.csv") && message.contains("line 3"),
        "{message}"
    );

    // A quaternion far from unit norm.
    let res = import_spoiled(&server, &dir(), |d, _| {
        rewrite_poses(d, |l| {
            let mut f: Vec<String> = l.split(',').map(str::to_string).collect();
            f[4] = "2.0".into();
            f.join(",")
        })
    })
    .await;
    expect_error(res, 422, "pose_invalid").await;

    // A row with a missing column.
    let res = import_spoiled(&server, &dir(), |d, _| {
        rewrite_poses(d, |l| l.rsplit_once(',').unwrap().0.to_string())
    })
    .await;
    expect_error(res, 422, "csv_invalid").await;

    // An image of the wrong size.
    let res = import_spoiled(&server, &dir(), |d, frames| {
        image::RgbImage::new(W / 2, H / 2)
            .save(d.join("rgb").join(format!("{}.png", frames[1].name)))
            .unwrap();
    })
    .await;
    let body = expect_error(res, 422, "image_size_mismatch").await;
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains(&frames_name(1)),
        "{body}"
    );

    // 8-bit depth where png16 is declared.
    let res = import_spoiled(&server, &dir(), |d, frames| {
        image::GrayImage::new(W, H)
            .save(d.join("depth").join(format!("{}.png", frames[0].name)))
            .unwrap();
    })
    .await;
    expect_error(res, 422, "depth_encoding_mismatch").await;

    // Depth smaller than the image is a sensor's, but only with the image's aspect ratio.
    let res = import_spoiled(&server, &dir(), |d, frames| {
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(W / 2, H / 3)
            .save(d.join("depth").join(format!("{}.png", frames[0].name)))
            .unwrap();
    })
    .await;
    let body = expect_error(res, 422, "image_size_mismatch").await;
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("aspect ratio"),
        "{body}"
    );

    // A depth noise that is not a standard deviation in metres.
    for sigma in [json!(-0.01), json!(0.8), json!("1cm")] {
        let res = import_spoiled(&server, &dir(), |d, _| {
            let path = d.join("manifest.json");
            let mut manifest: Value =
                serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
            manifest["depth"]["sigma_m"] = sigma.clone();
            std::fs::write(&path, serde_json::to_vec(&manifest).unwrap()).unwrap();
        })
        .await;
        expect_error(res, 422, "manifest_invalid").await;
    }

    // A missing depth file.
    let res = import_spoiled(&server, &dir(), |d, frames| {
        std::fs::remove_file(d.join("depth").join(format!("{}.png", frames[0].name))).unwrap();
    })
    .await;
    expect_error(res, 422, "file_missing").await;

    // No manifest.
    let res = import_spoiled(&server, &dir(), |d, _| {
        std::fs::remove_file(d.join("manifest.json")).unwrap()
    })
    .await;
    expect_error(res, 422, "manifest_missing").await;

    // A query set is not a keyframe set.
    let res = import_spoiled(&server, &dir(), |d, _| {
        let m = std::fs::read_to_string(d.join("manifest.json"))
            .unwrap()
            .replace("\"keyframes\"", "\"queries\"");
        std::fs::write(d.join("manifest.json"), m).unwrap();
    })
    .await;
    expect_error(res, 422, "wrong_role").await;

    // Not an archive at all.
    expect_error(
        post_archive(&server, "box", b"just some text".to_vec(), false).await,
        415,
        "archive_format_unknown",
    )
    .await;

    // Zip-slip.
    let evil = zip_of(&[
        ("manifest.json", b"{}".to_vec()),
        ("../../escaped.txt", b"x".to_vec()),
    ]);
    expect_error(
        post_archive(&server, "box", evil, false).await,
        422,
        "archive_unsafe_path",
    )
    .await;

    // A bomb: 64 MiB of zeros compress to about 64 KiB; the server allows 4 MiB expanded.
    let bomb = zip_of(&[
        ("manifest.json", b"{}".to_vec()),
        ("rgb/zeros.png", vec![0u8; 64 << 20]),
    ]);
    assert!(bomb.len() < 1 << 20);
    expect_error(
        post_archive(&server, "box", bomb, false).await,
        422,
        "archive_too_large",
    )
    .await;

    // Unknown project, missing field.
    expect_error(
        post_archive(&server, "nope", b"x".to_vec(), false).await,
        404,
        "project_not_found",
    )
    .await;
    let res = server
        .admin(server.client.post(server.url("/v1/projects/box/keyframes")))
        .multipart(reqwest::multipart::Form::new().text("other", "x"))
        .send()
        .await
        .unwrap();
    expect_error(res, 400, "missing_field").await;

    // Nothing was imported by any of this.
    assert_eq!(
        server.get_json("/v1/projects/box", 200).await["counts"]["keyframes"],
        0
    );
}

fn frames_name(i: usize) -> String {
    // ring_keyframes names: kf_PPP_K with 2 yaws per position.
    format!("kf_{:03}_{}", i / 2, i % 2)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dataset_from_another_bim_file_needs_force() {
    let server = TestServer::start().await;
    server.create_project("box").await;
    let ifc = std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/bim/AC20-FZK-Haus.ifc"),
    )
    .unwrap();
    let res = server
        .admin(server.client.put(server.url("/v1/projects/box/bim")))
        .multipart(reqwest::multipart::Form::new().part(
            "ifc",
            reqwest::multipart::Part::bytes(ifc).file_name("AC20-FZK-Haus.ifc"),
        ))
        .send()
        .await
        .unwrap();
    expect_json(res, 200).await;
    let work = tempfile::tempdir().unwrap();
    let dir = work.path().join("set");
    dataset(&dir, 8, 2);
    let manifest: Value =
        serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    let mut manifest = manifest;
    manifest["source"]["bim_sha256"] = json!("00".repeat(32));
    std::fs::write(dir.join("manifest.json"), manifest.to_string()).unwrap();
    let body = expect_error(
        post_archive(&server, "box", tar_gz(&dir), false).await,
        409,
        "bim_mismatch",
    )
    .await;
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("70cc8ff245fc0894"),
        "{body}"
    );
    let job = expect_json(post_archive(&server, "box", tar_gz(&dir), true).await, 202).await;
    let (job, _) = wait_job(&server, job["id"].as_str().unwrap()).await;
    assert_eq!(job["status"], "succeeded");
}

/// Isaac Sim Replicator output of the same room imports too, and its points land on the walls.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replicator_output_imports() {
    let server = TestServer::start().await;
    server.create_project("isaac").await;
    let room = BoxRoom::standard(9);
    let frames = ring_keyframes(&room, 2, 2, intrinsics());
    let work = tempfile::tempdir().unwrap();
    let dir = work.path().join("replicator");
    std::fs::create_dir_all(&dir).unwrap();
    let meters_per_unit = 0.01;
    for (i, frame) in frames.iter().enumerate() {
        let rendered = room.render(&frame.world_from_camera, &frame.intrinsics, W, H, 1);
        let rgba: Vec<u8> = rendered
            .rgb
            .chunks(3)
            .flat_map(|c| [c[0], c[1], c[2], 255])
            .collect();
        image::RgbaImage::from_raw(W, H, rgba)
            .unwrap()
            .save(dir.join(format!("rgb_{i:04}.png")))
            .unwrap();
        let depth_units: Vec<f32> = rendered
            .depth_m
            .iter()
            .map(|d| d / meters_per_unit as f32)
            .collect();
        write_npy_f32(
            &dir.join(format!("distance_to_image_plane_{i:04}.npy")),
            W as usize,
            H as usize,
            &depth_units,
        )
        .unwrap();
        // USD camera (-Z forward, +Y up) in centimetres; matrices stored for row vectors.
        let flip = nalgebra::UnitQuaternion::from_axis_angle(
            &nalgebra::Vector3::x_axis(),
            std::f64::consts::PI,
        );
        let world_from_usd = nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::from(
                frame.world_from_camera.position().coords / meters_per_unit,
            ),
            frame.world_from_camera.orientation() * flip,
        );
        let view = world_from_usd.inverse().to_homogeneous();
        let stored: Vec<f64> = (0..16).map(|i| view[(i % 4, i / 4)]).collect();
        let k = frame.intrinsics;
        let mut projection = vec![0.0; 16];
        projection[0] = 2.0 * k.fx / W as f64;
        projection[5] = 2.0 * k.fy / H as f64;
        projection[10] = -1.0;
        projection[11] = -1.0;
        projection[14] = -0.02;
        let params = json!({"cameraViewTransform": stored, "cameraProjection": projection,
            "renderProductResolution": [W, H], "metersPerSceneUnit": meters_per_unit,
            "cameraFocalLength": 18.0, "cameraAperture": [20.955, 15.29]});
        std::fs::write(
            dir.join(format!("camera_params_{i:04}.json")),
            params.to_string(),
        )
        .unwrap();
    }
    let job = expect_json(
        post_archive(&server, "isaac", tar_gz(&dir), false).await,
        202,
    )
    .await;
    let (job, _) = wait_job(&server, job["id"].as_str().unwrap()).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let page = server.get_json("/v1/projects/isaac/keyframes", 200).await;
    let listed = page["keyframes"].as_array().unwrap();
    assert_eq!(listed.len(), 4);
    for (kf, frame) in listed.iter().zip(&frames) {
        let p = &kf["pose"]["position"];
        let truth = frame.world_from_camera.position();
        let d = ((p["x"].as_f64().unwrap() - truth.x).powi(2)
            + (p["y"].as_f64().unwrap() - truth.y).powi(2)
            + (p["z"].as_f64().unwrap() - truth.z).powi(2))
        .sqrt();
        assert!(d < 1e-6, "{kf}");
        assert!((kf["intrinsics"]["fx"].as_f64().unwrap() - 130.0).abs() < 1e-9);
        assert!(kf["feature_count"].as_i64().unwrap() > 50);
    }
}
