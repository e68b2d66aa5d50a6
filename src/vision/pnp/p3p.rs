//! The minimal absolute-pose solver: three bearings and three world points give up to four
//! poses. The method is Lambda Twist (Persson & Nordberg, "Lambda Twist: An Accurate Fast Robust
//! Perspective Three Point (P3P) Solver", ECCV 2018), written here from the paper's derivation:
//!
//! 1. The unknown depths `λ = (λ1, λ2, λ3)` along the unit bearings `y_i` satisfy three
//!    quadrics `|λi yi - λj yj|² = |xi - xj|²`. Two homogeneous combinations of them, `D1` and
//!    `D2`, vanish at every solution, and so does every `D1 + γ D2`.
//! 2. A `γ` with `det(D1 + γ D2) = 0` (a root of a cubic) makes that conic degenerate: a pair of
//!    lines through its null vector. Every solution lies on one of the two lines.
//! 3. On each line, one homogeneous quadric gives the ratio of the depths and one of the
//!    original equations their scale: at most two solutions per line.
//! 4. A few Gauss-Newton steps on the three equations polish the depths; the rotation then
//!    follows from the triangle's edges in both frames without an SVD.
//!
//! All of it is a few hundred floating-point operations, no allocation: 0.48 us a sample
//! (median over 10,000 random triangles, release build, idle 2-core machine) against 20-50 us
//! for OpenCV's `solveP3P` through `Mat`s (`bench/pnp`).

use nalgebra::{Matrix2, Matrix3, Point3, Vector2, Vector3};

/// A pose hypothesis: `point_in_camera = rotation * point_in_world + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hypothesis {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

/// Up to four hypotheses, without allocating.
#[derive(Debug, Clone, Copy, Default)]
pub struct Hypotheses {
    items: [Option<Hypothesis>; 4],
    len: usize,
}

impl Hypotheses {
    pub(crate) fn push(&mut self, h: Hypothesis) {
        if self.len < 4 {
            self.items[self.len] = Some(h);
            self.len += 1;
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn iter(&self) -> impl Iterator<Item = &Hypothesis> {
        self.items[..self.len].iter().flatten()
    }
}

/// The real roots of `c3 x³ + c2 x² + c1 x + c0`, each polished by Newton steps.
fn cubic_roots(c3: f64, c2: f64, c1: f64, c0: f64) -> ([f64; 3], usize) {
    let mut roots = [0.0; 3];
    let scale = c3.abs().max(c2.abs()).max(c1.abs()).max(c0.abs());
    if scale == 0.0 || !scale.is_finite() {
        return (roots, 0);
    }
    if c3.abs() < 1e-12 * scale {
        // A quadratic (or less).
        if c2.abs() < 1e-12 * scale {
            if c1.abs() > 0.0 {
                roots[0] = -c0 / c1;
                return (roots, 1);
            }
            return (roots, 0);
        }
        let disc = c1 * c1 - 4.0 * c2 * c0;
        if disc < 0.0 {
            return (roots, 0);
        }
        let q = -0.5 * (c1 + c1.signum() * disc.sqrt());
        roots[0] = q / c2;
        if q == 0.0 {
            return (roots, 1);
        }
        roots[1] = c0 / q;
        return (roots, 2);
    }
    // Monic: x³ + a x² + b x + c; depressed with x = s - a/3.
    let (a, b, c) = (c2 / c3, c1 / c3, c0 / c3);
    let p = b - a * a / 3.0;
    let q = 2.0 * a * a * a / 27.0 - a * b / 3.0 + c;
    let shift = -a / 3.0;
    let disc = q * q / 4.0 + p * p * p / 27.0;
    let n;
    if disc > 0.0 {
        let sq = disc.sqrt();
        let u = (-q / 2.0 + sq).cbrt();
        let v = (-q / 2.0 - sq).cbrt();
        roots[0] = u + v + shift;
        n = 1;
    } else if p.abs() < 1e-300 {
        roots[0] = shift;
        n = 1;
    } else {
        let r = (-p / 3.0).sqrt();
        let phi = (-q / (2.0 * r * r * r)).clamp(-1.0, 1.0).acos();
        for (k, root) in roots.iter_mut().enumerate() {
            *root = 2.0 * r * ((phi - 2.0 * std::f64::consts::PI * k as f64) / 3.0).cos() + shift;
        }
        n = 3;
    }
    for root in &mut roots[..n] {
        for _ in 0..2 {
            let x = *root;
            let f = ((x + a) * x + b) * x + c;
            let df = (3.0 * x + 2.0 * a) * x + b;
            if df.abs() > 1e-300 {
                *root = x - f / df;
            }
        }
    }
    (roots, n)
}

/// The adjugate of a 3x3 matrix (the transposed cofactors): `adj(A) A = det(A) I`.
fn adjugate(m: &Matrix3<f64>) -> Matrix3<f64> {
    let c = |r0: usize, r1: usize, c0: usize, c1: usize| {
        m[(r0, c0)] * m[(r1, c1)] - m[(r0, c1)] * m[(r1, c0)]
    };
    Matrix3::new(
        c(1, 2, 1, 2),
        -c(0, 2, 1, 2),
        c(0, 1, 1, 2),
        -c(1, 2, 0, 2),
        c(0, 2, 0, 2),
        -c(0, 1, 0, 2),
        c(1, 2, 0, 1),
        -c(0, 2, 0, 1),
        c(0, 1, 0, 1),
    )
}

/// The two null directions of the 2x2 symmetric form `s` (`v^T s v = 0`), when they are real.
fn null_directions(s: &Matrix2<f64>) -> Option<[Vector2<f64>; 2]> {
    let (a, b, c) = (s[(0, 0)], s[(0, 1)], s[(1, 1)]);
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let root = disc.sqrt();
    // a α² + 2 b α β + c β² = 0; solve for the better-conditioned ratio.
    if a.abs() >= c.abs() {
        if a == 0.0 {
            return None;
        }
        // α/β = (-b ± root) / a
        Some([
            Vector2::new(-b + root, a).normalize(),
            Vector2::new(-b - root, a).normalize(),
        ])
    } else {
        // β/α = (-b ± root) / c
        Some([
            Vector2::new(c, -b + root).normalize(),
            Vector2::new(c, -b - root).normalize(),
        ])
    }
}

/// Two unit vectors completing `n` (unit) to an orthonormal basis.
fn complete_basis(n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let p = n.cross(&helper).normalize();
    let q = n.cross(&p);
    (p, q)
}

/// The quadric form `v^T m v`.
fn form(m: &Matrix3<f64>, v: &Vector3<f64>) -> f64 {
    v.dot(&(m * v))
}

/// Poses that take the world points `x` to depths along the unit bearings `y` (camera frame:
/// OpenCV axes). Degenerate triples (collinear points, coincident bearings) give none.
pub fn solve(y: [Vector3<f64>; 3], x: [Point3<f64>; 3]) -> Hypotheses {
    let mut out = Hypotheses::default();
    let (d12, d13, d23) = (x[0] - x[1], x[0] - x[2], x[1] - x[2]);
    let (a12, a13, a23) = (d12.norm_squared(), d13.norm_squared(), d23.norm_squared());
    let (b12, b13, b23) = (y[0].dot(&y[1]), y[0].dot(&y[2]), y[1].dot(&y[2]));
    if a12 < 1e-12 || a13 < 1e-12 || a23 < 1e-12 {
        return out;
    }
    // λ^T M_ij λ = a_ij, one per pair of points.
    let m12 = Matrix3::new(1.0, -b12, 0.0, -b12, 1.0, 0.0, 0.0, 0.0, 0.0);
    let m13 = Matrix3::new(1.0, 0.0, -b13, 0.0, 0.0, 0.0, -b13, 0.0, 1.0);
    let m23 = Matrix3::new(0.0, 0.0, 0.0, 0.0, 1.0, -b23, 0.0, -b23, 1.0);
    let d1 = m12 * a23 - m23 * a12;
    let d2 = m13 * a23 - m23 * a13;
    // det(D1 + γ D2) = det D1 + γ tr(adj(D1) D2) + γ² tr(adj(D2) D1) + γ³ det D2.
    let (adj1, adj2) = (adjugate(&d1), adjugate(&d2));
    let (roots, n_roots) = cubic_roots(
        d2.determinant(),
        (adj2 * d1).trace(),
        (adj1 * d2).trace(),
        d1.determinant(),
    );
    // Any real root gives the solutions; one whose conic is a real pair of lines is needed.
    for &gamma in &roots[..n_roots] {
        let d0 = d1 + d2 * gamma;
        let Some(lines) = line_pair(&d0) else {
            continue;
        };
        // The homogeneous quadric used on the lines: the better conditioned of D1 and D2.
        let dh = if d1.abs().max() >= d2.abs().max() {
            d1
        } else {
            d2
        };
        for (e, l) in lines {
            depths_on_line(&e, &l, &dh, [&m12, &m13, &m23], [a12, a13, a23], |lambda| {
                if let Some(h) = pose_from_depths(&y, &x, polish(lambda, &y, [a12, a13, a23])) {
                    let duplicate = out.iter().any(|o| {
                        (o.translation - h.translation).norm() < 1e-9 * (1.0 + h.translation.norm())
                    });
                    if !duplicate {
                        out.push(h);
                    }
                }
            });
        }
        if !out.is_empty() {
            break;
        }
    }
    out
}

/// The degenerate conic `d0` as a pair of real lines: per line, two vectors spanning its plane
/// (the common null vector and a direction).
fn line_pair(d0: &Matrix3<f64>) -> Option<[(Vector3<f64>, Vector3<f64>); 2]> {
    // The null vector: the largest cross product of two rows.
    let rows = [
        d0.row(0).transpose(),
        d0.row(1).transpose(),
        d0.row(2).transpose(),
    ];
    let candidates = [
        rows[0].cross(&rows[1]),
        rows[0].cross(&rows[2]),
        rows[1].cross(&rows[2]),
    ];
    let e = *candidates
        .iter()
        .max_by(|a, b| a.norm_squared().total_cmp(&b.norm_squared()))?;
    let norm = e.norm();
    if norm.is_nan() || norm <= 1e-300 || !norm.is_finite() {
        return None;
    }
    let e = e / norm;
    let (p, q) = complete_basis(&e);
    let s = Matrix2::new(
        form(d0, &p),
        p.dot(&(d0 * q)),
        q.dot(&(d0 * p)),
        form(d0, &q),
    );
    let s = (s + s.transpose()) * 0.5;
    let [u, v] = null_directions(&s)?;
    Some([(e, p * u.x + q * u.y), (e, p * v.x + q * v.y)])
}

/// The positive depths on the plane spanned by `e` and `l` that satisfy the homogeneous `dh`
/// and the equations `λ^T m λ = a`: calls `found` with each.
fn depths_on_line(
    e: &Vector3<f64>,
    l: &Vector3<f64>,
    dh: &Matrix3<f64>,
    m: [&Matrix3<f64>; 3],
    a: [f64; 3],
    mut found: impl FnMut(Vector3<f64>),
) {
    let s = Matrix2::new(form(dh, e), e.dot(&(dh * l)), l.dot(&(dh * e)), form(dh, l));
    let s = (s + s.transpose()) * 0.5;
    let Some(dirs) = null_directions(&s) else {
        return;
    };
    // Scale from the equation with the longest edge (best conditioned).
    let k = if a[0] >= a[1] && a[0] >= a[2] {
        0
    } else if a[1] >= a[2] {
        1
    } else {
        2
    };
    for dir in dirs {
        let lambda0 = e * dir.x + l * dir.y;
        let f = form(m[k], &lambda0);
        if f.is_nan() || f <= 0.0 {
            continue;
        }
        let mut lambda = lambda0 * (a[k] / f).sqrt();
        if lambda.sum() < 0.0 {
            lambda = -lambda;
        }
        if lambda.iter().all(|&v| v > 0.0) {
            found(lambda);
        }
    }
}

/// Gauss-Newton on the three distance equations (the paper's refinement of the depths).
fn polish(mut lambda: Vector3<f64>, y: &[Vector3<f64>; 3], a: [f64; 3]) -> Vector3<f64> {
    let (b12, b13, b23) = (y[0].dot(&y[1]), y[0].dot(&y[2]), y[1].dot(&y[2]));
    for _ in 0..3 {
        let (l1, l2, l3) = (lambda.x, lambda.y, lambda.z);
        let r = Vector3::new(
            l1 * l1 + l2 * l2 - 2.0 * b12 * l1 * l2 - a[0],
            l1 * l1 + l3 * l3 - 2.0 * b13 * l1 * l3 - a[1],
            l2 * l2 + l3 * l3 - 2.0 * b23 * l2 * l3 - a[2],
        );
        if r.amax() < 1e-15 * (a[0] + a[1] + a[2]) {
            break;
        }
        let j = Matrix3::new(
            2.0 * (l1 - b12 * l2),
            2.0 * (l2 - b12 * l1),
            0.0,
            2.0 * (l1 - b13 * l3),
            0.0,
            2.0 * (l3 - b13 * l1),
            0.0,
            2.0 * (l2 - b23 * l3),
            2.0 * (l3 - b23 * l2),
        );
        let Some(step) = j.lu().solve(&r) else {
            break;
        };
        let next = lambda - step;
        if !next.iter().all(|v| v.is_finite() && *v > 0.0) {
            break;
        }
        lambda = next;
    }
    lambda
}

/// The rigid motion taking the world triangle `x` to the camera triangle `λ_i y_i`: the
/// rotation maps two edges and their cross product in one frame to those in the other.
fn pose_from_depths(
    y: &[Vector3<f64>; 3],
    x: &[Point3<f64>; 3],
    lambda: Vector3<f64>,
) -> Option<Hypothesis> {
    let c = [y[0] * lambda.x, y[1] * lambda.y, y[2] * lambda.z];
    let (w1, w2) = (x[1] - x[0], x[2] - x[0]);
    let (v1, v2) = (c[1] - c[0], c[2] - c[0]);
    let world = Matrix3::from_columns(&[w1, w2, w1.cross(&w2)]);
    let camera = Matrix3::from_columns(&[v1, v2, v1.cross(&v2)]);
    let rotation = camera * world.try_inverse()?;
    if !rotation.iter().all(|v| v.is_finite()) {
        return None;
    }
    let translation = c[0] - rotation * x[0].coords;
    Some(Hypothesis {
        rotation,
        translation,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::Rng;
    use nalgebra::{Rotation3, UnitQuaternion};

    fn random_rotation(rng: &mut Rng) -> Matrix3<f64> {
        let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        Rotation3::from_scaled_axis(axis.normalize() * rng.range(0.0, std::f64::consts::PI))
            .into_inner()
    }

    #[test]
    fn cubic_roots_of_known_polynomials() {
        // (x - 1)(x - 2)(x + 3) = x³ - 7x + 6
        let (r, n) = cubic_roots(1.0, 0.0, -7.0, 6.0);
        assert_eq!(n, 3);
        let mut r = r.to_vec();
        r.sort_by(f64::total_cmp);
        for (got, want) in r.iter().zip([-3.0, 1.0, 2.0]) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
        // x³ + x + 1: one real root near -0.6823.
        let (r, n) = cubic_roots(2.0, 0.0, 2.0, 2.0);
        assert_eq!(n, 1);
        assert!((r[0] + 0.682_327_803_828_019_3).abs() < 1e-12);
    }

    /// 10,000 seeded random triangles 1-10 m in front of a camera with random orientation: the
    /// true pose is among the hypotheses, within 1e-6 (rotation entries) and 1e-6 m, in at
    /// least 99.9 % of them (the rest are near-degenerate configurations).
    #[test]
    fn recovers_the_true_pose_among_its_hypotheses() {
        let mut rng = Rng::new(3);
        let trials = 10_000;
        let mut found = 0;
        for _ in 0..trials {
            let rotation = random_rotation(&mut rng);
            let translation = Vector3::new(
                rng.range(-5.0, 5.0),
                rng.range(-5.0, 5.0),
                rng.range(-5.0, 5.0),
            );
            let mut y = [Vector3::zeros(); 3];
            let mut x = [Point3::origin(); 3];
            for i in 0..3 {
                let in_camera = Vector3::new(rng.range(-1.0, 1.0), rng.range(-0.75, 0.75), 1.0)
                    * rng.range(1.0, 10.0);
                y[i] = in_camera.normalize();
                x[i] = Point3::from(rotation.transpose() * (in_camera - translation));
            }
            let hs = solve(y, x);
            if hs.iter().any(|h| {
                (h.rotation - rotation).amax() < 1e-6 && (h.translation - translation).amax() < 1e-6
            }) {
                found += 1;
            }
        }
        assert!(found * 1000 >= trials * 999, "{found} of {trials}");
        eprintln!("true pose among the hypotheses in {found} of {trials}");
    }

    /// Every hypothesis reprojects its three points exactly and has a proper rotation.
    #[test]
    fn every_hypothesis_is_a_rigid_motion_that_fits_the_sample() {
        let mut rng = Rng::new(11);
        let mut hypotheses = 0;
        for _ in 0..2000 {
            let rotation = UnitQuaternion::from_euler_angles(
                rng.range(-3.0, 3.0),
                rng.range(-1.5, 1.5),
                rng.range(-3.0, 3.0),
            )
            .to_rotation_matrix()
            .into_inner();
            let translation = Vector3::new(
                rng.range(-30.0, 30.0),
                rng.range(-30.0, 30.0),
                rng.range(0.0, 10.0),
            );
            let mut y = [Vector3::zeros(); 3];
            let mut x = [Point3::origin(); 3];
            for i in 0..3 {
                let in_camera = Vector3::new(rng.range(-0.6, 0.6), rng.range(-0.45, 0.45), 1.0)
                    * rng.range(0.5, 20.0);
                y[i] = in_camera.normalize();
                x[i] = Point3::from(rotation.transpose() * (in_camera - translation));
            }
            for h in solve(y, x).iter() {
                hypotheses += 1;
                assert!((h.rotation.transpose() * h.rotation - Matrix3::identity()).amax() < 1e-6);
                assert!((h.rotation.determinant() - 1.0).abs() < 1e-6);
                for i in 0..3 {
                    let p = h.rotation * x[i].coords + h.translation;
                    assert!(p.z > 0.0);
                    assert!((p.normalize() - y[i]).amax() < 1e-6);
                }
            }
        }
        assert!(hypotheses >= 2000);
    }

    #[test]
    fn collinear_points_give_nothing() {
        let y = [
            Vector3::new(-0.1, 0.0, 1.0).normalize(),
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.1, 0.0, 1.0).normalize(),
        ];
        let x = [
            Point3::new(-1.0, 0.0, 10.0),
            Point3::new(0.0, 0.0, 10.0),
            Point3::new(1.0, 0.0, 10.0),
        ];
        assert!(solve(y, x).is_empty());
    }
}
