//! Correspondences: the photo's features, matched against keyframes, lifted to 2D-3D pairs.
//!
//! - [`PhotoFeatures::extract`]: the photo in grey, resampled to the keyframes' focal length,
//!   described with the set's feature kind and settings, once per request (a SIFT set's photo
//!   with about twice their focal length or more: at `sift_native_scale` times it, 1.5 by
//!   default, from its own pixels, [`native_scale`]; then it is not described again for guided
//!   re-matching).
//! - [`match_keyframes`]: descriptor matching (ratio test, mutual check) against each candidate
//!   keyframe in parallel; the matches of all candidates are pooled. A photo's view usually
//!   overlaps several keyframes partly; pooling gives more inliers and a wider spread over the
//!   image than the best single keyframe, which conditions PnP better, and RANSAC rejects the
//!   keyframes' wrong matches as it rejects any other outlier.
//! - [`guided`]: re-matching once a pose is known. Each keyframe point is projected into the
//!   photo with the pose; each photo feature takes the nearest descriptor among the points that
//!   land within a few pixels of it, with no ratio test (the geometry has already removed the
//!   competitors that make the ratio test necessary) but with a strict distance cap.

use std::sync::{Arc, OnceLock};

use nalgebra::{Point2, Point3};
use rayon::prelude::*;
use serde::Serialize;

use super::index::ProjectIndex;
use super::{LocalizeConfig, Photo};
use crate::geometry::{CameraFromWorld, Intrinsics};
use crate::store::keyframes::IndexedKeyframe;
use crate::vision::{self, Features, MatchSet};

/// How a keyframe came to be matched against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum KeyframeSource {
    /// Near the coarse pose (PoseNet's or the client's prior).
    Shortlist,
    /// Among those whose features vote most for the photo (hashed matching over the whole set).
    Retrieval,
    /// Near the first solved pose, added for guided re-matching.
    Guided,
}

/// A keyframe to match against, and why.
#[derive(Debug, Clone)]
pub struct Candidate<'a> {
    pub keyframe: &'a IndexedKeyframe,
    pub source: KeyframeSource,
    /// Its descriptors prepared for matching, once per request: the first matching and every
    /// guided round share them (clones of a candidate share them too).
    train: Arc<OnceLock<MatchSet>>,
    /// Its matches with the request's photo (ratio test), once per request: place recognition
    /// ranks by them and the place's matching reuses them.
    matches: Arc<OnceLock<Vec<vision::Match>>>,
}

impl<'a> Candidate<'a> {
    pub fn new(keyframe: &'a IndexedKeyframe, source: KeyframeSource) -> Self {
        Self {
            keyframe,
            source,
            train: Arc::default(),
            matches: Arc::default(),
        }
    }

    /// Its ratio-test matches with `photo` (computed on first use; a candidate serves one
    /// request, so one photo).
    pub fn matches(&self, photo: &PhotoFeatures, config: &LocalizeConfig) -> &[vision::Match] {
        self.matches
            .get_or_init(|| vision::match_sets(&photo.set, self.train(), &config.matching))
    }

    /// The keyframe's descriptors as the matcher takes them (packed bits, RootSIFT vectors).
    pub fn train(&self) -> &MatchSet {
        self.train
            .get_or_init(|| MatchSet::new(&self.keyframe.features.descriptors))
    }
}

/// Adds `keyframes` to `candidates` as `source`, skipping those already there.
pub fn add_candidates<'a>(
    candidates: &mut Vec<Candidate<'a>>,
    keyframes: impl IntoIterator<Item = &'a IndexedKeyframe>,
    source: KeyframeSource,
) {
    for keyframe in keyframes {
        if !candidates.iter().any(|c| c.keyframe.id == keyframe.id) {
            candidates.push(Candidate::new(keyframe, source));
        }
    }
}

/// The photo's features, ready to match.
pub struct PhotoFeatures {
    pub features: Features,
    pub set: MatchSet,
    /// Of the (resampled) image the features are in.
    pub intrinsics: Intrinsics,
    /// Size of the (resampled) image, pixels.
    pub width: u32,
    pub height: u32,
    /// Resampled image pixels per photo pixel.
    pub scale: f64,
    /// Described from a scale space starting at the image's own pixels, at 1.5-2 times the
    /// keyframes' focal length ([`native_scale`]): fine enough for guided re-matching, so the
    /// photo is not described again at its own resolution.
    pub native: bool,
}

impl PhotoFeatures {
    /// The photo resampled as [`resampled_gray`] says, described with the set's features
    /// (`config.max_features` at most).
    pub fn extract(
        index: &ProjectIndex,
        photo: &Photo,
        config: &LocalizeConfig,
    ) -> Result<Self, vision::VisionError> {
        if let Some(scale) = native_scale(index, photo, config) {
            return Self::extract_native(index, photo, scale, config);
        }
        let (gray, intrinsics, scale) = resampled_gray(index, photo, config);
        Self::from_gray(index, &gray, intrinsics, scale, config.max_features)
    }

    /// The photo at `scale` described by [`vision::extract_sift_native`], with as many features
    /// as guided re-matching at the photo's own resolution takes
    /// (`guided.full_resolution_scale` squared times `max_features`). Its keypoints are moved a
    /// quarter of a keyframe pixel right and down, to where OpenCV reports the keyframes'
    /// (their 3D points were lifted there): OpenCV's SIFT gives positions in its doubled image
    /// halved, a quarter of a pixel right and down of where the feature lies in the image.
    fn extract_native(
        index: &ProjectIndex,
        photo: &Photo,
        scale: f64,
        config: &LocalizeConfig,
    ) -> Result<Self, vision::VisionError> {
        let (gray, intrinsics, actual) = gray_at(photo, scale);
        let mut sift = index.feature_config.sift;
        sift.max_features = native_max_features(config);
        let mut features = vision::extract_sift_native(&gray, &sift)?;
        let shift = (0.25 * intrinsics.fx / index.median_fx) as f32;
        for keypoint in &mut features.keypoints {
            keypoint.uv_in_image[0] += shift;
            keypoint.uv_in_image[1] += shift;
        }
        Ok(Self::of(features, &gray, intrinsics, actual, true))
    }

    /// The photo at its own resolution (at most `guided.full_resolution_scale` times the
    /// resampled one), for guided
    /// re-matching of a SIFT set when [`Self::extract`] resampled it down (`None` otherwise, for
    /// ORB sets, or when `guided.full_resolution` is off): `max_features` grows with the pixels.
    pub fn extract_full_resolution(
        index: &ProjectIndex,
        photo: &Photo,
        resampled: &PhotoFeatures,
        config: &LocalizeConfig,
    ) -> Option<Result<Self, vision::VisionError>> {
        let resampled_scale = resampled.scale;
        // Scale-invariant descriptors only (SIFT; see `FeatureKind::is_scale_invariant`).
        if !(config.guided.enabled && config.guided.full_resolution)
            || resampled.native
            || resampled_scale >= 0.9
            || !index.kind().is_scale_invariant()
        {
            return None;
        }
        // At most `full_resolution_scale` times the resampled resolution (1.5: 2.25 times its
        // pixels and features; 2 refined the same photos about 2x slower, docs/benchmarks.md): a
        // 12-megapixel phone photo is not described whole.
        let scale = (config.guided.full_resolution_scale.max(1.0) * resampled_scale).min(1.0);
        let budget =
            (config.max_features as f64 * (scale / resampled_scale).powi(2)).round() as usize;
        let (gray, intrinsics, actual) = gray_at(photo, scale);
        Some(Self::from_gray(index, &gray, intrinsics, actual, budget))
    }

    fn from_gray(
        index: &ProjectIndex,
        gray: &image::GrayImage,
        intrinsics: Intrinsics,
        scale: f64,
        max_features: usize,
    ) -> Result<Self, vision::VisionError> {
        let features = index.feature_config.extract(gray, Some(max_features))?;
        Ok(Self::of(features, gray, intrinsics, scale, false))
    }

    /// `features` of `gray` (at `scale` of the photo, with `intrinsics`), prepared for matching.
    fn of(
        features: Features,
        gray: &image::GrayImage,
        intrinsics: Intrinsics,
        scale: f64,
        native: bool,
    ) -> Self {
        let set = MatchSet::new(&features.descriptors);
        Self {
            features,
            set,
            intrinsics,
            width: gray.width(),
            height: gray.height(),
            scale,
            native,
        }
    }

    /// A photo keypoint in the uploaded photo's pixels (OpenCV convention).
    pub fn uv_in_photo(&self, query: usize) -> [f32; 2] {
        let [u, v] = self.features.keypoints[query].uv_in_image;
        let s = self.scale as f32;
        [(u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5]
    }
}

/// The photo in grey, resampled to the keyframes' median focal length (features are only
/// partly scale-invariant, and photos come at other resolutions than renders) unless within
/// 10 % of it or `resample_photo` is off: the image, its intrinsics, and its pixels per photo
/// pixel.
pub fn resampled_gray(
    index: &ProjectIndex,
    photo: &Photo,
    config: &LocalizeConfig,
) -> (image::GrayImage, Intrinsics, f64) {
    gray_at(photo, resample_scale(index, photo, config))
}

/// The features a natively described photo keeps: as many as guided re-matching at the photo's
/// own resolution takes (`guided.full_resolution_scale` squared times `max_features`).
pub fn native_max_features(config: &LocalizeConfig) -> usize {
    (config.max_features as f64 * config.guided.full_resolution_scale.max(1.0).powi(2)).round()
        as usize
}

/// A SIFT photo is described natively ([`native_scale`]) from this many times the keyframes'
/// focal length. Below it its own pixels are coarser than the keyframes' doubled first octave,
/// and resampled to their focal length with OpenCV's doubling it keeps more of the features
/// they have (measured at 1x on the FZK demo: one photo's inliers 291 -> 64, docs/benchmarks.md
/// section 0i).
pub const NATIVE_MIN_RATIO: f64 = 1.8;

/// The scale at which [`PhotoFeatures::extract`] describes the photo natively: SIFT sets with
/// `sift_native_first_octave`, photos with at least [`NATIVE_MIN_RATIO`] times the keyframes'
/// median focal length; `sift_native_scale` times that focal length, or the photo's own pixels
/// if within 10 % of it. `None`: resampled to the keyframes' focal length ([`resample_scale`]).
pub fn native_scale(index: &ProjectIndex, photo: &Photo, config: &LocalizeConfig) -> Option<f64> {
    native_scale_for(index, photo.intrinsics.fx, config)
}

/// [`native_scale`] for a photo whose focal length is `photo_fx` pixels.
pub fn native_scale_for(
    index: &ProjectIndex,
    photo_fx: f64,
    config: &LocalizeConfig,
) -> Option<f64> {
    if !config.sift_native_first_octave
        || !config.resample_photo
        || index.kind() != vision::FeatureKind::Sift
        || index.median_fx <= 0.0
    {
        return None;
    }
    let ratio = photo_fx / index.median_fx;
    if ratio < NATIVE_MIN_RATIO {
        return None;
    }
    let scale = (config.sift_native_scale / ratio).min(1.0);
    Some(if (scale - 1.0).abs() <= 0.1 {
        1.0
    } else {
        scale
    })
}

/// The scale [`resampled_gray`] resamples the photo by (1: not resampled).
pub fn resample_scale(index: &ProjectIndex, photo: &Photo, config: &LocalizeConfig) -> f64 {
    if config.resample_photo && index.median_fx > 0.0 {
        let s = (index.median_fx / photo.intrinsics.fx).clamp(0.2, 2.0);
        if (s - 1.0).abs() > 0.1 {
            return s;
        }
    }
    1.0
}

/// The photo in grey at `scale` (its own pixels at 1): the image, its intrinsics, and the scale
/// the rounded size gives.
fn gray_at(photo: &Photo, scale: f64) -> (image::GrayImage, Intrinsics, f64) {
    if scale == 1.0 {
        return (vision::to_gray(&photo.rgb), photo.intrinsics, 1.0);
    }
    let (rgb, intrinsics, actual) = rgb_at(photo, scale);
    (vision::to_gray(&rgb), intrinsics, actual)
}

/// The photo at `scale` (its own pixels at 1; resampled with a triangle filter): the image, its
/// intrinsics, and the scale the rounded size gives.
pub fn rgb_at(photo: &Photo, scale: f64) -> (image::RgbImage, Intrinsics, f64) {
    if scale == 1.0 {
        return (photo.rgb.clone(), photo.intrinsics, 1.0);
    }
    let (w, h) = photo.rgb.dimensions();
    let (nw, nh) = (
        ((w as f64) * scale).round().max(1.0) as u32,
        ((h as f64) * scale).round().max(1.0) as u32,
    );
    let resized =
        image::imageops::resize(&photo.rgb, nw, nh, image::imageops::FilterType::Triangle);
    let actual = nw as f64 / w as f64;
    (resized, photo.intrinsics.scaled(actual), actual)
}

/// Where a correspondence came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Origin {
    /// Position of the keyframe in the candidates.
    pub candidate: usize,
    /// The photo keypoint.
    pub query: usize,
    /// The keyframe's feature.
    pub train: usize,
}

/// Pooled 2D-3D correspondences, index for index, with the matches per candidate.
#[derive(Debug, Clone, Default)]
pub struct Correspondences {
    pub points_in_world: Vec<Point3<f64>>,
    /// In the resampled photo's pixels.
    pub uv_in_image: Vec<Point2<f64>>,
    pub origin: Vec<Origin>,
    /// How distinctive each match is, lower is better (Lowe's ratio for the first matching,
    /// the descriptor distance over its cap for guided matches): PROSAC's order.
    pub quality: Vec<f32>,
    /// Matches per candidate, in candidate order.
    pub matches_per_candidate: Vec<usize>,
}

impl Correspondences {
    pub fn len(&self) -> usize {
        self.points_in_world.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points_in_world.is_empty()
    }

    fn push(&mut self, photo: &PhotoFeatures, kf: &IndexedKeyframe, origin: Origin, quality: f32) {
        let [u, v] = photo.features.keypoints[origin.query].uv_in_image;
        self.uv_in_image.push(Point2::new(u as f64, v as f64));
        self.points_in_world
            .push(kf.features.points_in_world[origin.train]);
        self.origin.push(origin);
        self.quality.push(quality);
    }
}

/// Matches the photo against each candidate (in parallel) and pools the correspondences.
pub fn match_keyframes(
    photo: &PhotoFeatures,
    candidates: &[Candidate<'_>],
    config: &LocalizeConfig,
) -> Correspondences {
    let per_candidate: Vec<&[vision::Match]> = candidates
        .par_iter()
        .map(|c| c.matches(photo, config))
        .collect();
    let mut out = Correspondences::default();
    for (k, (c, matches)) in candidates.iter().zip(&per_candidate).enumerate() {
        for m in matches.iter() {
            let origin = Origin {
                candidate: k,
                query: m.query,
                train: m.train,
            };
            out.push(photo, c.keyframe, origin, m.ratio);
        }
        out.matches_per_candidate.push(matches.len());
    }
    out
}

/// Photo keypoints bucketed by a square grid of `cell` pixels.
struct Grid {
    cell: f64,
    cols: usize,
    rows: usize,
    starts: Vec<u32>,
    order: Vec<u32>,
}

impl Grid {
    fn new(photo: &PhotoFeatures, cell: f64) -> Self {
        let cols = ((photo.width as f64 / cell).ceil() as usize).max(1);
        let rows = ((photo.height as f64 / cell).ceil() as usize).max(1);
        let cell_of = |uv: [f32; 2]| {
            let c = ((uv[0] as f64 / cell).max(0.0) as usize).min(cols - 1);
            let r = ((uv[1] as f64 / cell).max(0.0) as usize).min(rows - 1);
            r * cols + c
        };
        let mut starts = vec![0u32; cols * rows + 1];
        for k in &photo.features.keypoints {
            starts[cell_of(k.uv_in_image) + 1] += 1;
        }
        for i in 0..cols * rows {
            starts[i + 1] += starts[i];
        }
        let mut fill = starts.clone();
        let mut order = vec![0u32; photo.features.keypoints.len()];
        for (i, k) in photo.features.keypoints.iter().enumerate() {
            let c = cell_of(k.uv_in_image);
            order[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        Self {
            cell,
            cols,
            rows,
            starts,
            order,
        }
    }

    /// The keypoints of the cells that a disc of `radius` around `uv` touches.
    fn near(&self, uv: &Point2<f64>, radius: f64) -> impl Iterator<Item = usize> + '_ {
        let lo_c = ((uv.x - radius) / self.cell).floor().max(0.0) as usize;
        let hi_c = (((uv.x + radius) / self.cell).floor().max(0.0) as usize).min(self.cols - 1);
        let lo_r = ((uv.y - radius) / self.cell).floor().max(0.0) as usize;
        let hi_r = (((uv.y + radius) / self.cell).floor().max(0.0) as usize).min(self.rows - 1);
        (lo_r..=hi_r).flat_map(move |r| {
            (lo_c..=hi_c).flat_map(move |c| {
                let cell = r * self.cols + c;
                self.order[self.starts[cell] as usize..self.starts[cell + 1] as usize]
                    .iter()
                    .map(|&i| i as usize)
            })
        })
    }
}

/// Guided matching with the pose `camera_from_world` (see the module docs): per photo feature
/// the nearest descriptor among the candidates' points that project within `radius_px` of it,
/// seen from the photo at most `max_view_angle_deg` away from the keyframe's view of them, and
/// closer than the guided distance cap.
pub fn guided(
    photo: &PhotoFeatures,
    candidates: &[Candidate<'_>],
    camera_from_world: &CameraFromWorld,
    radius_px: f64,
    config: &LocalizeConfig,
) -> Correspondences {
    let grid = Grid::new(photo, radius_px.max(1.0));
    let k = &photo.intrinsics;
    let photo_centre = camera_from_world.inverse().position();
    let cos_max = config.guided.max_view_angle_deg.to_radians().cos();
    let (w, h) = (photo.width as f64, photo.height as f64);
    let cap = photo.set.max_distance(&config.guided.matching());
    let radius2 = radius_px * radius_px;
    // Per candidate: (photo keypoint, keyframe feature, distance) of every accepted pair.
    let per_candidate: Vec<Vec<(usize, usize, f32)>> = candidates
        .par_iter()
        .map(|c| {
            let kf = c.keyframe;
            let train = c.train();
            let kf_centre = kf.world_from_camera.position();
            let mut pairs = Vec::new();
            for (j, p) in kf.features.points_in_world.iter().enumerate() {
                let Some(uv) = k.project(&camera_from_world.point_in_camera(p)) else {
                    continue;
                };
                if uv.x < -0.5 || uv.y < -0.5 || uv.x > w - 0.5 || uv.y > h - 0.5 {
                    continue;
                }
                let (to_photo, to_kf) =
                    ((photo_centre - p).normalize(), (kf_centre - p).normalize());
                if to_photo.dot(&to_kf) < cos_max {
                    continue;
                }
                for q in grid.near(&uv, radius_px) {
                    let [u, v] = photo.features.keypoints[q].uv_in_image;
                    let (du, dv) = (u as f64 - uv.x, v as f64 - uv.y);
                    if du * du + dv * dv > radius2 {
                        continue;
                    }
                    let d = photo.set.distance(q, train, j);
                    if d <= cap {
                        pairs.push((q, j, d));
                    }
                }
            }
            pairs
        })
        .collect();
    // Each photo keypoint keeps its nearest descriptor over all candidates.
    let mut best: Vec<Option<(f32, usize, usize)>> = vec![None; photo.features.len()];
    for (ci, pairs) in per_candidate.iter().enumerate() {
        for &(q, j, d) in pairs {
            if best[q].is_none_or(|(bd, _, _)| d < bd) {
                best[q] = Some((d, ci, j));
            }
        }
    }
    let mut out = Correspondences {
        matches_per_candidate: vec![0; candidates.len()],
        ..Default::default()
    };
    for (q, b) in best.into_iter().enumerate() {
        if let Some((d, ci, j)) = b {
            out.matches_per_candidate[ci] += 1;
            let origin = Origin {
                candidate: ci,
                query: q,
                train: j,
            };
            out.push(
                photo,
                candidates[ci].keyframe,
                origin,
                d / cap.max(f32::MIN_POSITIVE),
            );
        }
    }
    out
}
