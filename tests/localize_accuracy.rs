//! Seeded synthetic ground truth for the refinement: keyframes of a textured box room are
//! imported; query photos are rendered at poses between the keyframes (other positions, yaw,
//! pitch, roll, and other intrinsics and resolution), with a prior perturbed by up to 1 m and
//! 20 degrees. At least 95 % of the queries must refine to within 5 cm and 1 degree, with each
//! feature kind (ORB and RootSIFT), guided re-matching included.

mod support;

use bimloc::geometry::{Intrinsics, Point3, WorldFromCamera};
use bimloc::keyframes::import::{self, ImportOptions};
use bimloc::localize::{self, IndexCache, LocalizeConfig, Options, Request};
use bimloc::synthetic::{BoxRoom, Rng, perturb, ring_keyframes, write_dataset};
use bimloc::vision::FeatureKind;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn orb_refined_poses_are_within_5_cm_and_1_degree() {
    refined_poses_are_within_5_cm_and_1_degree(FeatureKind::Orb).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sift_refined_poses_are_within_5_cm_and_1_degree() {
    refined_poses_are_within_5_cm_and_1_degree(FeatureKind::Sift).await;
}

/// Photos with twice the keyframes' focal length (640x480, fx 520 against 260): a SIFT set
/// describes them once from their own pixels resampled to 1.5 times the keyframes' focal length
/// (`sift_native_first_octave`, `sift_native_scale`, the defaults), and they refine as well; at
/// scale 2 from their pixels as they are.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sift_photos_described_from_their_own_pixels_are_within_5_cm_and_1_degree() {
    let (_dir, room, index) = box_room_index(FeatureKind::Sift).await;
    let photo_k = Intrinsics {
        fx: 520.0,
        fy: 520.0,
        cx: 319.5,
        cy: 239.5,
    };
    assert_eq!(
        localize::native_scale_for(&index, photo_k.fx, &LocalizeConfig::default()),
        Some(0.75)
    );
    let doubled = LocalizeConfig {
        sift_native_scale: 2.0,
        ..LocalizeConfig::default()
    };
    assert_eq!(
        localize::native_scale_for(&index, photo_k.fx, &doubled),
        Some(1.0)
    );
    check_refined_poses(&room, &index, FeatureKind::Sift, photo_k, (640, 480), 20).await;
}

/// The box room's keyframes imported as project "box" with `kind` features, and their index
/// (the temporary directory holds the database).
async fn box_room_index(
    kind: FeatureKind,
) -> (
    tempfile::TempDir,
    BoxRoom,
    std::sync::Arc<bimloc::localize::ProjectIndex>,
) {
    let dir = tempfile::tempdir().unwrap();
    let room = BoxRoom::standard(11);
    let keyframe_k = Intrinsics {
        fx: 260.0,
        fy: 260.0,
        cx: 159.5,
        cy: 119.5,
    };
    let frames = ring_keyframes(&room, 8, 6, keyframe_k);
    write_dataset(
        &dir.path().join("set"),
        &room,
        &frames,
        320,
        240,
        "keyframes",
    )
    .unwrap();
    let pool = support::database_with_project(dir.path(), "box").await;
    import::import_path(
        &pool,
        "box",
        &dir.path().join("set"),
        dir.path(),
        &ImportOptions {
            features: bimloc::keyframes::FeatureConfig::of_kind(kind),
            ..ImportOptions::default()
        },
    )
    .await
    .unwrap();
    let index = IndexCache::default()
        .get(&pool, "box")
        .await
        .unwrap()
        .unwrap();
    assert_eq!(index.kind(), kind);

    (dir, room, index)
}

/// The photos' camera: 400x300 with a longer lens than the keyframes'.
const PHOTO_K: Intrinsics = Intrinsics {
    fx: 330.0,
    fy: 330.0,
    cx: 199.5,
    cy: 149.5,
};

/// A photo of the room at `truth` with `k` (400x300), as PNG bytes.
fn photo_png(room: &BoxRoom, truth: &WorldFromCamera, k: &Intrinsics) -> Vec<u8> {
    photo_png_sized(room, truth, k, (400, 300))
}

/// A photo of the room at `truth` with `k`, `width x height`, as PNG bytes.
fn photo_png_sized(
    room: &BoxRoom,
    truth: &WorldFromCamera,
    k: &Intrinsics,
    (width, height): (u32, u32),
) -> Vec<u8> {
    let rendered = room.render(truth, k, width, height, 2);
    let mut png = Vec::new();
    image::RgbImage::from_raw(width, height, rendered.rgb)
        .unwrap()
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    png
}

async fn refined_poses_are_within_5_cm_and_1_degree(kind: FeatureKind) {
    let (_dir, room, index) = box_room_index(kind).await;
    check_refined_poses(&room, &index, kind, PHOTO_K, (400, 300), 40).await;
}

/// `queries` photos with `photo_k` and `size` at poses off the keyframe ring, priors up to 1 m
/// and 20 degrees off: at least 95 % refine within 5 cm and 1 degree.
async fn check_refined_poses(
    room: &BoxRoom,
    index: &std::sync::Arc<bimloc::localize::ProjectIndex>,
    kind: FeatureKind,
    photo_k: Intrinsics,
    size: (u32, u32),
    queries: usize,
) {
    let mut rng = Rng::new(2026);
    let mut good = 0;
    let mut timings = Vec::new();
    let mut errors = Vec::new();
    for q in 0..queries {
        let position = Point3::new(
            rng.range(1.2, 4.8),
            rng.range(1.0, 3.0),
            rng.range(1.2, 1.9),
        );
        let truth = BoxRoom::look(
            position,
            rng.range(0.0, std::f64::consts::TAU),
            rng.range(-0.25, 0.25),
            rng.range(-0.1, 0.1),
        );
        let png = photo_png_sized(room, &truth, &photo_k, size);
        let prior = perturb(&truth, &mut rng, 1.0, 20.0);
        let request = Request {
            image: &png,
            intrinsics: Some(photo_k),
            prior: Some(prior),
            options: Options::default(),
            max_pixels: 50_000_000,
            model_sha256: None,
        };
        let (answer, _) =
            localize::localize(Some(index), &request, None, &LocalizeConfig::default()).unwrap();
        assert_eq!(answer.feature_kind, Some(kind));
        let estimate = answer.pose.to_pose();
        let (dt, dr) = (estimate.distance_to(&truth), estimate.angle_to_deg(&truth));
        timings.push(answer.timings_ms.total);
        errors.push((q, answer.refined, answer.reason, answer.inliers, dt, dr));
        if answer.refined && dt <= 0.05 && dr <= 1.0 {
            good += 1;
        }
    }
    let mut dts: Vec<f64> = errors.iter().filter(|e| e.1).map(|e| e.4).collect();
    dts.sort_by(f64::total_cmp);
    let median = dts.get(dts.len() / 2).copied().unwrap_or(f64::NAN);
    timings.sort_by(f64::total_cmp);
    eprintln!(
        "median localize time {:.1} ms (test build)",
        timings[timings.len() / 2]
    );
    eprintln!(
        "{kind}: refined within 5 cm / 1 deg: {good}/{queries}; median translation error {:.4} m",
        median
    );
    for e in errors
        .iter()
        .filter(|e| !(e.1 && e.4 <= 0.05 && e.5 <= 1.0))
    {
        eprintln!(
            "  miss: query {} refined {} reason {:?} inliers {} error {:.3} m {:.2} deg",
            e.0, e.1, e.2, e.3, e.4, e.5
        );
    }
    assert!(
        good * 100 >= queries * 95,
        "{kind}: only {good} of {queries} queries within 5 cm and 1 degree"
    );
}

/// A prior at the right place that faces the other way: the keyframes near it see the wall
/// behind the camera, so they give no pose, and place recognition among the keyframes within
/// `prior_fallback_m` of the prior refines the photo. Turned off (0), the same photos do not
/// refine; and place recognition kept to 5 m of a pose 30 m from every keyframe ranks none.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_prior_facing_away_refines_through_place_recognition_near_it() {
    let (_dir, room, index) = box_room_index(FeatureKind::Sift).await;
    let photo_k = PHOTO_K;
    let mut rng = Rng::new(2027);
    let queries = 10;
    let (mut fallback, mut off, mut far) = (0, 0, 0);
    for _ in 0..queries {
        let position = Point3::new(rng.range(1.5, 4.5), rng.range(1.2, 2.8), 1.6);
        let yaw = rng.range(0.0, std::f64::consts::TAU);
        let truth = BoxRoom::look(position, yaw, 0.0, 0.0);
        let png = photo_png(&room, &truth, &photo_k);
        let facing_away = BoxRoom::look(position, yaw + std::f64::consts::PI, 0.0, 0.0);
        let far_away = BoxRoom::look(
            position + nalgebra::Vector3::new(30.0, 0.0, 0.0),
            yaw,
            0.0,
            0.0,
        );
        let ask = |prior: WorldFromCamera, fallback_m: f64| {
            localize_with_fallback(&index, &png, photo_k, prior, fallback_m)
        };
        let answer = ask(facing_away, 5.0);
        let estimate = answer.pose.to_pose();
        if answer.refined
            && answer.retrieval.is_some()
            && estimate.distance_to(&truth) <= 0.05
            && estimate.angle_to_deg(&truth) <= 1.0
        {
            fallback += 1;
        }
        off += ask(facing_away, 0.0).refined as usize;
        // The fallback's own search from 30 m away: nothing is ranked, nothing refines.
        let decoded = localize::photo::decode(&png, Some(photo_k), 50_000_000).unwrap();
        let (r, _, report) = localize::refine_anywhere(
            &index,
            &decoded,
            None,
            Some((&far_away, 5.0)),
            &LocalizeConfig::default(),
        );
        far += (r.pose.is_some() || !report.ranked.is_empty()) as usize;
    }
    eprintln!("of {queries}: through the fallback {fallback}, without it {off}, far prior {far}");
    assert!(
        fallback >= 8,
        "only {fallback} of {queries} refined through the fallback"
    );
    assert!(
        off <= 2,
        "{off} of {queries} refined facing away without the fallback"
    );
    assert_eq!(
        far, 0,
        "a prior facing away 30 m from every keyframe refined"
    );
}

/// A photo without a first pose at the pixel threshold is tried again at
/// `guided.first_threshold_deg`, and such a pose is answered only once guided re-matching
/// confirmed it. With a threshold of 0.001 px no first pose exists; at 0.4 deg (1.8 px at the
/// keyframes' 260 px focal length) one does, near the truth. Without re-matching rounds it
/// stays unconfirmed, so nothing is refined; with the retry off there is no pose at all.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_first_pose_found_at_the_wider_angle_is_answered_only_once_re_matching_confirms_it() {
    let (_dir, room, index) = box_room_index(FeatureKind::Sift).await;
    let mut rng = Rng::new(2028);
    let tight = |first_threshold_deg: f64, rounds: usize| {
        let mut c = LocalizeConfig {
            prior_fallback_m: 0.0,
            ..LocalizeConfig::default()
        };
        c.pnp.reprojection_threshold_px = 0.001;
        c.guided.first_threshold_deg = first_threshold_deg;
        c.guided.rounds = rounds;
        c
    };
    let queries = 6;
    let (mut found_wide, mut refined) = (0, 0);
    for _ in 0..queries {
        let position = Point3::new(rng.range(1.5, 4.5), rng.range(1.2, 2.8), 1.6);
        let truth = BoxRoom::look(position, rng.range(0.0, std::f64::consts::TAU), 0.0, 0.0);
        let png = photo_png(&room, &truth, &PHOTO_K);
        let photo = localize::photo::decode(&png, Some(PHOTO_K), 50_000_000).unwrap();
        let prior = perturb(&truth, &mut rng, 0.5, 10.0);
        let unconfirmed = localize::refine(&index, &photo, &prior, &tight(0.4, 0));
        assert!(
            unconfirmed.pose.is_none(),
            "an unconfirmed wide first pose was answered"
        );
        if unconfirmed
            .solved
            .is_some_and(|s| s.distance_to(&truth) < 0.1 && s.angle_to_deg(&truth) < 1.0)
        {
            found_wide += 1;
        }
        let off = localize::refine(&index, &photo, &prior, &tight(0.0, 0));
        assert!(
            off.pose.is_none() && off.solved.is_none(),
            "a first pose at 0.001 px"
        );
        // Re-matching at 0.001 px cannot confirm it either: still nothing answered.
        refined += localize::refine(&index, &photo, &prior, &tight(0.4, 4))
            .pose
            .is_some() as usize;
    }
    eprintln!(
        "of {queries}: a wide first pose near the truth {found_wide}, refined at 0.001 px {refined}"
    );
    assert!(
        found_wide >= 5,
        "only {found_wide} of {queries} found a first pose at 0.4 deg"
    );
    assert_eq!(refined, 0);
}

/// A photo of another room (other surfaces) with a prior in this one: the prior's keyframes
/// give no pose, the search near it finds none either. The answer says so: not refined, the
/// search's report is there (with it off, none), and its stages account for the time it took.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_search_near_the_prior_is_reported_and_timed() {
    let (_dir, _room, index) = box_room_index(FeatureKind::Sift).await;
    let elsewhere = BoxRoom::standard(977);
    let mut rng = Rng::new(2028);
    for _ in 0..3 {
        let position = Point3::new(rng.range(1.5, 4.5), rng.range(1.2, 2.8), 1.6);
        let truth = BoxRoom::look(position, rng.range(0.0, std::f64::consts::TAU), 0.0, 0.0);
        let png = photo_png(&elsewhere, &truth, &PHOTO_K);
        let ask =
            |fallback_m: f64| localize_with_fallback(&index, &png, PHOTO_K, truth, fallback_m);
        let answer = ask(5.0);
        assert!(!answer.refined, "a photo of another room refined");
        let report = answer
            .retrieval
            .as_ref()
            .expect("the search near the prior ran");
        assert!(!report.places.is_empty(), "no place was tried");
        assert!(report.places.iter().all(|p| p.outcome != "refined"));
        let t = answer.timings_ms;
        let stages = t.decode + t.coarse + t.features + t.retrieval + t.matching + t.pnp + t.guided;
        assert!(
            stages <= t.total + 1e-6 && stages >= 0.7 * t.total,
            "stages {stages:.2} ms of a total {:.2} ms",
            t.total
        );
        let without = ask(0.0);
        assert!(!without.refined && without.retrieval.is_none());
        assert_eq!(without.timings_ms.retrieval, 0.0);
    }
}

/// `png` (taken with `k`) localized from `prior` with the default config but for the search near
/// the prior (`prior_fallback_m`, 0: off).
fn localize_with_fallback(
    index: &std::sync::Arc<bimloc::localize::ProjectIndex>,
    png: &[u8],
    k: Intrinsics,
    prior: WorldFromCamera,
    fallback_m: f64,
) -> bimloc::localize::Answer {
    let request = Request {
        image: png,
        intrinsics: Some(k),
        prior: Some(prior),
        options: Options::default(),
        max_pixels: 50_000_000,
        model_sha256: None,
    };
    let config = LocalizeConfig {
        prior_fallback_m: fallback_m,
        ..LocalizeConfig::default()
    };
    localize::localize(Some(index), &request, None, &config)
        .unwrap()
        .0
}
