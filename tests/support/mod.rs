//! A real bimloc server for tests: `bimloc::serve` on 127.0.0.1:0 with a fresh database, in
//! its own runtime on its own thread, reached over real HTTP.
//!
//! The database is a temporary SQLite file, or with `BIMLOC_TEST_DB=postgres` a new database on a
//! real PostgreSQL server: the one at `BIMLOC_TEST_POSTGRES_URL`, or a throw-away server that
//! `scripts/pg-throwaway.sh` starts once per test binary (it stops when the binary exits).
//! `make test` runs the HTTP suites both ways.
//!
//! ```ignore
//! let server = TestServer::start().await;                  // admin + client tokens
//! let server = TestServer::start_with(|c| c.cpu_workers = Some(1)).await;
//! let res = server.admin(server.client.get(server.url("/v1/projects"))).send().await?;
//! let server = server.restart().await;                     // same DB file, same config
//! ```
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use bimloc::config::Config;
use bimloc::store::{Engine, Location};

/// The admin token of servers started with [`TestServer::start`].
pub const ADMIN_TOKEN: &str = "test-admin-token";
/// The client token of servers started with [`TestServer::start`].
pub const CLIENT_TOKEN: &str = "test-client-token";

/// A running server; stops (gracefully) when dropped.
pub struct TestServer {
    /// `http://127.0.0.1:PORT`, no trailing slash.
    pub base: String,
    /// The admin token (when the server has tokens).
    pub admin_token: String,
    /// The client token (when the server has tokens).
    pub client_token: String,
    /// A plain HTTP client (no default auth).
    pub client: reqwest::Client,
    /// The configuration it runs with.
    pub config: Config,
    dir: Arc<tempfile::TempDir>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<anyhow::Result<()>>>,
}

fn init_logging() {
    let filter = std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".into());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_test_writer()
        .try_init();
}

impl TestServer {
    /// A server with an admin and a client token and a fresh database.
    pub async fn start() -> TestServer {
        Self::start_with(|_| {}).await
    }

    /// Like [`start`](Self::start), with the configuration changed by `adjust` (it sees the
    /// tokens and the temporary `db` already set; set the tokens to `None` for an open server).
    pub async fn start_with(adjust: impl FnOnce(&mut Config)) -> TestServer {
        let dir = Arc::new(tempfile::tempdir().expect("temp dir"));
        let mut config = Config::with_db(fresh_database(dir.path()).await);
        config.admin_token = Some(ADMIN_TOKEN.into());
        config.client_token = Some(CLIENT_TOKEN.into());
        config.cpu_workers = Some(2);
        config.shutdown_grace_secs = 5;
        adjust(&mut config);
        Self::launch(config, dir).await
    }

    /// An open server (no tokens; loopback).
    pub async fn open() -> TestServer {
        Self::start_with(|c| {
            c.admin_token = None;
            c.client_token = None;
        })
        .await
    }

    /// Starts `config` (its `bind` is ignored: 127.0.0.1:0); errors from start-up panic.
    async fn launch(config: Config, dir: Arc<tempfile::TempDir>) -> TestServer {
        match Self::try_launch(config, dir).await {
            Ok(server) => server,
            Err(err) => panic!("test server did not start: {err:#}"),
        }
    }

    /// Starts `config` and waits for `/healthz`; the start-up error if `serve` fails.
    pub async fn try_launch(
        config: Config,
        dir: Arc<tempfile::TempDir>,
    ) -> anyhow::Result<TestServer> {
        init_logging();
        let std_listener = std::net::TcpListener::bind("127.0.0.1:0")?;
        std_listener.set_nonblocking(true)?;
        let addr = std_listener.local_addr()?;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let serve_config = config.clone();
        let thread = std::thread::spawn(move || -> anyhow::Result<()> {
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()?;
            runtime.block_on(async move {
                let listener = tokio::net::TcpListener::from_std(std_listener)?;
                bimloc::serve(serve_config, listener, async move {
                    let _ = stopped.await;
                })
                .await
            })
        });
        let client = reqwest::Client::builder()
            .timeout(Duration::from_secs(60))
            .build()?;
        let mut server = TestServer {
            base: format!("http://{addr}"),
            admin_token: config.admin_token.clone().unwrap_or_default(),
            client_token: config.client_token.clone().unwrap_or_default(),
            client,
            config,
            dir,
            stop: Some(stop),
            thread: Some(thread),
        };
        // Generous: a start with a demo directory imports its 404 keyframes first (the
        // 288-keyframe demo before took over a minute in a debug build on a loaded 2-core
        // machine).
        let deadline = Instant::now() + Duration::from_secs(420);
        loop {
            if server.thread.as_ref().is_some_and(|t| t.is_finished()) {
                let result = server.thread.take().expect("thread").join();
                return Err(match result {
                    Ok(Ok(())) => anyhow::anyhow!("serve returned before answering /healthz"),
                    Ok(Err(err)) => err,
                    Err(_) => anyhow::anyhow!("serve panicked"),
                });
            }
            if let Ok(res) = server.client.get(server.url("/healthz")).send().await
                && res.status().is_success()
            {
                return Ok(server);
            }
            if Instant::now() > deadline {
                anyhow::bail!("/healthz did not answer within 240 s");
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Stops this server and starts a new one on the same database file and configuration.
    pub async fn restart(mut self) -> TestServer {
        self.stop_now();
        let config = self.config.clone();
        let dir = self.dir.clone();
        Self::launch(config, dir).await
    }

    /// Stops the server and waits for `serve` to return (its result).
    pub fn stop_now(&mut self) -> Option<anyhow::Result<()>> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.thread.take().map(|t| {
            t.join()
                .unwrap_or_else(|_| Err(anyhow::anyhow!("serve panicked")))
        })
    }

    /// The database (a file, or a database on the PostgreSQL server).
    pub fn database(&self) -> Location {
        self.config.db.clone()
    }

    /// The temporary directory the database lives in (for test files).
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// `base` + `path`.
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Adds the admin token.
    pub fn admin(&self, req: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        req.bearer_auth(&self.admin_token)
    }

    /// Adds the client token.
    pub fn as_client(&self, req: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        req.bearer_auth(&self.client_token)
    }

    /// GET `path` as admin, expecting `status`; the JSON body.
    pub async fn get_json(&self, path: &str, status: u16) -> serde_json::Value {
        let res = self
            .admin(self.client.get(self.url(path)))
            .send()
            .await
            .expect("GET");
        expect_json(res, status).await
    }

    /// GET `path` without credentials; the body as text, whatever the status.
    pub async fn get_text(&self, path: &str) -> String {
        self.client
            .get(self.url(path))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap()
    }

    /// POST JSON to `path` as admin, expecting `status`; the JSON body.
    pub async fn post_json(
        &self,
        path: &str,
        body: &serde_json::Value,
        status: u16,
    ) -> serde_json::Value {
        let res = self
            .admin(self.client.post(self.url(path)))
            .json(body)
            .send()
            .await
            .expect("POST");
        expect_json(res, status).await
    }

    /// Creates a project `id` as admin; its JSON.
    pub async fn create_project(&self, id: &str) -> serde_json::Value {
        self.post_json(
            "/v1/projects",
            &serde_json::json!({ "id": id, "name": format!("Project {id}") }),
            201,
        )
        .await
    }
}

/// Asserts the status and returns the JSON body.
pub async fn expect_json(res: reqwest::Response, status: u16) -> serde_json::Value {
    let got = res.status().as_u16();
    let text = res.text().await.expect("body");
    assert_eq!(got, status, "unexpected status; body: {text}");
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("body is not JSON ({e}): {text}"))
}

/// Asserts an error answer: status, the JSON error shape, and its code.
pub async fn expect_error(res: reqwest::Response, status: u16, code: &str) -> serde_json::Value {
    let body = expect_json(res, status).await;
    assert_eq!(body["error"]["code"], code, "unexpected error code: {body}");
    assert!(
        body["error"]["message"].is_string(),
        "error without message: {body}"
    );
    assert_eq!(
        body.as_object().map(|o| o.len()),
        Some(1),
        "extra keys: {body}"
    );
    body
}

impl Drop for TestServer {
    fn drop(&mut self) {
        let _ = self.stop_now();
    }
}

/// The tools venv (`scripts/setup.sh` creates it; `BIMLOC_TOOLS_VENV` overrides where).
pub fn tools_python() -> PathBuf {
    let venv = std::env::var_os("BIMLOC_TOOLS_VENV").map_or_else(
        || Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv-tools"),
        PathBuf::from,
    );
    let python = venv.join("bin/python");
    assert!(
        python.exists(),
        "{} is missing: run `make setup` (scripts/setup.sh)",
        python.display()
    );
    python
}

/// The fixture models, built once per test binary into a temporary directory.
pub fn posenet_fixtures() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::Builder::new()
            .prefix("bimloc-posenet-")
            .tempdir()
            .expect("temp dir")
            .keep();
        let out = Command::new(tools_python())
            .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/make_test_model.py"))
            .arg(&dir)
            .output()
            .expect("run make_test_model.py");
        assert!(
            out.status.success(),
            "make_test_model.py failed:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        dir
    })
}

/// Checks that `value`'s keys are exactly the properties (all required) of the named schema in
/// `openapi.yaml`.
pub fn assert_matches_schema(value: &serde_json::Value, name: &str) {
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi.yaml"))
        .expect("openapi.yaml");
    let spec: serde_yaml::Value = serde_yaml::from_str(&text).expect("YAML");
    let schema = &spec["components"]["schemas"][name];
    let strings = |v: &serde_yaml::Value| -> std::collections::BTreeSet<String> {
        v.as_sequence()
            .expect("a list")
            .iter()
            .map(|k| k.as_str().expect("string").to_owned())
            .collect()
    };
    let required = strings(&schema["required"]);
    let properties: std::collections::BTreeSet<String> = schema["properties"]
        .as_mapping()
        .expect("properties")
        .keys()
        .map(|k| k.as_str().expect("string").to_owned())
        .collect();
    let answered: std::collections::BTreeSet<String> =
        value.as_object().expect("object").keys().cloned().collect();
    assert_eq!(answered, properties, "{name}: answer vs schema properties");
    assert_eq!(answered, required, "{name}: answer vs schema required");
}

/// The engine the tests' servers use: PostgreSQL with `BIMLOC_TEST_DB=postgres`, else SQLite.
pub fn engine() -> Engine {
    match std::env::var("BIMLOC_TEST_DB").as_deref() {
        Ok("postgres") => Engine::Postgres,
        Ok("sqlite") | Ok("") | Err(_) => Engine::Sqlite,
        Ok(other) => panic!("BIMLOC_TEST_DB={other:?}: expected sqlite or postgres"),
    }
}

/// The PostgreSQL server of these tests: `BIMLOC_TEST_POSTGRES_URL` (a user that may create
/// databases), or a throw-away one started here once. Panics when there is none: a test that
/// needs PostgreSQL never passes without it.
pub fn postgres_url() -> &'static str {
    static URL: OnceLock<String> = OnceLock::new();
    URL.get_or_init(|| {
        if let Ok(url) = std::env::var("BIMLOC_TEST_POSTGRES_URL")
            && !url.is_empty()
        {
            return url;
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/pg-throwaway.sh");
        let out = Command::new("bash")
            .arg(&script)
            .arg(port.to_string())
            .arg(std::process::id().to_string())
            .output()
            .expect("running scripts/pg-throwaway.sh");
        assert!(
            out.status.success(),
            "these tests need PostgreSQL, and scripts/pg-throwaway.sh could not start it \
             (install the postgresql package: scripts/setup.sh does): {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout)
            .expect("utf-8")
            .trim()
            .to_string()
    })
}

/// A new, empty database on the PostgreSQL server of [`postgres_url`].
pub async fn new_postgres_database() -> Location {
    use sqlx::Connection;
    let admin = postgres_url();
    let name = format!("t_{}", uuid::Uuid::new_v4().simple());
    let mut conn = sqlx::PgConnection::connect(admin)
        .await
        .unwrap_or_else(|e| panic!("connecting to the tests' PostgreSQL at {admin}: {e}"));
    sqlx::query(sqlx::AssertSqlSafe(format!("create database {name}")))
        .execute(&mut conn)
        .await
        .expect("create database");
    conn.close().await.ok();
    let mut url = url::Url::parse(admin).expect("the PostgreSQL URL parses");
    url.set_path(&name);
    Location::Postgres(url.to_string())
}

/// A new, empty database for one server of [`engine`]: a file in `dir`, or a new database.
pub async fn fresh_database(dir: &Path) -> Location {
    match engine() {
        Engine::Sqlite => Location::Sqlite(dir.join("bimloc.db")),
        Engine::Postgres => new_postgres_database().await,
    }
}

/// `dir` as a .tar.gz whose root holds one folder `set/`.
pub fn tar_gz_dir(dir: &Path) -> Vec<u8> {
    let mut bytes = Vec::new();
    {
        let gz = flate2::write::GzEncoder::new(&mut bytes, flate2::Compression::fast());
        let mut tar = tar::Builder::new(gz);
        tar.append_dir_all("set", dir).expect("tar the dataset");
        tar.into_inner().expect("gzip").finish().expect("gzip");
    }
    bytes
}

/// Imports the standard synthetic keyframe set of `room` (8 positions x 6 directions, 320x240,
/// fx 260) with `spaces` as its spaces.json into the existing project `project`, over HTTP, and
/// waits for the job to succeed.
pub async fn import_box_room(
    server: &TestServer,
    project: &str,
    room: &bimloc::synthetic::BoxRoom,
    spaces: &serde_json::Value,
) {
    import_box_room_with(server, project, room, spaces, None).await;
}

/// [`import_box_room`] with the `features` field (`orb`, `sift`) when given; the finished
/// job's JSON.
pub async fn import_box_room_with(
    server: &TestServer,
    project: &str,
    room: &bimloc::synthetic::BoxRoom,
    spaces: &serde_json::Value,
    features: Option<&str>,
) -> serde_json::Value {
    let work = tempfile::tempdir().expect("temp dir");
    let dir = work.path().join("set");
    write_box_renders(&dir, room);
    std::fs::write(dir.join("spaces.json"), spaces.to_string()).expect("spaces.json");
    let job = import_dir(server, project, &dir, features).await;
    assert_eq!(job["status"], "succeeded", "import failed: {job}");
    job
}

/// The box-room keyframes' camera: 320x240 at a focal length of 260 pixels.
pub const BOX_KEYFRAME_K: bimloc::geometry::Intrinsics = bimloc::geometry::Intrinsics {
    fx: 260.0,
    fy: 260.0,
    cx: 159.5,
    cy: 119.5,
};

/// Photos of the box room: 640x480 at a focal length of 520 pixels (resampled to the keyframes'
/// 260).
pub const BOX_PHOTO_K: bimloc::geometry::Intrinsics = bimloc::geometry::Intrinsics {
    fx: 520.0,
    fy: 520.0,
    cx: 319.5,
    cy: 239.5,
};

/// The renders of `room` as a keyframe dataset at `dir`: a ring of 8 positions x 6 directions,
/// 320x240 with [`BOX_KEYFRAME_K`].
pub fn write_box_renders(dir: &Path, room: &bimloc::synthetic::BoxRoom) {
    let frames = bimloc::synthetic::ring_keyframes(room, 8, 6, BOX_KEYFRAME_K);
    bimloc::synthetic::write_dataset(dir, room, &frames, 320, 240, "keyframes").expect("dataset");
}

/// Posed photos of `room` without depth, written to `dir` as a keyframes dataset with no
/// `depth` section: 6 positions x 8 directions (the capture tests' ring), 320x240, named
/// `photo_*` (the renders' are `kf_*`).
pub fn write_posed_photos(dir: &Path, room: &bimloc::synthetic::BoxRoom) {
    let frames = bimloc::synthetic::ring_keyframes(room, 6, 8, BOX_KEYFRAME_K);
    bimloc::synthetic::write_dataset(dir, room, &frames, 320, 240, "keyframes").expect("dataset");
    std::fs::remove_dir_all(dir.join("depth")).expect("depth/");
    let path = dir.join("manifest.json");
    let mut manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).expect("manifest")).expect("JSON");
    manifest.as_object_mut().expect("object").remove("depth");
    manifest["source"] = serde_json::json!({"capture": "synthetic posed photos, no depth"});
    std::fs::write(&path, serde_json::to_vec_pretty(&manifest).expect("JSON")).expect("write");
    let poses = std::fs::read_to_string(dir.join("poses.csv")).expect("poses.csv");
    std::fs::write(dir.join("poses.csv"), poses.replace("kf_", "photo_")).expect("write");
    for entry in std::fs::read_dir(dir.join("rgb")).expect("rgb/") {
        let path = entry.expect("entry").path();
        let name = path.file_name().expect("name").to_str().expect("UTF-8");
        let renamed = dir.join("rgb").join(name.replace("kf_", "photo_"));
        std::fs::rename(&path, renamed).expect("rename");
    }
}

/// Imports the dataset at `dir` into the existing project `project` over HTTP (a .tar.gz, the
/// `features` field when given) and waits for its job to end; the ended job's JSON.
pub async fn import_dir(
    server: &TestServer,
    project: &str,
    dir: &Path,
    features: Option<&str>,
) -> serde_json::Value {
    let fields: Vec<(&str, &str)> = features.map(|k| ("features", k)).into_iter().collect();
    import_dir_with(server, project, dir, &fields).await
}

/// [`import_dir`] with the form fields `fields` (`mode`, `features`, ...).
pub async fn import_dir_with(
    server: &TestServer,
    project: &str,
    dir: &Path,
    fields: &[(&str, &str)],
) -> serde_json::Value {
    let res = post_dataset(server, project, dir, fields).await;
    let job = expect_json(res, 202).await;
    finished_job(
        server,
        job["id"].as_str().expect("id"),
        Duration::from_secs(120),
    )
    .await
}

/// `POST /v1/projects/{project}/keyframes` of the dataset at `dir` (a .tar.gz) with the form
/// fields `fields`, as the admin.
pub async fn post_dataset(
    server: &TestServer,
    project: &str,
    dir: &Path,
    fields: &[(&str, &str)],
) -> reqwest::Response {
    let mut form = reqwest::multipart::Form::new().part(
        "archive",
        reqwest::multipart::Part::bytes(tar_gz_dir(dir)).file_name("set.tar.gz"),
    );
    for (name, value) in fields {
        form = form.text(name.to_string(), value.to_string());
    }
    let url = server.url(&format!("/v1/projects/{project}/keyframes"));
    server
        .admin(server.client.post(url))
        .multipart(form)
        .send()
        .await
        .expect("POST")
}

/// `POST /v1/projects/{project}/localize` of a photo with its intrinsics, a prior and `options`,
/// with the bearer `token`.
pub async fn localize_photo(
    server: &TestServer,
    project: &str,
    image: Vec<u8>,
    k: &bimloc::geometry::Intrinsics,
    prior: &bimloc::geometry::WorldFromCamera,
    options: serde_json::Value,
    token: &str,
) -> reqwest::Response {
    let form = reqwest::multipart::Form::new()
        .part(
            "image",
            reqwest::multipart::Part::bytes(image).file_name("photo.png"),
        )
        .text(
            "intrinsics",
            serde_json::json!({"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}).to_string(),
        )
        .text(
            "prior",
            serde_json::to_string(&bimloc::store::keyframes::PoseJson::from_pose(prior))
                .expect("pose JSON"),
        )
        .text("options", options.to_string());
    server
        .client
        .post(server.url(&format!("/v1/projects/{project}/localize")))
        .bearer_auth(token)
        .multipart(form)
        .send()
        .await
        .expect("POST")
}

/// The job `id` once it has ended (`succeeded` or `failed`); panics after `within`.
pub async fn finished_job(server: &TestServer, id: &str, within: Duration) -> serde_json::Value {
    let deadline = Instant::now() + within;
    loop {
        let job = server.get_json(&format!("/v1/jobs/{id}"), 200).await;
        if matches!(job["status"].as_str(), Some("succeeded" | "failed")) {
            return job;
        }
        assert!(
            Instant::now() < deadline,
            "job {id} not ended within {within:?}: {job}"
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

/// A fresh SQLite database `bimloc.db` in `dir` holding the project `id` (named `Box`), for
/// tests that import and localize without a server.
pub async fn database_with_project(dir: &Path, id: &str) -> bimloc::store::Pool {
    let pool = bimloc::store::open(&dir.join("bimloc.db").into())
        .await
        .expect("database");
    bimloc::store::projects::create(
        &pool,
        &bimloc::store::projects::NewProject {
            id,
            name: "Box",
            description: "",
        },
    )
    .await
    .expect("create the project")
    .expect("a new project");
    pool
}

/// A metric's value from `/metrics`.
pub async fn metric(s: &TestServer, name: &str) -> f64 {
    s.get_text("/metrics")
        .await
        .lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or_else(|| panic!("no {name} in /metrics"))
}
