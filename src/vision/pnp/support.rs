//! Whether a pose is where its main support puts it, or where a few correspondences pull it.
//!
//! Points on one wall determine a pose well except along one valley of the cost: turning and
//! moving sideways together (a degree at 3 m is 5 cm), which leaves the wall's pixels nearly
//! where they were. A handful of wrong matches from elsewhere that happen to agree with a pose
//! along that valley then decide where on it the fit ends, and the covariance of the fit, which
//! counts them as exact, calls the result well determined. Measured on the FZK-Haus (539
//! keyframes, no prior): one photo's 113 inliers on one wall, from five keyframes, fit the true
//! pose with a median of 0.7-1.0 px; eight matches from five keyframes of the next room (8-46 px
//! off at the truth) pulled the answer 25 cm / 5 deg along the valley, where the wall's points
//! still lie within 2 px, and the fit's position standard deviation was 6 mm.
//!
//! [`minority_shift`] refits the pose on the correspondences of the groups (keyframes) that each
//! gave a fair share of its inliers, starting at the answer and rescored over all of those
//! groups' correspondences until the set settles (the answer's inliers alone were chosen at the
//! answer and keep a refit near it: measured 5 cm instead of 25 on that photo), and reports how
//! far that moves the camera centre against the refit's own standard deviation. A consistent
//! minority moves it by a fraction of that; one that steers the answer moves it by many.

use nalgebra::{Point2, Point3, Vector3};

use super::refine::{self, Loss, centre_covariance};
use crate::geometry::{CameraFromWorld, Intrinsics};

/// The pose of the main support against the answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SupportShift {
    /// Correspondences of the groups that gave at least the share asked for within the
    /// threshold of their own fit.
    pub majority: usize,
    /// How far the refit on them moved the camera centre, metres.
    pub shift_m: f64,
    /// The refit's position standard deviation along its weakest direction, metres.
    pub std_m: f64,
}

/// Refits `camera_from_world` on the inliers whose group (`group_of[i]` for correspondence `i`)
/// holds at least `min_share` of the inliers, then on those groups' correspondences within
/// `threshold_px` of the refit until that set settles (see the module docs). `None` when every
/// group holds that share (nothing to compare), when the majority has fewer than six inliers,
/// or when its fit leaves the position undetermined.
#[allow(clippy::too_many_arguments)]
pub fn minority_shift(
    camera_from_world: &CameraFromWorld,
    intrinsics: &Intrinsics,
    points_in_world: &[Point3<f64>],
    uv_in_image: &[Point2<f64>],
    inliers: &[usize],
    group_of: &[usize],
    min_share: f64,
    threshold_px: f64,
) -> Option<SupportShift> {
    let groups = group_of.iter().copied().max()? + 1;
    let mut count = vec![0usize; groups];
    for &i in inliers {
        count[group_of[i]] += 1;
    }
    let enough = (min_share * inliers.len() as f64).ceil() as usize;
    let major = |i: usize| count[group_of[i]] >= enough;
    let majority: Vec<usize> = inliers.iter().copied().filter(|&i| major(i)).collect();
    if majority.len() == inliers.len() || majority.len() < 6 {
        return None;
    }
    // Centred on the majority's points (building coordinates are tens of metres).
    let centre = majority
        .iter()
        .fold(Vector3::zeros(), |acc, &i| acc + points_in_world[i].coords)
        / majority.len() as f64;
    let points: Vec<Point3<f64>> = points_in_world.iter().map(|p| p - centre).collect();
    let r = camera_from_world.rotation_matrix();
    let t = camera_from_world.translation() + r * centre;
    // The majority's own fit: on its inliers, then rescored over all of its groups'
    // correspondences until that settles, as the final fit is (the inliers were chosen at the
    // answer, which would keep the refit near it).
    let theirs: Vec<usize> = (0..points.len()).filter(|&i| major(i)).collect();
    let (mut r_major, mut t_major, mut subset) = (r, t, majority);
    for _ in 0..10 {
        let (r_next, t_next) = refine::refine_lm(
            &r_major,
            &t_major,
            intrinsics,
            &points,
            uv_in_image,
            &subset,
            30,
            Loss::Squared,
        );
        let pose = CameraFromWorld::from_matrix(r_next, t_next);
        let more: Vec<usize> = theirs
            .iter()
            .copied()
            .filter(|&i| {
                intrinsics
                    .project(&pose.point_in_camera(&points[i]))
                    .is_some_and(|uv| (uv - uv_in_image[i]).norm() <= threshold_px)
            })
            .collect();
        (r_major, t_major) = (r_next, t_next);
        if more.len() < subset.len() || more == subset {
            break;
        }
        subset = more;
    }
    let covariance = centre_covariance(
        &r_major,
        &t_major,
        intrinsics,
        &points,
        uv_in_image,
        &subset,
    )?;
    let std_m = covariance.symmetric_eigenvalues().max().max(0.0).sqrt();
    // Camera centres, centred coordinates: C = -Rᵀ t.
    let answer = -(r.transpose() * t);
    let refit = -(r_major.transpose() * t_major);
    Some(SupportShift {
        majority: subset.len(),
        shift_m: (refit - answer).norm(),
        std_m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{BoxRoom, Rng};

    const K: Intrinsics = Intrinsics {
        fx: 277.128,
        fy: 277.128,
        cx: 159.5,
        cy: 119.5,
    };

    /// A wall (x = 3, 2 x 1.2 m, relief of +-2 cm) seen from 2.9 m with 0.5 px of seeded noise,
    /// as group 0; `extra` points deeper in the scene (x = 6, through a door) as group 1, their
    /// pixels those of `extra_pose` (the truth, or a pose 25 cm / 5 deg along the wall's valley).
    fn scene(
        extra_pose: &CameraFromWorld,
        truth: &CameraFromWorld,
    ) -> (Vec<Point3<f64>>, Vec<Point2<f64>>, Vec<usize>) {
        let mut rng = Rng::new(21);
        let (mut points, mut uv, mut group) = (Vec::new(), Vec::new(), Vec::new());
        for g in 0..2 {
            let (n, pose) = if g == 0 {
                (110, truth)
            } else {
                (8, extra_pose)
            };
            for _ in 0..n {
                let p = if g == 0 {
                    Point3::new(
                        3.0 + rng.range(-0.02, 0.02),
                        rng.range(-1.0, 1.0),
                        rng.range(0.8, 2.0),
                    )
                } else {
                    Point3::new(6.0, rng.range(-0.4, 0.4), rng.range(0.5, 2.0))
                };
                let q = K.project(&pose.point_in_camera(&p)).unwrap();
                points.push(p);
                uv.push(Point2::new(
                    q.x + 0.5 * rng.normal(),
                    q.y + 0.5 * rng.normal(),
                ));
                group.push(g);
            }
        }
        (points, uv, group)
    }

    fn fit(start: &CameraFromWorld, points: &[Point3<f64>], uv: &[Point2<f64>]) -> CameraFromWorld {
        let all: Vec<usize> = (0..points.len()).collect();
        let (r, t) = refine::refine_lm(
            &start.rotation_matrix(),
            &start.translation(),
            &K,
            points,
            uv,
            &all,
            50,
            Loss::Squared,
        );
        CameraFromWorld::from_matrix(r, t)
    }

    #[test]
    fn a_few_matches_that_steer_the_pose_along_the_walls_valley_move_it_by_many_deviations() {
        let truth = BoxRoom::look(Point3::new(0.1, 0.0, 1.4), 0.0, 0.0, 0.0).inverse();
        // Along the valley: 25 cm sideways and turned 5 deg about the vertical, so that the
        // wall (2.9 m ahead) stays where it was in the image.
        let slid = BoxRoom::look(
            Point3::new(0.1, 0.25, 1.4),
            (-0.25f64 / 2.9).atan(),
            0.0,
            0.0,
        )
        .inverse();
        let (points, uv, group) = scene(&slid, &truth);
        let answer = fit(&slid, &points, &uv);
        let inliers: Vec<usize> = (0..points.len()).collect();
        let shift = minority_shift(&answer, &K, &points, &uv, &inliers, &group, 0.1, 2.0).unwrap();
        assert!(shift.majority >= 100, "{shift:?}");
        assert!(
            shift.shift_m > 5.0 * shift.std_m && shift.shift_m > 0.05,
            "{shift:?}"
        );

        // The same minority consistent with the truth: it moves the pose by a fraction.
        let (points, uv, group) = scene(&truth, &truth);
        let answer = fit(&truth, &points, &uv);
        let shift = minority_shift(&answer, &K, &points, &uv, &inliers, &group, 0.1, 2.0).unwrap();
        assert!(shift.shift_m < 3.0 * shift.std_m, "{shift:?}");
    }

    #[test]
    fn nothing_to_compare_when_every_group_holds_a_fair_share() {
        let truth = BoxRoom::look(Point3::new(0.1, 0.0, 1.4), 0.0, 0.0, 0.0).inverse();
        let (points, uv, _) = scene(&truth, &truth);
        let group: Vec<usize> = (0..points.len()).map(|i| i % 3).collect();
        let inliers: Vec<usize> = (0..points.len()).collect();
        assert_eq!(
            minority_shift(&truth, &K, &points, &uv, &inliers, &group, 0.1, 2.0),
            None
        );
    }
}
