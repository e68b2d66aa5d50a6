//! The web viewer (`/viewer`) in a real headless Chromium, driven over WebDriver
//! (chromedriver + fantoccini) against a started service with tokens and a small project: sign
//! in at the page's token prompt, pick the project, see its rooms, keyframes and stored photo on
//! the plan, localize a photo from the page, and see its camera glyph appear in the right room.
//! The last screen is saved as `target/artifacts/viewer.png`, pass or fail.
//!
//! Needs Debian's `chromium` and `chromium-driver` (`scripts/setup.sh` installs them).

mod support;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, ensure};
use bimloc::geometry::{Intrinsics, Point3, WorldFromCamera};
use bimloc::synthetic::BoxRoom;
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{Value, json};
use support::{TestServer, expect_json};

const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";

/// Keyframes of the test project: 8 positions x 6 directions.
const KEYFRAMES: usize = 48;

/// Where the screenshot goes: `target/artifacts/` (or `$BIMLOC_ARTIFACTS_DIR`).
fn artifacts_dir() -> PathBuf {
    std::env::var_os("BIMLOC_ARTIFACTS_DIR").map_or_else(
        || {
            Path::new(env!("CARGO_TARGET_TMPDIR"))
                .parent()
                .expect("target dir")
                .join("artifacts")
        },
        PathBuf::from,
    )
}

/// chromedriver on a free loopback port; killed when dropped.
struct Driver {
    child: Child,
    url: String,
}

impl Driver {
    async fn start() -> Driver {
        for tool in [CHROMIUM, CHROMEDRIVER] {
            assert!(
                Path::new(tool).exists(),
                "{tool} is missing: run `make setup` (scripts/setup.sh installs Debian's chromium and chromium-driver)"
            );
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let child = Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .arg("--allowed-ips=127.0.0.1")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start chromedriver");
        let mut driver = Driver {
            child,
            url: format!("http://127.0.0.1:{port}"),
        };
        let deadline = Instant::now() + Duration::from_secs(20);
        while tokio::net::TcpStream::connect(("127.0.0.1", port))
            .await
            .is_err()
        {
            if let Ok(Some(status)) = driver.child.try_wait() {
                panic!("chromedriver exited: {status}");
            }
            assert!(
                Instant::now() < deadline,
                "chromedriver did not listen within 20 s"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        driver
    }

    /// A new headless Chromium session with a fresh profile in `profile`.
    async fn session(&self, profile: &Path) -> Client {
        let mut caps = serde_json::Map::new();
        caps.insert(
            "goog:chromeOptions".into(),
            json!({
                "binary": CHROMIUM,
                "args": [
                    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                    "--no-first-run", "--disable-background-networking",
                    "--disable-component-update", "--disable-sync",
                    "--disable-dev-shm-usage", "--window-size=1440,900",
                    "--force-device-scale-factor=1",
                    format!("--user-data-dir={}", profile.display()),
                ],
            }),
        );
        ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
            .capabilities(caps)
            .connect(&self.url)
            .await
            .expect("a WebDriver session in headless Chromium")
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A project `box`: the standard 6 x 4 m room with 48 keyframes, split on the plan into two
/// rooms, R1 (x < 3) and R2 (x > 3); and an empty project beside it, so that one is picked.
async fn projects(server: &TestServer, room: &BoxRoom) {
    server.create_project("box").await;
    server.create_project("empty").await;
    let spaces = json!({"spaces": [
        {"number": "R1", "name": "Office", "storey": "EG", "elevation": 0.0,
         "z_min": 0.0, "z_max": 3.0, "footprint": [[0, 0], [3, 0], [3, 4], [0, 4]]},
        {"number": "R2", "name": "Meeting room", "storey": "EG", "elevation": 0.0,
         "z_min": 0.0, "z_max": 3.0, "footprint": [[3, 0], [6, 0], [6, 4], [3, 4]]},
    ]});
    support::import_box_room(server, "box", room, &spaces).await;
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

/// One stored photo before the page opens: a blank one in R1 that keeps its coarse pose.
async fn stored_coarse_photo(server: &TestServer) {
    let prior = BoxRoom::look(Point3::new(1.5, 2.0, 1.5), 0.5, 0.0, 0.0);
    let (q, c) = (prior.orientation(), prior.position());
    let prior = json!({"position": {"x": c.x, "y": c.y, "z": c.z},
        "orientation": {"qw": q.w, "qx": q.i, "qy": q.j, "qz": q.k}});
    let blank = png(&image::RgbImage::from_pixel(
        640,
        480,
        image::Rgb([128, 128, 128]),
    ));
    let form = reqwest::multipart::Form::new()
        .part(
            "image",
            reqwest::multipart::Part::bytes(blank).file_name("blank.png"),
        )
        .text("prior", prior.to_string())
        .text("options", json!({"store": true}).to_string());
    let res = server
        .admin(server.client.post(server.url("/v1/projects/box/localize")))
        .multipart(form)
        .send()
        .await
        .unwrap();
    let answer = expect_json(res, 200).await;
    assert_eq!(answer["refined"], false, "{answer}");
}

/// Polls the JavaScript expression `expr` until it is truthy; its last value otherwise.
async fn wait_until(client: &Client, expr: &str, what: &str, secs: u64) -> anyhow::Result<Value> {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let value = client
            .execute(&format!("return ({expr});"), vec![])
            .await
            .with_context(|| format!("evaluating {expr}"))?;
        let truthy = match &value {
            Value::Null => false,
            Value::Bool(b) => *b,
            Value::Number(n) => n.as_f64() != Some(0.0),
            Value::String(s) => !s.is_empty(),
            _ => true,
        };
        if truthy {
            return Ok(value);
        }
        ensure!(
            Instant::now() < deadline,
            "timed out after {secs} s waiting for {what} ({expr} = {value})"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn count(client: &Client, css: &str) -> anyhow::Result<usize> {
    Ok(client.find_all(Locator::Css(css)).await?.len())
}

async fn fill(client: &Client, css: &str, text: &str) -> anyhow::Result<()> {
    let input = client.find(Locator::Css(css)).await?;
    input.clear().await?;
    input.send_keys(text).await?;
    Ok(())
}

/// The steps in the page; errors (not panics) so that the screenshot and clean-up still run.
async fn scenario(
    client: &Client,
    server: &TestServer,
    photo: &Path,
    k: &Intrinsics,
) -> anyhow::Result<()> {
    // The page asks for a token: the API answered 401.
    client.goto(&server.url("/viewer")).await?;
    wait_until(
        client,
        "document.getElementById('token-dialog').open",
        "the token prompt",
        15,
    )
    .await?;
    fill(client, "#token-input", &server.admin_token).await?;
    client
        .find(Locator::Css("#token-submit"))
        .await?
        .click()
        .await?;

    // Pick the project.
    wait_until(
        client,
        "document.querySelectorAll('#projects button[data-project]').length === 2",
        "the project list",
        15,
    )
    .await?;
    client
        .find(Locator::Css("#projects button[data-project='box']"))
        .await?
        .click()
        .await?;
    wait_until(
        client,
        "document.querySelectorAll('#plan g.kf').length > 0",
        "the plan",
        20,
    )
    .await?;
    ensure!(
        count(client, "#plan g.space").await? == 2,
        "rooms on the plan"
    );
    for number in ["R1", "R2"] {
        let label = client
            .find(Locator::Css(&format!(
                "#plan g.space[data-number='{number}']"
            )))
            .await?;
        ensure!(label.attr("data-name").await?.is_some());
    }
    let labels: Vec<String> = {
        let mut v = Vec::new();
        for t in client
            .find_all(Locator::Css("#plan text.room-number"))
            .await?
        {
            v.push(t.text().await?);
        }
        v
    };
    ensure!(labels == ["R1", "R2"], "room labels {labels:?}");
    let kfs = count(client, "#plan g.kf").await?;
    ensure!(kfs == KEYFRAMES, "{kfs} keyframe glyphs, not {KEYFRAMES}");
    ensure!(count(client, "#plan g.kf line.kf-dir").await? == KEYFRAMES);
    ensure!(count(client, "#plan g.loc").await? == 1, "the stored photo");
    ensure!(count(client, "#plan g.loc.coarse[data-refined='false']").await? == 1);
    // The keyframe toggle hides and shows them.
    client
        .find(Locator::Css("#show-keyframes"))
        .await?
        .click()
        .await?;
    ensure!(count(client, "#plan g.kf").await? == 0, "keyframes hidden");
    client
        .find(Locator::Css("#show-keyframes"))
        .await?
        .click()
        .await?;
    ensure!(count(client, "#plan g.kf").await? == KEYFRAMES);

    // A keyframe opens with its image, and may give the starting pose.
    client
        .find(Locator::Css("#plan g.kf:last-of-type circle.kf-dot"))
        .await?
        .click()
        .await?;
    wait_until(
        client,
        "(document.querySelector('#detail-body img.kf-image') || {}).naturalWidth === 320",
        "the keyframe's image",
        15,
    )
    .await?;
    ensure!(
        client
            .find(Locator::Css("#prior-keyframe"))
            .await?
            .is_enabled()
            .await?,
        "the selected keyframe as the starting pose"
    );

    // Upload a photo with its intrinsics and a starting pose typed in (as a pick would).
    client
        .find(Locator::Css("#photo-input"))
        .await?
        .send_keys(&photo.display().to_string())
        .await?;
    client
        .find(Locator::Css("#intrinsics-details summary"))
        .await?
        .click()
        .await?;
    fill(client, "#k-fx", &k.fx.to_string()).await?;
    fill(client, "#k-fy", &k.fy.to_string()).await?;
    fill(client, "#k-cx", &k.cx.to_string()).await?;
    fill(client, "#k-cy", &k.cy.to_string()).await?;
    client
        .find(Locator::Css("#prior-plan"))
        .await?
        .click()
        .await?;
    fill(client, "#prior-x", "4.2").await?;
    fill(client, "#prior-y", "2.1").await?;
    fill(client, "#prior-z", "1.5").await?;
    fill(client, "#prior-heading", "15").await?;
    ensure!(
        count(client, "#plan g.prior-marker").await? == 1,
        "the prior on the plan"
    );
    client
        .find(Locator::Css("#localize-button"))
        .await?
        .click()
        .await?;

    // Its camera glyph appears at once, refined, in R2.
    wait_until(
        client,
        "document.querySelectorAll('#plan g.loc').length === 2",
        "the new camera glyph",
        60,
    )
    .await?;
    let status = client
        .find(Locator::Css("#upload-status"))
        .await?
        .text()
        .await?;
    ensure!(status.starts_with("Refined in R2"), "status: {status}");
    let fresh = client.find(Locator::Css("#plan g.loc.fresh")).await?;
    ensure!(fresh.attr("data-refined").await?.as_deref() == Some("true"));
    ensure!(fresh.attr("data-space").await?.as_deref() == Some("R2"));
    // ... and on the plan it lies inside R2's outline, not R1's.
    let inside = client
        .execute(
            "const dot = document.querySelector('#plan g.loc.fresh circle.glyph-dot').getBoundingClientRect();\
             const x = dot.left + dot.width / 2, y = dot.top + dot.height / 2;\
             const hit = document.elementsFromPoint(x, y).map(e => e.closest('g.space')).find(Boolean);\
             return hit ? hit.dataset.number : null;",
            vec![],
        )
        .await?;
    ensure!(inside == json!("R2"), "the glyph lies in room {inside}");
    // The detail panel: the photo beside its best keyframe, with inlier lines, and the numbers.
    wait_until(
        client,
        "Number((document.getElementById('match-canvas') || {dataset: {}}).dataset.lines || 0) > 0",
        "the inlier matches",
        20,
    )
    .await?;
    let detail = client
        .find(Locator::Css("#detail-body"))
        .await?
        .text()
        .await?
        .to_lowercase();
    // (The rendered text: the style sheet upper-cases some labels.)
    for expected in [
        "refined",
        "inliers",
        "error",
        "r2 meeting room",
        "matching",
        "px",
        "ms",
    ] {
        ensure!(
            detail.contains(expected),
            "detail lacks {expected:?}: {detail}"
        );
    }

    // /viewer?project=box opens the project directly (the token stays in the tab).
    client.goto(&server.url("/viewer?project=box")).await?;
    wait_until(
        client,
        "document.querySelectorAll('#plan g.loc').length === 2",
        "the project opened from the URL",
        20,
    )
    .await?;
    ensure!(count(client, "#plan g.loc.refined[data-space='R2']").await? == 1);
    client
        .find(Locator::Css("#plan g.loc.refined circle.glyph-dot"))
        .await?
        .click()
        .await?;
    wait_until(
        client,
        "Number((document.getElementById('match-canvas') || {dataset: {}}).dataset.lines || 0) > 0",
        "the detail of a stored photo",
        20,
    )
    .await?;
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_viewer_shows_the_plan_and_localizes_a_photo_from_the_page() {
    let started = Instant::now();
    let server = TestServer::start().await;
    let room = BoxRoom::standard(31);
    projects(&server, &room).await;
    stored_coarse_photo(&server).await;

    let k = Intrinsics {
        fx: 560.0,
        fy: 560.0,
        cx: 319.5,
        cy: 239.5,
    };
    let truth: WorldFromCamera = BoxRoom::look(Point3::new(4.4, 2.3, 1.55), 0.25, 0.0, 0.0);
    let rendered = room.render(&truth, &k, 640, 480, 2);
    let photo = server.dir().join("photo.png");
    std::fs::write(
        &photo,
        png(&image::RgbImage::from_raw(640, 480, rendered.rgb).unwrap()),
    )
    .unwrap();

    let driver = Driver::start().await;
    let profile = tempfile::tempdir().unwrap();
    let client = driver.session(profile.path()).await;
    let result = scenario(&client, &server, &photo, &k).await;

    let dir = artifacts_dir();
    std::fs::create_dir_all(&dir).unwrap();
    let shot = dir.join("viewer.png");
    match client.screenshot().await {
        Ok(png) => std::fs::write(&shot, png).unwrap(),
        Err(err) => eprintln!("no screenshot: {err}"),
    }
    let _ = client.close().await;
    drop(driver);
    eprintln!(
        "viewer test: {:.1} s, screenshot {}",
        started.elapsed().as_secs_f64(),
        shot.display()
    );
    if let Err(err) = result {
        panic!("{err:#} (screenshot: {})", shot.display());
    }
}

/// The page's own files: public (no token) even on a server with tokens, with their content
/// types, a CSP that allows only the service itself, and the API's 404 for anything else.
#[tokio::test]
async fn the_viewer_files_are_public_with_their_types_and_a_self_only_csp() {
    let server = TestServer::start().await;
    for (path, content_type) in [
        ("/viewer", "text/html; charset=utf-8"),
        ("/viewer/index.html", "text/html; charset=utf-8"),
        ("/viewer/viewer.css", "text/css; charset=utf-8"),
        ("/viewer/viewer.js", "text/javascript; charset=utf-8"),
        ("/viewer/icon.svg", "image/svg+xml"),
    ] {
        let res = server.client.get(server.url(path)).send().await.unwrap();
        assert_eq!(res.status(), 200, "{path}");
        assert_eq!(res.headers()["content-type"], content_type, "{path}");
        assert_eq!(res.headers()["x-content-type-options"], "nosniff");
        let csp = res.headers()["content-security-policy"].to_str().unwrap();
        assert!(csp.starts_with("default-src 'self'"), "{csp}");
        assert!(csp.contains("img-src 'self' blob: data:"), "{csp}");
        assert!(!csp.contains("unsafe"), "{csp}");
        assert!(!res.bytes().await.unwrap().is_empty());
    }
    // Nothing in the page reaches outside the service.
    for file in ["index.html", "viewer.css", "viewer.js"] {
        let text = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("viewer")
                .join(file),
        )
        .unwrap();
        assert!(
            !text.contains("https://"),
            "{file} names an outside address"
        );
    }
    let res = server
        .client
        .get(server.url("/viewer/nope.js"))
        .send()
        .await
        .unwrap();
    support::expect_error(res, 404, "route_not_found").await;
}
