//! Two replicas on one PostgreSQL database, each a real `bimloc serve` process: projects, jobs
//! and keyframe sets written through one are seen through the other at once, their caches follow
//! the other's imports, an import queued through one that does not import is run by the other,
//! and when the one importing is killed (SIGKILL, mid-import) the other takes the job back
//! within a lease and runs it again from its stored upload, keeping the previous active set
//! until the new one is complete.
//!
//! PostgreSQL is always needed here (a throw-away server unless `BIMLOC_TEST_POSTGRES_URL` is
//! set; see `tests/support`): without it these tests fail, they do not skip.

mod support;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use bimloc::geometry::{Intrinsics, Point3, UnitQuaternion, WorldFromCamera};
use bimloc::store::Location;
use bimloc::synthetic::BoxRoom;
use serde_json::{Value, json};
use support::{ADMIN_TOKEN, CLIENT_TOKEN, expect_json, tar_gz_dir};

/// Seconds a replica's job lease lasts in these tests (the service's default is 30).
const LEASE_SECS: u64 = 2;

/// One `bimloc serve` process.
struct Replica {
    base: String,
    child: Child,
    log: PathBuf,
    client: reqwest::Client,
}

impl Replica {
    async fn start(db: &Location, log_dir: &Path, name: &str) -> Replica {
        Self::start_with(db, log_dir, name, &[]).await
    }

    /// A replica with `extra` arguments to `bimloc serve`.
    async fn start_with(db: &Location, log_dir: &Path, name: &str, extra: &[&str]) -> Replica {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .unwrap()
            .port();
        let log = log_dir.join(format!("{name}.log"));
        let child = Command::new(env!("CARGO_BIN_EXE_bimloc"))
            .arg("serve")
            .args(["--bind", &format!("127.0.0.1:{port}")])
            .args(["--db", &db_url(db)])
            .args(["--admin-token", ADMIN_TOKEN, "--client-token", CLIENT_TOKEN])
            .args(["--job-lease-secs", &LEASE_SECS.to_string()])
            .args(["--import-threads", "1", "--cpu-workers", "2"])
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .expect("starting bimloc serve");
        let mut replica = Replica {
            base: format!("http://127.0.0.1:{port}"),
            child,
            log,
            client: reqwest::Client::builder()
                .timeout(Duration::from_secs(60))
                .build()
                .unwrap(),
        };
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            if let Ok(Some(status)) = replica.child.try_wait() {
                panic!("{name} exited ({status}): {}", replica.log_text());
            }
            if let Ok(res) = replica.client.get(replica.url("/healthz")).send().await
                && res.status().is_success()
            {
                return replica;
            }
            assert!(Instant::now() < deadline, "{name} did not answer /healthz");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    async fn get(&self, path: &str) -> reqwest::Response {
        self.client
            .get(self.url(path))
            .bearer_auth(ADMIN_TOKEN)
            .send()
            .await
            .unwrap()
    }

    async fn get_json(&self, path: &str, status: u16) -> Value {
        expect_json(self.get(path).await, status).await
    }

    async fn create_project(&self, id: &str) {
        let res = self
            .client
            .post(self.url("/v1/projects"))
            .bearer_auth(ADMIN_TOKEN)
            .json(&json!({"name": id, "id": id}))
            .send()
            .await
            .unwrap();
        expect_json(res, 201).await;
    }

    /// Posts a keyframe archive; the queued job.
    async fn post_keyframes(&self, project: &str, archive: Vec<u8>, features: &str) -> Value {
        let form = reqwest::multipart::Form::new()
            .part(
                "archive",
                reqwest::multipart::Part::bytes(archive).file_name("set.tar.gz"),
            )
            .text("features", features.to_string());
        let res = self
            .client
            .post(self.url(&format!("/v1/projects/{project}/keyframes")))
            .bearer_auth(ADMIN_TOKEN)
            .multipart(form)
            .send()
            .await
            .unwrap();
        expect_json(res, 202).await
    }

    /// Polls the job (through this replica) until `done` says so; its JSON.
    async fn wait_job(&self, id: &str, within: Duration, done: impl Fn(&Value) -> bool) -> Value {
        let deadline = Instant::now() + within;
        loop {
            let job = self.get_json(&format!("/v1/jobs/{id}"), 200).await;
            if done(&job) {
                return job;
            }
            assert!(Instant::now() < deadline, "job after {within:?}: {job}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    async fn localize(
        &self,
        project: &str,
        photo: Vec<u8>,
        prior: &WorldFromCamera,
    ) -> reqwest::Response {
        let q = prior.orientation();
        let c = prior.position();
        let form = reqwest::multipart::Form::new()
            .part(
                "image",
                reqwest::multipart::Part::bytes(photo).file_name("photo.png"),
            )
            .text(
                "intrinsics",
                json!({"fx": PHOTO_K.fx, "fy": PHOTO_K.fy, "cx": PHOTO_K.cx, "cy": PHOTO_K.cy})
                    .to_string(),
            )
            .text(
                "prior",
                json!({"position": {"x": c.x, "y": c.y, "z": c.z},
                       "orientation": {"qw": q.w, "qx": q.i, "qy": q.j, "qz": q.k}})
                .to_string(),
            );
        self.client
            .post(self.url(&format!("/v1/projects/{project}/localize")))
            .bearer_auth(CLIENT_TOKEN)
            .multipart(form)
            .send()
            .await
            .unwrap()
    }

    /// The process id (the middle part of its job owner name, `host/pid/random`).
    fn pid(&self) -> u32 {
        self.child.id()
    }

    /// SIGKILL: no shutdown, no cleanup.
    fn kill_9(&mut self) {
        self.child.kill().expect("kill -9");
        self.child.wait().expect("reaped");
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn db_url(db: &Location) -> String {
    match db {
        Location::Postgres(url) => url.clone(),
        Location::Sqlite(_) => unreachable!("replicas share a PostgreSQL database"),
    }
}

const PHOTO_K: Intrinsics = Intrinsics {
    fx: 560.0,
    fy: 560.0,
    cx: 319.5,
    cy: 239.5,
};

/// A keyframe archive of `room`: `positions` x 6 directions at `width` x `height`.
fn keyframe_archive(room: &BoxRoom, positions: usize, width: u32, height: u32) -> Vec<u8> {
    let work = tempfile::tempdir().unwrap();
    let dir = work.path().join("set");
    let f = 260.0 * f64::from(width) / 320.0;
    let k = Intrinsics {
        fx: f,
        fy: f,
        cx: (f64::from(width) - 1.0) / 2.0,
        cy: (f64::from(height) - 1.0) / 2.0,
    };
    let frames = bimloc::synthetic::ring_keyframes(room, positions, 6, k);
    bimloc::synthetic::write_dataset(&dir, room, &frames, width, height, "keyframes").unwrap();
    tar_gz_dir(&dir)
}

/// A photo of `room` and a prior 0.3 m and a few degrees off.
fn photo_and_prior(room: &BoxRoom) -> (Vec<u8>, WorldFromCamera) {
    let truth = BoxRoom::look(Point3::new(2.4, 1.7, 1.45), 0.9, 0.1, 0.03);
    let r = room.render(&truth, &PHOTO_K, 640, 480, 2);
    let mut png = Vec::new();
    image::RgbImage::from_raw(640, 480, r.rgb)
        .unwrap()
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let prior = WorldFromCamera::new(
        truth.position() + nalgebra::Vector3::new(0.3, -0.2, 0.1),
        UnitQuaternion::from_euler_angles(0.05, -0.05, 0.1) * truth.orientation(),
    );
    (png, prior)
}

fn succeeded(job: &Value) -> bool {
    assert_ne!(job["status"], "failed", "{job}");
    job["status"] == "succeeded"
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_replicas_see_each_others_projects_jobs_sets_and_deletes() {
    let db = support::new_postgres_database().await;
    let logs = tempfile::tempdir().unwrap();
    let a = Replica::start(&db, logs.path(), "a").await;
    let b = Replica::start(&db, logs.path(), "b").await;
    let room = BoxRoom::standard(21);
    let (photo, prior) = photo_and_prior(&room);

    a.create_project("box").await;
    assert_eq!(b.get_json("/v1/projects/box", 200).await["id"], "box");

    // Imported through A, followed through B, localized through B (which caches the ORB index).
    let job = a
        .post_keyframes("box", keyframe_archive(&room, 8, 320, 240), "orb")
        .await;
    let job = b
        .wait_job(
            job["id"].as_str().unwrap(),
            Duration::from_secs(120),
            succeeded,
        )
        .await;
    assert_eq!(job["result"]["keyframes"], 48);
    let answer = expect_json(b.localize("box", photo.clone(), &prior).await, 200).await;
    assert_eq!(
        (answer["refined"].clone(), answer["feature_kind"].clone()),
        (json!(true), json!("orb")),
        "{answer}"
    );

    // A new set activated through A: B's next answer comes from it, never from the one it cached.
    let job = a
        .post_keyframes("box", keyframe_archive(&room, 8, 320, 240), "sift")
        .await;
    let job = a
        .wait_job(
            job["id"].as_str().unwrap(),
            Duration::from_secs(120),
            succeeded,
        )
        .await;
    let new_set = job["result"]["keyframe_set"].as_str().unwrap().to_string();
    let answer = expect_json(b.localize("box", photo.clone(), &prior).await, 200).await;
    assert_eq!(answer["feature_kind"], "sift", "{answer}");
    assert_eq!(answer["refined"], true, "{answer}");
    let listed = b
        .get_json("/v1/projects/box/keyframes?limit=500", 200)
        .await;
    let ids: Vec<i64> = listed["keyframes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k["id"].as_i64().unwrap())
        .collect();
    for used in answer["keyframes"].as_array().unwrap() {
        assert!(
            ids.contains(&used["id"].as_i64().unwrap()),
            "keyframe {used} is not of set {new_set}"
        );
    }

    // Deleted through B: A sees it at once, and so does A's localize (its cache included).
    let _warm = expect_json(a.localize("box", photo.clone(), &prior).await, 200).await;
    let res = b
        .client
        .delete(b.url("/v1/projects/box"))
        .bearer_auth(ADMIN_TOKEN)
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 204);
    support::expect_error(a.get("/v1/projects/box").await, 404, "project_not_found").await;
    support::expect_error(
        a.localize("box", photo, &prior).await,
        404,
        "project_not_found",
    )
    .await;
}

/// The database's keyframe sets (id, state, keyframes), and counts of keyframes, feature rows,
/// stored upload chunks; and the jobs (id, status, attempts) in the order they were created.
#[allow(clippy::type_complexity)]
async fn database_contents(
    db: &Location,
) -> (
    Vec<(String, String, i64)>,
    (i64, i64, i64),
    Vec<(String, String, i64)>,
) {
    let pool = bimloc::store::open(db).await.unwrap();
    let sets = sqlx::query_as("select id, state, keyframe_count from keyframe_set order by id")
        .fetch_all(&pool)
        .await
        .unwrap();
    let counts = sqlx::query_as(
        "select (select count(*) from keyframe), (select count(*) from keyframe_feature), \
         (select count(*) from job_upload)",
    )
    .fetch_one(&pool)
    .await
    .unwrap();
    let jobs = sqlx::query_as("select id, status, attempts from job order by created_at, id")
        .fetch_all(&pool)
        .await
        .unwrap();
    pool.close().await;
    (sets, counts, jobs)
}

/// The owner column of job `id` (`host/pid/random`, or null when queued without one).
async fn job_owner(db: &Location, id: &str) -> Option<String> {
    let pool = bimloc::store::open(db).await.unwrap();
    let owner = sqlx::query_scalar("select owner from job where id = $1")
        .bind(id)
        .fetch_one(&pool)
        .await
        .unwrap();
    pool.close().await;
    owner
}

fn owned_by(owner: &Option<String>, replica: &Replica) -> bool {
    owner
        .as_deref()
        .is_some_and(|o| o.contains(&format!("/{}/", replica.pid())))
}

/// A replica started with `--import-workers 0` accepts an import (validates it, stores the
/// archive with the job) and never runs it; the other replica claims it from the queue and
/// completes it. Afterwards the database holds the one set, the one job, and no stored upload.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_import_queued_on_a_replica_that_does_not_import_is_run_by_another() {
    let db = support::new_postgres_database().await;
    let logs = tempfile::tempdir().unwrap();
    let a = Replica::start_with(&db, logs.path(), "a", &["--import-workers", "0"]).await;
    let b = Replica::start(&db, logs.path(), "b").await;
    let room = BoxRoom::standard(21);
    let (photo, prior) = photo_and_prior(&room);

    a.create_project("box").await;
    let queued = a
        .post_keyframes("box", keyframe_archive(&room, 8, 320, 240), "orb")
        .await;
    assert_eq!(queued["status"], "queued", "{queued}");
    assert_eq!(queued["attempts"], 0, "{queued}");
    let id = queued["id"].as_str().unwrap().to_string();
    let running = a
        .wait_job(&id, Duration::from_secs(120), |j| j["status"] != "queued")
        .await;
    let owner = job_owner(&db, &id).await;
    assert!(
        running["status"] == "succeeded" || owned_by(&owner, &b),
        "run by {owner:?}, not by b (pid {}): {running}",
        b.pid()
    );
    let done = a.wait_job(&id, Duration::from_secs(120), succeeded).await;
    assert_eq!(done["result"]["keyframes"], 48, "{done}");
    assert_eq!(done["attempts"], 1, "{done}");
    assert!(owned_by(&job_owner(&db, &id).await, &b));
    let set = done["result"]["keyframe_set"].as_str().unwrap().to_string();

    // Both replicas localize from it.
    for replica in [&a, &b] {
        let answer = expect_json(replica.localize("box", photo.clone(), &prior).await, 200).await;
        assert_eq!(answer["refined"], true, "{answer}");
    }
    let (sets, counts, jobs) = database_contents(&db).await;
    assert_eq!(sets, vec![(set, "active".to_string(), 48)]);
    assert_eq!(counts, (48, 48, 0), "keyframes, features, upload chunks");
    assert_eq!(jobs, vec![(id, "succeeded".to_string(), 1)]);

    // A replica that does not import refuses to start on SQLite, where no other one could.
    let sqlite = logs.path().join("alone.db");
    let out = Command::new(env!("CARGO_BIN_EXE_bimloc"))
        .arg("serve")
        .args(["--bind", "127.0.0.1:0", "--db"])
        .arg(&sqlite)
        .args(["--import-workers", "0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--import-workers 0"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The replica running an import is killed (SIGKILL) once it has written its first chunk of
/// keyframes; the live one takes the job back within a lease, runs it again from the archive
/// stored with it, and the old set serves until the new one is complete. Afterwards the database
/// holds the new set alone, both jobs succeeded (the second in two runs), and no stored upload.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_killed_mid_import_loses_its_job_to_a_live_one_that_runs_it_again() {
    let db = support::new_postgres_database().await;
    let logs = tempfile::tempdir().unwrap();
    let mut a = Replica::start(&db, logs.path(), "a").await;
    let mut b = Replica::start(&db, logs.path(), "b").await;
    let room = BoxRoom::standard(21);
    let (photo, prior) = photo_and_prior(&room);

    a.create_project("box").await;
    let first = a
        .post_keyframes("box", keyframe_archive(&room, 8, 320, 240), "orb")
        .await;
    let first = a
        .wait_job(
            first["id"].as_str().unwrap(),
            Duration::from_secs(120),
            succeeded,
        )
        .await;
    let first_id = first["id"].as_str().unwrap().to_string();
    let kept_set = first["result"]["keyframe_set"]
        .as_str()
        .unwrap()
        .to_string();

    // A slow import (96 SIFT frames at 640x480 on one thread) posted to A; either replica may
    // claim it. The one running it is killed once it has written its first chunk of keyframes.
    let second = a
        .post_keyframes("box", keyframe_archive(&room, 16, 640, 480), "sift")
        .await;
    let second_id = second["id"].as_str().unwrap().to_string();
    let running = a
        .wait_job(&second_id, Duration::from_secs(120), |j| {
            assert!(
                j["status"] != "succeeded" && j["status"] != "failed",
                "finished before the kill: {j}"
            );
            j["status"] == "running" && j["progress"]["done"].as_u64().unwrap_or(0) >= 16
        })
        .await;
    assert_eq!(running["progress"]["total"], 96);
    assert_eq!(running["attempts"], 1);
    let owner = job_owner(&db, &second_id).await;
    let (dead, live) = if owned_by(&owner, &a) {
        (&mut a, &b)
    } else {
        assert!(owned_by(&owner, &b), "owner {owner:?}");
        (&mut b, &a)
    };
    eprintln!("killing the replica running the import: {owner:?}");
    dead.kill_9();
    let killed = Instant::now();

    // Taken back within a lease (plus a third until the live one looks), run again from the
    // stored archive by the live replica.
    let again = live
        .wait_job(&second_id, Duration::from_secs(60), |j| {
            assert_ne!(j["status"], "failed", "{j}");
            j["attempts"] == 2 && j["status"] == "running"
        })
        .await;
    let taken_back = killed.elapsed();
    assert!(owned_by(&job_owner(&db, &second_id).await, live));
    assert!(
        taken_back < Duration::from_secs(LEASE_SECS * 3),
        "taken back after {taken_back:?}: {again}"
    );
    eprintln!(
        "the killed replica's job was running again on the live one {taken_back:?} after the kill (lease {LEASE_SECS} s)"
    );
    // Until the new set is complete, the old one serves, through the live replica.
    let answer = expect_json(live.localize("box", photo.clone(), &prior).await, 200).await;
    assert_eq!(
        (answer["refined"].clone(), answer["feature_kind"].clone()),
        (json!(true), json!("orb")),
        "{answer}"
    );
    let done = live
        .wait_job(&second_id, Duration::from_secs(300), succeeded)
        .await;
    eprintln!("run again to the end {:?} after the kill", killed.elapsed());
    assert_eq!(done["result"]["keyframes"], 96, "{done}");
    assert_eq!(done["attempts"], 2, "{done}");
    let new_set = done["result"]["keyframe_set"].as_str().unwrap().to_string();
    assert_ne!(new_set, kept_set);
    let answer = expect_json(live.localize("box", photo, &prior).await, 200).await;
    assert_eq!(
        (answer["refined"].clone(), answer["feature_kind"].clone()),
        (json!(true), json!("sift")),
        "{answer}"
    );

    // Exactly what should be there: the new set (active, its 96 keyframes and features), no
    // staging set (the killed run's was deleted), no stored upload, the two jobs as they ended.
    let (sets, counts, jobs) = database_contents(&db).await;
    assert_eq!(sets, vec![(new_set, "active".to_string(), 96)]);
    assert_eq!(counts, (96, 96, 0), "keyframes, features, upload chunks");
    assert_eq!(
        jobs,
        vec![
            (first_id, "succeeded".to_string(), 1),
            (second_id, "succeeded".to_string(), 2)
        ]
    );
}
