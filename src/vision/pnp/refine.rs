//! Levenberg-Marquardt on the reprojection error of a pose, natively: the local optimisation
//! inside RANSAC and the final fit. The pose is updated on the left,
//! `R <- exp([ω]x) R`, `t <- t + δt`, so that a point's camera coordinates `q = R p + t` move
//! by `ω x (q - t) + δt`; the residual is the pixel error of the pinhole projection (OpenCV
//! axes, no distortion).

use nalgebra::{Matrix3, Matrix6, Point2, Point3, Rotation3, Vector3, Vector6};

use crate::geometry::Intrinsics;

/// The loss on a correspondence's squared pixel error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Loss {
    /// Least squares.
    Squared,
    /// Cauchy, `s² ln(1 + r²/s²)` with scale `s` pixels: errors beyond `s` weigh less and less,
    /// so a few wrong or badly lifted correspondences among the inliers pull the pose less.
    Cauchy(f64),
}

impl Loss {
    fn value(self, r2: f64) -> f64 {
        match self {
            Self::Squared => r2,
            Self::Cauchy(s) => s * s * (r2 / (s * s)).ln_1p(),
        }
    }

    /// The weight of iteratively reweighted least squares: d loss / d r².
    fn weight(self, r2: f64) -> f64 {
        match self {
            Self::Squared => 1.0,
            Self::Cauchy(s) => 1.0 / (1.0 + r2 / (s * s)),
        }
    }
}

/// The loss summed over `subset`; infinite when a point is behind the camera.
fn cost(
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    k: &Intrinsics,
    points: &[Point3<f64>],
    uv: &[Point2<f64>],
    subset: &[usize],
    loss: Loss,
) -> f64 {
    let mut sum = 0.0;
    for &i in subset {
        let q = rotation * points[i].coords + translation;
        if q.z <= 1e-9 {
            return f64::INFINITY;
        }
        let du = k.fx * q.x / q.z + k.cx - uv[i].x;
        let dv = k.fy * q.y / q.z + k.cy - uv[i].y;
        sum += loss.value(du * du + dv * dv);
    }
    sum
}

/// A correspondence's pixel residual `(u, v)` (projection minus observation) and its rows of
/// the Jacobian with respect to the left update `(ω, δt)` of `(rotation, translation)`.
fn residual_and_jacobian(
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    k: &Intrinsics,
    point: &Point3<f64>,
    uv: &Point2<f64>,
) -> (f64, f64, Vector6<f64>, Vector6<f64>) {
    let rp = rotation * point.coords;
    let q = rp + translation;
    let iz = 1.0 / q.z;
    let (x, y) = (q.x * iz, q.y * iz);
    let ru = k.fx * x + k.cx - uv.x;
    let rv = k.fy * y + k.cy - uv.y;
    // d(u, v) / dq
    let du = Vector3::new(k.fx * iz, 0.0, -k.fx * x * iz);
    let dv = Vector3::new(0.0, k.fy * iz, -k.fy * y * iz);
    // dq/dω = -[rp]x, so d/dω = rp x d(u,v)/dq; dq/dδt = I.
    let ju = Vector6::from_iterator(rp.cross(&du).iter().chain(du.iter()).copied());
    let jv = Vector6::from_iterator(rp.cross(&dv).iter().chain(dv.iter()).copied());
    (ru, rv, ju, jv)
}

/// Refines `(rotation, translation)` on the correspondences `subset` by Levenberg-Marquardt
/// (reweighted for a robust `loss`), at most `iterations` steps; returns the input when it
/// cannot improve it.
#[allow(clippy::too_many_arguments)]
pub fn refine_lm(
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    k: &Intrinsics,
    points: &[Point3<f64>],
    uv: &[Point2<f64>],
    subset: &[usize],
    iterations: usize,
    loss: Loss,
) -> (Matrix3<f64>, Vector3<f64>) {
    let (mut r, mut t) = (*rotation, *translation);
    if subset.len() < 3 {
        return (r, t);
    }
    let mut current = cost(&r, &t, k, points, uv, subset, loss);
    if !current.is_finite() {
        return (r, t);
    }
    let mut damping = 1e-4;
    for _ in 0..iterations {
        let mut jtj = Matrix6::<f64>::zeros();
        let mut jtr = Vector6::<f64>::zeros();
        for &i in subset {
            let (ru, rv, ju, jv) = residual_and_jacobian(&r, &t, k, &points[i], &uv[i]);
            let w = loss.weight(ru * ru + rv * rv);
            jtj += (ju * ju.transpose() + jv * jv.transpose()) * w;
            jtr += (ju * ru + jv * rv) * w;
        }
        let mut improved = false;
        for _ in 0..8 {
            let mut a = jtj;
            for d in 0..6 {
                a[(d, d)] += damping * (jtj[(d, d)] + 1e-9);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(&(-jtr))) else {
                damping *= 10.0;
                continue;
            };
            let omega = Vector3::new(step[0], step[1], step[2]);
            let dt = Vector3::new(step[3], step[4], step[5]);
            let r_next = Rotation3::from_scaled_axis(omega).into_inner() * r;
            let t_next = t + dt;
            let next = cost(&r_next, &t_next, k, points, uv, subset, loss);
            if next < current {
                let converged = (current - next) <= 1e-12 * current || step.amax() < 1e-12;
                (r, t, current) = (r_next, t_next, next);
                damping = (damping * 0.1).max(1e-10);
                improved = !converged;
                break;
            }
            damping *= 10.0;
        }
        if !improved {
            break;
        }
    }
    // Keep the rotation orthonormal after many small updates.
    let r = Rotation3::from_matrix(&r).into_inner();
    (r, t)
}

/// The uncertainty of a fitted pose: the covariance of the camera centre in world coordinates
/// (m²), `σ² G (JᵀJ)⁻¹ Gᵀ`, where `J` is the Jacobian of the reprojection residuals of `subset`
/// with respect to the left update of `(rotation, translation)` (camera from world), `σ²` the
/// residuals' variance as measured (sum of squares over `2n - 6`), and `G` the derivative of
/// the centre `C = -Rᵀt` with respect to that update. The marginal of the position includes its
/// coupling with the rotation, which is what leaves a pose on one planar wall weakly determined
/// (a small turn and a shift along the wall explain the same pixels). `None` for fewer than 4
/// points, a point behind the camera, or a singular `JᵀJ`.
pub fn centre_covariance(
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    k: &Intrinsics,
    points: &[Point3<f64>],
    uv: &[Point2<f64>],
    subset: &[usize],
) -> Option<Matrix3<f64>> {
    if subset.len() < 4 {
        return None;
    }
    let mut jtj = Matrix6::<f64>::zeros();
    let mut squares = 0.0;
    for &i in subset {
        if (rotation * points[i].coords + translation).z <= 1e-9 {
            return None;
        }
        let (ru, rv, ju, jv) = residual_and_jacobian(rotation, translation, k, &points[i], &uv[i]);
        squares += ru * ru + rv * rv;
        jtj += ju * ju.transpose() + jv * jv.transpose();
    }
    let variance = squares / (2 * subset.len() - 6) as f64;
    let covariance = jtj.try_inverse()? * variance;
    // C' = -R'ᵀ t' with R' = exp([ω]x) R, t' = t + δt: dC/dω = -Rᵀ [t]x, dC/dδt = -Rᵀ.
    let rt = rotation.transpose();
    let mut g = nalgebra::Matrix3x6::<f64>::zeros();
    g.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(-rt * translation.cross_matrix()));
    g.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-rt));
    Some(g * covariance * g.transpose())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::Rng;

    /// From a pose 5 cm / 2 deg off, LM on 100 noise-free points converges to the truth.
    #[test]
    fn converges_to_the_truth_from_a_nearby_pose() {
        let k = Intrinsics {
            fx: 400.0,
            fy: 400.0,
            cx: 319.5,
            cy: 239.5,
        };
        let mut rng = Rng::new(5);
        let rotation = Rotation3::from_euler_angles(0.3, -0.2, 1.0).into_inner();
        let translation = Vector3::new(0.5, -0.3, 2.0);
        let mut points = Vec::new();
        let mut uv = Vec::new();
        for _ in 0..100 {
            let q = Vector3::new(
                rng.range(-2.0, 2.0),
                rng.range(-1.5, 1.5),
                rng.range(2.0, 8.0),
            );
            points.push(Point3::from(rotation.transpose() * (q - translation)));
            uv.push(Point2::new(
                k.fx * q.x / q.z + k.cx,
                k.fy * q.y / q.z + k.cy,
            ));
        }
        let subset: Vec<usize> = (0..100).collect();
        let off_r = Rotation3::from_euler_angles(0.02, 0.01, -0.03).into_inner() * rotation;
        let off_t = translation + Vector3::new(0.05, -0.02, 0.03);
        let (r, t) = refine_lm(&off_r, &off_t, &k, &points, &uv, &subset, 30, Loss::Squared);
        assert!((r - rotation).amax() < 1e-9, "{}", (r - rotation).amax());
        assert!((t - translation).amax() < 1e-9);
    }

    /// On 200 noisy points (1 px), the same least-squares minimum as OpenCV's
    /// `solvePnPRefineLM` from the same start: within 1e-6 m and 1e-6 rad.
    #[test]
    fn reaches_the_same_minimum_as_opencv() {
        use opencv::core::{Mat, Point2d, Point3d, TermCriteria, TermCriteria_Type, Vector};
        use opencv::prelude::*;
        let k = Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 319.5,
            cy: 239.5,
        };
        let mut rng = Rng::new(9);
        let rotation = Rotation3::from_euler_angles(-1.4, 0.1, 2.0).into_inner();
        let translation = Vector3::new(1.0, 2.0, 5.0);
        let (mut points, mut uv) = (Vec::new(), Vec::new());
        for _ in 0..200 {
            let q = Vector3::new(
                rng.range(-3.0, 3.0),
                rng.range(-2.0, 2.0),
                rng.range(2.0, 9.0),
            );
            points.push(Point3::from(rotation.transpose() * (q - translation)));
            uv.push(Point2::new(
                k.fx * q.x / q.z + k.cx + rng.normal(),
                k.fy * q.y / q.z + k.cy + rng.normal(),
            ));
        }
        let subset: Vec<usize> = (0..200).collect();
        let start_r = Rotation3::from_euler_angles(0.01, -0.02, 0.01).into_inner() * rotation;
        let start_t = translation + Vector3::new(0.03, 0.02, -0.04);
        let (r, t) = refine_lm(
            &start_r,
            &start_t,
            &k,
            &points,
            &uv,
            &subset,
            50,
            Loss::Squared,
        );

        let object: Vector<Point3d> = points.iter().map(|p| Point3d::new(p.x, p.y, p.z)).collect();
        let image: Vector<Point2d> = uv.iter().map(|p| Point2d::new(p.x, p.y)).collect();
        let km = Mat::from_slice_2d(&k.matrix()).unwrap();
        let sr = Rotation3::from_matrix_unchecked(start_r).scaled_axis();
        let mut rvec = Mat::from_slice_2d(&[[sr.x], [sr.y], [sr.z]]).unwrap();
        let mut tvec = Mat::from_slice_2d(&[[start_t.x], [start_t.y], [start_t.z]]).unwrap();
        let criteria = TermCriteria::new(
            TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
            50,
            1e-12,
        )
        .unwrap();
        opencv::calib3d::solve_pnp_refine_lm(
            &object,
            &image,
            &km,
            &Mat::default(),
            &mut rvec,
            &mut tvec,
            criteria,
        )
        .unwrap();
        let cv_r = Rotation3::from_scaled_axis(Vector3::new(
            *rvec.at::<f64>(0).unwrap(),
            *rvec.at::<f64>(1).unwrap(),
            *rvec.at::<f64>(2).unwrap(),
        ));
        let cv_t = Vector3::new(
            *tvec.at::<f64>(0).unwrap(),
            *tvec.at::<f64>(1).unwrap(),
            *tvec.at::<f64>(2).unwrap(),
        );
        let angle = (Rotation3::from_matrix_unchecked(r) * cv_r.inverse()).angle();
        assert!(angle < 1e-6, "rotation {angle} rad apart");
        assert!(
            (t - cv_t).norm() < 1e-6,
            "translation {} m apart",
            (t - cv_t).norm()
        );
        // Both moved off the noise-free truth by the same noise, not to it.
        assert!((t - translation).norm() > 1e-5);
    }

    /// The predicted spread of the camera centre matches the spread of fits to seeded noisy
    /// data (1 px), within 25 %; points on one far wall leave it far wider than points spread
    /// in depth.
    #[test]
    fn centre_covariance_predicts_the_spread_of_fits() {
        let k = Intrinsics {
            fx: 300.0,
            fy: 300.0,
            cx: 159.5,
            cy: 119.5,
        };
        let rotation = Rotation3::from_euler_angles(0.2, -0.4, 0.7).into_inner();
        let translation = Vector3::new(-0.3, 0.2, 1.0);
        let centre = -rotation.transpose() * translation;
        let mut rng = Rng::new(31);
        let scene = |rng: &mut Rng, depth: (f64, f64)| -> Vec<Point3<f64>> {
            (0..150)
                .map(|_| {
                    let q = Vector3::new(
                        rng.range(-1.5, 1.5),
                        rng.range(-1.0, 1.0),
                        rng.range(depth.0, depth.1),
                    );
                    Point3::from(rotation.transpose() * (q - translation))
                })
                .collect()
        };
        let project = |p: &Point3<f64>| {
            let q = rotation * p.coords + translation;
            Point2::new(k.fx * q.x / q.z + k.cx, k.fy * q.y / q.z + k.cy)
        };
        let spread_of = |points: &[Point3<f64>], rng: &mut Rng| -> (f64, f64) {
            let subset: Vec<usize> = (0..points.len()).collect();
            let (mut predicted, mut squares) = (0.0, 0.0);
            let trials = 200;
            for _ in 0..trials {
                let uv: Vec<Point2<f64>> = points
                    .iter()
                    .map(|p| {
                        let uv = project(p);
                        Point2::new(uv.x + rng.normal(), uv.y + rng.normal())
                    })
                    .collect();
                let (r, t) = refine_lm(
                    &rotation,
                    &translation,
                    &k,
                    points,
                    &uv,
                    &subset,
                    20,
                    Loss::Squared,
                );
                let c = -r.transpose() * t;
                squares += (c - centre).norm_squared();
                predicted += centre_covariance(&r, &t, &k, points, &uv, &subset)
                    .expect("covariance")
                    .trace();
            }
            (
                (predicted / trials as f64).sqrt(),
                (squares / trials as f64).sqrt(),
            )
        };
        let deep = scene(&mut rng, (2.0, 8.0));
        let wall = scene(&mut rng, (6.0, 6.05));
        let (deep_predicted, deep_measured) = spread_of(&deep, &mut rng);
        let (wall_predicted, wall_measured) = spread_of(&wall, &mut rng);
        for (predicted, measured) in [
            (deep_predicted, deep_measured),
            (wall_predicted, wall_measured),
        ] {
            assert!(
                (predicted / measured - 1.0).abs() < 0.25,
                "predicted {predicted:.4} m, measured {measured:.4} m"
            );
        }
        assert!(
            wall_predicted > 3.0 * deep_predicted,
            "wall {wall_predicted:.4} m, deep {deep_predicted:.4} m"
        );
    }
}
