//! The committed demo (`demo/`): imported on first start as the project `demo`, not again after.

mod support;

use std::path::Path;

use support::TestServer;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_is_imported_once_on_first_start() {
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("demo");
    let server = TestServer::start_with(|c| c.demo_dir = Some(demo.clone())).await;
    let project = server.get_json("/v1/projects/demo", 200).await;
    let keyframes = std::fs::read_to_string(demo.join("keyframes/poses.csv"))
        .unwrap()
        .lines()
        .count()
        - 1;
    let photos = std::fs::read_to_string(demo.join("queries/poses.csv"))
        .unwrap()
        .lines()
        .count()
        - 1;
    assert_eq!(project["counts"]["keyframes"], keyframes, "{project}");
    // The example photos were localized without a prior and kept in the history: the viewer
    // shows them at once, some refined by ORB + PnP.
    assert_eq!(project["counts"]["localizations"], photos, "{project}");
    let history = server
        .get_json("/v1/projects/demo/localizations?limit=100", 200)
        .await;
    let stored = history["localizations"].as_array().unwrap();
    assert_eq!(stored.len(), photos);
    assert!(
        stored.iter().any(|l| l["refined"] == true),
        "no example photo refined: {history}"
    );
    assert_eq!(project["counts"]["spaces"], 7);
    let spaces = server.get_json("/v1/projects/demo/spaces", 200).await;
    let numbers: Vec<&str> = spaces["spaces"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["number"].as_str().unwrap())
        .collect();
    assert_eq!(numbers.len(), 7, "{numbers:?}");
    let page = server
        .get_json("/v1/projects/demo/keyframes?limit=1", 200)
        .await;
    assert!(
        page["keyframes"][0]["feature_count"].as_i64().unwrap() > 300,
        "{page}"
    );
    assert_eq!(project["model"]["contract"], "posenet-v1", "{project}");
    // Without a prior the demo's PoseNet gives the coarse pose of an example query.
    let photo = std::fs::read(demo.join("queries/rgb/q00000_2.jpg")).unwrap();
    let form = reqwest::multipart::Form::new()
        .part(
            "image",
            reqwest::multipart::Part::bytes(photo).file_name("q.png"),
        )
        .text(
            "intrinsics",
            r#"{"fx": 554.256258, "fy": 554.256258, "cx": 319.5, "cy": 239.5}"#,
        );
    let res = server
        .admin(server.client.post(server.url("/v1/projects/demo/localize")))
        .multipart(form)
        .send()
        .await
        .unwrap();
    let answer = support::expect_json(res, 200).await;
    assert_eq!(answer["coarse_source"], "posenet", "{answer}");
    assert_eq!(answer["model_sha256"], project["model"]["sha256"]);
    let before = project["updated_at"].clone();
    // A restart on the same database keeps the project as it is.
    let server = server.restart().await;
    let project = server.get_json("/v1/projects/demo", 200).await;
    assert_eq!(project["updated_at"], before);
    assert_eq!(project["counts"]["keyframes"], keyframes);
    assert_eq!(project["counts"]["localizations"], photos);
}
