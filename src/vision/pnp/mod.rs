//! Camera pose from 2D-3D correspondences: LO-RANSAC (Chum, Matas & Kittler 2003) around a
//! native minimal solver (Lambda Twist, [`p3p`]), with native Levenberg-Marquardt ([`refine`])
//! on the inliers of every new best model, and at the end until the inlier set stops changing.
//!
//! - **Sampling**: uniform, or PROSAC (Chum & Matas 2005) when the correspondences come with a
//!   quality (the matcher's ratio or descriptor distance: lower is better). PROSAC draws its
//!   samples from the best-ranked correspondences first and widens the pool on the schedule of
//!   the paper (`T_N` = twice `iterations`), so that on photos where the good matches are
//!   a small share of all of them a correct model comes after tens of samples, not thousands.
//! - **Scoring stops early**: a hypothesis is dropped as soon as its inliers so far plus the
//!   points left to test cannot beat the best model (exact: the best model is the same).
//! - **Stopping**: the usual confidence bound on the inlier ratio; with PROSAC, on the inlier
//!   ratio of the best-ranked prefix that holds at least half of the best model's inliers (the
//!   samples so far were drawn from within it).
//! - **Giving up**: after `give_up_after` samples without a hypothesis of at least
//!   `give_up_fraction * min_inliers` inliers, the photo will not localize (measured on the
//!   benchmark sets: `docs/benchmarks.md`), and the remaining samples are not drawn.
//!
//! Why not `cv::solvePnPRansac`: with AP3P it re-fits the final model with EPnP on all inliers
//! and returns the inliers of that fit. On interior scenes (points on two or three walls) EPnP
//! can land on a wrong pose; measured on a synthetic room, a photo with 1169 of 1743 correct
//! correspondences came back with 267 "inliers" at 1.3 m / 50 degrees from the truth. Here the
//! final model is always the LM refinement of the best hypothesis, scored on every point.
//! OpenCV's minimal solvers remain selectable (`solver`), for comparison.

pub mod p3p;
pub mod planar;
pub mod refine;
pub mod support;

use nalgebra::{Matrix3, Point2, Point3, Vector3};
use opencv::core::{Mat, Point2d, Point3d, Vector};
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use super::VisionError;
use crate::geometry::{CameraFromWorld, Intrinsics};
use crate::synthetic::Rng;
use p3p::{Hypotheses, Hypothesis};

/// The minimal solver inside RANSAC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PnpSolver {
    /// Persson & Nordberg 2018, native ([`p3p`]): the default.
    LambdaTwist,
    /// Ke & Roumeliotis 2017, OpenCV `SOLVEPNP_AP3P` through `Mat`s (20-50 us a sample).
    Ap3p,
    /// Gao et al. 2003, OpenCV `SOLVEPNP_P3P`.
    P3p,
}

impl PnpSolver {
    /// The name used in the configuration (`--pnp-solver`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::LambdaTwist => "lambda_twist",
            Self::Ap3p => "ap3p",
            Self::P3p => "p3p",
        }
    }
}

impl std::str::FromStr for PnpSolver {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().replace('-', "_").as_str() {
            "lambda_twist" | "lambdatwist" => Ok(Self::LambdaTwist),
            "ap3p" => Ok(Self::Ap3p),
            "p3p" => Ok(Self::P3p),
            other => Err(format!(
                "unknown PnP solver {other:?}: lambda_twist, ap3p or p3p"
            )),
        }
    }
}

impl std::fmt::Display for PnpSolver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// PnP-RANSAC settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PnpConfig {
    pub solver: PnpSolver,
    /// RANSAC samples at most (fewer when the inlier ratio allows: adaptive stopping).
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
    /// Draw samples in order of match quality (PROSAC) when qualities are given.
    pub prosac: bool,
    /// Drop hypotheses by a sequential probability ratio test instead of scoring every point.
    pub sprt: bool,
    /// The final fit's loss on the inliers: Cauchy with this scale, pixels, or least squares
    /// (`None`).
    pub final_loss_scale_px: Option<f64>,
    /// After this many samples (0: never) ...
    pub give_up_after: usize,
    /// ... without a hypothesis of `give_up_fraction * min_inliers` inliers, stop: no pose.
    pub give_up_fraction: f64,
}

impl Default for PnpConfig {
    fn default() -> Self {
        Self {
            solver: PnpSolver::LambdaTwist,
            iterations: 10_000,
            reprojection_threshold_px: 2.0,
            confidence: 0.9999,
            min_inliers: 30,
            refine: true,
            prosac: true,
            sprt: true,
            final_loss_scale_px: None,
            give_up_after: 0,
            give_up_fraction: 0.5,
        }
    }
}

/// Why the sampling ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PnpStop {
    /// The confidence bound was reached.
    Confident,
    /// `iterations` samples were drawn.
    IterationCap,
    /// No hypothesis came near `min_inliers` within `give_up_after` samples.
    GaveUp,
}

/// A solved pose with the correspondences that agree with it.
#[derive(Debug, Clone, PartialEq)]
pub struct PnpSolution {
    pub camera_from_world: CameraFromWorld,
    /// Indices into the correspondences.
    pub inliers: Vec<usize>,
    /// Median reprojection error of the inliers, pixels.
    pub median_reprojection_error_px: f64,
    /// RANSAC samples drawn.
    pub iterations: usize,
    pub stopped: PnpStop,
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

/// The correspondences as the loop uses them: in rank order, world points centred.
struct Problem<'a> {
    points: Vec<Point3<f64>>,
    uv: Vec<Point2<f64>>,
    bearings: Vec<Vector3<f64>>,
    k: &'a Intrinsics,
    threshold_sq: f64,
}

impl Problem<'_> {
    fn len(&self) -> usize {
        self.points.len()
    }

    fn is_inlier(&self, h: &Hypothesis, i: usize) -> bool {
        let q = h.rotation * self.points[i].coords + h.translation;
        if q.z <= 1e-9 {
            return false;
        }
        let iz = 1.0 / q.z;
        let du = self.k.fx * q.x * iz + self.k.cx - self.uv[i].x;
        let dv = self.k.fy * q.y * iz + self.k.cy - self.uv[i].y;
        du * du + dv * dv <= self.threshold_sq
    }

    /// Whether `h` has more than `must_beat` inliers, testing the points in `order`: `false` as
    /// soon as it cannot (exact), or when the SPRT decides it is a bad model (with the
    /// probability of that for a good model bounded by `1 / A`). Feeds the test's estimate of
    /// how often bad models agree with a point.
    fn beats(&self, h: &Hypothesis, must_beat: usize, order: &[u32], sprt: &mut Sprt) -> bool {
        let n = self.len();
        let (mut count, mut ratio) = (0, 0.0);
        for (tested, &i) in order.iter().enumerate() {
            if self.is_inlier(h, i as usize) {
                count += 1;
                ratio += sprt.ln_inlier;
            } else {
                ratio += sprt.ln_outlier;
                if count + (n - tested - 1) <= must_beat {
                    return false;
                }
            }
            if sprt.enabled && ratio > sprt.ln_a {
                sprt.rejected(count, tested + 1);
                return false;
            }
        }
        count > must_beat
    }

    fn inliers(&self, h: &Hypothesis) -> Vec<usize> {
        (0..self.len()).filter(|&i| self.is_inlier(h, i)).collect()
    }

    fn refine(
        &self,
        h: &Hypothesis,
        subset: &[usize],
        iterations: usize,
        loss: refine::Loss,
    ) -> Hypothesis {
        let (rotation, translation) = refine::refine_lm(
            &h.rotation,
            &h.translation,
            self.k,
            &self.points,
            &self.uv,
            subset,
            iterations,
            loss,
        );
        Hypothesis {
            rotation,
            translation,
        }
    }

    /// The final fit: LM on `inliers` and rescoring, kept while the inlier set does not shrink,
    /// until it stops changing (at most ten rounds).
    fn settle(
        &self,
        mut h: Hypothesis,
        mut inliers: Vec<usize>,
        loss: refine::Loss,
    ) -> (Hypothesis, Vec<usize>) {
        for _ in 0..10 {
            let refit = self.refine(&h, &inliers, 30, loss);
            let more = self.inliers(&refit);
            if more.len() < inliers.len() {
                break;
            }
            let settled = more == inliers;
            (h, inliers) = (refit, more);
            if settled {
                break;
            }
        }
        (h, inliers)
    }

    /// Is the sample usable: non-collinear 3D points, distinct image points?
    fn well_spread(&self, [a, b, c]: [usize; 3]) -> bool {
        let p = &self.points;
        let area = (p[b] - p[a]).cross(&(p[c] - p[a])).norm();
        let apart = |i: usize, j: usize| (self.uv[i] - self.uv[j]).norm() > 2.0;
        area > 1e-4 && apart(a, b) && apart(a, c) && apart(b, c)
    }
}

/// Wald's sequential probability ratio test of a hypothesis (Matas & Chum, "Randomized
/// RANSAC with sequential probability ratio test", ICCV 2005; Chum & Matas, "Optimal
/// randomized RANSAC", PAMI 2008): points are tested in random order, and a hypothesis is
/// dropped once the likelihood ratio of "bad model" (a point agrees with probability `delta`)
/// over "good model" (with `epsilon`) exceeds `A`. A bad model is then dropped after about
/// `ln A / C` points instead of all of them; a good one is dropped with probability at most
/// `1 / A`, which the stopping bound pays for with more samples. `A` minimises the expected
/// time per good sample (the paper's `A = t_M C / m_S + 1 + ln A`).
struct Sprt {
    /// Whether the configuration asks for the test at all (`PnpConfig::sprt`).
    allowed: bool,
    /// Whether hypotheses are tested: allowed, and a good model's `epsilon` well above `delta`.
    enabled: bool,
    epsilon: f64,
    delta: f64,
    ln_inlier: f64,
    ln_outlier: f64,
    ln_a: f64,
    /// 1 / A: the chance a good model is dropped.
    miss: f64,
    /// Points that agreed, and points tested, over the dropped hypotheses.
    agreed: usize,
    tested: usize,
}

/// A minimal solve costs about this many point tests (Lambda Twist: 0.5 us measured, a point
/// test a few ns), with about this many models a sample.
const SPRT_MODEL_COST: f64 = 200.0;
const SPRT_MODELS_PER_SAMPLE: f64 = 2.0;

impl Sprt {
    fn new(allowed: bool, epsilon: f64, delta: f64) -> Self {
        let mut s = Self {
            allowed,
            enabled: false,
            epsilon,
            delta,
            ln_inlier: 0.0,
            ln_outlier: 0.0,
            ln_a: f64::INFINITY,
            miss: 0.0,
            agreed: 0,
            tested: 0,
        };
        s.design(epsilon, delta);
        s
    }

    /// Sets the test for a good model's inlier ratio `epsilon` and a bad one's `delta`.
    fn design(&mut self, epsilon: f64, delta: f64) {
        let (epsilon, delta) = (epsilon.clamp(1e-6, 0.999), delta.clamp(1e-6, 0.999));
        self.epsilon = epsilon;
        self.delta = delta;
        // No test when bad models agree as often as good ones.
        self.enabled = self.allowed && epsilon > 1.5 * delta;
        if !self.enabled {
            (self.ln_inlier, self.ln_outlier, self.ln_a, self.miss) =
                (0.0, 0.0, f64::INFINITY, 0.0);
            return;
        }
        self.ln_inlier = (delta / epsilon).ln();
        self.ln_outlier = ((1.0 - delta) / (1.0 - epsilon)).ln();
        // The expected log-likelihood increment of a bad model's point.
        let c = (1.0 - delta) * self.ln_outlier + delta * self.ln_inlier;
        let k = SPRT_MODEL_COST * c / SPRT_MODELS_PER_SAMPLE;
        let mut a = k + 1.0;
        for _ in 0..10 {
            a = k + 1.0 + a.ln();
        }
        self.ln_a = a.ln();
        self.miss = 1.0 / a;
    }

    /// A dropped hypothesis had `agreed` of `tested` points: re-estimates `delta`, and
    /// re-designs the test when it moved by more than a tenth.
    fn rejected(&mut self, agreed: usize, tested: usize) {
        self.agreed += agreed;
        self.tested += tested;
        if self.tested >= 200 {
            let delta = (self.agreed as f64 + 1.0) / (self.tested as f64 + 2.0);
            if (delta - self.delta).abs() > 0.1 * self.delta {
                self.design(self.epsilon, delta);
            }
        }
    }

    /// A model with inlier ratio `epsilon` was found: the good models to expect are at least as good.
    fn found(&mut self, epsilon: f64) {
        if epsilon > self.epsilon {
            self.design(epsilon, self.delta);
        }
    }
}

/// Samples of three: uniform over all correspondences, or PROSAC's progressively widening
/// pool of the best-ranked ones.
struct Sampler {
    rng: Rng,
    n: usize,
    prosac: Option<Prosac>,
}

/// PROSAC's schedule (Chum & Matas 2005, section 2.3), for samples of m = 3.
struct Prosac {
    /// The pool: the `pool` best-ranked correspondences.
    pool: usize,
    /// T_n: expected samples drawn from the first `pool` among `t_full` uniform ones.
    t_n: f64,
    /// T'_n: the sample at which the pool grows.
    t_prime: f64,
}

impl Sampler {
    fn new(n: usize, seed: u64, prosac: bool, t_full: f64) -> Self {
        let prosac = prosac.then(|| {
            // T_3 = T_N * C(3, 3) / C(N, 3).
            let nf = n as f64;
            let t_n = t_full * 6.0 / (nf * (nf - 1.0) * (nf - 2.0));
            Prosac {
                pool: 3,
                t_n,
                t_prime: 1.0,
            }
        });
        Self {
            rng: Rng::new(seed),
            n,
            prosac,
        }
    }

    fn below(&mut self, bound: usize) -> usize {
        (self.rng.next_u64() % bound as u64) as usize
    }

    /// `first` and two more distinct indices below `bound` (`bound >= 3`).
    fn completed(&mut self, first: usize, bound: usize) -> Option<[usize; 3]> {
        for _ in 0..16 {
            let (b, c) = (self.below(bound), self.below(bound));
            if b != first && c != first && b != c {
                return Some([first, b, c]);
            }
        }
        None
    }

    /// The sample for draw number `t` (from 1).
    fn sample(&mut self, t: usize) -> Option<[usize; 3]> {
        let n = self.n;
        let Some(p) = &mut self.prosac else {
            let first = self.below(n);
            return self.completed(first, n);
        };
        if t as f64 >= p.t_prime && p.pool < n {
            let pool = p.pool as f64;
            let t_next = p.t_n * (pool + 1.0) / (pool + 1.0 - 3.0);
            p.t_prime += (t_next - p.t_n).ceil();
            p.t_n = t_next;
            p.pool += 1;
        }
        let pool = p.pool;
        if p.t_prime < t as f64 || pool == n {
            let first = self.below(pool);
            self.completed(first, pool)
        } else {
            // The newest member of the pool and two from before it.
            self.completed(pool - 1, pool - 1)
        }
    }

    /// How many of the best-ranked correspondences the samples have come from so far.
    fn pool(&self) -> usize {
        self.prosac.as_ref().map_or(self.n, |p| p.pool)
    }
}

/// Samples needed to draw one all-inlier sample of three with `confidence` at inlier ratio `w`.
fn samples_needed(w: f64, confidence: f64, miss: f64) -> f64 {
    let all_good = w.powi(3) * (1.0 - miss);
    if all_good >= 1.0 - 1e-12 {
        return 1.0;
    }
    if all_good <= 0.0 {
        return f64::INFINITY;
    }
    ((1.0 - confidence).ln() / (1.0 - all_good).ln())
        .ceil()
        .max(1.0)
}

/// Per pool size `j` (index), the fewest samples after which no better model is expected among
/// the first `p >= j` correspondences: the confidence bound on the best model's inlier ratio
/// within each prefix that holds at least half of its inliers (and `min_inliers`), minimised
/// over the prefixes from `j` on.
fn stopping_bounds(
    inliers: &[usize],
    n: usize,
    confidence: f64,
    min_inliers: usize,
    miss: f64,
) -> Vec<f64> {
    let mut is_inlier = vec![false; n];
    for &i in inliers {
        is_inlier[i] = true;
    }
    let enough = min_inliers.max(inliers.len().div_ceil(2));
    let mut bound = vec![f64::INFINITY; n + 1];
    let mut count = 0;
    for p in 1..=n {
        count += is_inlier[p - 1] as usize;
        if count >= enough {
            bound[p] = samples_needed(count as f64 / p as f64, confidence, miss);
        }
    }
    for p in (0..n).rev() {
        bound[p] = bound[p].min(bound[p + 1]);
    }
    bound
}

/// A pose as OpenCV's solvers give it: a Rodrigues rotation vector and a translation.
fn from_opencv(rvec: &Mat, tvec: &Mat) -> Result<Hypothesis, opencv::Error> {
    let mut r_mat = Mat::default();
    opencv::calib3d::rodrigues_def(rvec, &mut r_mat)?;
    let mut rotation = Matrix3::zeros();
    for r in 0..3 {
        for c in 0..3 {
            rotation[(r, c)] = *r_mat.at_2d::<f64>(r as i32, c as i32)?;
        }
    }
    let translation = Vector3::new(
        *tvec.at::<f64>(0)?,
        *tvec.at::<f64>(1)?,
        *tvec.at::<f64>(2)?,
    );
    Ok(Hypothesis {
        rotation,
        translation,
    })
}

/// OpenCV's minimal solvers, for comparison: converts through `Mat`s.
fn minimal_opencv(problem: &Problem<'_>, sample: [usize; 3], solver: PnpSolver) -> Hypotheses {
    let flag = match solver {
        PnpSolver::P3p => opencv::calib3d::SOLVEPNP_P3P,
        _ => opencv::calib3d::SOLVEPNP_AP3P,
    };
    let run = || -> Result<Hypotheses, opencv::Error> {
        let k = Mat::from_slice_2d(&problem.k.matrix())?;
        let object: Vector<Point3d> = sample
            .iter()
            .map(|&i| {
                Point3d::new(
                    problem.points[i].x,
                    problem.points[i].y,
                    problem.points[i].z,
                )
            })
            .collect();
        let image: Vector<Point2d> = sample
            .iter()
            .map(|&i| Point2d::new(problem.uv[i].x, problem.uv[i].y))
            .collect();
        let mut rvecs: Vector<Mat> = Vector::new();
        let mut tvecs: Vector<Mat> = Vector::new();
        let n = opencv::calib3d::solve_p3p(
            &object,
            &image,
            &k,
            &Mat::default(),
            &mut rvecs,
            &mut tvecs,
            flag,
        )?;
        let mut out = Hypotheses::default();
        for i in 0..(n.max(0) as usize).min(rvecs.len()) {
            out.push(from_opencv(&rvecs.get(i)?, &tvecs.get(i)?)?);
        }
        Ok(out)
    };
    // A solver error on a degenerate sample is a failed hypothesis, nothing more.
    run().unwrap_or_default()
}

/// Solves for `camera_from_world` from correspondences `points_in_world[i] <-> uv_in_image[i]`,
/// sampling uniformly. `Ok(None)` when no pose with at least `min_inliers` inliers was found.
/// Deterministic: the samples come from a generator seeded by the input size.
pub fn solve_pnp_ransac(
    points_in_world: &[Point3<f64>],
    uv_in_image: &[Point2<f64>],
    intrinsics: &Intrinsics,
    config: &PnpConfig,
) -> Result<Option<PnpSolution>, VisionError> {
    solve_pnp_ranked(points_in_world, uv_in_image, None, intrinsics, config)
}

/// As [`solve_pnp_ransac`], with a quality per correspondence (lower is better: a ratio-test
/// ratio, a descriptor distance) that PROSAC samples by when `config.prosac` is on.
pub fn solve_pnp_ranked(
    points_in_world: &[Point3<f64>],
    uv_in_image: &[Point2<f64>],
    quality: Option<&[f32]>,
    intrinsics: &Intrinsics,
    config: &PnpConfig,
) -> Result<Option<PnpSolution>, VisionError> {
    Ok(search(points_in_world, uv_in_image, quality, intrinsics, config).solution)
}

/// What the sampling found, and how it ended (also when it found nothing, which the tests
/// check; a solution carries both).
#[cfg_attr(not(test), allow(dead_code))]
struct Search {
    solution: Option<PnpSolution>,
    samples: usize,
    stopped: PnpStop,
}

fn search(
    points_in_world: &[Point3<f64>],
    uv_in_image: &[Point2<f64>],
    quality: Option<&[f32]>,
    intrinsics: &Intrinsics,
    config: &PnpConfig,
) -> Search {
    assert_eq!(
        points_in_world.len(),
        uv_in_image.len(),
        "one 3D point per 2D point"
    );
    let n = points_in_world.len();
    let nothing = |samples, stopped| Search {
        solution: None,
        samples,
        stopped,
    };
    if n < config.min_inliers.max(4) {
        return nothing(0, PnpStop::IterationCap);
    }
    // Rank order (best first) when PROSAC samples; the input order otherwise.
    let mut order: Vec<usize> = (0..n).collect();
    let prosac = match quality {
        Some(q) if config.prosac => {
            assert_eq!(q.len(), n, "one quality per correspondence");
            order.sort_by(|&a, &b| q[a].total_cmp(&q[b]).then(a.cmp(&b)));
            true
        }
        _ => false,
    };
    // Centre the world points: the solvers are better conditioned near the origin than at
    // building scale (tens of metres).
    let centre = points_in_world
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.coords)
        / n as f64;
    let k = intrinsics;
    let uv: Vec<Point2<f64>> = order.iter().map(|&i| uv_in_image[i]).collect();
    let problem = Problem {
        points: order.iter().map(|&i| points_in_world[i] - centre).collect(),
        bearings: uv
            .iter()
            .map(|p| Vector3::new((p.x - k.cx) / k.fx, (p.y - k.cy) / k.fy, 1.0).normalize())
            .collect(),
        uv,
        k,
        threshold_sq: (config.reprojection_threshold_px as f64).powi(2),
    };
    let max_samples = config.iterations.max(1) as usize;
    let mut sampler = Sampler::new(n, 0xB1A7_10C0 ^ n as u64, prosac, 2.0 * max_samples as f64);
    let mut best: Option<(Hypothesis, Vec<usize>)> = None;
    let mut bounds: Vec<f64> = Vec::new();
    let give_up_below = (config.give_up_fraction * config.min_inliers as f64).ceil() as usize;
    // Points are tested in a random order (the SPRT assumes it; rank order would not do).
    let mut shuffle = Rng::new(0x5EED_0F7E ^ n as u64);
    let mut test_order: Vec<u32> = (0..n as u32).collect();
    for i in (1..n).rev() {
        test_order.swap(i, (shuffle.next_u64() % (i as u64 + 1)) as usize);
    }
    // A good model has at least `min_inliers` inliers; bad ones start from 1 %.
    let mut sprt = Sprt::new(config.sprt, config.min_inliers as f64 / n as f64, 0.01);
    let mut stopped = PnpStop::IterationCap;
    let mut t = 0;
    while t < max_samples {
        t += 1;
        let best_count = best.as_ref().map_or(0, |(_, b)| b.len());
        if !bounds.is_empty() && t as f64 > bounds[sampler.pool()] {
            stopped = PnpStop::Confident;
            t -= 1;
            break;
        }
        if config.give_up_after > 0 && t > config.give_up_after && best_count < give_up_below {
            stopped = PnpStop::GaveUp;
            t -= 1;
            break;
        }
        let Some(sample) = sampler.sample(t) else {
            continue;
        };
        if !problem.well_spread(sample) {
            continue;
        }
        let hypotheses = match config.solver {
            PnpSolver::LambdaTwist => p3p::solve(
                sample.map(|i| problem.bearings[i]),
                sample.map(|i| problem.points[i]),
            ),
            other => minimal_opencv(&problem, sample, other),
        };
        for h in hypotheses.iter() {
            let must_beat = best.as_ref().map_or(3, |(_, b)| b.len());
            if !problem.beats(h, must_beat, &test_order, &mut sprt) {
                continue;
            }
            let (mut h, mut inliers) = (*h, problem.inliers(h));
            if config.refine {
                // Local optimisation: refit on the inliers, rescore, keep while it improves.
                for _ in 0..3 {
                    let refit = problem.refine(&h, &inliers, 10, refine::Loss::Squared);
                    let more = problem.inliers(&refit);
                    if more.len() < inliers.len() {
                        break;
                    }
                    let grew = more.len() > inliers.len();
                    (h, inliers) = (refit, more);
                    if !grew {
                        break;
                    }
                }
            }
            sprt.found(inliers.len() as f64 / n as f64);
            if inliers.len() >= config.min_inliers {
                // 0 when no test runs.
                let miss = sprt.miss;
                bounds = if prosac {
                    stopping_bounds(&inliers, n, config.confidence, config.min_inliers, miss)
                } else {
                    let w = inliers.len() as f64 / n as f64;
                    vec![samples_needed(w, config.confidence, miss); n + 1]
                };
            }
            best = Some((h, inliers));
        }
    }
    let Some((mut h, mut inliers)) = best else {
        return nothing(t, stopped);
    };
    if stopped == PnpStop::GaveUp {
        return nothing(t, stopped);
    }
    let final_loss = match config.final_loss_scale_px {
        Some(s) if s > 0.0 => refine::Loss::Cauchy(s),
        _ => refine::Loss::Squared,
    };
    if config.refine {
        // The final fit until the inlier set stops changing. The local optimisation above
        // stops at three rounds while the count grows; measured on the bench's pooled
        // correspondences (bench/pnp), 7 of 120 synthetic photos then stayed 5-8 cm off with
        // fewer inliers than the truth has, and converging fixed every one.
        (h, inliers) = problem.settle(h, inliers, final_loss);
    }
    if inliers.len() < config.min_inliers {
        return nothing(t, stopped);
    }
    let pose = CameraFromWorld::from_matrix(h.rotation, h.translation);
    let mut inlier_errors: Vec<f64> = inliers
        .iter()
        .map(
            |&i| match k.project(&pose.point_in_camera(&problem.points[i])) {
                Some(projected) => (projected - problem.uv[i]).norm(),
                None => f64::INFINITY,
            },
        )
        .collect();
    let median_reprojection_error_px = median(&mut inlier_errors);
    // Back from centred points: point_in_camera = R (p - centre) + t = R p + (t - R centre).
    let r = pose.rotation_matrix();
    let camera_from_world = CameraFromWorld::from_matrix(r, pose.translation() - r * centre);
    // Back to the caller's indices, ascending.
    let mut inliers: Vec<usize> = inliers.into_iter().map(|i| order[i]).collect();
    inliers.sort_unstable();
    Search {
        solution: Some(PnpSolution {
            camera_from_world,
            inliers,
            median_reprojection_error_px,
            iterations: t,
            stopped,
        }),
        samples: t,
        stopped,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::WorldFromCamera;
    use crate::synthetic::Rng;
    use nalgebra::UnitQuaternion;

    const K: Intrinsics = Intrinsics {
        fx: 500.0,
        fy: 500.0,
        cx: 319.5,
        cy: 239.5,
    };

    /// A seeded scene at building scale: `n` correspondences, the first `inliers` of them true
    /// (0.5 px noise), the rest anywhere in the image; the truth and a quality per
    /// correspondence (true ones rank better, with overlap: quality = rank noise).
    struct Scene {
        truth: WorldFromCamera,
        world: Vec<Point3<f64>>,
        uv: Vec<Point2<f64>>,
        quality: Vec<f32>,
    }

    fn scene(seed: u64, n: usize, inliers: usize) -> Scene {
        let mut rng = Rng::new(seed);
        let truth = WorldFromCamera::new(
            Point3::new(30.0 + rng.range(-2.0, 2.0), 8.0 + rng.range(-2.0, 2.0), 4.6),
            UnitQuaternion::from_euler_angles(
                -1.5 + rng.range(-0.2, 0.2),
                rng.range(-0.2, 0.2),
                rng.range(-3.0, 3.0),
            ),
        );
        let (mut world, mut uv, mut quality) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..n {
            let (u, v) = (rng.range(0.0, 639.0), rng.range(0.0, 479.0));
            let p_cam = K.back_project(&Point2::new(u, v), rng.range(1.0, 8.0));
            world.push(truth.point_in_world(&p_cam));
            if i < inliers {
                uv.push(Point2::new(u + 0.5 * rng.normal(), v + 0.5 * rng.normal()));
                quality.push(rng.range(0.3, 0.8) as f32);
            } else {
                uv.push(Point2::new(rng.range(0.0, 639.0), rng.range(0.0, 479.0)));
                quality.push(rng.range(0.5, 1.0) as f32);
            }
        }
        Scene {
            truth,
            world,
            uv,
            quality,
        }
    }

    fn error(s: &Scene, solution: &PnpSolution) -> (f64, f64) {
        let estimate = solution.camera_from_world.inverse();
        (
            estimate.distance_to(&s.truth),
            estimate.angle_to_deg(&s.truth),
        )
    }

    /// 200 points seen by a camera far from the origin (building scale), 30 % outliers, 0.5 px
    /// noise: over 20 seeded trials, every solution is within 1 cm / 0.1 deg.
    #[test]
    fn recovers_pose_with_outliers_at_building_scale() {
        let mut good = 0;
        for seed in 0..20 {
            let s = scene(seed, 200, 140);
            let solution = solve_pnp_ransac(&s.world, &s.uv, &K, &PnpConfig::default())
                .unwrap()
                .unwrap();
            let (dt, dr) = error(&s, &solution);
            if dt < 0.01 && dr < 0.1 && solution.inliers.len() >= 130 {
                good += 1;
            }
        }
        assert_eq!(good, 20);
    }

    /// Every minimal solver, with and without SPRT, at 90 % outliers (60 of 600 true): every
    /// seeded trial within 2 cm / 0.2 deg, and the SPRT's answers are as good as full scoring's.
    #[test]
    fn every_solver_and_scoring_finds_the_pose_among_90_percent_outliers() {
        for solver in [PnpSolver::LambdaTwist, PnpSolver::Ap3p] {
            for sprt in [true, false] {
                let config = PnpConfig {
                    solver,
                    sprt,
                    ..PnpConfig::default()
                };
                // OpenCV's solver is 20-50x slower a sample: fewer trials of it.
                let trials = if solver == PnpSolver::LambdaTwist {
                    10
                } else {
                    3
                };
                for seed in 0..trials {
                    let s = scene(100 + seed, 600, 60);
                    let solution = solve_pnp_ransac(&s.world, &s.uv, &K, &config)
                        .unwrap()
                        .unwrap_or_else(|| panic!("{solver:?} sprt {sprt} seed {seed}: no pose"));
                    let (dt, dr) = error(&s, &solution);
                    assert!(
                        dt < 0.02 && dr < 0.2 && solution.inliers.len() >= 55,
                        "{solver:?} sprt {sprt} seed {seed}: {dt} m {dr} deg {} inliers",
                        solution.inliers.len()
                    );
                }
            }
        }
    }

    /// With a quality that ranks true matches better (as the ratio test does), PROSAC needs far
    /// fewer samples than uniform sampling at 85 % outliers, for the same pose: over 10 seeded
    /// scenes, at most a fifth of the samples in total.
    #[test]
    fn prosac_needs_fewer_samples_when_quality_ranks_the_true_matches_first() {
        let (mut prosac_samples, mut uniform_samples) = (0, 0);
        for seed in 0..10 {
            let s = scene(200 + seed, 400, 60);
            let config = PnpConfig::default();
            let ranked = solve_pnp_ranked(&s.world, &s.uv, Some(&s.quality), &K, &config)
                .unwrap()
                .unwrap();
            let uniform = solve_pnp_ransac(&s.world, &s.uv, &K, &config)
                .unwrap()
                .unwrap();
            for solution in [&ranked, &uniform] {
                let (dt, dr) = error(&s, solution);
                assert!(dt < 0.02 && dr < 0.2, "seed {seed}: {dt} m {dr} deg");
            }
            assert_eq!(ranked.stopped, PnpStop::Confident);
            prosac_samples += ranked.iterations;
            uniform_samples += uniform.iterations;
        }
        eprintln!("PROSAC {prosac_samples} samples, uniform {uniform_samples}");
        assert!(
            prosac_samples * 5 <= uniform_samples,
            "PROSAC {prosac_samples} samples, uniform {uniform_samples}"
        );
    }

    /// Correspondences that agree with no pose: no answer, after the whole sample budget when
    /// no give-up is configured, after `give_up_after` samples when it is.
    #[test]
    fn pure_outliers_give_no_pose_and_the_give_up_stops_early() {
        let s = scene(7, 300, 0);
        let config = PnpConfig::default();
        let full = search(&s.world, &s.uv, Some(&s.quality), &K, &config);
        assert!(full.solution.is_none());
        assert_eq!(full.stopped, PnpStop::IterationCap);
        assert_eq!(full.samples, config.iterations as usize);
        let early = PnpConfig {
            give_up_after: 500,
            ..config
        };
        let given_up = search(&s.world, &s.uv, Some(&s.quality), &K, &early);
        assert!(given_up.solution.is_none());
        assert_eq!(given_up.stopped, PnpStop::GaveUp);
        assert_eq!(given_up.samples, 500);
    }

    #[test]
    fn too_few_points_is_no_solution() {
        let world = vec![Point3::new(0.0, 0.0, 5.0); 5];
        let uv = vec![Point2::new(319.5, 239.5); 5];
        assert!(
            solve_pnp_ransac(&world, &uv, &K, &PnpConfig::default())
                .unwrap()
                .is_none()
        );
    }
}
