//! One photo's way: decode -> coarse pose (PoseNet or the client's prior) -> shortlist of
//! keyframes near it, plus (for PoseNet's coarse poses) the keyframes that look most like the
//! photo ([`direct`]: hashed matching against the whole set, votes per keyframe) -> ORB matches
//! against them -> PnP-RANSAC on the pooled 2D-3D correspondences -> the answer.
//!
//! Pooling: the correspondences of every shortlisted keyframe go into one RANSAC. A photo's view
//! usually overlaps several keyframes partly; pooling gives more inliers and a wider spread over
//! the image than the best single keyframe, which conditions PnP better, and RANSAC rejects the
//! keyframes' wrong matches as it rejects any other outlier.

pub mod direct;
pub mod index;
pub mod photo;

use std::time::Instant;

use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

use crate::geometry::{Intrinsics, WorldFromCamera, angle_between_deg};
use crate::store::keyframes::{IndexedKeyframe, PoseJson, Space};
use crate::vision::{self, MatchConfig, PnpConfig};
pub use index::{IndexCache, ProjectIndex};
pub use photo::{IntrinsicsSource, Photo, PhotoError};

/// How a photo is localized. `Default` is the documented configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LocalizeConfig {
    /// Keyframes matched against, nearest to the coarse pose first.
    pub top_k: usize,
    /// Further keyframes matched against: those with the most votes when the photo's features
    /// are matched against every keyframe feature of the set at once ([`direct`]), whatever
    /// the coarse pose says. 0 turns this retrieval off; requests with a prior default to 0.
    pub retrieval_k: usize,
    /// Shortlist score = position distance (m) + viewing-angle difference (deg) / this: with 30,
    /// 30 degrees of rotation weigh as much as 1 m of distance.
    pub degrees_per_metre: f64,
    /// Keyframes looking more than this away from the coarse pose's direction are skipped, deg.
    pub max_view_angle_deg: f64,
    pub matching: MatchConfig,
    pub pnp: PnpConfig,
    /// Resample the photo so its focal length in pixels matches the keyframes' before ORB: ORB
    /// is only partly scale-invariant, and photos come at other resolutions than renders.
    pub resample_photo: bool,
    /// ORB features extracted from the photo, at most.
    pub max_features: usize,
    /// Fewer pooled correspondences than this: `too_few_matches`.
    pub min_matches: usize,
}

impl Default for LocalizeConfig {
    fn default() -> Self {
        Self {
            top_k: 6,
            retrieval_k: 6,
            degrees_per_metre: 30.0,
            max_view_angle_deg: 100.0,
            matching: MatchConfig::default(),
            pnp: PnpConfig::default(),
            resample_photo: true,
            max_features: 2000,
            min_matches: 20,
        }
    }
}

/// The request's `options` field.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Options {
    /// Refine with ORB + PnP (default true); false answers the coarse pose.
    #[serde(default = "yes")]
    pub refine: bool,
    /// Keyframes to match against.
    #[serde(default)]
    pub top_k: Option<usize>,
    /// Keyframes added by retrieval (0 turns retrieval off).
    #[serde(default)]
    pub retrieval_k: Option<usize>,
    /// ORB features of the photo, at most.
    #[serde(default)]
    pub max_features: Option<usize>,
    /// Keep the answer in the project's localization history.
    #[serde(default)]
    pub store: bool,
}

fn yes() -> bool {
    true
}

impl Default for Options {
    fn default() -> Self {
        Self {
            refine: true,
            top_k: None,
            retrieval_k: None,
            max_features: None,
            store: false,
        }
    }
}

/// Where the coarse pose came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CoarseSource {
    Posenet,
    Prior,
}

/// How a keyframe took part.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct KeyframeUse {
    pub id: i64,
    pub name: String,
    pub matches: usize,
    pub inliers: usize,
}

/// A room, as the answer names it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpaceRef {
    pub number: String,
    pub name: String,
    pub storey: String,
}

/// Per-stage wall time, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Timings {
    pub decode: f64,
    pub coarse: f64,
    pub features: f64,
    pub matching: f64,
    pub pnp: f64,
    pub total: f64,
}

/// Intrinsics as the answer shows them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IntrinsicsJson {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub source: IntrinsicsSource,
}

/// One PnP inlier: where the photo saw it, where the keyframe saw it, where it is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InlierMatch {
    /// Pixels of the uploaded (upright) photo, OpenCV convention.
    pub uv_in_photo: [f32; 2],
    /// Pixels of the keyframe image.
    pub uv_in_keyframe: [f32; 2],
    pub point_in_world: [f64; 3],
}

/// The inliers that came from one keyframe (for the viewer).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyframeMatches {
    pub keyframe_id: i64,
    pub keyframe_name: String,
    pub inliers: Vec<InlierMatch>,
}

/// The answer to a localize request.
#[derive(Debug, Clone, Serialize)]
pub struct Answer {
    pub pose: PoseJson,
    /// Always `world_from_camera` (OpenCV camera axes).
    pub frame: &'static str,
    pub refined: bool,
    /// Why the pose is not refined, when it is not.
    pub reason: Option<&'static str>,
    pub coarse_pose: PoseJson,
    pub coarse_source: CoarseSource,
    pub inliers: usize,
    pub inlier_ratio: f64,
    /// Median reprojection error of the inliers, pixels of the uploaded photo.
    pub reprojection_error_px: Option<f64>,
    pub correspondences: usize,
    pub keyframes: Vec<KeyframeUse>,
    pub intrinsics: IntrinsicsJson,
    pub image_size: [u32; 2],
    pub space: Option<SpaceRef>,
    pub timings_ms: Timings,
    pub model_sha256: Option<String>,
    /// The inliers per keyframe, best keyframe first: kept with stored localizations, not part
    /// of the answer.
    #[serde(skip)]
    pub matches: Vec<KeyframeMatches>,
}

/// Retrieval adds a keyframe only with at least this many votes.
const MIN_VOTES: u32 = 4;

/// The refinement's result.
#[derive(Debug, Clone)]
pub struct Refinement {
    pub pose: Option<WorldFromCamera>,
    pub reason: Option<&'static str>,
    pub inliers: usize,
    pub correspondences: usize,
    pub reprojection_error_px: Option<f64>,
    pub keyframes: Vec<KeyframeUse>,
    pub matches: Vec<KeyframeMatches>,
    pub features_ms: f64,
    pub matching_ms: f64,
    pub pnp_ms: f64,
}

impl Refinement {
    fn failed(reason: &'static str) -> Self {
        Self {
            pose: None,
            reason: Some(reason),
            inliers: 0,
            correspondences: 0,
            reprojection_error_px: None,
            keyframes: Vec::new(),
            matches: Vec::new(),
            features_ms: 0.0,
            matching_ms: 0.0,
            pnp_ms: 0.0,
        }
    }
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1000.0
}

/// The `top_k` keyframes nearest to `coarse` by the shortlist score (see [`LocalizeConfig`]).
pub fn shortlist<'a>(
    keyframes: &'a [IndexedKeyframe],
    coarse: &WorldFromCamera,
    config: &LocalizeConfig,
    top_k: usize,
) -> Vec<&'a IndexedKeyframe> {
    let forward = coarse.forward();
    let mut scored: Vec<(f64, &IndexedKeyframe)> = keyframes
        .iter()
        .filter(|kf| {
            let cos = kf
                .world_from_camera
                .forward()
                .dot(&forward)
                .clamp(-1.0, 1.0);
            cos.acos().to_degrees() <= config.max_view_angle_deg
        })
        .map(|kf| {
            let distance = kf.world_from_camera.distance_to(coarse);
            let angle =
                angle_between_deg(&kf.world_from_camera.orientation(), &coarse.orientation());
            (distance + angle / config.degrees_per_metre, kf)
        })
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0));
    scored.into_iter().take(top_k).map(|(_, kf)| kf).collect()
}

/// The photo in grey, resampled to the keyframes' median focal length (ORB is only partly
/// scale-invariant, and photos come at other resolutions than renders) unless within 10 % of
/// it or `resample_photo` is off: the image, its intrinsics, and its pixels per photo pixel.
pub fn resampled_gray(
    index: &ProjectIndex,
    photo: &Photo,
    config: &LocalizeConfig,
) -> (image::GrayImage, Intrinsics, f64) {
    let mut scale = 1.0;
    if config.resample_photo && index.median_fx > 0.0 {
        let s = (index.median_fx / photo.intrinsics.fx).clamp(0.2, 2.0);
        if (s - 1.0).abs() > 0.1 {
            scale = s;
        }
    }
    if scale == 1.0 {
        return (vision::to_gray(&photo.rgb), photo.intrinsics, 1.0);
    }
    let (w, h) = photo.rgb.dimensions();
    let (nw, nh) = (
        ((w as f64) * scale).round().max(1.0) as u32,
        ((h as f64) * scale).round().max(1.0) as u32,
    );
    let resized =
        image::imageops::resize(&photo.rgb, nw, nh, image::imageops::FilterType::Triangle);
    let actual = nw as f64 / w as f64;
    (
        vision::to_gray(&resized),
        photo.intrinsics.scaled(actual),
        actual,
    )
}

/// Refines `coarse` for `photo` against the project's keyframes.
pub fn refine(
    index: &ProjectIndex,
    photo: &Photo,
    coarse: &WorldFromCamera,
    config: &LocalizeConfig,
) -> Refinement {
    if index.keyframes.is_empty() {
        return Refinement::failed("no_keyframes");
    }
    let started = Instant::now();
    let (gray, intrinsics, scale) = resampled_gray(index, photo, config);
    let mut orb = index.feature_config.orb;
    orb.max_features = config.max_features;
    let features = match vision::extract_orb(&gray, &orb) {
        Ok(f) => f,
        Err(e) => {
            tracing::warn!(error = %e, "ORB failed on the photo");
            return Refinement::failed("features_failed");
        }
    };
    let features_ms = ms(started);

    // The keyframes to match: those shortlisted around the coarse pose, then those that look
    // like the photo (most votes of the hashed matching against the whole set).
    let photo = PhotoFeatures {
        packed: vision::pack(&features.descriptors),
        features,
        intrinsics,
        scale,
    };
    let started = Instant::now();
    let mut candidates = shortlist(&index.keyframes, coarse, config, config.top_k);
    if config.retrieval_k > 0 {
        let mut votes = vec![0u32; index.keyframes.len()];
        for m in index.direct.query(&photo.packed) {
            votes[index.direct.owner(m.feature).0] += 1;
        }
        let mut ranked: Vec<usize> = (0..votes.len())
            .filter(|&k| votes[k] >= MIN_VOTES)
            .collect();
        ranked.sort_by_key(|&k| (std::cmp::Reverse(votes[k]), k));
        for k in ranked.into_iter().take(config.retrieval_k) {
            let kf = &index.keyframes[k];
            if !candidates.iter().any(|c| c.id == kf.id) {
                candidates.push(kf);
            }
        }
    }
    let retrieval_ms = ms(started);
    let mut result = match_and_solve(index, &photo, &candidates, config);
    result.features_ms = features_ms;
    result.matching_ms += retrieval_ms;
    result
}

/// The photo's features, ready to match.
struct PhotoFeatures {
    features: vision::Features,
    packed: Vec<vision::PackedDescriptor>,
    /// Of the (resampled) image the features are in.
    intrinsics: Intrinsics,
    /// Resampled image pixels per photo pixel.
    scale: f64,
}

/// Matches the photo against `candidates` one by one and solves PnP on the pooled
/// correspondences (`features_ms` is left 0).
fn match_and_solve(
    index: &ProjectIndex,
    photo: &PhotoFeatures,
    candidates: &[&IndexedKeyframe],
    config: &LocalizeConfig,
) -> Refinement {
    if candidates.is_empty() {
        return Refinement::failed("no_keyframes");
    }
    let started = Instant::now();
    let (features, photo_packed, intrinsics, scale) = (
        &photo.features,
        &photo.packed,
        photo.intrinsics,
        photo.scale,
    );
    let per_keyframe: Vec<Vec<vision::Match>> = {
        use rayon::prelude::*;
        candidates
            .par_iter()
            .map(|kf| match index.packed(kf.id) {
                Some(train) => vision::match_packed(photo_packed, train, &config.matching),
                None => vision::match_descriptors(
                    &features.descriptors,
                    &kf.features.descriptors,
                    &config.matching,
                ),
            })
            .collect()
    };
    let mut points_in_world: Vec<Point3<f64>> = Vec::new();
    let mut uv_in_image: Vec<Point2<f64>> = Vec::new();
    // For each correspondence: (keyframe position in `candidates`, photo keypoint, keyframe keypoint).
    let mut origin: Vec<(usize, usize, usize)> = Vec::new();
    let mut uses: Vec<KeyframeUse> = Vec::new();
    for (k, (kf, matches)) in candidates.iter().zip(&per_keyframe).enumerate() {
        for m in matches {
            let [u, v] = features.keypoints[m.query].uv_in_image;
            uv_in_image.push(Point2::new(u as f64, v as f64));
            points_in_world.push(kf.features.points_in_world[m.train]);
            origin.push((k, m.query, m.train));
        }
        uses.push(KeyframeUse {
            id: kf.id,
            name: kf.name.clone(),
            matches: matches.len(),
            inliers: 0,
        });
    }
    let matching_ms = ms(started);
    let correspondences = points_in_world.len();
    let mut result = Refinement {
        pose: None,
        reason: None,
        inliers: 0,
        correspondences,
        reprojection_error_px: None,
        keyframes: uses,
        matches: Vec::new(),
        features_ms: 0.0,
        matching_ms,
        pnp_ms: 0.0,
    };
    if correspondences < config.min_matches {
        result.reason = Some("too_few_matches");
        return result;
    }
    let started = Instant::now();
    let solved = vision::solve_pnp_ransac(&points_in_world, &uv_in_image, &intrinsics, &config.pnp);
    result.pnp_ms = ms(started);
    let solution = match solved {
        Ok(Some(s)) => s,
        Ok(None) => {
            result.reason = Some("too_few_inliers");
            return result;
        }
        Err(e) => {
            tracing::warn!(error = %e, "PnP failed");
            result.reason = Some("pnp_failed");
            return result;
        }
    };
    for &i in &solution.inliers {
        result.keyframes[origin[i].0].inliers += 1;
    }
    let s = scale as f32;
    let mut matches: Vec<KeyframeMatches> = candidates
        .iter()
        .map(|kf| KeyframeMatches {
            keyframe_id: kf.id,
            keyframe_name: kf.name.clone(),
            inliers: Vec::new(),
        })
        .collect();
    for &i in &solution.inliers {
        let (k, q, t) = origin[i];
        let [u, v] = features.keypoints[q].uv_in_image;
        let p = candidates[k].features.points_in_world[t];
        matches[k].inliers.push(InlierMatch {
            // Back to the uploaded photo's pixels (OpenCV convention).
            uv_in_photo: [(u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5],
            uv_in_keyframe: candidates[k].features.keypoints[t].uv_in_image,
            point_in_world: [p.x, p.y, p.z],
        });
    }
    matches.retain(|m| !m.inliers.is_empty());
    matches.sort_by_key(|m| std::cmp::Reverse(m.inliers.len()));
    result.matches = matches;
    result.inliers = solution.inliers.len();
    result.reprojection_error_px = Some(solution.median_reprojection_error_px / scale);
    result.pose = Some(solution.camera_from_world.inverse());
    result
}

/// The room whose footprint contains the position and whose z range (with 0.3 m of slack)
/// holds it; the smallest such room when several do.
pub fn space_at<'a>(spaces: &'a [Space], position: &Point3<f64>) -> Option<&'a Space> {
    spaces
        .iter()
        .filter(|s| position.z >= s.z_min - 0.3 && position.z <= s.z_max + 0.3)
        .filter(|s| contains(&s.footprint, position.x, position.y))
        .min_by(|a, b| polygon_area(&a.footprint).total_cmp(&polygon_area(&b.footprint)))
}

fn contains(polygon: &[[f64; 2]], x: f64, y: f64) -> bool {
    let mut inside = false;
    let n = polygon.len();
    for i in 0..n {
        let [xi, yi] = polygon[i];
        let [xj, yj] = polygon[(i + n - 1) % n];
        if (yi > y) != (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi {
            inside = !inside;
        }
    }
    inside
}

fn polygon_area(polygon: &[[f64; 2]]) -> f64 {
    let n = polygon.len();
    (0..n)
        .map(|i| {
            let [x0, y0] = polygon[i];
            let [x1, y1] = polygon[(i + 1) % n];
            x0 * y1 - x1 * y0
        })
        .sum::<f64>()
        .abs()
        / 2.0
}

/// The coarse stage: PoseNet on the upright photo.
pub type CoarseFn<'a> = &'a dyn Fn(&image::RgbImage) -> Result<WorldFromCamera, String>;

/// A localize request, decoded.
pub struct Request<'a> {
    pub image: &'a [u8],
    pub intrinsics: Option<Intrinsics>,
    pub prior: Option<WorldFromCamera>,
    pub options: Options,
    pub max_pixels: u64,
    pub model_sha256: Option<String>,
}

/// Why a request could not be answered at all.
#[derive(Debug, thiserror::Error)]
pub enum LocalizeError {
    #[error(transparent)]
    Photo(#[from] PhotoError),
    /// No model and no prior.
    #[error("the project has no PoseNet model; send a prior pose")]
    NoCoarsePose,
    /// The model failed to run.
    #[error("the PoseNet model failed: {0}")]
    Model(String),
}

/// Runs the whole way for one photo; the answer and the decoded photo. CPU-heavy and blocking: call it off the async threads.
/// `posenet` gives the coarse pose when the request has no prior.
pub fn localize(
    index: Option<&ProjectIndex>,
    request: &Request<'_>,
    posenet: Option<CoarseFn<'_>>,
    config: &LocalizeConfig,
) -> Result<(Answer, Photo), LocalizeError> {
    let total = Instant::now();
    let started = Instant::now();
    let photo = photo::decode(request.image, request.intrinsics, request.max_pixels)?;
    let decode_ms = ms(started);
    let started = Instant::now();
    let (coarse, coarse_source) = match (request.prior, posenet) {
        (Some(prior), _) => (prior, CoarseSource::Prior),
        (None, Some(model)) => (
            model(&photo.rgb).map_err(LocalizeError::Model)?,
            CoarseSource::Posenet,
        ),
        (None, None) => return Err(LocalizeError::NoCoarsePose),
    };
    let coarse_ms = ms(started);
    let mut config = *config;
    if let Some(k) = request.options.top_k {
        config.top_k = k.clamp(1, 64);
    }
    // Retrieval is for PoseNet's coarse poses, metres off. A client's prior (a tracked pose, a
    // previous fix) is trusted: keyframes far from it add matches to points lifted from far
    // away, which cost accuracy (measured: 39 -> 37 of 40 within 5 cm on the synthetic room).
    if coarse_source == CoarseSource::Prior {
        config.retrieval_k = 0;
    }
    if let Some(k) = request.options.retrieval_k {
        config.retrieval_k = k.min(64);
    }
    if let Some(n) = request.options.max_features {
        config.max_features = n.clamp(100, 10_000);
    }
    let refinement = match (request.options.refine, index) {
        (false, _) => Refinement::failed("refine_disabled"),
        (true, None) => Refinement::failed("no_keyframes"),
        (true, Some(index)) => refine(index, &photo, &coarse, &config),
    };
    let pose = refinement.pose.unwrap_or(coarse);
    let space = index
        .and_then(|i| space_at(&i.spaces, &pose.position()))
        .map(|s| SpaceRef {
            number: s.number.clone(),
            name: s.name.clone(),
            storey: s.storey.clone(),
        });
    let (width, height) = photo.rgb.dimensions();
    let k = photo.intrinsics;
    let answer = Answer {
        pose: PoseJson::from_pose(&pose),
        frame: "world_from_camera",
        refined: refinement.pose.is_some(),
        reason: refinement.reason,
        coarse_pose: PoseJson::from_pose(&coarse),
        coarse_source,
        inliers: refinement.inliers,
        inlier_ratio: if refinement.correspondences > 0 {
            refinement.inliers as f64 / refinement.correspondences as f64
        } else {
            0.0
        },
        reprojection_error_px: refinement.reprojection_error_px,
        correspondences: refinement.correspondences,
        keyframes: refinement.keyframes,
        intrinsics: IntrinsicsJson {
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            source: photo.intrinsics_source,
        },
        image_size: [width, height],
        space,
        timings_ms: Timings {
            decode: decode_ms,
            coarse: coarse_ms,
            features: refinement.features_ms,
            matching: refinement.matching_ms,
            pnp: refinement.pnp_ms,
            total: ms(total),
        },
        model_sha256: match coarse_source {
            CoarseSource::Posenet => request.model_sha256.clone(),
            CoarseSource::Prior => None,
        },
        matches: refinement.matches,
    };
    Ok((answer, photo))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_in_room() {
        let square = vec![[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]];
        assert!(contains(&square, 1.0, 1.0));
        assert!(!contains(&square, 5.0, 1.0));
        let l_shape = vec![
            [0.0, 0.0],
            [4.0, 0.0],
            [4.0, 1.0],
            [1.0, 1.0],
            [1.0, 3.0],
            [0.0, 3.0],
        ];
        assert!(contains(&l_shape, 0.5, 2.0));
        assert!(!contains(&l_shape, 2.0, 2.0));
        assert!((polygon_area(&l_shape) - 6.0).abs() < 1e-12);
    }
}
