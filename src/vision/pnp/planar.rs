//! The second pose that points on one plane allow.
//!
//! A pose fitted to points that lie on (or near) one plane has two local minima of the
//! reprojection error (Schweighofer & Pinz, "Robust pose estimation from a planar target",
//! PAMI 2006): the camera tilted one way or, mirrored about the line of sight, the other. Seen
//! from a few metres at a small patch of one wall, the two explain the pixels almost equally
//! well, and which one RANSAC and the final fit land on is decided by noise: in a capture of
//! the FZK-Haus a photo was answered 1.6 m / 32 deg off because its inliers (a strip of one
//! wall 35 by 10 cm, 2.6 mm thick) fitted the mirrored pose with 0.94 px against the true
//! side's 1.84 px. The covariance of the fit cannot see this: it describes one minimum.
//!
//! [`planar_rival`] finds the other minimum: IPPE (Collins & Bartoli, "Infinitesimal Plane-based
//! Pose Estimation", IJCV 2014; OpenCV's `SOLVEPNP_IPPE`) on the inliers projected onto their
//! best-fit plane gives both poses in closed form; the mirrored one is refined on the
//! correspondences it explains (native Levenberg-Marquardt, rescored until its inlier set
//! settles) and counted when it stays far from the answer. One that slides back onto the answer
//! lay in the answer's own valley of the cost, which the fit's covariance measures
//! (`ill_conditioned`): counting IPPE's raw pose instead refused right answers (a Duplex photo
//! 3 cm off, whose valley's far end 35 cm / 9 deg away explained 78 % of its inliers). Points
//! that are not planar make the mirrored pose fit badly once their true 3D positions are used,
//! so the check needs no planarity threshold.

use nalgebra::{Matrix3, Point2, Point3, SymmetricEigen, Vector3};
use opencv::core::{Mat, Point2d, Point3d, Vector};

use super::p3p::Hypothesis;
use super::refine::Loss;
use super::{Problem, from_opencv};
use crate::geometry::{CameraFromWorld, Intrinsics};

/// The other pose the inliers' plane admits, refined on the correspondences it explains.
#[derive(Debug, Clone, PartialEq)]
pub struct Rival {
    pub camera_from_world: CameraFromWorld,
    /// Correspondences within the threshold of it.
    pub inliers: usize,
}

/// How far a pose must be from the answer to count as another answer: a position farther than
/// `distance_m`, or an orientation turned more than `angle_deg`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Distinct {
    pub distance_m: f64,
    pub angle_deg: f64,
}

impl Distinct {
    fn apart(&self, a: &CameraFromWorld, b: &CameraFromWorld) -> bool {
        let (a, b) = (a.inverse(), b.inverse());
        a.distance_to(&b) > self.distance_m || a.angle_to_deg(&b) > self.angle_deg
    }
}

/// The other pose, distinct from `camera_from_world`, that the plane through the points of
/// `inliers` admits (see the module docs), or `None` when there is none (fewer than six
/// inliers, IPPE failed or gave one pose, or the mirrored one refines back onto the answer).
/// `threshold_px` is the inlier threshold of the fit.
pub fn planar_rival(
    camera_from_world: &CameraFromWorld,
    intrinsics: &Intrinsics,
    points_in_world: &[Point3<f64>],
    uv_in_image: &[Point2<f64>],
    inliers: &[usize],
    threshold_px: f64,
    distinct: Distinct,
) -> Option<Rival> {
    if inliers.len() < 6 {
        return None;
    }
    // Centred on the inliers (building coordinates are tens of metres).
    let centre = inliers
        .iter()
        .fold(Vector3::zeros(), |acc, &i| acc + points_in_world[i].coords)
        / inliers.len() as f64;
    let points: Vec<Point3<f64>> = points_in_world.iter().map(|p| p - centre).collect();
    let scatter = inliers.iter().fold(Matrix3::zeros(), |acc, &i| {
        acc + points[i].coords * points[i].coords.transpose()
    });
    let eigen = SymmetricEigen::new(scatter);
    let mut axes: Vec<usize> = (0..3).collect();
    axes.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
    let e1: Vector3<f64> = eigen.eigenvectors.column(axes[0]).into_owned();
    let e2: Vector3<f64> = eigen.eigenvectors.column(axes[1]).into_owned();
    // Rows: the plane's axes in world coordinates, right-handed (IPPE's poses must be rotations).
    let plane_from_centred =
        Matrix3::from_rows(&[e1.transpose(), e2.transpose(), e1.cross(&e2).transpose()]);
    let on_plane: Vec<Point3<f64>> = inliers
        .iter()
        .map(|&i| {
            let q = plane_from_centred * points[i].coords;
            Point3::new(q.x, q.y, 0.0)
        })
        .collect();
    let uv: Vec<Point2<f64>> = inliers.iter().map(|&i| uv_in_image[i]).collect();
    let poses = ippe(&on_plane, &uv, intrinsics).ok()?;

    // The answer, for centred points: R (p - centre) + t' with t' = t + R centre.
    let answer_r = camera_from_world.rotation_matrix();
    let answer_centred = CameraFromWorld::from_matrix(
        answer_r,
        camera_from_world.translation() + answer_r * centre,
    );
    // camera = R_plane (plane_from_centred p) + t. Of IPPE's two, the one nearer the answer is
    // the answer's own (on points off the plane it can be degrees away from it): the other is
    // the mirror.
    let mut poses: Vec<CameraFromWorld> = poses
        .into_iter()
        .map(|p| {
            CameraFromWorld::from_matrix(p.rotation_matrix() * plane_from_centred, p.translation())
        })
        .collect();
    let from_answer = |p: &CameraFromWorld| {
        let (a, b) = (p.inverse(), answer_centred.inverse());
        a.distance_to(&b) + a.angle_to_deg(&b) / 10.0
    };
    poses.sort_by(|a, b| from_answer(a).total_cmp(&from_answer(b)));
    let mirror = poses.into_iter().nth(1)?;
    if !distinct.apart(&mirror, &answer_centred) {
        return None;
    }
    // Refined as the final fit is (`Problem::settle`): on what it explains, until that settles.
    // One that slides back onto the answer was a point of the answer's own valley of the cost
    // (which the fit's covariance describes, `ill_conditioned`), not another minimum.
    let problem = Problem {
        points,
        bearings: Vec::new(), // only sampling uses them
        uv: uv_in_image.to_vec(),
        k: intrinsics,
        threshold_sq: threshold_px * threshold_px,
    };
    let h = Hypothesis {
        rotation: mirror.rotation_matrix(),
        translation: mirror.translation(),
    };
    let support = problem.inliers(&h);
    let (h, support) = if support.len() < 4 {
        (h, support)
    } else {
        problem.settle(h, support, Loss::Squared)
    };
    let pose = CameraFromWorld::from_matrix(h.rotation, h.translation);
    if !distinct.apart(&pose, &answer_centred) {
        return None;
    }
    Some(Rival {
        camera_from_world: CameraFromWorld::from_matrix(
            h.rotation,
            h.translation - h.rotation * centre,
        ),
        inliers: support.len(),
    })
}

/// OpenCV's IPPE on points with z = 0: up to two poses of the camera from the plane's frame.
fn ippe(
    on_plane: &[Point3<f64>],
    uv: &[Point2<f64>],
    intrinsics: &Intrinsics,
) -> Result<Vec<CameraFromWorld>, opencv::Error> {
    let object: Vector<Point3d> = on_plane
        .iter()
        .map(|p| Point3d::new(p.x, p.y, 0.0))
        .collect();
    let image: Vector<Point2d> = uv.iter().map(|p| Point2d::new(p.x, p.y)).collect();
    let k = Mat::from_slice_2d(&intrinsics.matrix())?;
    let mut rvecs: Vector<Mat> = Vector::new();
    let mut tvecs: Vector<Mat> = Vector::new();
    let n = opencv::calib3d::solve_pnp_generic(
        &object,
        &image,
        &k,
        &Mat::default(),
        &mut rvecs,
        &mut tvecs,
        false,
        opencv::calib3d::SolvePnPMethod::SOLVEPNP_IPPE,
        &Mat::default(),
        &Mat::default(),
        &mut Mat::default(),
    )?;
    let mut out = Vec::new();
    for i in 0..(n.max(0) as usize).min(rvecs.len()) {
        let h = from_opencv(&rvecs.get(i)?, &tvecs.get(i)?)?;
        out.push(CameraFromWorld::from_matrix(h.rotation, h.translation));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{BoxRoom, Rng};
    use crate::vision::pnp::refine;

    const K: Intrinsics = Intrinsics {
        fx: 277.128,
        fy: 277.128,
        cx: 159.5,
        cy: 119.5,
    };
    const APART: Distinct = Distinct {
        distance_m: 0.25,
        angle_deg: 2.0,
    };

    /// The points seen from `world_from_camera` (inside the 320 x 240 image), with seeded
    /// Gaussian pixel noise of 0.5 px, and the true pose refined on them (the answer a fit
    /// gives at the truth's minimum).
    fn observe(
        points: Vec<Point3<f64>>,
        position: Point3<f64>,
        yaw_deg: f64,
        seed: u64,
    ) -> (CameraFromWorld, Vec<Point3<f64>>, Vec<Point2<f64>>) {
        let truth = BoxRoom::look(position, yaw_deg.to_radians(), -0.05, 0.0).inverse();
        let mut rng = Rng::new(seed);
        let (mut seen, mut uv) = (Vec::new(), Vec::new());
        for p in points {
            let Some(q) = K.project(&truth.point_in_camera(&p)) else {
                continue;
            };
            if q.x < 0.0 || q.x > 320.0 || q.y < 0.0 || q.y > 240.0 {
                continue;
            }
            seen.push(p);
            uv.push(Point2::new(
                q.x + 0.5 * rng.normal(),
                q.y + 0.5 * rng.normal(),
            ));
        }
        let all: Vec<usize> = (0..seen.len()).collect();
        let (r, t) = refine::refine_lm(
            &truth.rotation_matrix(),
            &truth.translation(),
            &K,
            &seen,
            &uv,
            &all,
            30,
            Loss::Squared,
        );
        (CameraFromWorld::from_matrix(r, t), seen, uv)
    }

    fn wall_patch(rng: &mut Rng, n: usize, y: (f64, f64), z: (f64, f64)) -> Vec<Point3<f64>> {
        (0..n)
            .map(|_| Point3::new(3.0, rng.range(y.0, y.1), rng.range(z.0, z.1)))
            .collect()
    }

    #[test]
    fn a_small_patch_of_one_wall_seen_obliquely_has_a_mirrored_pose_as_good_as_the_answer() {
        // A strip of the wall x = 3, 35 x 10 cm, from 2 m and 49 deg off its normal (as the
        // capture photo of the module docs): the mirrored minimum stays apart (measured 3.0 m /
        // 94 deg away, 58 of 60 points within 2 px).
        let mut rng = Rng::new(11);
        let patch = wall_patch(&mut rng, 60, (0.0, 0.35), (1.2, 1.3));
        let position = Point3::new(1.7, -1.3, 1.4);
        let yaw = (0.175f64 + 1.3).atan2(3.0 - 1.7).to_degrees();
        let (answer, points, uv) = observe(patch, position, yaw, 1);
        let inliers: Vec<usize> = (0..points.len()).collect();
        assert!(inliers.len() >= 50, "{} points seen", inliers.len());
        let rival = planar_rival(&answer, &K, &points, &uv, &inliers, 2.0, APART)
            .expect("the mirrored pose");
        let (a, b) = (rival.camera_from_world.inverse(), answer.inverse());
        assert!(a.distance_to(&b) > 0.5, "{} m apart", a.distance_to(&b));
        assert!(
            rival.inliers as f64 >= 0.9 * inliers.len() as f64,
            "{} of {}",
            rival.inliers,
            inliers.len()
        );
    }

    #[test]
    fn points_on_two_walls_or_a_whole_wall_leave_no_comparable_rival() {
        let mut rng = Rng::new(12);
        // A corner: the walls x = 3 (y 0..1) and y = 1 (x 2..3).
        let mut corner = wall_patch(&mut rng, 60, (0.0, 1.0), (0.5, 2.0));
        corner.extend((0..60).map(|_| Point3::new(rng.range(2.0, 3.0), 1.0, rng.range(0.5, 2.0))));
        let corner_view = (
            Point3::new(0.8, -0.8, 1.4),
            (1.8f64).atan2(2.2).to_degrees(),
        );
        // A whole wall, 3 x 2 m, from 2 m: its perspective tells the two sides apart.
        let wall = wall_patch(&mut rng, 150, (-1.5, 1.5), (0.3, 2.3));
        let wall_view = (
            Point3::new(1.0, -0.3, 1.4),
            (0.5f64).atan2(2.0).to_degrees(),
        );
        for (points, (position, yaw)) in [(corner, corner_view), (wall, wall_view)] {
            let (answer, points, uv) = observe(points, position, yaw, 2);
            let inliers: Vec<usize> = (0..points.len()).collect();
            assert!(inliers.len() >= 60, "{} points seen", inliers.len());
            let rival = planar_rival(&answer, &K, &points, &uv, &inliers, 2.0, APART);
            let share = rival.map_or(0.0, |r| r.inliers as f64 / inliers.len() as f64);
            // Half at most, with room below the service's 0.7: measured 0 for both (a version
            // that counted IPPE's unrefined pose found 0.4 for the corner, a pose fitting one
            // of its walls alone).
            assert!(share <= 0.5, "a rival with {share} of the inliers");
        }
    }

    #[test]
    fn too_few_inliers_give_no_rival() {
        let mut rng = Rng::new(13);
        let patch = wall_patch(&mut rng, 5, (0.0, 0.4), (1.0, 1.3));
        let yaw = (0.6f64).atan2(2.4).to_degrees();
        let (answer, points, uv) = observe(patch, Point3::new(0.6, -0.4, 1.3), yaw, 3);
        let inliers: Vec<usize> = (0..points.len()).collect();
        assert_eq!(
            planar_rival(&answer, &K, &points, &uv, &inliers, 2.0, APART),
            None
        );
    }
}
