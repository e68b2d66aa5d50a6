//! Solving: PnP-RANSAC on the pooled correspondences, then guided re-matching with the pose
//! until the inlier set settles, then the checks a pose must pass to be answered as refined.
//!
//! A first pose may rest on fewer inliers than an answer needs (`guided.min_first_inliers`):
//! it only seeds the re-matching. Guided matches lie within a few pixels of where the first
//! pose projects the keyframes' points, so re-matching cannot move a wrong first pose far; what
//! it can do is confirm it, and only descriptor-verified matches (the guided distance cap)
//! count. Inliers that the set's mesh hides from the pose's camera are left out
//! ([`hidden_points`]). The answer is refined only with `pnp.min_inliers` inliers after
//! re-matching, at least `guided.min_inlier_ratio` of the re-matched correspondences, spread
//! over at least `guided.min_cells` cells of a 6 x 4 grid over the photo, with its camera
//! centre determined (`max_position_std_m`), where the keyframes that gave most of its inliers
//! put it on their own (`max_support_shift_sigmas`, [`vision::minority_shift`]), and without
//! another minimum of comparable support that points on one plane allow (`max_rival_share`,
//! [`vision::planar_rival`]): a wrong pose answered as refined is worse than `refined: false`.

use std::borrow::Borrow;
use std::time::Instant;

use super::correspondences::{self, Candidate, Correspondences, KeyframeSource, PhotoFeatures};
use super::index::ProjectIndex;
use super::shortlist::shortlist;
use super::{InlierMatch, KeyframeMatches, KeyframeUse, LocalizeConfig};
use crate::geometry::WorldFromCamera;
use crate::vision::{self, PnpConfig, PnpSolution};

/// The refinement's result.
#[derive(Debug, Clone, Default)]
pub struct Refinement {
    pub pose: Option<WorldFromCamera>,
    pub reason: Option<&'static str>,
    /// Inliers of the pose that the set's mesh hides from its camera, left out of `inliers`.
    pub hidden_inliers: usize,
    pub inliers: usize,
    pub correspondences: usize,
    pub reprojection_error_px: Option<f64>,
    /// The camera centre's standard deviation along its least determined direction, metres.
    pub position_std_m: Option<f64>,
    /// The pose that was solved, also when the checks refused it (`pose` is then `None`).
    pub solved: Option<WorldFromCamera>,
    pub keyframes: Vec<KeyframeUse>,
    pub matches: Vec<KeyframeMatches>,
    /// Guided re-matching rounds run (0: none).
    pub guided_rounds: usize,
    pub features_ms: f64,
    pub matching_ms: f64,
    pub pnp_ms: f64,
    pub guided_ms: f64,
}

impl Refinement {
    pub fn failed(reason: &'static str) -> Self {
        Self {
            reason: Some(reason),
            ..Self::default()
        }
    }
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1000.0
}

/// Grid over the photo for the spread check: columns x rows.
const SPREAD_GRID: (usize, usize) = (6, 4);

/// Cells of the spread grid holding at least one inlier.
pub fn occupied_cells(
    photo: &PhotoFeatures,
    correspondences: &Correspondences,
    inliers: &[usize],
) -> usize {
    let (cols, rows) = SPREAD_GRID;
    let mut cells = vec![false; cols * rows];
    for &i in inliers {
        let uv = correspondences.uv_in_image[i];
        let c = ((uv.x / photo.width as f64 * cols as f64).max(0.0) as usize).min(cols - 1);
        let r = ((uv.y / photo.height as f64 * rows as f64).max(0.0) as usize).min(rows - 1);
        cells[r * cols + c] = true;
    }
    cells.iter().filter(|&&c| c).count()
}

/// PnP on `correspondences` with at least `min_inliers`.
fn pnp(
    photo: &PhotoFeatures,
    correspondences: &Correspondences,
    config: &PnpConfig,
    min_inliers: usize,
) -> Result<Option<PnpSolution>, vision::VisionError> {
    let config = PnpConfig {
        min_inliers,
        ..*config
    };
    vision::solve_pnp_ranked(
        &correspondences.points_in_world,
        &correspondences.uv_in_image,
        Some(&correspondences.quality),
        &photo.intrinsics,
        &config,
    )
}

/// Solves the photo's pose from the first correspondences against `candidates` (features of
/// `photo`), re-matches with it (when `guided.enabled`; against the photo's features at its own
/// resolution when `full` gives them: it is called once, after a first pose is found), and
/// checks the result (see the module docs). `features_ms` counts only `full`'s time, and
/// `matching_ms` is left 0, for the caller.
pub fn solve<'a, F: Borrow<PhotoFeatures>>(
    index: &'a ProjectIndex,
    photo: &PhotoFeatures,
    full: impl FnOnce() -> Option<F>,
    candidates: Vec<Candidate<'a>>,
    first: Correspondences,
    config: &LocalizeConfig,
) -> Refinement {
    let mut result = Refinement {
        correspondences: first.len(),
        keyframes: uses(&candidates, &first, &[]),
        ..Refinement::default()
    };
    if first.len() < config.min_matches {
        result.reason = Some("too_few_matches");
        return result;
    }
    let guided = config.guided.enabled;
    let min_first = if guided {
        config.guided.min_first_inliers.min(config.pnp.min_inliers)
    } else {
        config.pnp.min_inliers
    };
    let started = Instant::now();
    let mut solved = pnp(photo, &first, &config.pnp, min_first);
    // No first pose at the pixel threshold: once more at the angular one, when that is wider
    // (keyframes finer than 0.4 deg a pixel); such a pose must be confirmed by re-matching.
    let mut widened = false;
    if guided && matches!(solved, Ok(None)) {
        let wide_px =
            (config.guided.first_threshold_deg.to_radians().tan() * photo.intrinsics.fx) as f32;
        if wide_px > config.pnp.reprojection_threshold_px {
            let wide = PnpConfig {
                reprojection_threshold_px: wide_px,
                ..config.pnp
            };
            solved = pnp(photo, &first, &wide, min_first);
            widened = true;
        }
    }
    result.pnp_ms = ms(started);
    let mut solution = match solved {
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
    tracing::debug!(
        inliers = solution.inliers.len(),
        correspondences = first.len(),
        widened,
        position_std_m = ?position_std(&solution, photo, &first),
        position = ?solution.camera_from_world.inverse().position().coords.as_slice(),
        "first pose"
    );
    let (mut correspondences, mut candidates) = (first, candidates);
    // The photo features of the correspondences once a guided round was kept (else the first
    // ones, of `photo`).
    let mut rematched: Option<&PhotoFeatures> = None;
    // Extracted only now that a first pose exists (a photo that fails before does not pay).
    let started = Instant::now();
    let full = guided.then(full).flatten();
    result.features_ms = ms(started);
    if guided {
        let rematch = full.as_ref().map_or(photo, Borrow::borrow);
        // Radii are in the resampled photo's pixels; the full-resolution one has more.
        let pixels = rematch.scale / photo.scale;
        let started = Instant::now();
        let mut solution_at_final_radius = false;
        for round in 0..config.guided.rounds {
            let pose = solution.camera_from_world.inverse();
            let mut around = candidates.clone();
            correspondences::add_candidates(
                &mut around,
                shortlist(&index.keyframes, &pose, config, config.guided.keyframes),
                KeyframeSource::Guided,
            );
            // Coarse to fine: the first pose may be tens of pixels off at the image's edges
            // (a degree at a few metres), and matches sought only within a few pixels of a
            // wrong pose pull it to a nearby wrong one that they support well. So the radius
            // starts at 4x and halves each round down to `radius_px`.
            let shrink = guided_shrink(round);
            let radius = shrink * config.guided.radius_px * pixels;
            let found = correspondences::guided(
                rematch,
                &around,
                &solution.camera_from_world,
                radius,
                config,
            );
            result.guided_rounds = round + 1;
            let Ok(Some(next)) = pnp(rematch, &found, &config.pnp, config.pnp.min_inliers) else {
                break;
            };
            let previous = solution.camera_from_world.inverse();
            let moved = next.camera_from_world.inverse();
            let (moved_m, moved_deg) =
                (moved.distance_to(&previous), moved.angle_to_deg(&previous));
            tracing::debug!(
                round,
                radius,
                correspondences = found.len(),
                inliers = next.inliers.len(),
                moved_m,
                moved_deg,
                "guided round"
            );
            let settled = moved_m < 1e-3 && moved_deg < 0.01;
            // Once a pose came from the final radius, keep a re-matched one only when it is
            // supported by more inliers. While the radius shrinks the counts are not comparable
            // (a wider radius admits more matches), so each round's pose is taken.
            if solution_at_final_radius && next.inliers.len() < solution.inliers.len() {
                break;
            }
            solution_at_final_radius = shrink <= 1.0;
            (solution, correspondences, candidates) = (next, found, around);
            rematched = Some(rematch);
            if settled && shrink <= 1.0 {
                break;
            }
        }
        result.guided_ms = ms(started);
    }
    result.correspondences = correspondences.len();
    // Inliers that the BIM's surfaces hide from the pose's camera are not support: guided
    // re-matching pairs the photo's features with every keyframe point that projects near them,
    // those behind a wall too, and a wrong pose seen through a wall is held up by them.
    if config.drop_hidden_inliers
        && let Some(raycaster) = index.raycaster.as_deref()
    {
        let centre = solution.camera_from_world.inverse().position();
        let hidden = hidden_points(
            raycaster,
            &centre,
            &correspondences.points_in_world,
            &solution.inliers,
        );
        tracing::debug!(
            hidden = hidden.len(),
            inliers = solution.inliers.len(),
            "hidden inliers"
        );
        solution
            .inliers
            .retain(|i| hidden.binary_search(i).is_err());
        result.hidden_inliers = hidden.len();
    }
    result.keyframes = uses(&candidates, &correspondences, &solution.inliers);
    result.solved = Some(solution.camera_from_world.inverse());
    if widened && rematched.is_none() {
        // its inliers were counted at the wider threshold, and no re-matching confirmed it
        result.reason = Some("too_few_inliers");
        return result;
    }
    result.inliers = solution.inliers.len();
    if solution.inliers.len() < config.pnp.min_inliers {
        result.reason = Some("too_few_inliers");
        return result;
    }
    let current = rematched.unwrap_or(photo);
    if rematched.is_some()
        && (solution.inliers.len() as f64)
            < config.guided.min_inlier_ratio * correspondences.len() as f64
    {
        result.reason = Some("weak_support");
        return result;
    }
    if guided
        && occupied_cells(current, &correspondences, &solution.inliers) < config.guided.min_cells
    {
        result.reason = Some("inliers_clustered");
        return result;
    }
    // How well the inliers determine the position (see `vision::centre_covariance`).
    let position_std_m = position_std(&solution, current, &correspondences);
    result.position_std_m = position_std_m;
    if position_std_m.is_none_or(|s| s > config.max_position_std_m) {
        result.reason = Some("ill_conditioned");
        return result;
    }
    // The pose the keyframes that gave most of the inliers determine alone: a few matches from
    // elsewhere must not be what decides it.
    if config.max_support_shift_sigmas > 0.0 {
        let group_of: Vec<usize> = correspondences.origin.iter().map(|o| o.candidate).collect();
        if let Some(shift) = vision::minority_shift(
            &solution.camera_from_world,
            &current.intrinsics,
            &correspondences.points_in_world,
            &correspondences.uv_in_image,
            &solution.inliers,
            &group_of,
            MINORITY_SHARE,
            config.pnp.reprojection_threshold_px as f64,
        ) {
            tracing::debug!(
                inliers = solution.inliers.len(),
                majority = shift.majority,
                shift_m = shift.shift_m,
                std_m = shift.std_m,
                "support shift"
            );
            if shift.shift_m > SUPPORT_SHIFT_FLOOR_M
                && shift.shift_m > config.max_support_shift_sigmas * shift.std_m
            {
                result.reason = Some("steered_by_few");
                return result;
            }
        }
    }
    // The other minimum of points on one plane: comparable support there is no answer.
    if config.max_rival_share > 0.0
        && let Some(rival) = vision::planar_rival(
            &solution.camera_from_world,
            &current.intrinsics,
            &correspondences.points_in_world,
            &correspondences.uv_in_image,
            &solution.inliers,
            config.pnp.reprojection_threshold_px as f64,
            RIVAL_APART,
        )
    {
        let share = rival.inliers as f64 / solution.inliers.len() as f64;
        let (a, b) = (
            rival.camera_from_world.inverse(),
            solution.camera_from_world.inverse(),
        );
        tracing::debug!(
            rival_inliers = rival.inliers,
            inliers = solution.inliers.len(),
            share,
            apart_m = a.distance_to(&b),
            apart_deg = a.angle_to_deg(&b),
            centre = ?b.0.translation.vector.as_slice(),
            "planar rival"
        );
        if share >= config.max_rival_share {
            result.reason = Some("ambiguous_pose");
            return result;
        }
    }
    let mut matches: Vec<KeyframeMatches> = candidates
        .iter()
        .map(|c| KeyframeMatches {
            keyframe_id: c.keyframe.id,
            keyframe_name: c.keyframe.name.clone(),
            inliers: Vec::new(),
        })
        .collect();
    for &i in &solution.inliers {
        let o = correspondences.origin[i];
        let kf = candidates[o.candidate].keyframe;
        let p = kf.features.points_in_world[o.train];
        matches[o.candidate].inliers.push(InlierMatch {
            uv_in_photo: current.uv_in_photo(o.query),
            uv_in_keyframe: kf.features.keypoints[o.train].uv_in_image,
            point_in_world: [p.x, p.y, p.z],
        });
    }
    matches.retain(|m| !m.inliers.is_empty());
    matches.sort_by_key(|m| std::cmp::Reverse(m.inliers.len()));
    result.matches = matches;
    result.reprojection_error_px = Some(solution.median_reprojection_error_px / current.scale);
    result.pose = Some(solution.camera_from_world.inverse());
    result
}

/// The camera centre's standard deviation along its least determined direction, metres, of
/// `solution` fitted to `correspondences` of `photo` (see `vision::centre_covariance`).
fn position_std(
    solution: &PnpSolution,
    photo: &PhotoFeatures,
    correspondences: &Correspondences,
) -> Option<f64> {
    let r = solution
        .camera_from_world
        .0
        .rotation
        .to_rotation_matrix()
        .into_inner();
    let t = solution.camera_from_world.0.translation.vector;
    vision::centre_covariance(
        &r,
        &t,
        &photo.intrinsics,
        &correspondences.points_in_world,
        &correspondences.uv_in_image,
        &solution.inliers,
    )
    .map(|c| c.symmetric_eigenvalues().max().max(0.0).sqrt())
}

/// A keyframe that gave fewer than this share of a pose's inliers is a minority of its support
/// (`vision::minority_shift`).
const MINORITY_SHARE: f64 = 0.1;

/// The `inliers` (ascending, as they are given) that the mesh hides from a camera at `centre`:
/// a surface crosses the segment to the point more than [`HIDDEN_MARGIN_M`] (or
/// [`HIDDEN_MARGIN_SHARE`] of its distance) before it. A keyframe's point lies on a surface
/// that its render saw; one that a wall stands in front of is not what the photo shows there.
pub fn hidden_points(
    raycaster: &crate::geometry::RayCaster,
    centre: &nalgebra::Point3<f64>,
    points_in_world: &[nalgebra::Point3<f64>],
    inliers: &[usize],
) -> Vec<usize> {
    inliers
        .iter()
        .copied()
        .filter(|&i| {
            raycaster.sight(
                centre,
                &points_in_world[i],
                HIDDEN_MARGIN_M,
                HIDDEN_MARGIN_SHARE,
            ) == crate::geometry::Sight::Hidden
        })
        .collect()
}

/// A surface this much (or [`HIDDEN_MARGIN_SHARE`] of the distance, when more) before an
/// inlier's point hides it: rendered depth puts points on their surfaces within millimetres,
/// a point on an edge may sit on the nearer or the farther of its two surfaces.
pub const HIDDEN_MARGIN_M: f64 = 0.1;
pub const HIDDEN_MARGIN_SHARE: f64 = 0.05;

/// A refit on the majority that moves the camera less than this does not matter, whatever its
/// deviation: it is within the recall line of 5 cm.
const SUPPORT_SHIFT_FLOOR_M: f64 = 0.05;

/// A rival pose counts when answering it instead would be a wrong answer: farther from the
/// answer than the line the benchmarks count false accepts at (25 cm or 5 deg). A closer one
/// (the same valley of the cost, measured 10 cm / 2.5 deg on a Duplex photo whose answer was
/// 3 cm off) leaves the answer good for what it is used for.
const RIVAL_APART: vision::Distinct = vision::Distinct {
    distance_m: 0.25,
    angle_deg: 5.0,
};

/// The guided search radius of `round` (from 0) as a multiple of `GuidedConfig::radius_px`:
/// 4, 2, then 1.
fn guided_shrink(round: usize) -> f64 {
    match round {
        0 => 4.0,
        1 => 2.0,
        _ => 1.0,
    }
}

/// How each candidate took part: its matches and inliers.
fn uses(
    candidates: &[Candidate<'_>],
    correspondences: &Correspondences,
    inliers: &[usize],
) -> Vec<KeyframeUse> {
    let mut out: Vec<KeyframeUse> = candidates
        .iter()
        .zip(&correspondences.matches_per_candidate)
        .map(|(c, &matches)| KeyframeUse {
            id: c.keyframe.id,
            name: c.keyframe.name.clone(),
            source: c.source,
            matches,
            inliers: 0,
        })
        .collect();
    for &i in inliers {
        out[correspondences.origin[i].candidate].inliers += 1;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Mesh, RayCaster};
    use nalgebra::Point3;

    /// A wall 20 cm thick at y = 2 m: of the points seen from the origin, those beyond it are
    /// hidden, its far face too (20 cm behind the near face, the margin at 2.2 m is 11 cm);
    /// those on its near face (and within the margin of it), before it and beside it are not.
    #[test]
    fn points_behind_a_wall_are_hidden_and_those_on_it_are_not() {
        let mut mesh = Mesh::default();
        mesh.push_box(Point3::new(-2.0, 2.0, 0.0), Point3::new(2.0, 2.2, 3.0), 1);
        let raycaster = RayCaster::new(&mesh);
        let centre = Point3::new(0.0, 0.0, 1.5);
        let points = [
            Point3::new(0.5, 7.0, 1.0),  // behind the wall
            Point3::new(0.5, 2.0, 1.0),  // on its near face
            Point3::new(0.5, 2.05, 1.0), // inside the wall, within the margin
            Point3::new(0.0, 1.0, 1.5),  // before it
            Point3::new(8.0, 7.0, 1.0),  // beside it
            Point3::new(0.3, 2.2, 1.4),  // on its far face
        ];
        let all: Vec<usize> = (0..points.len()).collect();
        assert_eq!(
            hidden_points(&raycaster, &centre, &points, &all),
            vec![0, 5]
        );
        assert_eq!(
            hidden_points(&raycaster, &centre, &points, &[1, 3, 5]),
            vec![5]
        );
    }
}
