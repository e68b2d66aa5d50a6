//! Camera pose from 2D-3D correspondences: LO-RANSAC (Chum, Matas & Kittler 2003) around
//! OpenCV's minimal solver (`solveP3P`, AP3P by default), with Levenberg-Marquardt
//! (`solvePnPRefineLM`) on the inliers of every new best model, and at the end until the inlier
//! set stops changing.
//!
//! Why not `cv::solvePnPRansac`: with AP3P it re-fits the final model with EPnP on all inliers
//! and returns the inliers of that fit. On interior scenes (points on two or three walls) EPnP
//! can land on a wrong pose; measured on a synthetic room, a photo with 1169 of 1743 correct
//! correspondences came back with 267 "inliers" at 1.3 m / 50 degrees from the truth. Here the
//! final model is always the LM refinement of the best hypothesis, scored on every point.

use nalgebra::{Matrix3, Point2, Point3, Vector3};
use opencv::core::{Mat, Point2d, Point3d, TermCriteria, TermCriteria_Type, Vector};
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use super::VisionError;
use crate::geometry::{CameraFromWorld, Intrinsics};
use crate::synthetic::Rng;

/// The minimal solver inside RANSAC (OpenCV `solveP3P` flags).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PnpSolver {
    /// Ke & Roumeliotis 2017, `SOLVEPNP_AP3P`: fast and stable on minimal samples.
    Ap3p,
    /// Gao et al. 2003, `SOLVEPNP_P3P`.
    P3p,
}

impl PnpSolver {
    fn flag(self) -> i32 {
        match self {
            Self::Ap3p => opencv::calib3d::SOLVEPNP_AP3P,
            Self::P3p => opencv::calib3d::SOLVEPNP_P3P,
        }
    }
}

/// PnP-RANSAC settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PnpConfig {
    pub solver: PnpSolver,
    /// RANSAC iterations at most (fewer when the inlier ratio allows: adaptive stopping).
    /// Inlier ratios near 5 % happen on renders: keep this high.
    pub iterations: i32,
    /// Inlier threshold, pixels of reprojection error.
    pub reprojection_threshold_px: f32,
    /// RANSAC confidence of having drawn one all-inlier sample.
    pub confidence: f64,
    /// Fewer inliers than this is no solution.
    pub min_inliers: usize,
    /// Refine with Levenberg-Marquardt (local optimisation and the final fit).
    pub refine: bool,
}

impl Default for PnpConfig {
    fn default() -> Self {
        Self {
            solver: PnpSolver::Ap3p,
            iterations: 10_000,
            reprojection_threshold_px: 2.0,
            confidence: 0.9999,
            min_inliers: 20,
            refine: true,
        }
    }
}

/// A solved pose with the correspondences that agree with it.
#[derive(Debug, Clone, PartialEq)]
pub struct PnpSolution {
    pub camera_from_world: CameraFromWorld,
    /// Indices into the correspondences.
    pub inliers: Vec<usize>,
    /// Median reprojection error of the inliers, pixels.
    pub median_reprojection_error_px: f64,
    /// RANSAC iterations run.
    pub iterations: usize,
}

fn camera_matrix(intrinsics: &Intrinsics) -> Result<Mat, VisionError> {
    let k = intrinsics.matrix();
    Ok(Mat::from_slice_2d(&k)?)
}

fn rvec_tvec(camera_from_world: &CameraFromWorld) -> Result<(Mat, Mat), VisionError> {
    let r = camera_from_world.rotation_matrix();
    let rows: [[f64; 3]; 3] = [
        [r[(0, 0)], r[(0, 1)], r[(0, 2)]],
        [r[(1, 0)], r[(1, 1)], r[(1, 2)]],
        [r[(2, 0)], r[(2, 1)], r[(2, 2)]],
    ];
    let r_mat = Mat::from_slice_2d(&rows)?;
    let mut rvec = Mat::default();
    opencv::calib3d::rodrigues_def(&r_mat, &mut rvec)?;
    let t = camera_from_world.translation();
    let tvec = Mat::from_slice_2d(&[[t.x], [t.y], [t.z]])?;
    Ok((rvec, tvec))
}

fn pose_from_rvec_tvec(rvec: &Mat, tvec: &Mat) -> Result<CameraFromWorld, VisionError> {
    let mut r_mat = Mat::default();
    opencv::calib3d::rodrigues_def(rvec, &mut r_mat)?;
    let mut r = Matrix3::zeros();
    for i in 0..3 {
        for j in 0..3 {
            r[(i, j)] = *r_mat.at_2d::<f64>(i as i32, j as i32)?;
        }
    }
    let t = Vector3::new(
        *tvec.at::<f64>(0)?,
        *tvec.at::<f64>(1)?,
        *tvec.at::<f64>(2)?,
    );
    Ok(CameraFromWorld::from_matrix(r, t))
}

/// Reprojection error of each correspondence under `camera_from_world`, pixels (infinite behind
/// the camera).
pub fn reprojection_errors(
    camera_from_world: &CameraFromWorld,
    intrinsics: &Intrinsics,
    points_in_world: &[Point3<f64>],
    uv_in_image: &[Point2<f64>],
) -> Vec<f64> {
    points_in_world
        .iter()
        .zip(uv_in_image)
        .map(
            |(p, uv)| match intrinsics.project(&camera_from_world.point_in_camera(p)) {
                Some(projected) => (projected - uv).norm(),
                None => f64::INFINITY,
            },
        )
        .collect()
}

fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

fn inliers_of(
    pose: &CameraFromWorld,
    intrinsics: &Intrinsics,
    points: &[Point3<f64>],
    uv: &[Point2<f64>],
    threshold: f64,
) -> Vec<usize> {
    let threshold_sq = threshold * threshold;
    let r = pose.rotation_matrix();
    let t = pose.translation();
    (0..points.len())
        .filter(|&i| {
            let p = r * points[i].coords + t;
            if p.z <= 1e-9 {
                return false;
            }
            let du = intrinsics.fx * p.x / p.z + intrinsics.cx - uv[i].x;
            let dv = intrinsics.fy * p.y / p.z + intrinsics.cy - uv[i].y;
            du * du + dv * dv <= threshold_sq
        })
        .collect()
}

fn refine_lm(
    pose: &CameraFromWorld,
    points: &[Point3<f64>],
    uv: &[Point2<f64>],
    subset: &[usize],
    k: &Mat,
) -> Result<CameraFromWorld, VisionError> {
    let object: Vector<Point3d> = subset
        .iter()
        .map(|&i| Point3d::new(points[i].x, points[i].y, points[i].z))
        .collect();
    let image: Vector<Point2d> = subset
        .iter()
        .map(|&i| Point2d::new(uv[i].x, uv[i].y))
        .collect();
    let (mut r, mut t) = rvec_tvec(pose)?;
    let criteria = TermCriteria::new(
        TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
        30,
        1e-10,
    )?;
    opencv::calib3d::solve_pnp_refine_lm(
        &object,
        &image,
        k,
        &Mat::default(),
        &mut r,
        &mut t,
        criteria,
    )?;
    pose_from_rvec_tvec(&r, &t)
}

/// The minimal solver on three correspondences: up to four poses.
fn minimal(
    points: &[Point3<f64>],
    uv: &[Point2<f64>],
    sample: [usize; 3],
    k: &Mat,
    solver: PnpSolver,
) -> Result<Vec<CameraFromWorld>, VisionError> {
    let object: Vector<Point3d> = sample
        .iter()
        .map(|&i| Point3d::new(points[i].x, points[i].y, points[i].z))
        .collect();
    let image: Vector<Point2d> = sample
        .iter()
        .map(|&i| Point2d::new(uv[i].x, uv[i].y))
        .collect();
    let mut rvecs: Vector<Mat> = Vector::new();
    let mut tvecs: Vector<Mat> = Vector::new();
    let n = opencv::calib3d::solve_p3p(
        &object,
        &image,
        k,
        &Mat::default(),
        &mut rvecs,
        &mut tvecs,
        solver.flag(),
    )?;
    let mut poses = Vec::with_capacity(n.max(0) as usize);
    for i in 0..(n.max(0) as usize).min(rvecs.len()) {
        poses.push(pose_from_rvec_tvec(&rvecs.get(i)?, &tvecs.get(i)?)?);
    }
    Ok(poses)
}

/// Is the sample usable: distinct, non-collinear 3D points, distinct image points?
fn well_spread(points: &[Point3<f64>], uv: &[Point2<f64>], [a, b, c]: [usize; 3]) -> bool {
    let area = (points[b] - points[a])
        .cross(&(points[c] - points[a]))
        .norm();
    let apart = |i: usize, j: usize| (uv[i] - uv[j]).norm() > 2.0;
    area > 1e-4 && apart(a, b) && apart(a, c) && apart(b, c)
}

/// Solves for `camera_from_world` from correspondences `points_in_world[i] <-> uv_in_image[i]`.
/// `Ok(None)` when no pose with at least `min_inliers` inliers was found. Deterministic: the
/// samples come from a generator seeded by the input size.
pub fn solve_pnp_ransac(
    points_in_world: &[Point3<f64>],
    uv_in_image: &[Point2<f64>],
    intrinsics: &Intrinsics,
    config: &PnpConfig,
) -> Result<Option<PnpSolution>, VisionError> {
    assert_eq!(
        points_in_world.len(),
        uv_in_image.len(),
        "one 3D point per 2D point"
    );
    let n = points_in_world.len();
    if n < config.min_inliers.max(4) {
        return Ok(None);
    }
    // Centre the world points: the solvers are better conditioned near the origin than at
    // building scale (tens of metres).
    let centre = points_in_world
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.coords)
        / n as f64;
    let points: Vec<Point3<f64>> = points_in_world.iter().map(|p| p - centre).collect();
    let k = camera_matrix(intrinsics)?;
    let threshold = config.reprojection_threshold_px as f64;
    let mut rng = Rng::new(0xB1A7_10C0 ^ n as u64);
    let mut best: Option<(CameraFromWorld, Vec<usize>)> = None;
    let mut needed = config.iterations.max(1) as usize;
    let mut iterations = 0;
    while iterations < needed.min(config.iterations.max(1) as usize) {
        iterations += 1;
        let sample = [0; 3].map(|_| (rng.next_u64() % n as u64) as usize);
        if sample[0] == sample[1] || sample[0] == sample[2] || sample[1] == sample[2] {
            continue;
        }
        if !well_spread(&points, uv_in_image, sample) {
            continue;
        }
        // A solver error on a degenerate sample is a failed hypothesis, nothing more.
        let Ok(hypotheses) = minimal(&points, uv_in_image, sample, &k, config.solver) else {
            continue;
        };
        for pose in hypotheses {
            let inliers = inliers_of(&pose, intrinsics, &points, uv_in_image, threshold);
            if inliers.len() < 4 || best.as_ref().is_some_and(|(_, b)| inliers.len() <= b.len()) {
                continue;
            }
            let (mut pose, mut inliers) = (pose, inliers);
            if config.refine {
                // Local optimisation: refit on the inliers, rescore, keep while it improves.
                for _ in 0..3 {
                    let Ok(refit) = refine_lm(&pose, &points, uv_in_image, &inliers, &k) else {
                        break;
                    };
                    let more = inliers_of(&refit, intrinsics, &points, uv_in_image, threshold);
                    if more.len() < inliers.len() {
                        break;
                    }
                    let grew = more.len() > inliers.len();
                    (pose, inliers) = (refit, more);
                    if !grew {
                        break;
                    }
                }
            }
            let ratio = inliers.len() as f64 / n as f64;
            let all_good = ratio.powi(3);
            needed = if all_good >= 1.0 - 1e-12 {
                iterations
            } else {
                ((1.0 - config.confidence).ln() / (1.0 - all_good).ln())
                    .ceil()
                    .max(1.0) as usize
            };
            best = Some((pose, inliers));
        }
    }
    let Some((mut pose, mut inliers)) = best else {
        return Ok(None);
    };
    if config.refine {
        // The final fit: LM and rescoring until the inlier set stops changing. The local
        // optimisation above stops at three rounds while the count grows; measured on the
        // bench's pooled correspondences (bench/pnp), 7 of 120 synthetic photos then stayed
        // 5-8 cm off with fewer inliers than the truth has, and converging fixed every one.
        for _ in 0..10 {
            let Ok(refit) = refine_lm(&pose, &points, uv_in_image, &inliers, &k) else {
                break;
            };
            let more = inliers_of(&refit, intrinsics, &points, uv_in_image, threshold);
            if more.len() < inliers.len() {
                break;
            }
            let settled = more == inliers;
            (pose, inliers) = (refit, more);
            if settled {
                break;
            }
        }
    }
    if inliers.len() < config.min_inliers {
        return Ok(None);
    }
    let errors = reprojection_errors(&pose, intrinsics, &points, uv_in_image);
    let mut inlier_errors: Vec<f64> = inliers.iter().map(|&i| errors[i]).collect();
    let median_reprojection_error_px = median(&mut inlier_errors);
    // Back from centred points: point_in_camera = R (p - centre) + t = R p + (t - R centre).
    let t = pose.translation() - pose.rotation_matrix() * centre;
    let camera_from_world = CameraFromWorld::from_matrix(pose.rotation_matrix(), t);
    Ok(Some(PnpSolution {
        camera_from_world,
        inliers,
        median_reprojection_error_px,
        iterations,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::WorldFromCamera;
    use crate::synthetic::Rng;
    use nalgebra::UnitQuaternion;

    /// 200 points seen by a camera far from the origin (building scale), 30 % outliers, 0.5 px
    /// noise: over 20 seeded trials, every solution is within 1 cm / 0.1 deg.
    #[test]
    fn recovers_pose_with_outliers_at_building_scale() {
        let k = Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 319.5,
            cy: 239.5,
        };
        let mut good = 0;
        for seed in 0..20 {
            let mut rng = Rng::new(seed);
            let truth = WorldFromCamera::new(
                Point3::new(30.0 + rng.range(-2.0, 2.0), 8.0 + rng.range(-2.0, 2.0), 4.6),
                UnitQuaternion::from_euler_angles(
                    -1.5 + rng.range(-0.2, 0.2),
                    rng.range(-0.2, 0.2),
                    rng.range(-3.0, 3.0),
                ),
            );
            let mut world = Vec::new();
            let mut uv = Vec::new();
            while world.len() < 200 {
                let u = rng.range(0.0, 639.0);
                let v = rng.range(0.0, 479.0);
                let z = rng.range(1.0, 8.0);
                let p_cam = k.back_project(&Point2::new(u, v), z);
                world.push(truth.point_in_world(&p_cam));
                let outlier = world.len() % 10 < 3;
                let observed = if outlier {
                    Point2::new(rng.range(0.0, 639.0), rng.range(0.0, 479.0))
                } else {
                    Point2::new(u + 0.5 * rng.normal(), v + 0.5 * rng.normal())
                };
                uv.push(observed);
            }
            let solution = solve_pnp_ransac(&world, &uv, &k, &PnpConfig::default())
                .unwrap()
                .unwrap();
            let estimate = solution.camera_from_world.inverse();
            let dt = estimate.distance_to(&truth);
            let dr = estimate.angle_to_deg(&truth);
            if dt < 0.01 && dr < 0.1 && solution.inliers.len() >= 130 {
                good += 1;
            }
        }
        assert_eq!(good, 20);
    }

    #[test]
    fn too_few_points_is_no_solution() {
        let k = Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 319.5,
            cy: 239.5,
        };
        let world = vec![Point3::new(0.0, 0.0, 5.0); 5];
        let uv = vec![Point2::new(319.5, 239.5); 5];
        assert!(
            solve_pnp_ransac(&world, &uv, &k, &PnpConfig::default())
                .unwrap()
                .is_none()
        );
    }
}
