//! Hostile clients, over a real socket: each test is named for a defect a hostile (or merely
//! careless) client found, and fails when it comes back.

mod support;

use std::time::{Duration, Instant};

use bimloc::geometry::{Intrinsics, Point3, WorldFromCamera};
use bimloc::synthetic::BoxRoom;
use reqwest::multipart::{Form, Part};
use serde_json::json;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use support::{TestServer, expect_error, expect_json, metric};

/// Reads until the server closes the connection (EOF or reset); how long that took, or `None`
/// when it stayed open for `within`.
async fn closed_within(stream: &mut TcpStream, within: Duration) -> Option<Duration> {
    let start = Instant::now();
    let mut buf = [0u8; 1024];
    loop {
        let left = within.checked_sub(start.elapsed())?;
        match tokio::time::timeout(left, stream.read(&mut buf)).await {
            Err(_) => return None,
            Ok(Ok(0)) | Ok(Err(_)) => return Some(start.elapsed()),
            Ok(Ok(_)) => continue,
        }
    }
}

fn addr(s: &TestServer) -> String {
    s.base.trim_start_matches("http://").to_owned()
}

/// `/healthz` on a fresh connection (no pooling), timed.
async fn healthz(s: &TestServer) -> (u16, Duration) {
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(0)
        .timeout(Duration::from_secs(30))
        .build()
        .unwrap();
    let start = Instant::now();
    let res = client.get(s.url("/healthz")).send().await.expect("healthz");
    (res.status().as_u16(), start.elapsed())
}

/// Connections that sent half a request line used to stay open for good: enough of them used
/// every descriptor and `/healthz` stopped answering. Now at most `--max-connections` are open,
/// `/healthz` still gets in, and each is closed within `--header-timeout-secs`.
#[tokio::test]
async fn half_request_lines_neither_exhaust_connections_nor_stop_healthz() {
    let s = TestServer::start_with(|c| {
        c.max_connections = 64;
        c.header_timeout_secs = 3;
    })
    .await;
    let mut slow = Vec::new();
    for _ in 0..300 {
        let mut stream = TcpStream::connect(addr(&s)).await.expect("connect");
        stream.write_all(b"GET /healthz HT").await.expect("write");
        slow.push(stream);
    }
    let (status, took) = healthz(&s).await;
    assert_eq!(status, 200);
    // Generous for a loaded 2-core machine; blocked, it never answered at all.
    assert!(took < Duration::from_secs(5), "/healthz took {took:?}");
    // Every slow connection is closed: the older ones at once (to make room), the newest 64
    // within the header timeout (3 s; 12 s allows for a loaded machine).
    let start = Instant::now();
    for (i, stream) in slow.iter_mut().enumerate() {
        let left = Duration::from_secs(12).saturating_sub(start.elapsed());
        assert!(
            closed_within(stream, left).await.is_some(),
            "slow connection {i} still open {:?} after the last was opened",
            start.elapsed()
        );
    }
    let (status, _) = healthz(&s).await;
    assert_eq!(status, 200);
}

/// A connection that never sends a byte, and a kept-alive one nobody uses, used to stay open
/// for good. Now the first is closed after the header timeout and the second after the
/// keep-alive timeout.
#[tokio::test]
async fn silent_and_idle_keep_alive_connections_are_closed() {
    let s = TestServer::start_with(|c| {
        c.header_timeout_secs = 2;
        c.keep_alive_secs = 3;
    })
    .await;
    let mut silent = TcpStream::connect(addr(&s)).await.unwrap();
    let mut kept = TcpStream::connect(addr(&s)).await.unwrap();
    kept.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    // The answer first (keep-alive: the connection stays open after it).
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(10), kept.read(&mut buf))
        .await
        .expect("an answer")
        .unwrap();
    assert!(buf[..n].starts_with(b"HTTP/1.1 200"), "{:?}", &buf[..n]);
    let silent_closed = closed_within(&mut silent, Duration::from_secs(15))
        .await
        .expect("the silent connection is closed");
    assert!(
        silent_closed >= Duration::from_millis(1500),
        "closed too early: {silent_closed:?}"
    );
    let kept_closed = closed_within(&mut kept, Duration::from_secs(15))
        .await
        .expect("the idle kept-alive connection is closed");
    // It stays usable for a while (keep-alive 3 s, less the time the silent one took).
    assert!(
        silent_closed + kept_closed >= Duration::from_millis(2500),
        "closed too early: {:?}",
        silent_closed + kept_closed
    );
}

/// A request in flight is not cut off by the timeouts (a body sent slower than both), and a
/// full set of idle connections does not keep a real request out.
#[tokio::test]
async fn busy_connections_are_not_cut_off() {
    let s = TestServer::start_with(|c| {
        c.header_timeout_secs = 1;
        c.keep_alive_secs = 1;
        c.max_connections = 4;
        c.admin_token = None;
        c.client_token = None;
    })
    .await;
    let mut stream = TcpStream::connect(addr(&s)).await.unwrap();
    let body = br#"{"name": "Slow Body"}"#;
    let head = format!(
        "POST /v1/projects HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes()).await.unwrap();
    stream.write_all(&body[..5]).await.unwrap();
    tokio::time::sleep(Duration::from_millis(2500)).await;
    stream.write_all(&body[5..]).await.unwrap();
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(10), stream.read(&mut buf))
        .await
        .expect("an answer")
        .unwrap();
    assert!(
        buf[..n].starts_with(b"HTTP/1.1 201"),
        "{}",
        String::from_utf8_lossy(&buf[..n])
    );
    // Four idle connections fill the limit; the next real request still gets in.
    let mut idle = Vec::new();
    for _ in 0..4 {
        idle.push(TcpStream::connect(addr(&s)).await.unwrap());
    }
    let (status, _) = healthz(&s).await;
    assert_eq!(status, 200);
}

// ---- Memory ----------------------------------------------------------------------------------

fn spaces() -> serde_json::Value {
    json!({"spaces": [{"number": "R1", "name": "Box room", "storey": "EG", "elevation": 0.0,
        "z_min": 0.0, "z_max": 3.0, "footprint": [[0, 0], [6, 0], [6, 4], [0, 4]]}]})
}

/// The metric once it reads `value`, or its last reading after `within` (for effects that
/// follow a job's end: the job is seen `succeeded` just before the import's last step runs).
async fn metric_settles(s: &TestServer, name: &str, value: f64, within: Duration) -> f64 {
    let deadline = Instant::now() + within;
    loop {
        let now = metric(s, name).await;
        if now == value || Instant::now() > deadline {
            return now;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

const PHOTO_K: Intrinsics = Intrinsics {
    fx: 560.0,
    fy: 560.0,
    cx: 319.5,
    cy: 239.5,
};

fn encode(img: &image::DynamicImage, format: image::ImageFormat) -> Vec<u8> {
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), format)
        .unwrap();
    bytes
}

/// A 640x480 photo of `room` near where its keyframes were taken, and its prior.
fn photo_of(room: &BoxRoom, format: image::ImageFormat) -> (Vec<u8>, WorldFromCamera) {
    let truth = BoxRoom::look(Point3::new(2.4, 1.7, 1.45), 0.9, 0.1, 0.03);
    let r = room.render(&truth, &PHOTO_K, 640, 480, 2);
    let img = image::DynamicImage::ImageRgb8(image::RgbImage::from_raw(640, 480, r.rgb).unwrap());
    (encode(&img, format), truth)
}

fn prior_fields(prior: &WorldFromCamera, store: bool) -> Vec<(&'static str, String)> {
    let q = prior.orientation();
    let c = prior.position();
    vec![
        (
            "intrinsics",
            json!({"fx": PHOTO_K.fx, "fy": PHOTO_K.fy, "cx": PHOTO_K.cx, "cy": PHOTO_K.cy})
                .to_string(),
        ),
        (
            "prior",
            json!({"position": {"x": c.x, "y": c.y, "z": c.z},
                   "orientation": {"qw": q.w, "qx": q.i, "qy": q.j, "qz": q.k}})
            .to_string(),
        ),
        ("options", json!({ "store": store }).to_string()),
    ]
}

async fn localize(
    s: &TestServer,
    project: &str,
    image: Vec<u8>,
    fields: &[(&str, String)],
) -> reqwest::Response {
    let mut form = Form::new().part("image", Part::bytes(image).file_name("photo"));
    for (name, value) in fields {
        form = form.text(name.to_string(), value.clone());
    }
    s.admin(
        s.client
            .post(s.url(&format!("/v1/projects/{project}/localize"))),
    )
    .multipart(form)
    .send()
    .await
    .unwrap()
}

/// The keyframe index cache kept every project's index for good, deleted projects and replaced
/// sets too. Now a deleted project's index goes at once, a replaced set's when its import ends,
/// and with a small budget only the most recently used index stays.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_index_cache_forgets_deleted_projects_and_keeps_to_its_budget() {
    // 1 byte: any index is over it, so only the newest stays.
    let s = TestServer::start_with(|c| c.index_cache_bytes = 1).await;
    let room = BoxRoom::standard(21);
    let (photo, prior) = photo_of(&room, image::ImageFormat::Png);
    for project in ["one", "two"] {
        s.create_project(project).await;
        support::import_box_room(&s, project, &room, &spaces()).await;
        let res = localize(&s, project, photo.clone(), &prior_fields(&prior, false)).await;
        expect_json(res, 200).await;
    }
    assert_eq!(metric(&s, "bimloc_index_cache_projects").await, 1.0);
    assert!(metric(&s, "bimloc_index_cache_bytes").await > 100_000.0);
    // Replacing a set drops the old set's index when the import ends (just after its job reads
    // `succeeded`: the success is recorded in the transaction that activates the set).
    support::import_box_room(&s, "two", &room, &spaces()).await;
    assert_eq!(
        metric_settles(
            &s,
            "bimloc_index_cache_projects",
            0.0,
            Duration::from_secs(10)
        )
        .await,
        0.0
    );
    let res = localize(&s, "two", photo.clone(), &prior_fields(&prior, false)).await;
    expect_json(res, 200).await;
    assert_eq!(metric(&s, "bimloc_index_cache_projects").await, 1.0);
    let res = s
        .admin(s.client.delete(s.url("/v1/projects/two")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 204);
    assert_eq!(metric(&s, "bimloc_index_cache_projects").await, 0.0);
    assert_eq!(metric(&s, "bimloc_index_cache_bytes").await, 0.0);
}

/// A small PNG of 8000 x 8000 used to cost 350-450 MB to decode. Photos over
/// `--max-photo-pixels` are refused from their header, before decoding.
#[tokio::test]
async fn a_huge_png_is_refused_before_it_is_decoded() {
    let s = TestServer::start().await;
    s.create_project("box").await;
    let big = image::DynamicImage::ImageLuma8(image::GrayImage::new(5000, 5000));
    let bytes = encode(&big, image::ImageFormat::Png);
    assert!(bytes.len() < 1 << 20, "a small file: {} bytes", bytes.len());
    let prior = BoxRoom::look(Point3::new(2.4, 1.7, 1.45), 0.9, 0.1, 0.03);
    let res = localize(&s, "box", bytes, &prior_fields(&prior, false)).await;
    let body = expect_error(res, 422, "image_too_large").await;
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("24000000"),
        "{body}"
    );
}

// ---- Client mistakes that used to answer 500 -------------------------------------------------

fn zip_of(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut cursor = std::io::Cursor::new(Vec::new());
    {
        let mut zip = zip::ZipWriter::new(&mut cursor);
        for (name, data) in entries {
            zip.start_file(*name, zip::write::SimpleFileOptions::default())
                .unwrap();
            std::io::Write::write_all(&mut zip, data).unwrap();
        }
        zip.finish().unwrap();
    }
    cursor.into_inner()
}

async fn post_archive(
    s: &TestServer,
    project: &str,
    archive: Vec<u8>,
    file_name: &'static str,
) -> reqwest::Response {
    let form = Form::new().part("archive", Part::bytes(archive).file_name(file_name));
    s.admin(
        s.client
            .post(s.url(&format!("/v1/projects/{project}/keyframes"))),
    )
    .multipart(form)
    .send()
    .await
    .unwrap()
}

/// An archive with a file and a directory of the same name (`a`, `a/b`) or a 300-character
/// name used to answer 500 (EEXIST, ENOTDIR, ENAMETOOLONG from the file system).
#[tokio::test]
async fn archives_with_clashing_or_overlong_names_are_client_errors() {
    let s = TestServer::start().await;
    s.create_project("box").await;
    let res = post_archive(
        &s,
        "box",
        zip_of(&[("a", b"file"), ("a/b", b"under it")]),
        "set.zip",
    )
    .await;
    expect_error(res, 422, "archive_path_conflict").await;
    let res = post_archive(
        &s,
        "box",
        zip_of(&[("a/b", b"under it"), ("a", b"file")]),
        "set.zip",
    )
    .await;
    expect_error(res, 422, "archive_path_conflict").await;
    let long = "x".repeat(300);
    let res = post_archive(
        &s,
        "box",
        zip_of(&[(long.as_str(), b"name too long")]),
        "set.zip",
    )
    .await;
    expect_error(res, 422, "archive_name_too_long").await;
    // Nothing half-written is left behind in the work directory.
    let left: Vec<_> = std::fs::read_dir(std::env::temp_dir())
        .unwrap()
        .flatten()
        .filter(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with(&format!("bimloc-import-p{}-", std::process::id()))
        })
        .filter(|e| e.path().join("a").exists() || e.path().join(&long).exists())
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

/// The first 4000 bytes of a JPEG photo used to localize (the rest filled grey) and, with
/// `store`, be kept. Now a truncated or garbled JPEG is 422 `image_invalid`, nothing stored.
#[tokio::test]
async fn truncated_jpeg_photos_are_refused_and_not_stored() {
    let s = TestServer::start().await;
    s.create_project("box").await;
    let room = BoxRoom::standard(21);
    let (jpeg, prior) = photo_of(&room, image::ImageFormat::Jpeg);
    assert!(jpeg.len() > 8000);
    let res = localize(
        &s,
        "box",
        jpeg[..4000].to_vec(),
        &prior_fields(&prior, true),
    )
    .await;
    expect_error(res, 422, "image_invalid").await;
    let mut garbled = jpeg.clone();
    let n = garbled.len();
    garbled[n / 2..n / 2 + 64].fill(0xFF);
    garbled[n / 2 + 64] = 0xC4;
    let res = localize(&s, "box", garbled, &prior_fields(&prior, true)).await;
    expect_error(res, 422, "image_invalid").await;
    // The whole photo is not refused for its bytes (the project has no keyframes to match).
    let res = localize(&s, "box", jpeg, &prior_fields(&prior, false)).await;
    let status = res.status().as_u16();
    let body = res.text().await.unwrap();
    assert!(!body.contains("image_invalid"), "{status} {body}");
    let list = s.get_json("/v1/projects/box/localizations", 200).await;
    assert_eq!(list["localizations"], json!([]), "{list}");
}

/// Keyframe import used to accept JPEGs with garbled or missing data.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_keyframe_set_with_a_truncated_jpeg_is_refused() {
    let s = TestServer::start().await;
    s.create_project("box").await;
    let work = tempfile::tempdir().unwrap();
    let dir = work.path().join("set");
    let room = BoxRoom::standard(3);
    let k = Intrinsics {
        fx: 130.0,
        fy: 130.0,
        cx: 79.5,
        cy: 59.5,
    };
    let frames = bimloc::synthetic::ring_keyframes(&room, 2, 2, k);
    bimloc::synthetic::write_dataset(&dir, &room, &frames, 160, 120, "keyframes").unwrap();
    let png_path = dir.join("rgb").join(format!("{}.png", frames[1].name));
    let img = image::open(&png_path).unwrap();
    std::fs::remove_file(&png_path).unwrap();
    let jpeg = encode(&img, image::ImageFormat::Jpeg);
    std::fs::write(
        dir.join("rgb").join(format!("{}.jpg", frames[1].name)),
        &jpeg[..jpeg.len() * 2 / 3],
    )
    .unwrap();
    let res = post_archive(&s, "box", support::tar_gz_dir(&dir), "set.tar.gz").await;
    let job = expect_json(res, 202).await;
    let id = job["id"].as_str().unwrap();
    let job = support::finished_job(&s, id, Duration::from_secs(60)).await;
    assert_eq!(job["status"], "failed", "{job}");
    assert_eq!(job["error"]["code"], "image_invalid", "{job}");
    assert!(
        job["error"]["message"].as_str().unwrap().contains(".jpg"),
        "{job}"
    );
}

/// A form field over its own limit used to answer 413 with the route's limit in the message.
#[tokio::test]
async fn a_form_field_over_its_own_limit_is_400_invalid_field() {
    let s = TestServer::start().await;
    s.create_project("box").await;
    let fields = vec![("intrinsics", format!("{{\"fx\": {}1}}", "0".repeat(5000)))];
    let res = localize(&s, "box", vec![1, 2, 3], &fields).await;
    let body = expect_error(res, 400, "invalid_field").await;
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("intrinsics"),
        "{body}"
    );
}

/// Deleting a project while a stored localization on it ran used to answer that localization
/// 500 (a foreign-key failure on insert). The race is timed to hit the window (the delete
/// lands while the photo is being matched); whichever way it falls, never a 5xx.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deleting_a_project_during_a_stored_localization_is_not_a_500() {
    let s = TestServer::start().await;
    let room = BoxRoom::standard(21);
    let (photo, prior) = photo_of(&room, image::ImageFormat::Png);
    let mut hit = 0;
    for round in 0..3 {
        s.create_project("box").await;
        support::import_box_room(&s, "box", &room, &spaces()).await;
        let started = Instant::now();
        expect_json(
            localize(&s, "box", photo.clone(), &prior_fields(&prior, false)).await,
            200,
        )
        .await;
        let took = started.elapsed();
        let stored = prior_fields(&prior, true);
        let racing = localize(&s, "box", photo.clone(), &stored);
        let deleting = async {
            tokio::time::sleep(took / 2).await;
            s.admin(s.client.delete(s.url("/v1/projects/box")))
                .send()
                .await
                .unwrap()
        };
        let (res, deleted) = tokio::join!(racing, deleting);
        assert_eq!(deleted.status(), 204);
        let status = res.status().as_u16();
        let body = res.text().await.unwrap();
        assert!(status < 500, "round {round}: {status} {body}");
        if status == 404 {
            assert!(body.contains("project_not_found"), "{body}");
            hit += 1;
        }
    }
    eprintln!("the delete landed during the localization in {hit} of 3 rounds");
}

/// An external writer holding the database's lock past the busy timeout used to make a write
/// answer 500. Now: 503 `database_busy` with Retry-After, and `/healthz` answers meanwhile.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_locked_by_another_writer_answers_503_with_retry_after() {
    use sqlx::Connection;
    let s = TestServer::start().await;
    let bimloc::store::Location::Sqlite(path) = s.database() else {
        panic!("this test holds a SQLite lock: run it on SQLite");
    };
    let url = format!("sqlite://{}", path.display());
    let mut other = sqlx::SqliteConnection::connect(&url).await.unwrap();
    sqlx::query("begin immediate")
        .execute(&mut other)
        .await
        .unwrap();
    let writing = s
        .admin(s.client.post(s.url("/v1/projects")))
        .json(&json!({"name": "Locked Out"}))
        .send();
    let health = async {
        tokio::time::sleep(Duration::from_millis(500)).await;
        healthz(&s).await
    };
    let (res, (health_status, health_took)) = tokio::join!(writing, health);
    let res = res.unwrap();
    assert_eq!(health_status, 200);
    assert!(health_took < Duration::from_secs(5), "{health_took:?}");
    assert_eq!(res.status(), 503);
    let retry = res
        .headers()
        .get("retry-after")
        .map(|v| v.to_str().unwrap().to_owned());
    assert!(retry.is_some_and(|v| v.parse::<u32>().is_ok()));
    expect_error(res, 503, "database_busy").await;
    sqlx::query("rollback").execute(&mut other).await.unwrap();
    s.post_json("/v1/projects", &json!({"name": "Let In"}), 201)
        .await;
}

/// Temporary uploads and unpacked archives survived a crash (2 + 8 GiB at most by default).
/// Now start-up removes those of a process that no longer runs and keeps a live one's.
#[tokio::test]
async fn start_up_removes_the_temporary_files_a_crash_left() {
    let work = tempfile::tempdir().unwrap();
    // No process has this id (pid_max is at most 2^22).
    let dead_upload = work.path().join("bimloc-upload-p4000000000-abc");
    let dead_import = work.path().join("bimloc-import-p4000000000-def");
    let live = work
        .path()
        .join(format!("bimloc-upload-p{}-mine", std::process::id()));
    let other = work.path().join("unrelated-file");
    std::fs::write(&dead_upload, b"half an archive").unwrap();
    std::fs::create_dir_all(dead_import.join("rgb")).unwrap();
    std::fs::write(dead_import.join("rgb/k0.png"), b"x").unwrap();
    std::fs::write(&live, b"in use").unwrap();
    std::fs::write(&other, b"not ours").unwrap();
    let dir = work.path().to_owned();
    let _s = TestServer::start_with(move |c| c.work_dir = Some(dir)).await;
    assert!(!dead_upload.exists());
    assert!(!dead_import.exists());
    assert!(live.exists());
    assert!(other.exists());
}

/// A running import held no CPU worker although the docs say it counts against
/// `--cpu-workers`. With one worker, a localize during an import is now 503 `busy`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_running_import_holds_a_cpu_worker() {
    let s = TestServer::start_with(|c| {
        c.cpu_workers = Some(1);
        c.import_threads = Some(1);
    })
    .await;
    let room = BoxRoom::standard(21);
    s.create_project("box").await;
    // The first import makes the project localizable; the second runs while we localize.
    support::import_box_room(&s, "box", &room, &spaces()).await;
    let (photo, prior) = photo_of(&room, image::ImageFormat::Png);
    let work = tempfile::tempdir().unwrap();
    let dir = work.path().join("set");
    let k = Intrinsics {
        fx: 260.0,
        fy: 260.0,
        cx: 159.5,
        cy: 119.5,
    };
    let frames = bimloc::synthetic::ring_keyframes(&room, 8, 6, k);
    bimloc::synthetic::write_dataset(&dir, &room, &frames, 320, 240, "keyframes").unwrap();
    let res = post_archive(&s, "box", support::tar_gz_dir(&dir), "set.tar.gz").await;
    let job = expect_json(res, 202).await;
    let id = job["id"].as_str().unwrap().to_owned();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let job = s.get_json(&format!("/v1/jobs/{id}"), 200).await;
        match job["status"].as_str() {
            Some("running") => break,
            Some("queued") => {}
            _ => panic!("the import ended before it was seen running: {job}"),
        }
        assert!(Instant::now() < deadline, "{job}");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let res = localize(&s, "box", photo.clone(), &prior_fields(&prior, false)).await;
    assert!(res.headers().contains_key("retry-after"));
    expect_error(res, 503, "busy").await;
    let job = support::finished_job(&s, &id, Duration::from_secs(60)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    expect_json(
        localize(&s, "box", photo, &prior_fields(&prior, false)).await,
        200,
    )
    .await;
}

// ---- Browsers --------------------------------------------------------------------------------

/// CORS used to answer `Access-Control-Allow-Headers: *`, which the Fetch standard does not let
/// cover `Authorization`: a browser app could not send its token.
#[tokio::test]
async fn cors_lists_the_headers_it_allows_authorization_included() {
    let s =
        TestServer::start_with(|c| c.cors_origins = vec!["https://app.example.org".into()]).await;
    let res = s
        .client
        .request(reqwest::Method::OPTIONS, s.url("/v1/projects"))
        .header("origin", "https://app.example.org")
        .header("access-control-request-method", "POST")
        .header(
            "access-control-request-headers",
            "authorization,content-type",
        )
        .send()
        .await
        .unwrap();
    assert!(res.status().is_success(), "{}", res.status());
    let allowed = res
        .headers()
        .get("access-control-allow-headers")
        .map(|v| v.to_str().unwrap().to_ascii_lowercase())
        .unwrap_or_default();
    assert_ne!(allowed.trim(), "*");
    assert!(allowed.contains("authorization"), "{allowed}");
    assert!(allowed.contains("content-type"), "{allowed}");
}

/// `/docs` sent no Content-Security-Policy and its Swagger UI kept the token in localStorage.
#[tokio::test]
async fn docs_have_a_csp_and_do_not_persist_the_token() {
    let s = TestServer::start().await;
    let res = s.client.get(s.url("/docs/")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    let csp = res
        .headers()
        .get("content-security-policy")
        .map(|v| v.to_str().unwrap().to_owned())
        .unwrap_or_default();
    assert!(csp.contains("script-src 'self'"), "{csp:?}");
    assert!(csp.contains("frame-ancestors 'none'"), "{csp:?}");
    let init = s.get_text("/docs/swagger-initializer.js").await;
    assert!(init.contains("\"persistAuthorization\": false"), "{init}");
}

/// Stopping waits for requests in flight only: idle kept-alive and silent connections do not
/// hold a stop for the whole grace period.
#[tokio::test]
async fn a_stop_does_not_wait_for_idle_connections() {
    let mut s = TestServer::start_with(|c| c.shutdown_grace_secs = 30).await;
    let mut kept = TcpStream::connect(addr(&s)).await.unwrap();
    kept.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(10), kept.read(&mut buf))
        .await
        .expect("an answer")
        .unwrap();
    assert!(buf[..n].starts_with(b"HTTP/1.1 200"));
    let _silent = TcpStream::connect(addr(&s)).await.unwrap();
    let started = Instant::now();
    let stopped = tokio::task::spawn_blocking(move || s.stop_now())
        .await
        .unwrap();
    assert!(stopped.is_some_and(|r| r.is_ok()));
    assert!(
        started.elapsed() < Duration::from_secs(15),
        "the stop took {:?} (grace 30 s)",
        started.elapsed()
    );
}
