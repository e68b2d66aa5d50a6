//! The API contract: `openapi.yaml` against the route table, its validity as OpenAPI 3, the
//! offline Swagger UI, and a Python client generated from it driving the running service.

mod support;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use bimloc::http::auth::Access;
use support::TestServer;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn spec() -> serde_yaml::Value {
    let text = std::fs::read_to_string(root().join("openapi.yaml")).expect("openapi.yaml");
    serde_yaml::from_str(&text).expect("openapi.yaml is YAML")
}

/// The tools venv (`scripts/setup.sh` creates it; `BIMLOC_TOOLS_VENV` overrides where).
fn tools_python() -> PathBuf {
    let venv = std::env::var_os("BIMLOC_TOOLS_VENV")
        .map_or_else(|| root().join(".venv-tools"), PathBuf::from);
    let python = venv.join("bin/python");
    assert!(
        python.exists(),
        "{} is missing: run `make setup` (scripts/setup.sh)",
        python.display()
    );
    python
}

const METHODS: [&str; 8] = [
    "get", "put", "post", "delete", "patch", "head", "options", "trace",
];

/// Every documented route exists, every route is documented, and each operation's `security`
/// says what the route's auth layer enforces.
#[test]
fn spec_and_route_table_agree() {
    let spec = spec();
    let paths = spec["paths"].as_mapping().expect("paths");
    let mut in_spec = BTreeSet::new();
    let mut security = std::collections::BTreeMap::new();
    for (path, item) in paths {
        let path = path.as_str().expect("path key");
        for method in METHODS {
            if let Some(op) = item.get(method) {
                in_spec.insert((method.to_uppercase(), path.to_owned()));
                let schemes: Vec<String> = op["security"]
                    .as_sequence()
                    .unwrap_or_else(|| panic!("{method} {path} states no `security`"))
                    .iter()
                    .filter_map(|req| req.as_mapping())
                    .flat_map(|m| m.keys().filter_map(|k| k.as_str().map(str::to_owned)))
                    .collect();
                security.insert((method.to_uppercase(), path.to_owned()), schemes);
            }
        }
    }
    let table = bimloc::http::routes::table();
    let in_code: BTreeSet<(String, String)> = table
        .iter()
        .filter(|r| r.in_spec)
        .map(|r| (r.method.as_str().to_owned(), r.path.to_owned()))
        .collect();
    let only_spec: Vec<_> = in_spec.difference(&in_code).collect();
    let only_code: Vec<_> = in_code.difference(&in_spec).collect();
    assert!(
        only_spec.is_empty() && only_code.is_empty(),
        "openapi.yaml and the route table disagree.\n  only in openapi.yaml: {only_spec:?}\n  only in code: {only_code:?}"
    );
    assert_eq!(
        in_code.len(),
        table.iter().filter(|r| r.in_spec).count(),
        "a route is registered twice"
    );
    for route in table.iter().filter(|r| r.in_spec) {
        let schemes = &security[&(route.method.as_str().to_owned(), route.path.to_owned())];
        let expected: Vec<String> = match route.access {
            Access::Public => vec![],
            Access::Read | Access::Localize | Access::Admin => vec!["bearerAuth".into()],
        };
        assert_eq!(
            schemes, &expected,
            "{} {}: security in the spec vs {:?} in code",
            route.method, route.path, route.access
        );
    }
    // Every undocumented route is a page's: the Swagger UI's or the viewer's.
    for route in table.iter().filter(|r| !r.in_spec) {
        assert!(
            route.path.starts_with("/docs") || route.path.starts_with("/viewer"),
            "{} {} is not documented",
            route.method,
            route.path
        );
    }
}

#[test]
fn spec_is_valid_openapi_3() {
    let out = Command::new(tools_python())
        .args([
            "-c",
            "import sys\nfrom openapi_spec_validator import validate\n\
             from openapi_spec_validator.readers import read_from_filename\n\
             d, _ = read_from_filename(sys.argv[1]); validate(d); print('valid', d['openapi'])",
        ])
        .arg(root().join("openapi.yaml"))
        .output()
        .expect("run python");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "openapi-spec-validator: {stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.starts_with("valid 3."), "{stdout}");
}

#[tokio::test]
async fn served_spec_and_offline_swagger_ui() {
    let s = TestServer::start().await;
    let res = s.client.get(s.url("/openapi.yaml")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    assert!(
        res.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("application/yaml")
    );
    let served = res.text().await.unwrap();
    assert_eq!(
        served,
        std::fs::read_to_string(root().join("openapi.yaml")).unwrap()
    );

    let no_redirect = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let res = no_redirect.get(s.url("/docs")).send().await.unwrap();
    assert_eq!(res.status(), 308);
    assert_eq!(res.headers()["location"], "/docs/");
    let html = s.get_text("/docs/").await;
    assert!(html.contains("swagger-ui"), "{html}");
    assert!(
        !html.contains("https://"),
        "the page loads nothing from the network:\n{html}"
    );
    let init = s.get_text("/docs/swagger-initializer.js").await;
    assert!(init.contains("/openapi.yaml"), "{init}");
    let bundle = s
        .client
        .get(s.url("/docs/swagger-ui-bundle.js"))
        .send()
        .await
        .unwrap();
    assert_eq!(bundle.status(), 200);
    assert!(bundle.bytes().await.unwrap().len() > 100_000);
    let res = s.client.get(s.url("/docs/nope.js")).send().await.unwrap();
    support::expect_error(res, 404, "route_not_found").await;
}

/// An app developer's view: generate a Python client from openapi.yaml with
/// openapi-python-client (strictly: any warning fails) and drive the project and BIM endpoints
/// with it against the running service.
#[tokio::test]
async fn generated_python_client_drives_the_service() {
    let python = tools_python();
    let generator = python.with_file_name("openapi-python-client");
    let out_dir = tempfile::tempdir().unwrap();
    let package = out_dir.path().join("bimloc_client");
    let generated = Command::new(&generator)
        .arg("generate")
        .arg("--path")
        .arg(root().join("openapi.yaml"))
        .arg("--config")
        .arg(root().join("tests/python/openapi-python-client.yaml"))
        .args(["--meta", "none", "--fail-on-warning", "--output-path"])
        .arg(&package)
        .output()
        .expect("run openapi-python-client");
    assert!(
        generated.status.success(),
        "openapi-python-client failed:\n{}{}",
        String::from_utf8_lossy(&generated.stdout),
        String::from_utf8_lossy(&generated.stderr)
    );

    let s = TestServer::start().await;
    s.create_project("existing").await;
    let ifc = root().join("../shared/data/bim/AC20-FZK-Haus.ifc");
    let (base, admin, client) = (
        s.base.clone(),
        s.admin_token.clone(),
        s.client_token.clone(),
    );
    // A small keyframe set and a photo of the same synthetic room, with a prior 0.3 m off.
    let room = bimloc::synthetic::BoxRoom::standard(31);
    let k = bimloc::geometry::Intrinsics {
        fx: 260.0,
        fy: 260.0,
        cx: 159.5,
        cy: 119.5,
    };
    let set = out_dir.path().join("set");
    bimloc::synthetic::write_dataset(
        &set,
        &room,
        &bimloc::synthetic::ring_keyframes(&room, 6, 4, k),
        320,
        240,
        "keyframes",
    )
    .unwrap();
    let spaces = serde_json::json!({"spaces": [{"number": "R1", "name": "Box", "storey": "EG", "elevation": 0.0,
        "z_min": 0.0, "z_max": 3.0, "footprint": [[0, 0], [6, 0], [6, 4], [0, 4]]}]});
    std::fs::write(set.join("spaces.json"), spaces.to_string()).unwrap();
    let archive = out_dir.path().join("set.tar.gz");
    {
        let gz = flate2::write::GzEncoder::new(
            std::fs::File::create(&archive).unwrap(),
            flate2::Compression::fast(),
        );
        let mut tar = tar::Builder::new(gz);
        tar.append_dir_all("set", &set).unwrap();
        tar.into_inner().unwrap().finish().unwrap();
    }
    let truth = bimloc::synthetic::BoxRoom::look(
        bimloc::geometry::Point3::new(2.8, 2.2, 1.5),
        1.0,
        0.0,
        0.0,
    );
    let photo = out_dir.path().join("photo.png");
    let rendered = room.render(&truth, &k, 320, 240, 2);
    image::RgbImage::from_raw(320, 240, rendered.rgb)
        .unwrap()
        .save(&photo)
        .unwrap();
    let p = truth.position();
    let q = truth.orientation();
    let prior = serde_json::json!({"position": {"x": p.x + 0.2, "y": p.y - 0.2, "z": p.z + 0.1},
        "orientation": {"qw": q.w, "qx": q.i, "qy": q.j, "qz": q.k}})
    .to_string();

    let script = root().join("tests/python/drive_client.py");
    let out_path = out_dir.path().to_owned();
    let run = tokio::task::spawn_blocking(move || {
        Command::new(&python)
            .arg(script)
            .args([&base, &admin, &client])
            .arg(ifc)
            .arg(archive)
            .arg(photo)
            .arg(prior)
            .env("PYTHONPATH", out_path)
            .output()
            .expect("run python")
    })
    .await
    .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout).to_string();
    assert!(
        run.status.success(),
        "drive_client.py failed:\n{stdout}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let expected = [
        "health ok",
        "created client-made Client Made from python 0 None None",
        "conflict 409 project_exists",
        "listed existing,client-made",
        "got client-made True",
        "forbidden 403 forbidden",
        "bim IFC4 True house.ifc",
        "download 200 True",
        "import succeeded 24 24 sift",
        "keyframes 24 None sift",
        "spaces R1",
        "localize True prior world_from_camera R1 True sift",
        "history 1 True",
        "job 404 job_not_found",
        "deleted 204",
        "missing 404 project_not_found",
    ];
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines, expected, "drive_client.py printed:\n{stdout}");
}
