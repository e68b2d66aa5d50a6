//! Camera pose from 2D-3D correspondences: OpenCV `solvePnPRansac`, then Levenberg-Marquardt on
//! the inliers (`solvePnPRefineLM`), then the inliers re-selected under the refined pose.

use nalgebra::{Matrix3, Point2, Point3, Vector3};
use opencv::core::{Mat, Point2d, Point3d, TermCriteria, TermCriteria_Type, Vector};
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use super::VisionError;
use crate::geometry::{CameraFromWorld, Intrinsics};

/// The minimal solver inside RANSAC (OpenCV `SOLVEPNP_*` flags).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PnpSolver {
    /// Ke & Roumeliotis 2017, `SOLVEPNP_AP3P`: fast, stable on minimal samples.
    Ap3p,
    /// Gao et al. 2003, `SOLVEPNP_P3P`.
    P3p,
    /// Lepetit et al. 2009, `SOLVEPNP_EPNP`.
    Epnp,
    /// Terzakis & Lourakis 2020, `SOLVEPNP_SQPNP` (throws on some degenerate samples).
    Sqpnp,
}

impl PnpSolver {
    fn flag(self) -> i32 {
        use opencv::calib3d::*;
        match self {
            Self::Ap3p => SOLVEPNP_AP3P,
            Self::P3p => SOLVEPNP_P3P,
            Self::Epnp => SOLVEPNP_EPNP,
            Self::Sqpnp => SOLVEPNP_SQPNP,
        }
    }
}

/// PnP-RANSAC settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PnpConfig {
    pub solver: PnpSolver,
    /// RANSAC iterations at most. Inlier ratios near 5 % happen on renders: keep this high.
    pub iterations: i32,
    /// Inlier threshold, pixels of reprojection error.
    pub reprojection_threshold_px: f32,
    /// RANSAC confidence.
    pub confidence: f64,
    /// Fewer inliers than this is no solution.
    pub min_inliers: usize,
    /// Refine on the inliers with Levenberg-Marquardt.
    pub refine: bool,
}

impl Default for PnpConfig {
    fn default() -> Self {
        Self {
            solver: PnpSolver::Ap3p,
            iterations: 2000,
            reprojection_threshold_px: 3.0,
            confidence: 0.9999,
            min_inliers: 15,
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

/// Solves for `camera_from_world` from correspondences `points_in_world[i] <-> uv_in_image[i]`.
/// `Ok(None)` when no pose with at least `min_inliers` inliers was found; an OpenCV error on a
/// degenerate input is reported as `Err` and callers treat it as a failed refinement.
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
    if points_in_world.len() < config.min_inliers.max(4) {
        return Ok(None);
    }
    // Centre the world points: PnP is better conditioned near the origin than at building scale.
    let centre = points_in_world
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.coords)
        / points_in_world.len() as f64;
    let object: Vector<Point3d> = points_in_world
        .iter()
        .map(|p| Point3d::new(p.x - centre.x, p.y - centre.y, p.z - centre.z))
        .collect();
    let image: Vector<Point2d> = uv_in_image
        .iter()
        .map(|uv| Point2d::new(uv.x, uv.y))
        .collect();
    let k = camera_matrix(intrinsics)?;
    let no_distortion = Mat::default();
    let mut rvec = Mat::default();
    let mut tvec = Mat::default();
    let mut inlier_mat = Mat::default();
    let found = opencv::calib3d::solve_pnp_ransac(
        &object,
        &image,
        &k,
        &no_distortion,
        &mut rvec,
        &mut tvec,
        false,
        config.iterations,
        config.reprojection_threshold_px,
        config.confidence,
        &mut inlier_mat,
        config.solver.flag(),
    )?;
    if !found || inlier_mat.rows() < config.min_inliers as i32 {
        return Ok(None);
    }
    let shift = |pose: CameraFromWorld| {
        // camera_from_centred = camera_from_world * world_from_centred (a translation by centre).
        let t = pose.translation() - pose.rotation_matrix() * centre;
        CameraFromWorld::from_matrix(pose.rotation_matrix(), t)
    };
    let unshift = |pose: &CameraFromWorld| {
        let t = pose.translation() + pose.rotation_matrix() * centre;
        CameraFromWorld::from_matrix(pose.rotation_matrix(), t)
    };
    let mut camera_from_world = pose_from_rvec_tvec(&rvec, &tvec).map(shift)?;
    let threshold = config.reprojection_threshold_px as f64;
    let select = |pose: &CameraFromWorld| -> Vec<usize> {
        reprojection_errors(pose, intrinsics, points_in_world, uv_in_image)
            .iter()
            .enumerate()
            .filter(|(_, e)| **e <= threshold)
            .map(|(i, _)| i)
            .collect()
    };
    let mut inliers = select(&camera_from_world);
    if config.refine {
        for _ in 0..2 {
            if inliers.len() < config.min_inliers.max(4) {
                break;
            }
            let object_in: Vector<Point3d> = inliers
                .iter()
                .map(|&i| object.get(i))
                .collect::<Result<_, _>>()?;
            let image_in: Vector<Point2d> = inliers
                .iter()
                .map(|&i| image.get(i))
                .collect::<Result<_, _>>()?;
            let (mut r, mut t) = rvec_tvec(&unshift(&camera_from_world))?;
            let criteria = TermCriteria::new(
                TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
                30,
                1e-10,
            )?;
            opencv::calib3d::solve_pnp_refine_lm(
                &object_in,
                &image_in,
                &k,
                &no_distortion,
                &mut r,
                &mut t,
                criteria,
            )?;
            camera_from_world = shift(pose_from_rvec_tvec(&r, &t)?);
            inliers = select(&camera_from_world);
        }
    }
    if inliers.len() < config.min_inliers {
        return Ok(None);
    }
    let errors = reprojection_errors(&camera_from_world, intrinsics, points_in_world, uv_in_image);
    let mut inlier_errors: Vec<f64> = inliers.iter().map(|&i| errors[i]).collect();
    let median_reprojection_error_px = median(&mut inlier_errors);
    Ok(Some(PnpSolution {
        camera_from_world,
        inliers,
        median_reprojection_error_px,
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
            let camera_from_world = truth.inverse();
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
            let _ = camera_from_world;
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
