//! One photo's way, as stages that can each be called alone:
//!
//! 1. decode ([`photo`]) and the coarse pose (the client's prior, or PoseNet's, or none);
//! 2. [`correspondences::PhotoFeatures::extract`]: the photo's features, of the keyframe set's
//!    kind (ORB or RootSIFT), once;
//! 3. the keyframes to match: with a prior, [`shortlist`], those near it ([`refine`]); without
//!    one, place recognition over the whole set ([`vocabulary`], [`rank_places`], [`places`]):
//!    places, each a few keyframes that see the same 3D cells, best first, PoseNet's
//!    neighbourhood one place among them ([`refine_anywhere`]);
//! 4. [`correspondences::match_keyframes`]: descriptor matches against them, pooled into 2D-3D
//!    correspondences (per place without a prior);
//! 5. [`solve`]: PnP-RANSAC, guided re-matching with the first pose until the inlier set
//!    settles, the inliers that the set's mesh hides from the pose left out, and the checks a
//!    refined pose must pass;
//! 6. the answer ([`answer`]: the room the pose lies in);
//! 7. on request, the photo kept as a keyframe of its set when its pose is confident and the
//!    set's mesh agrees with it ([`keep`]).
//!
//! [`localize`] runs stages 1 to 6; `examples/bench.rs` calls them one by one.

pub mod answer;
pub mod correspondences;
pub mod index;
pub mod keep;
pub mod photo;
pub mod places;
pub mod shortlist;
pub mod solve;
pub mod vocabulary;

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::geometry::{Intrinsics, WorldFromCamera};
use crate::store::keyframes::PoseJson;
use crate::vision::{self, FeatureKind, MatchConfig, PnpConfig};
pub use answer::space_at;
pub use correspondences::{
    Candidate, Correspondences, KeyframeSource, NATIVE_MIN_RATIO, PhotoFeatures, native_scale,
    native_scale_for, resampled_gray,
};
pub use index::{IndexCache, IndexError, ProjectIndex};
pub use photo::{IntrinsicsSource, Photo, PhotoError};
pub use places::PlacesConfig;
pub use shortlist::shortlist;
pub use solve::Refinement;

/// Guided re-matching after the first pose (see [`solve`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GuidedConfig {
    pub enabled: bool,
    /// Rounds of re-matching and re-solving at most (fewer once the pose settles).
    pub rounds: usize,
    /// A keyframe point re-matches photo features within this many pixels of where the pose
    /// projects it (4x this in the first round, 2x in the second).
    pub radius_px: f64,
    /// Keyframes near the first pose added to the candidates (those that see the same walls).
    pub keyframes: usize,
    /// The first pose needs this many inliers to start re-matching (the answer still needs
    /// `pnp.min_inliers` after it).
    pub min_first_inliers: usize,
    /// When no first pose is found at `pnp.reprojection_threshold_px`, it is sought again at
    /// this angle (degrees; in the resampled photo's pixels, `tan(angle) * fx`) if that is
    /// wider, and such a pose is answered only when re-matching confirmed it at the pixel
    /// threshold. A threshold in pixels is an angle that depends on the keyframes' resolution:
    /// 2 px is 0.41 deg at the Institute's 320x240 keyframes (fx 277) and 0.21 deg at the FZK
    /// demo's 640x480 ones (fx 554), where a corner photo found no first pose from 100
    /// matches (docs/benchmarks.md). 0 turns the retry off.
    pub first_threshold_deg: f64,
    /// ORB: a guided match is at most this many bits apart.
    pub max_distance: f32,
    /// RootSIFT: a guided match is at most this far apart (Euclidean, unit vectors).
    pub max_l2: f32,
    /// A keyframe point seen from the photo more than this away from the keyframe's view of it
    /// is not re-matched, degrees.
    pub max_view_angle_deg: f64,
    /// Inliers must fall in at least this many cells of a 6 x 4 grid over the photo.
    pub min_cells: usize,
    /// SIFT sets: when the photo was resampled down to the keyframes' focal length, re-match
    /// with the features of the photo at its own resolution (finer keypoints, a more precise
    /// pose).
    pub full_resolution: bool,
    /// ... at most this many times the resampled photo's resolution (pixels grow with its
    /// square, and SIFT's time with them).
    pub full_resolution_scale: f64,
    /// The re-matched correspondences must agree with the pose at least this often: guided
    /// matches already lie within a few pixels of the pose's projections and under the
    /// distance cap, so when fewer than this share of them are inliers the descriptors do not
    /// confirm the pose (`weak_support`).
    pub min_inlier_ratio: f64,
}

impl Default for GuidedConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            rounds: 4,
            radius_px: 4.0,
            keyframes: 12,
            min_first_inliers: 12,
            first_threshold_deg: 0.4,
            max_distance: 50.0,
            max_l2: 0.6,
            max_view_angle_deg: 60.0,
            min_cells: 4,
            full_resolution: true,
            full_resolution_scale: 1.5,
            min_inlier_ratio: 0.2,
        }
    }
}

impl GuidedConfig {
    /// The distance caps as a [`MatchConfig`].
    pub fn matching(&self) -> MatchConfig {
        MatchConfig {
            max_distance: self.max_distance,
            max_l2: self.max_l2,
            ..MatchConfig::default()
        }
    }
}

/// Another answer with at least this share of an answer's inliers is comparable support: the
/// answer is ambiguous (two places far apart, or the two poses one plane allows).
pub const AMBIGUOUS_SHARE: f64 = 0.7;

/// How a photo is localized. `Default` is the documented configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LocalizeConfig {
    /// Keyframes matched against, nearest to the coarse pose first.
    pub top_k: usize,
    /// With a prior: further keyframes matched against, those place recognition ranks first
    /// ([`rank_places`]) whatever the prior says. 0 (the default) trusts the prior.
    pub retrieval_k: usize,
    /// Shortlist score = position distance (m) + viewing-angle difference (deg) / this: with 30,
    /// 30 degrees of rotation weigh as much as 1 m of distance.
    pub degrees_per_metre: f64,
    /// Shortlist distance: height differences count this many times (floors are opaque).
    pub vertical_weight: f64,
    /// Keyframes looking more than this away from the coarse pose's direction are skipped, deg.
    pub max_view_angle_deg: f64,
    pub matching: MatchConfig,
    pub pnp: PnpConfig,
    pub guided: GuidedConfig,
    /// Resample the photo so its focal length in pixels matches the keyframes': features are
    /// only partly scale-invariant, and photos come at other resolutions than renders.
    pub resample_photo: bool,
    /// SIFT sets: a photo with at least [`NATIVE_MIN_RATIO`](correspondences::NATIVE_MIN_RATIO) times the keyframes' focal length
    /// is described once, at `sift_native_scale` times it (or its own, if less), from a scale
    /// space that starts at its own pixels ([`vision::extract_sift_native`]), instead of at the
    /// keyframes' focal length with OpenCV's interpolated doubled first octave and then again
    /// at its own resolution for guided re-matching.
    pub sift_native_first_octave: bool,
    /// ... at this many times the keyframes' focal length. 2 matches the keyframes' doubled
    /// first octave pixel for pixel; 1.5 describes 0.56 times the pixels: on the Institute's
    /// photos (640x480 against 320x240 keyframes, prior 0.5 m / 10 deg) the features stage
    /// 38 -> 24 ms at the median and the request 55 -> 34 ms; as many photos refined on the
    /// Institute's two query sets and the Duplex's, the refined median 0.6-1.2 cm instead of
    /// 0.5-0.8 (docs/benchmarks.md 0o). 1 to 2 (clamped where the flag is read).
    pub sift_native_scale: f64,
    /// Features extracted from the photo, at most.
    pub max_features: usize,
    /// Fewer pooled correspondences than this: `too_few_matches`.
    pub min_matches: usize,
    /// Place recognition for photos without a prior (see [`places`]).
    pub places: PlacesConfig,
    /// A refined pose whose camera centre is less determined than this (standard deviation
    /// along its weakest direction, from the final fit) is refused: `ill_conditioned`.
    pub max_position_std_m: f64,
    /// A refined pose whose inliers' plane also admits another pose (the mirrored minimum of
    /// points on one plane, [`crate::vision::planar_rival`]) more than 25 cm or 5 deg away that
    /// explains at least this share of the answer's inlier count is refused: `ambiguous_pose`
    /// (0 turns the check off). The same share as two places' `ambiguous_place`.
    pub max_rival_share: f64,
    /// A refined pose that the keyframes which gave at least a tenth of its inliers, refitted
    /// alone, put farther away than this many of their fit's position standard deviations (and
    /// more than 5 cm) is refused: `steered_by_few` ([`crate::vision::minority_shift`]; 0 turns
    /// the check off).
    pub max_support_shift_sigmas: f64,
    /// A place refined with at least this many inliers ends the search: the places after it
    /// are not tried.
    pub places_stop_inliers: usize,
    /// Leave out of a pose's inliers those that the set's mesh hides from its camera (sets
    /// without a mesh are not checked); see [`solve::hidden_points`].
    pub drop_hidden_inliers: bool,
    /// With a prior whose keyframes give no pose: place recognition among the keyframes within
    /// this many metres of it, as without a prior (0 turns it off). A tracked pose or an
    /// earlier fix is near the truth but its nearest keyframes need not be the ones that see
    /// what the photo sees.
    pub prior_fallback_m: f64,
    /// ... and that search tries this many places at most (without a prior, `places.tried`).
    /// 1: on the benchmark sets every photo the fallback rescued (Institute RootSIFT
    /// `q00006_212`, FZK ORB `q00009_4`) refined at its first place, and an ORB photo that does
    /// not localize cost 185 ms at the median instead of 332 with 3 (docs/benchmarks.md 0m).
    pub prior_fallback_places: usize,
    /// When a photo whose request asks to keep it qualifies as a keyframe ([`keep`]).
    pub keep: keep::KeepConfig,
}

impl Default for LocalizeConfig {
    fn default() -> Self {
        Self {
            top_k: 6,
            retrieval_k: 0,
            degrees_per_metre: 30.0,
            vertical_weight: 3.0,
            max_view_angle_deg: 100.0,
            matching: MatchConfig::default(),
            // A photo whose matches hold no pose stops after 1000 samples without a hypothesis
            // of half the inliers needed, instead of drawing all 10000 (docs/benchmarks.md,
            // section 0i: the same answers on 152 photos of 10 sets).
            pnp: PnpConfig {
                give_up_after: 1000,
                ..PnpConfig::default()
            },
            guided: GuidedConfig::default(),
            resample_photo: true,
            sift_native_first_octave: true,
            sift_native_scale: 1.5,
            max_features: 2000,
            min_matches: 20,
            places: PlacesConfig::default(),
            max_position_std_m: 0.1,
            max_rival_share: AMBIGUOUS_SHARE,
            max_support_shift_sigmas: 3.0,
            places_stop_inliers: 60,
            drop_hidden_inliers: true,
            prior_fallback_m: 5.0,
            prior_fallback_places: 1,
            keep: keep::KeepConfig::default(),
        }
    }
}

/// The request's `options` field.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Options {
    /// Refine with feature matching + PnP (default true); false answers the coarse pose.
    #[serde(default = "yes")]
    pub refine: bool,
    /// Keyframes to match against.
    #[serde(default)]
    pub top_k: Option<usize>,
    /// Without a prior: keyframes place recognition ranks (0 turns it off: only those around
    /// PoseNet's pose). With a prior: keyframes it adds to those near the prior.
    #[serde(default)]
    pub retrieval_k: Option<usize>,
    /// Features of the photo, at most.
    #[serde(default)]
    pub max_features: Option<usize>,
    /// Keep the answer in the project's localization history.
    #[serde(default)]
    pub store: bool,
    /// Keep the photo as a keyframe of the project's set when its pose is confident and the
    /// set's mesh agrees with it (the answer's `kept` says whether it was, and why not).
    #[serde(default)]
    pub keep: bool,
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
            keep: false,
        }
    }
}

/// Where the coarse pose came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CoarseSource {
    Posenet,
    Prior,
    /// Neither: the pose of the keyframe place recognition ranked first.
    Retrieval,
}

/// How a keyframe took part.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct KeyframeUse {
    pub id: i64,
    pub name: String,
    /// Why it was matched against: near the coarse pose, found by retrieval, or near the first
    /// solved pose (guided re-matching).
    pub source: KeyframeSource,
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

/// A place that place recognition tried.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlaceTried {
    /// Its keyframes, the best ranked first.
    pub keyframes: Vec<i64>,
    /// The sum of their retrieval scores.
    pub score: f32,
    /// `retrieval`, or `posenet` for the keyframes around PoseNet's coarse pose.
    pub source: &'static str,
    /// `refined`, or why it was not.
    pub outcome: &'static str,
    pub inliers: usize,
}

/// What place recognition found for a photo without a prior.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct RetrievalReport {
    /// The keyframes it ranked, best first (`places.candidates` at most).
    pub ranked: Vec<i64>,
    /// The places tried, in order.
    pub places: Vec<PlaceTried>,
    /// Milliseconds ranking, re-ranking and grouping took.
    pub ms: f64,
}

/// Per-stage wall time, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Timings {
    pub decode: f64,
    pub coarse: f64,
    pub features: f64,
    /// Place recognition: the vocabulary's ranking and its re-ranking by the candidates'
    /// verified matches (0 when it did not run: with a prior whose keyframes gave a pose).
    pub retrieval: f64,
    pub matching: f64,
    pub pnp: f64,
    /// Guided re-matching and its re-solves.
    pub guided: f64,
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
    /// The keyframe set's feature kind (null without keyframes).
    pub feature_kind: Option<FeatureKind>,
    /// Guided re-matching rounds run (0: none).
    pub guided_rounds: usize,
    pub inliers: usize,
    /// Inliers of the pose that the keyframe set's mesh hides from its camera, left out of
    /// `inliers` (0 without a mesh).
    pub hidden_inliers: usize,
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
    /// Place recognition's account (photos without a prior, or with one whose keyframes gave no
    /// pose and the fallback near it refined): what it ranked and which places it tried; null
    /// otherwise.
    pub retrieval: Option<RetrievalReport>,
    /// The refined pose's uncertainty: the standard deviation of the camera centre along its
    /// least determined direction, metres (from the final fit; null when not refined).
    pub position_std_m: Option<f64>,
    /// Whether the photo was kept as a keyframe (null unless the request's options asked to
    /// keep it).
    pub kept: Option<keep::KeptReport>,
    /// The inliers per keyframe, best keyframe first: kept with stored localizations, not part
    /// of the answer.
    #[serde(skip)]
    pub matches: Vec<KeyframeMatches>,
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1000.0
}

/// Refines `coarse` for `photo` against the project's keyframes: stages 2 to 5.
pub fn refine(
    index: &ProjectIndex,
    photo: &Photo,
    coarse: &WorldFromCamera,
    config: &LocalizeConfig,
) -> Refinement {
    refine_near(index, photo, coarse, None, config).0
}

/// [`refine`], and when that gives no pose and `fallback_m` is some radius: place recognition
/// among the keyframes within it of `coarse` ([`refine_anywhere`]) with the same photo
/// features, whose answer is taken when it refines; its report (and its time) either way.
fn refine_near(
    index: &ProjectIndex,
    photo: &Photo,
    coarse: &WorldFromCamera,
    fallback_m: Option<f64>,
    config: &LocalizeConfig,
) -> (Refinement, Option<RetrievalReport>) {
    if index.keyframes.is_empty() {
        return (Refinement::failed("no_keyframes"), None);
    }
    let (resampled, features_ms) = match photo_features(index, photo, config) {
        Ok(extracted) => extracted,
        Err(reason) => return (Refinement::failed(reason), None),
    };
    let near = refine_features(index, photo, &resampled, features_ms, coarse, config);
    let Some(radius_m) = fallback_m.filter(|_| near.pose.is_none()) else {
        return (near, None);
    };
    let within = Some((coarse, radius_m));
    let mut fallback = *config;
    fallback.places.tried = config.prior_fallback_places.max(1);
    let (anywhere, _, report) = refine_anywhere_features(
        index,
        photo,
        &resampled,
        features_ms,
        None,
        within,
        &fallback,
    );
    if anywhere.pose.is_some() {
        (anywhere, Some(report))
    } else {
        // The answer stays the shortlist's, but the search happened: its time and its report
        // are part of the answer (an unrefined photo's stages add up to its total).
        let mut near = near;
        near.features_ms += (anywhere.features_ms - features_ms).max(0.0);
        near.matching_ms += anywhere.matching_ms;
        near.pnp_ms += anywhere.pnp_ms;
        near.guided_ms += anywhere.guided_ms;
        (near, Some(report))
    }
}

/// The photo's features for matching ([`PhotoFeatures::extract`]) and the milliseconds they
/// took, or the reason a refinement without them fails.
fn photo_features(
    index: &ProjectIndex,
    photo: &Photo,
    config: &LocalizeConfig,
) -> Result<(PhotoFeatures, f64), &'static str> {
    let started = Instant::now();
    match PhotoFeatures::extract(index, photo, config) {
        Ok(f) => Ok((f, ms(started))),
        Err(e) => {
            tracing::warn!(error = %e, "feature extraction failed on the photo");
            Err("features_failed")
        }
    }
}

/// [`refine`] with the photo's features extracted.
fn refine_features(
    index: &ProjectIndex,
    photo: &Photo,
    resampled: &PhotoFeatures,
    features_ms: f64,
    coarse: &WorldFromCamera,
    config: &LocalizeConfig,
) -> Refinement {
    let started = Instant::now();
    let candidates = candidates(index, resampled, coarse, config);
    let first = correspondences::match_keyframes(resampled, &candidates, config);
    let matching_ms = ms(started);
    // The full-resolution features (for guided re-matching of SIFT sets) only once a first pose
    // is found: a photo that will not localize does not pay for them. OpenCV's SIFT uses both
    // cores, so extracting them beside the matching gained nothing on 2 cores.
    let full = || {
        PhotoFeatures::extract_full_resolution(index, photo, resampled, config)?
            .inspect_err(|e| {
                tracing::warn!(error = %e, "feature extraction failed on the full-resolution photo")
            })
            .ok()
    };
    let mut result = solve::solve(index, resampled, full, candidates, first, config);
    result.features_ms += features_ms;
    result.matching_ms = matching_ms;
    result
}

/// The keyframes to match first: those shortlisted around the coarse pose, then those that
/// look like the photo (`retrieval_k` of them; 0 turns retrieval off).
pub fn candidates<'a>(
    index: &'a ProjectIndex,
    photo: &PhotoFeatures,
    coarse: &WorldFromCamera,
    config: &LocalizeConfig,
) -> Vec<Candidate<'a>> {
    let mut candidates = Vec::new();
    correspondences::add_candidates(
        &mut candidates,
        shortlist(&index.keyframes, coarse, config, config.top_k),
        KeyframeSource::Shortlist,
    );
    if config.retrieval_k > 0 {
        // The ranked keyframes' own candidates: their matches (when re-ranking used every
        // photo feature) are not computed again.
        let (ranked, ranked_candidates) = rank_with_candidates(index, photo, None, config);
        for (k, _) in ranked.into_iter().take(config.retrieval_k) {
            if candidates
                .iter()
                .any(|c| c.keyframe.id == index.keyframes[k].id)
            {
                continue;
            }
            if let Some((_, c)) = ranked_candidates.iter().find(|(p, _)| *p == k) {
                candidates.push(c.clone());
            }
        }
    }
    candidates
}

/// Place recognition's ranking for the photo's features: the vocabulary's best
/// `places.candidates` keyframes (Hamming-embedded inverted file, [`vocabulary`]), re-ranked by
/// the inliers of a pose fitted to their ratio-test matches with the photo
/// ([`places::verified_inliers`]; the matches, then the vocabulary's score break ties), with
/// those counts (the matches when `places.verify_samples` is 0). Checked, the Institute's 20
/// photos without a prior refined 18 instead of 16 (docs/benchmarks.md 0h). Measured (docs/benchmarks.md): the vocabulary alone put a keyframe within 2 m /
/// 45 deg first for 30-31 % of the Institute's and the Duplex's photos (plain TF-IDF: 5 and
/// 25 %), re-ranked 56-83 % on three buildings. The re-ranking matches the photo's
/// `places.rank_features` strongest features only (when it has more, their matches are not the
/// place's: those use every feature), in the vocabulary's order, 20 candidates at a time, until
/// one has `places.rerank_stop_inliers` verified inliers; the candidates not reached are left
/// out (15: the same answers on four buildings' photos, one more on one, at a third of the
/// stage's time; docs/benchmarks.md 0j).
pub fn rank_places(
    index: &ProjectIndex,
    photo: &PhotoFeatures,
    config: &LocalizeConfig,
) -> Vec<(usize, f32)> {
    let config = &searching(index, None, config);
    rank_with_candidates(index, photo, None, config).0
}

/// `config` with as many place candidates as a search among the keyframes of `index` (those
/// within `within`'s radius of its pose, if some) ranks ([`places::PlacesConfig::candidates_for`]).
fn searching(
    index: &ProjectIndex,
    within: Option<(&WorldFromCamera, f64)>,
    config: &LocalizeConfig,
) -> LocalizeConfig {
    let searched = match within {
        Some((centre, radius_m)) => index
            .keyframes
            .iter()
            .filter(|kf| kf.world_from_camera.distance_to(centre) <= radius_m)
            .count(),
        None => index.keyframes.len(),
    };
    let mut config = *config;
    config.places.candidates = config.places.candidates_for(searched);
    config
}

/// The vocabulary's candidates by keyframe position (their matches kept).
type Ranked<'a> = Vec<(usize, Candidate<'a>)>;

/// [`rank_places`], and the ranked keyframes as candidates.
fn rank_with_candidates<'a>(
    index: &'a ProjectIndex,
    photo: &PhotoFeatures,
    within: Option<(&WorldFromCamera, f64)>,
    config: &LocalizeConfig,
) -> (Vec<(usize, f32)>, Ranked<'a>) {
    let embedded = index.places.as_ref().map(|p| (p, p.embed(&photo.set)));
    let mut scores = embedded
        .as_ref()
        .map(|(p, words)| p.scores(words))
        .unwrap_or_default();
    if let Some((centre, radius_m)) = within {
        for (score, kf) in scores.iter_mut().zip(&index.keyframes) {
            if kf.world_from_camera.distance_to(centre) > radius_m {
                *score = 0.0;
            }
        }
    }
    let mut first = vocabulary::ranked(&scores, config.places.candidates);
    // Only the best by distinct signature agreements (counted, or checked by a pose) are
    // matched (0: all of them).
    let reranked = config.places.reranked;
    if reranked > 0
        && first.len() > reranked
        && let Some((p, words)) = embedded.as_ref()
    {
        let keys: Vec<usize> = first.iter().map(|&(k, _)| k).collect();
        let counts = if config.places.verify_signatures {
            signature_inliers(index, photo, p, words, &keys, config)
        } else {
            p.distinct_agreements(
                words,
                &keys,
                vocabulary::DISTINCT_BITS,
                vocabulary::DISTINCT_MARGIN,
            )
        };
        let mut order: Vec<(usize, f32, u32)> = first
            .iter()
            .zip(&counts)
            .map(|(&(k, s), &c)| (k, s, c))
            .collect();
        order.sort_by(|a, b| b.2.cmp(&a.2).then(b.1.total_cmp(&a.1)).then(a.0.cmp(&b.0)));
        first = order
            .into_iter()
            .take(reranked)
            .map(|(k, s, _)| (k, s))
            .collect();
    }
    let shortlisted: Ranked<'a> = first
        .iter()
        .map(|&(k, _)| {
            (
                k,
                Candidate::new(&index.keyframes[k], KeyframeSource::Retrieval),
            )
        })
        .collect();
    // The photo's strongest features only: re-ranking costs a matching per candidate.
    let subset = (photo.set.len() > config.places.rank_features).then(|| {
        let mut rows: Vec<usize> = (0..photo.set.len()).collect();
        let response = |i: usize| photo.features.keypoints[i].response;
        rows.sort_by(|&a, &b| response(b).total_cmp(&response(a)).then(a.cmp(&b)));
        rows.truncate(config.places.rank_features);
        let set = photo.set.subset(&rows);
        (set, rows)
    });
    // Ranked by verified inliers, then matches, then the vocabulary's score. In the
    // vocabulary's order, `places::RERANK_BATCH` at a time, until one has
    // `places.rerank_stop_inliers` (0: all).
    let mut ranked: Vec<(usize, f32, f32, f32)> = Vec::with_capacity(shortlisted.len());
    let stop = config.places.rerank_stop_inliers;
    let batch = if stop > 0 {
        places::RERANK_BATCH
    } else {
        shortlisted.len().max(1)
    };
    for chunk in shortlisted.chunks(batch) {
        use rayon::prelude::*;
        let checked: Vec<(usize, f32, f32, f32)> = chunk
            .par_iter()
            .map(|&(k, ref c)| {
                let owned;
                let matches: &[vision::Match] = match &subset {
                    Some((s, _)) => {
                        owned = vision::match_sets(s, c.train(), &config.matching);
                        &owned
                    }
                    None => c.matches(photo, config),
                };
                let verified = if config.places.verify_samples > 0 {
                    let query =
                        |m: &vision::Match| subset.as_ref().map_or(m.query, |(_, r)| r[m.query]);
                    places::verified_inliers(
                        photo,
                        c.keyframe,
                        matches.iter().map(|m| (query(m), m.train, m.ratio)),
                        &config.pnp,
                        config.places.verify_samples,
                    ) as f32
                } else {
                    matches.len() as f32
                };
                (k, verified, matches.len() as f32, scores[k])
            })
            .collect();
        // Earlier batches had none at the stop: only this one's need looking at.
        let confirmed = stop > 0 && checked.iter().any(|r| r.1 >= stop as f32);
        ranked.extend(checked);
        if confirmed {
            break;
        }
    }
    tracing::debug!(
        candidates = shortlisted.len(),
        reranked = ranked.len(),
        best = ranked.iter().map(|r| r.1).fold(0.0, f32::max),
        best_per_batch = ?ranked
            .chunks(batch)
            .map(|c| c.iter().map(|r| r.1).fold(0.0, f32::max))
            .collect::<Vec<_>>(),
        "places re-ranked"
    );
    ranked.sort_by(|a, b| {
        b.1.total_cmp(&a.1)
            .then(b.2.total_cmp(&a.2))
            .then(b.3.total_cmp(&a.3))
            .then(a.0.cmp(&b.0))
    });
    (
        ranked.into_iter().map(|(k, n, _, _)| (k, n)).collect(),
        shortlisted,
    )
}

/// Per candidate of `keys` (keyframe positions): the inliers of a pose fitted to its distinct
/// signature agreements with the photo taken as matches
/// ([`vocabulary::InvertedFile::signature_matches`]; PnP-RANSAC of `places.verify_samples`
/// samples, [`places::verified_inliers`]). One pass over the photo's postings matches every
/// candidate: no descriptor is compared.
fn signature_inliers(
    index: &ProjectIndex,
    photo: &PhotoFeatures,
    places: &vocabulary::PlaceIndex,
    words: &vocabulary::PhotoWords,
    keys: &[usize],
    config: &LocalizeConfig,
) -> Vec<u32> {
    use rayon::prelude::*;
    let found = places.signature_matches(
        words,
        keys,
        vocabulary::DISTINCT_BITS,
        vocabulary::DISTINCT_MARGIN,
    );
    keys.par_iter()
        .zip(found)
        .map(|(&k, matches)| {
            places::verified_inliers(
                photo,
                &index.keyframes[k],
                matches
                    .iter()
                    .map(|&(q, f, bits)| (q as usize, f as usize, bits as f32)),
                &config.pnp,
                config.places.verify_samples.max(1),
            ) as u32
        })
        .collect()
}

/// Refines `photo` without a usable prior: the places that place recognition finds ([`places`]),
/// and the keyframes around PoseNet's coarse pose when there is one (a place like the others,
/// scored by the same retrieval scores), each matched and solved alone, best scored first, until
/// one refines with `places_stop_inliers` or `places.tried` were tried. The refined place with
/// the most inliers is the answer; two refined places that disagree by more than a metre with
/// comparable support are refused (`ambiguous_place`): a building repeats its rooms.
/// Also returns the coarse pose the answer falls back to (PoseNet's, else the pose of the first
/// ranked keyframe) and what retrieval did.
///
/// `within` (a pose and a radius) keeps place recognition to the keyframes within the radius of
/// the pose: a prior's fallback.
pub fn refine_anywhere(
    index: &ProjectIndex,
    photo: &Photo,
    posenet: Option<&WorldFromCamera>,
    within: Option<(&WorldFromCamera, f64)>,
    config: &LocalizeConfig,
) -> (Refinement, Option<WorldFromCamera>, RetrievalReport) {
    if index.keyframes.is_empty() {
        let report = RetrievalReport::default();
        return (Refinement::failed("no_keyframes"), posenet.copied(), report);
    }
    match photo_features(index, photo, config) {
        Ok((resampled, features_ms)) => refine_anywhere_features(
            index,
            photo,
            &resampled,
            features_ms,
            posenet,
            within,
            config,
        ),
        Err(reason) => (
            Refinement::failed(reason),
            posenet.copied(),
            RetrievalReport::default(),
        ),
    }
}

/// [`refine_anywhere`] with the photo's features extracted.
fn refine_anywhere_features(
    index: &ProjectIndex,
    photo: &Photo,
    resampled: &PhotoFeatures,
    features_ms: f64,
    posenet: Option<&WorldFromCamera>,
    within: Option<(&WorldFromCamera, f64)>,
    config: &LocalizeConfig,
) -> (Refinement, Option<WorldFromCamera>, RetrievalReport) {
    let mut report = RetrievalReport::default();
    let started = Instant::now();
    let config = &searching(index, within, config);
    let (ranked, shortlisted) = rank_with_candidates(index, resampled, within, config);
    let mut found: Vec<(places::Place, &'static str)> =
        places::group(&index.cells, &ranked, &config.places)
            .into_iter()
            .map(|p| (p, "retrieval"))
            .collect();
    if let Some(coarse) = posenet {
        let members: Vec<usize> = shortlist(&index.keyframes, coarse, config, config.top_k)
            .into_iter()
            .filter_map(|kf| index.position(kf.id))
            .collect();
        // Scored like the others: the confirmed word matches of its keyframes (those not
        // among the vocabulary's best count 0).
        let score = members
            .iter()
            .filter_map(|&k| ranked.iter().find(|r| r.0 == k).map(|r| r.1))
            .sum();
        found.push((places::Place { members, score }, "posenet"));
        found.sort_by(|a, b| b.0.score.total_cmp(&a.0.score));
        if let Some(&(first, _)) = ranked.first() {
            places::keep_tried(&mut found, config.places.tried, |(p, source)| {
                *source == "retrieval" && p.members.contains(&first)
            });
        }
    }
    report.ranked = ranked.iter().map(|&(k, _)| index.keyframes[k].id).collect();
    report.ms = ms(started);
    let coarse = posenet.copied().or_else(|| {
        ranked
            .first()
            .map(|&(k, _)| index.keyframes[k].world_from_camera)
    });
    // The full-resolution features once, for whichever place first gets a pose.
    let full = std::cell::OnceCell::new();
    let full_features = || {
        full.get_or_init(|| {
            PhotoFeatures::extract_full_resolution(index, photo, resampled, config)?
                .inspect_err(|e| {
                    tracing::warn!(error = %e, "feature extraction failed on the full-resolution photo")
                })
                .ok()
        })
        .as_ref()
    };
    let mut best: Option<Refinement> = None;
    // Every place's solved pose (refused ones too) with its inliers: rivals of the answer.
    let mut solved: Vec<(WorldFromCamera, usize)> = Vec::new();
    let mut totals = Refinement {
        features_ms,
        ..Refinement::default()
    };
    for (place, source) in found.iter().take(config.places.tried) {
        let started = Instant::now();
        let kind = if *source == "posenet" {
            KeyframeSource::Shortlist
        } else {
            KeyframeSource::Retrieval
        };
        // The vocabulary's candidates keep their prepared descriptors.
        let mut candidates: Vec<Candidate<'_>> = place
            .members
            .iter()
            .map(|&k| {
                shortlisted
                    .iter()
                    .find(|(p, _)| *p == k)
                    .map(|(_, c)| {
                        let mut c = c.clone();
                        c.source = kind;
                        c
                    })
                    .unwrap_or_else(|| Candidate::new(&index.keyframes[k], kind))
            })
            .collect();
        // And the keyframes nearest the place's best ranked one, as a prior at its pose would
        // shortlist them: those that see the same walls from nearby.
        if let Some(&seed) = place.members.first()
            && config.places.neighbours > 0
        {
            correspondences::add_candidates(
                &mut candidates,
                shortlist(
                    &index.keyframes,
                    &index.keyframes[seed].world_from_camera,
                    config,
                    config.places.neighbours,
                ),
                kind,
            );
        }
        let first = correspondences::match_keyframes(resampled, &candidates, config);
        totals.matching_ms += ms(started);
        let result = solve::solve(index, resampled, full_features, candidates, first, config);
        totals.features_ms += result.features_ms;
        totals.pnp_ms += result.pnp_ms;
        totals.guided_ms += result.guided_ms;
        report.places.push(PlaceTried {
            keyframes: place
                .members
                .iter()
                .map(|&k| index.keyframes[k].id)
                .collect(),
            score: place.score,
            source,
            outcome: result.reason.unwrap_or("refined"),
            inliers: result.inliers,
        });
        let stop = result.pose.is_some() && result.inliers >= config.places_stop_inliers;
        if let Some(pose) = result.solved
            && result.inliers >= config.pnp.min_inliers
        {
            solved.push((pose, result.inliers));
        }
        if best
            .as_ref()
            .is_none_or(|b| (result.pose.is_some(), result.inliers) > (b.pose.is_some(), b.inliers))
        {
            best = Some(result);
        }
        if stop {
            break;
        }
    }
    let mut result = best.unwrap_or_else(|| Refinement::failed("no_place_found"));
    if let Some(pose) = result.pose {
        // Another place fits the photo too, far from this one, with comparable support (even
        // if its own checks refused it).
        let rival = solved.iter().any(|&(p, inliers)| {
            p.distance_to(&pose) > 1.0 && inliers as f64 >= AMBIGUOUS_SHARE * result.inliers as f64
        });
        if rival {
            result.pose = None;
            result.reason = Some("ambiguous_place");
        }
    }
    result.features_ms = totals.features_ms;
    result.matching_ms = totals.matching_ms;
    result.pnp_ms = totals.pnp_ms;
    result.guided_ms = totals.guided_ms;
    (result, coarse, report)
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
    /// No prior, no model, and no place recognition (no keyframes, or refinement turned off).
    #[error(
        "no prior, no PoseNet model, and no place recognition to run (the project has no keyframes, or `refine` is false); send a prior pose"
    )]
    NoCoarsePose,
    /// No prior, no model, and place recognition found nothing like the photo.
    #[error(
        "no keyframe looks like the photo (place recognition found no candidate); send a prior pose"
    )]
    PlaceNotFound,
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
    // The coarse stage: the client's prior, else PoseNet's pose (a soft prior for place
    // recognition), else place recognition alone.
    let has_places = index.is_some_and(|i| i.places.is_some());
    let (posenet_pose, coarse_source) = match (request.prior, posenet) {
        (Some(prior), _) => (Some(prior), CoarseSource::Prior),
        (None, Some(model)) => (
            Some(model(&photo.rgb).map_err(LocalizeError::Model)?),
            CoarseSource::Posenet,
        ),
        (None, None) if has_places && request.options.refine => (None, CoarseSource::Retrieval),
        (None, None) => return Err(LocalizeError::NoCoarsePose),
    };
    let coarse_ms = ms(started);
    let mut config = *config;
    if let Some(k) = request.options.top_k {
        config.top_k = k.clamp(1, 64);
    }
    if let Some(n) = request.options.max_features {
        config.max_features = n.clamp(100, 10_000);
    }
    // A client's prior (a tracked pose, a previous fix) is trusted: the keyframes around it.
    // Without one, place recognition over the whole set, PoseNet's pose one place among them.
    // `retrieval_k` 0 (an option) keeps to the keyframes around PoseNet's pose.
    let retrieval_k = request.options.retrieval_k.map(|k| k.min(64));
    let anywhere = coarse_source != CoarseSource::Prior && has_places && retrieval_k != Some(0);
    if let Some(k) = retrieval_k {
        config.places.candidates = k.max(1);
        config.places.candidates_share = 0.0;
    }
    // With a prior, place recognition's keyframes only when asked for (`retrieval_k`).
    config.retrieval_k = match coarse_source {
        CoarseSource::Prior => retrieval_k.unwrap_or(config.retrieval_k),
        _ => 0,
    };
    let (refinement, coarse, retrieval) = match (request.options.refine, index) {
        (false, _) => (Refinement::failed("refine_disabled"), posenet_pose, None),
        (true, None) => (Refinement::failed("no_keyframes"), posenet_pose, None),
        (true, Some(index)) if anywhere => {
            let (r, coarse, report) =
                refine_anywhere(index, &photo, posenet_pose.as_ref(), None, &config);
            (r, coarse, Some(report))
        }
        (true, Some(index)) => {
            let coarse = posenet_pose.expect("a prior or PoseNet's pose");
            let fallback = (coarse_source == CoarseSource::Prior
                && has_places
                && config.prior_fallback_m > 0.0
                && retrieval_k != Some(0))
            .then_some(config.prior_fallback_m);
            let (r, report) = refine_near(index, &photo, &coarse, fallback, &config);
            (r, Some(coarse), report)
        }
    };
    // Without a prior and a model, a photo that shares no visual word with any keyframe.
    let Some(coarse) = coarse else {
        return Err(LocalizeError::PlaceNotFound);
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
        feature_kind: index.map(ProjectIndex::kind),
        guided_rounds: refinement.guided_rounds,
        inliers: refinement.inliers,
        hidden_inliers: refinement.hidden_inliers,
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
            retrieval: retrieval.as_ref().map_or(0.0, |r| r.ms),
            matching: refinement.matching_ms,
            pnp: refinement.pnp_ms,
            guided: refinement.guided_ms,
            total: ms(total),
        },
        model_sha256: match coarse_source {
            CoarseSource::Posenet => request.model_sha256.clone(),
            CoarseSource::Prior | CoarseSource::Retrieval => None,
        },
        retrieval,
        position_std_m: refinement.position_std_m,
        kept: None,
        matches: refinement.matches,
    };
    Ok((answer, photo))
}
