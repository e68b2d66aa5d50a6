//! The HTTP API over a real socket: projects, errors, auth, limits, BIM upload, jobs, metrics,
//! restart.

mod support;

use reqwest::StatusCode;
use reqwest::multipart::{Form, Part};
use serde_json::json;
use std::time::{Duration, Instant};
use support::{TestServer, expect_error, expect_json};

#[tokio::test]
async fn project_crud() {
    let s = TestServer::start().await;
    let created = s
        .post_json(
            "/v1/projects",
            &json!({"name": "FZK Haus", "description": "Karlsruhe"}),
            201,
        )
        .await;
    assert_eq!(created["id"], "fzk-haus");
    assert_eq!(created["name"], "FZK Haus");
    assert_eq!(created["description"], "Karlsruhe");
    assert_eq!(
        created["counts"],
        json!({"keyframes": 0, "spaces": 0, "localizations": 0})
    );
    assert_eq!(created["model"], json!(null));
    assert_eq!(created["bim"], json!(null));
    assert!(created["created_at"].as_str().unwrap().ends_with('Z'));

    let other = s
        .post_json("/v1/projects", &json!({"name": "Other", "id": "demo"}), 201)
        .await;
    assert_eq!(other["id"], "demo");
    assert_eq!(other["description"], "");

    let list = s.get_json("/v1/projects", 200).await;
    let ids: Vec<_> = list["projects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["id"].clone())
        .collect();
    assert_eq!(ids, vec![json!("fzk-haus"), json!("demo")]);

    assert_eq!(s.get_json("/v1/projects/fzk-haus", 200).await, created);

    let res = s
        .admin(s.client.delete(s.url("/v1/projects/fzk-haus")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), StatusCode::NO_CONTENT);
    let res = s
        .admin(s.client.get(s.url("/v1/projects/fzk-haus")))
        .send()
        .await
        .unwrap();
    expect_error(res, 404, "project_not_found").await;
    let res = s
        .admin(s.client.delete(s.url("/v1/projects/fzk-haus")))
        .send()
        .await
        .unwrap();
    expect_error(res, 404, "project_not_found").await;
    let list = s.get_json("/v1/projects", 200).await;
    assert_eq!(list["projects"].as_array().unwrap().len(), 1);
}

#[tokio::test]
async fn create_errors_have_codes() {
    let s = TestServer::start().await;
    s.create_project("demo").await;
    let post = |body: &'static str, ct: &'static str| {
        s.admin(s.client.post(s.url("/v1/projects")))
            .header("content-type", ct)
            .body(body)
            .send()
    };
    expect_error(
        post(r#"{"id": "demo", "name": "again"}"#, "application/json")
            .await
            .unwrap(),
        409,
        "project_exists",
    )
    .await;
    expect_error(
        post(r#"{"name": "x""#, "application/json").await.unwrap(),
        400,
        "invalid_json",
    )
    .await;
    expect_error(
        post(r#"{"description": "no name"}"#, "application/json")
            .await
            .unwrap(),
        400,
        "missing_field",
    )
    .await;
    expect_error(
        post(r#"{"name": 5}"#, "application/json").await.unwrap(),
        400,
        "invalid_body",
    )
    .await;
    expect_error(
        post(r#"{"name": "a", "colour": "red"}"#, "application/json")
            .await
            .unwrap(),
        400,
        "invalid_body",
    )
    .await;
    expect_error(
        post(r#"{"name": "  "}"#, "application/json").await.unwrap(),
        400,
        "invalid_name",
    )
    .await;
    expect_error(
        post(r#"{"name": "a", "id": "Not A Slug"}"#, "application/json")
            .await
            .unwrap(),
        400,
        "invalid_project_id",
    )
    .await;
    expect_error(
        post(r#"{"name": "!!!"}"#, "application/json")
            .await
            .unwrap(),
        400,
        "invalid_project_id",
    )
    .await;
    expect_error(
        post(r#"{"name": "x"}"#, "text/plain").await.unwrap(),
        415,
        "unsupported_media_type",
    )
    .await;
    expect_error(
        post(r#"{"name": "x"}"#, "").await.unwrap(),
        415,
        "unsupported_media_type",
    )
    .await;
}

#[tokio::test]
async fn unknown_routes_methods_and_oversized_bodies() {
    let s = TestServer::start_with(|c| c.max_json_bytes = 1024).await;
    let res = s.client.get(s.url("/v1/nothing")).send().await.unwrap();
    expect_error(res, 404, "route_not_found").await;
    let res = s
        .admin(s.client.patch(s.url("/v1/projects")))
        .send()
        .await
        .unwrap();
    expect_error(res, 405, "method_not_allowed").await;

    // Over the limit with a Content-Length: refused before the body is read.
    let big = format!(r#"{{"name": "{}"}}"#, "x".repeat(4000));
    let res = s
        .admin(s.client.post(s.url("/v1/projects")))
        .header("content-type", "application/json")
        .body(big.clone())
        .send()
        .await
        .unwrap();
    expect_error(res, 413, "payload_too_large").await;
    // Over the limit while streaming (chunked, no Content-Length).
    let stream = futures::stream::iter(
        big.into_bytes()
            .chunks(500)
            .map(|c| Ok::<_, std::io::Error>(c.to_vec()))
            .collect::<Vec<_>>(),
    );
    let res = s
        .admin(s.client.post(s.url("/v1/projects")))
        .header("content-type", "application/json")
        .body(reqwest::Body::wrap_stream(stream))
        .send()
        .await
        .unwrap();
    expect_error(res, 413, "payload_too_large").await;
}

#[tokio::test]
async fn tokens_decide_who_may_do_what() {
    let s = TestServer::start().await;
    let body = json!({"name": "p", "id": "p"});
    // Writes need admin.
    let res = s
        .client
        .post(s.url("/v1/projects"))
        .json(&body)
        .send()
        .await
        .unwrap();
    let err = expect_error(res, 401, "unauthorized").await;
    assert!(err["error"]["message"].as_str().unwrap().contains("token"));
    let res = s
        .client
        .post(s.url("/v1/projects"))
        .bearer_auth("wrong")
        .json(&body)
        .send()
        .await
        .unwrap();
    expect_error(res, 401, "unauthorized").await;
    let res = s
        .as_client(s.client.post(s.url("/v1/projects")))
        .json(&body)
        .send()
        .await
        .unwrap();
    expect_error(res, 403, "forbidden").await;
    let res = s
        .admin(s.client.post(s.url("/v1/projects")))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 201);
    // Reads need client or admin.
    let res = s.client.get(s.url("/v1/projects")).send().await.unwrap();
    assert_eq!(res.headers()["www-authenticate"], "Bearer");
    expect_error(res, 401, "unauthorized").await;
    let res = s
        .as_client(s.client.get(s.url("/v1/projects/p")))
        .send()
        .await
        .unwrap();
    expect_json(res, 200).await;
    let res = s
        .as_client(s.client.delete(s.url("/v1/projects/p")))
        .send()
        .await
        .unwrap();
    expect_error(res, 403, "forbidden").await;
    // Localize takes a client token; auth comes first.
    let res = s
        .client
        .post(s.url("/v1/projects/p/localize"))
        .send()
        .await
        .unwrap();
    expect_error(res, 401, "unauthorized").await;
    let res = s
        .as_client(s.client.post(s.url("/v1/projects/p/localize")))
        .send()
        .await
        .unwrap();
    // Past auth: the body (none here) is what is wrong, or the route is not served yet.
    let status = res.status().as_u16();
    assert!(
        ![401, 403].contains(&status),
        "a client token may localize: {status}"
    );
    let res = s
        .as_client(s.client.post(s.url("/v1/projects/p/keyframes")))
        .send()
        .await
        .unwrap();
    expect_error(res, 403, "forbidden").await;
    // Health, readiness, metrics and the spec are public.
    for path in ["/healthz", "/readyz", "/metrics", "/openapi.yaml", "/docs/"] {
        let res = s.client.get(s.url(path)).send().await.unwrap();
        assert_eq!(res.status(), 200, "{path}");
    }
}

#[tokio::test]
async fn open_service_only_on_loopback() {
    let s = TestServer::open().await;
    s.post_json("/v1/projects", &json!({"name": "open"}), 201)
        .await;
    drop(s);

    let dir = std::sync::Arc::new(tempfile::tempdir().unwrap());
    let config = bimloc::config::Config::with_db(dir.path().join("x.db"));
    let listener = tokio::net::TcpListener::bind("0.0.0.0:0").await.unwrap();
    let err = bimloc::serve(config.clone(), listener, async {})
        .await
        .unwrap_err();
    assert!(format!("{err:#}").contains("--insecure-open"), "{err:#}");

    let mut insecure = config;
    insecure.insecure_open = true;
    let listener = tokio::net::TcpListener::bind("0.0.0.0:0").await.unwrap();
    // Starts, then stops at once (the shutdown future is ready).
    bimloc::serve(insecure, listener, async {}).await.unwrap();
}

#[tokio::test]
async fn tokens_file_is_read() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tokens");
    std::fs::write(&path, "# ops\nadmin:file-admin\nclient:file-client\n").unwrap();
    let s = TestServer::start_with(|c| {
        c.admin_token = None;
        c.client_token = None;
        c.tokens_file = Some(path.clone());
    })
    .await;
    let res = s
        .client
        .post(s.url("/v1/projects"))
        .bearer_auth("file-admin")
        .json(&json!({"name": "f"}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 201);
    let res = s
        .client
        .get(s.url("/v1/projects/f"))
        .bearer_auth("file-client")
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    let res = s
        .client
        .delete(s.url("/v1/projects/f"))
        .bearer_auth("file-client")
        .send()
        .await
        .unwrap();
    expect_error(res, 403, "forbidden").await;
}

fn bim_sample() -> Vec<u8> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/bim/AC20-FZK-Haus.ifc");
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn ifc_form(field: &str, name: &str, bytes: Vec<u8>) -> Form {
    Form::new().part(
        field.to_owned(),
        Part::bytes(bytes).file_name(name.to_owned()),
    )
}

#[tokio::test]
async fn bim_upload_and_download() {
    use sha2::Digest;
    let s = TestServer::start().await;
    s.create_project("haus").await;
    let ifc = bim_sample();
    let sha = hex::encode(sha2::Sha256::digest(&ifc));

    let res = s
        .client
        .get(s.url("/v1/projects/haus/bim"))
        .bearer_auth(&s.client_token)
        .send()
        .await
        .unwrap();
    expect_error(res, 404, "bim_not_found").await;

    let res = s
        .admin(s.client.put(s.url("/v1/projects/haus/bim")))
        .multipart(ifc_form("ifc", "AC20-FZK-Haus.ifc", ifc.clone()))
        .send()
        .await
        .unwrap();
    let bim = expect_json(res, 200).await;
    assert_eq!(bim["sha256"], sha);
    assert_eq!(bim["size_bytes"], ifc.len());
    assert_eq!(bim["schema"], "IFC4");
    assert_eq!(bim["file_name"], "AC20-FZK-Haus.ifc");
    assert!(
        bim["originating_system"]
            .as_str()
            .unwrap()
            .contains("ARCHICAD"),
        "{bim}"
    );

    let project = s.get_json("/v1/projects/haus", 200).await;
    assert_eq!(project["bim"], bim);

    let res = s
        .as_client(s.client.get(s.url("/v1/projects/haus/bim")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    assert_eq!(res.headers()["content-type"], "application/x-step");
    assert!(
        res.headers()["content-disposition"]
            .to_str()
            .unwrap()
            .contains("AC20-FZK-Haus.ifc")
    );
    assert_eq!(res.bytes().await.unwrap().as_ref(), &ifc[..]);

    // Refused uploads.
    let put = |form: Form| {
        s.admin(s.client.put(s.url("/v1/projects/haus/bim")))
            .multipart(form)
            .send()
    };
    expect_error(
        put(ifc_form("ifc", "x.ifc", b"PK\x03\x04 a zip".to_vec()))
            .await
            .unwrap(),
        415,
        "not_ifc",
    )
    .await;
    expect_error(
        put(ifc_form("file", "x.ifc", ifc.clone())).await.unwrap(),
        400,
        "missing_field",
    )
    .await;
    let res = s
        .admin(s.client.put(s.url("/v1/projects/nope/bim")))
        .multipart(ifc_form("ifc", "x.ifc", ifc.clone()))
        .send()
        .await
        .unwrap();
    expect_error(res, 404, "project_not_found").await;
    let res = s
        .admin(s.client.put(s.url("/v1/projects/haus/bim")))
        .json(&json!({}))
        .send()
        .await
        .unwrap();
    expect_error(res, 415, "unsupported_media_type").await;
    // The refused uploads left the stored file alone.
    assert_eq!(s.get_json("/v1/projects/haus", 200).await["bim"], bim);

    // Deleting the project deletes its BIM file.
    let res = s
        .admin(s.client.delete(s.url("/v1/projects/haus")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 204);
    s.create_project("haus").await;
    let res = s
        .admin(s.client.get(s.url("/v1/projects/haus/bim")))
        .send()
        .await
        .unwrap();
    expect_error(res, 404, "bim_not_found").await;
}

#[tokio::test]
async fn upload_limit_applies_to_upload_routes_only() {
    let s = TestServer::start_with(|c| {
        c.max_upload_bytes = 100_000;
        c.max_json_bytes = 1000;
    })
    .await;
    s.create_project("haus").await;
    // 200 kB: over the limit, yet small enough to sit in the socket buffers, so that the client
    // reads the early 413 instead of a reset (the server answers without reading the body).
    let res = s
        .admin(s.client.put(s.url("/v1/projects/haus/bim")))
        .multipart(ifc_form("ifc", "big.ifc", bim_sample()[..200_000].to_vec()))
        .send()
        .await
        .unwrap();
    expect_error(res, 413, "payload_too_large").await;
    // 50 kB fits the upload route, though it is far over the JSON limit. On a new connection:
    // the server closes the one whose body it did not read, and a pooled client may not have
    // noticed yet (seen against PostgreSQL, whose slower answers shift the timing).
    let mut small = b"ISO-10303-21;\nHEADER;FILE_DESCRIPTION((''),'2;1');FILE_NAME('a','b',(''),(''),'p','tool','');FILE_SCHEMA(('IFC2X3'));ENDSEC;\nDATA;\n".to_vec();
    small.resize(50_000, b' ');
    let fresh = reqwest::Client::new();
    let res = s
        .admin(fresh.put(s.url("/v1/projects/haus/bim")))
        .multipart(ifc_form("ifc", "s.ifc", small))
        .send()
        .await
        .unwrap();
    let bim = expect_json(res, 200).await;
    assert_eq!(bim["schema"], "IFC2X3");
    assert_eq!(bim["originating_system"], "tool");
}

/// A job left unfinished by a replica that is gone, with the staging keyframe set it was writing.
async fn orphaned_job(pool: &bimloc::store::Pool, project: &str, lease: Duration) -> String {
    let job = bimloc::store::jobs::create(pool, "keyframe_import", Some(project), lease)
        .await
        .unwrap();
    bimloc::store::jobs::set_running(pool, &job.id)
        .await
        .unwrap();
    bimloc::store::jobs::set_progress(pool, &job.id, "extracting_features", 3, 10)
        .await
        .unwrap();
    sqlx::query(
        "insert into keyframe_set (id, project_id, state, manifest, feature_config, created_at, job_id) \
         values ($1, $2, 'staging', '{}', '{}', '2026-01-01T00:00:00.000Z', $3)",
    )
    .bind(format!("staging-of-{}", job.id))
    .bind(project)
    .bind(&job.id)
    .execute(pool)
    .await
    .unwrap();
    job.id
}

/// Polls the job until it is `failed` (at most `within`); its JSON.
async fn until_failed(s: &TestServer, job_id: &str, within: Duration) -> serde_json::Value {
    let deadline = Instant::now() + within;
    loop {
        let job = s.get_json(&format!("/v1/jobs/{job_id}"), 200).await;
        if job["status"] == "failed" {
            return job;
        }
        assert!(
            Instant::now() < deadline,
            "job still {} after {within:?}",
            job["status"]
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn keyframe_sets(pool: &bimloc::store::Pool) -> i64 {
    sqlx::query_scalar("select count(*) from keyframe_set")
        .fetch_one(pool)
        .await
        .unwrap()
}

#[tokio::test]
async fn restart_keeps_data_and_fails_interrupted_jobs() {
    let s = TestServer::start_with(|c| c.job_lease_secs = 1).await;
    s.create_project("kept").await;
    // A job left running, and its staging keyframe set, as a crash mid-import leaves them; its
    // lease ends 3 s from now (on PostgreSQL, a restart ends only jobs whose lease expired).
    let pool = bimloc::store::open(&s.database()).await.unwrap();
    let job = orphaned_job(&pool, "kept", Duration::from_secs(3)).await;
    let running = s.get_json(&format!("/v1/jobs/{job}"), 200).await;
    assert_eq!(running["status"], "running");
    assert_eq!(
        running["progress"],
        json!({"phase": "extracting_features", "done": 3, "total": 10})
    );
    pool.close().await;

    let s = s.restart().await;
    assert_eq!(s.get_json("/v1/projects/kept", 200).await["id"], "kept");
    let failed = until_failed(&s, &job, Duration::from_secs(10)).await;
    assert_eq!(failed["error"]["code"], "interrupted");
    assert!(failed["finished_at"].is_string());
    let pool = bimloc::store::open(&s.database()).await.unwrap();
    assert_eq!(keyframe_sets(&pool).await, 0, "the staging set is deleted");
    let res = s
        .admin(s.client.get(s.url("/v1/jobs/nope")))
        .send()
        .await
        .unwrap();
    expect_error(res, 404, "job_not_found").await;
}

/// A running service ends a job whose lease expired (its replica died) within a lease and a
/// third, and leaves a job whose lease is held alone however long it runs.
#[tokio::test]
async fn a_job_whose_lease_expires_fails_as_interrupted_and_a_held_one_runs_on() {
    let s = TestServer::start_with(|c| c.job_lease_secs = 1).await;
    s.create_project("p").await;
    let pool = bimloc::store::open(&s.database()).await.unwrap();
    let lease = Duration::from_secs(1);
    let held = orphaned_job(&pool, "p", lease).await;
    let _holding = bimloc::store::jobs::Lease::hold(pool.clone(), held.clone(), lease);
    let orphan = orphaned_job(&pool, "p", lease).await;
    let started = Instant::now();
    let failed = until_failed(&s, &orphan, Duration::from_secs(5)).await;
    assert_eq!(failed["error"]["code"], "interrupted");
    assert!(
        started.elapsed() < Duration::from_millis(1700),
        "{:?}",
        started.elapsed()
    );
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert_eq!(
        s.get_json(&format!("/v1/jobs/{held}"), 200).await["status"],
        "running"
    );
    let staging: Vec<String> = sqlx::query_scalar("select id from keyframe_set")
        .fetch_all(&pool)
        .await
        .unwrap();
    assert_eq!(staging, vec![format!("staging-of-{held}")]);
    pool.close().await;
}

#[tokio::test]
async fn jobs_store_lifecycle() {
    let s = TestServer::start().await;
    s.create_project("p").await;
    let pool = bimloc::store::open(&s.database()).await.unwrap();
    use bimloc::store::jobs;
    let lease = Duration::from_secs(30);
    let job = jobs::create(&pool, "keyframe_import", Some("p"), lease)
        .await
        .unwrap();
    assert_eq!(job.status, jobs::JobStatus::Queued);
    jobs::set_running(&pool, &job.id).await.unwrap();
    let mut conn = pool.acquire().await.unwrap();
    assert!(
        jobs::succeed(&mut conn, &job.id, &json!({"keyframes": 12}))
            .await
            .unwrap()
    );
    drop(conn);
    // Finished jobs stay finished.
    jobs::fail(&pool, &job.id, "late", "ignored").await.unwrap();
    let done = s.get_json(&format!("/v1/jobs/{}", job.id), 200).await;
    assert_eq!(done["status"], "succeeded");
    assert_eq!(done["result"], json!({"keyframes": 12}));
    assert_eq!(done["error"], json!(null));
    assert_eq!(done["project"], "p");
    assert_eq!(done["attempts"], 1);
    let other = jobs::create(&pool, "keyframe_import", Some("p"), lease)
        .await
        .unwrap();
    jobs::fail(&pool, &other.id, "bad_archive", "manifest.json: missing")
        .await
        .unwrap();
    let failed = s.get_json(&format!("/v1/jobs/{}", other.id), 200).await;
    assert_eq!(
        failed["error"],
        json!({"code": "bad_archive", "message": "manifest.json: missing"})
    );
    // Deleting the project deletes its jobs.
    s.admin(s.client.delete(s.url("/v1/projects/p")))
        .send()
        .await
        .unwrap();
    let res = s
        .admin(s.client.get(s.url(&format!("/v1/jobs/{}", job.id))))
        .send()
        .await
        .unwrap();
    expect_error(res, 404, "job_not_found").await;
}

#[tokio::test]
async fn metrics_count_requests_by_route_and_status() {
    let s = TestServer::start().await;
    s.create_project("m").await;
    for _ in 0..3 {
        s.get_json("/v1/projects/m", 200).await;
    }
    let res = s
        .admin(s.client.get(s.url("/v1/projects/missing")))
        .send()
        .await
        .unwrap();
    expect_error(res, 404, "project_not_found").await;
    let res = s.client.get(s.url("/no/such/route")).send().await.unwrap();
    assert_eq!(res.status(), 404);
    let res = s.client.get(s.url("/metrics")).send().await.unwrap();
    assert!(
        res.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/plain")
    );
    let text = res.text().await.unwrap();
    let line = |l: &str| assert!(text.lines().any(|x| x == l), "missing {l:?} in:\n{text}");
    line(
        r#"bimloc_http_requests_total{method="GET",route="/v1/projects/{project}",status="200"} 3"#,
    );
    line(
        r#"bimloc_http_requests_total{method="GET",route="/v1/projects/{project}",status="404"} 1"#,
    );
    line(r#"bimloc_http_requests_total{method="POST",route="/v1/projects",status="201"} 1"#);
    line(r#"bimloc_http_requests_total{method="GET",route="unmatched",status="404"} 1"#);
    line(
        r#"bimloc_http_request_duration_seconds_count{method="GET",route="/v1/projects/{project}",status="200"} 3"#,
    );
    line(
        r#"bimloc_http_request_duration_seconds_bucket{method="GET",route="/v1/projects/{project}",status="200",le="+Inf"} 3"#,
    );
    line("bimloc_cpu_workers 2");
}

#[tokio::test]
async fn health_readiness_and_request_ids() {
    let s = TestServer::start().await;
    let res = s
        .client
        .get(s.url("/healthz"))
        .header("x-request-id", "abc-123")
        .send()
        .await
        .unwrap();
    assert_eq!(res.headers()["x-request-id"], "abc-123");
    assert_eq!(expect_json(res, 200).await["status"], "ok");
    let res = s.client.get(s.url("/readyz")).send().await.unwrap();
    assert_eq!(res.headers()["x-request-id"].len(), 36, "a generated uuid");
    assert_eq!(expect_json(res, 200).await["status"], "ready");
}
