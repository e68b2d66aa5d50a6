//! Lifting keyframe keypoints to 3D with the keyframe's depth, intrinsics and pose.

use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

use super::depth::DepthMap;
use crate::geometry::{Intrinsics, WorldFromCamera};

/// Which keypoints get a 3D point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LiftConfig {
    /// Nearer than this (metres) is refused.
    pub min_depth_m: f64,
    /// Farther than this (metres) is refused: far points are imprecise and often seen through
    /// windows.
    pub max_depth_m: f64,
    /// Depth discontinuity test: in the 3x3 neighbourhood of the keypoint, neighbouring pixels
    /// may differ in depth by at most this fraction of the depth. Planar surfaces pass up to steep
    /// grazing angles; occlusion edges fail.
    pub max_relative_step: f64,
    /// Crease test: the second differences of inverse depth across the 3x3 neighbourhood, as a
    /// fraction of the centre's inverse depth, at most this. Inverse depth is affine on a plane,
    /// so planes pass (up to png16 quantisation) and room corners and object edges fail, where
    /// interpolating between two surfaces would misplace the point.
    pub max_relative_curvature: f64,
}

impl Default for LiftConfig {
    fn default() -> Self {
        Self {
            min_depth_m: 0.2,
            max_depth_m: 20.0,
            max_relative_step: 0.08,
            max_relative_curvature: 0.004,
        }
    }
}

/// The planar depth at subpixel `uv`, interpolating inverse depth bilinearly (exact on planes),
/// or `None` when the neighbourhood has missing depth or a discontinuity.
pub fn depth_at(depth: &DepthMap, uv: &Point2<f64>, config: &LiftConfig) -> Option<f64> {
    let (u0, v0) = (uv.x.floor() as i64, uv.y.floor() as i64);
    let (ru, rv) = (uv.x.round() as i64, uv.y.round() as i64);
    // Continuity over the 3x3 window around the nearest pixel (covers the 2x2 interpolation cell).
    let centre = depth.at(ru, rv)? as f64;
    for dv in -1..=1 {
        for du in -1..=1 {
            let d = depth.at(ru + du, rv + dv)? as f64;
            if (d - centre).abs() > config.max_relative_step * centre {
                return None;
            }
        }
    }
    let inv = |u: i64, v: i64| depth.at(u, v).map(|d| 1.0 / d as f64);
    let id = 1.0 / centre;
    let curvature = [
        inv(ru - 1, rv)? + inv(ru + 1, rv)? - 2.0 * id,
        inv(ru, rv - 1)? + inv(ru, rv + 1)? - 2.0 * id,
        inv(ru - 1, rv - 1)? + inv(ru + 1, rv + 1)? - 2.0 * id,
        inv(ru - 1, rv + 1)? + inv(ru + 1, rv - 1)? - 2.0 * id,
    ];
    if curvature
        .iter()
        .any(|c| c.abs() > config.max_relative_curvature * id)
    {
        return None;
    }
    let (wu, wv) = (uv.x - u0 as f64, uv.y - v0 as f64);
    let top = inv(u0, v0)? * (1.0 - wu) + inv(u0 + 1, v0)? * wu;
    let bottom = inv(u0, v0 + 1)? * (1.0 - wu) + inv(u0 + 1, v0 + 1)? * wu;
    let z = 1.0 / (top * (1.0 - wv) + bottom * wv);
    (z >= config.min_depth_m && z <= config.max_depth_m).then_some(z)
}

/// Sensor depth (`sigma_m > 0`): the half-width, in depth pixels, of the window a plane is fitted
/// over (5x5).
pub const NOISY_WINDOW_RADIUS: i64 = 2;

/// Sensor depth: the share of the window's pixels that must have depth.
pub const NOISY_MIN_VALID: f64 = 0.6;

/// Sensor depth: a window whose worst pixel is farther than this many standard deviations from the
/// fitted plane holds an occlusion edge, a crease or mixed pixels, and is refused. With 25 pixels of
/// Gaussian noise about 1 % of the windows on a plane are refused; a step of more than about
/// 7 standard deviations always is.
pub const NOISY_MAX_RESIDUAL_SIGMAS: f64 = 3.5;

/// A keyframe's depth as lifting reads it: the map, the colour image it belongs to, its noise.
#[derive(Debug, Clone, Copy)]
pub struct KeyframeDepth<'a> {
    pub map: &'a DepthMap,
    /// The colour image's size. The map is that size, or smaller with its aspect ratio
    /// (`dataset::depth_size_fits`).
    pub image_width: u32,
    pub image_height: u32,
    /// Standard deviation of the depth values in metres; 0 for rendered depth.
    pub sigma_m: f64,
    /// The stored depth's step in metres (png16: its scale), 0 for float depth.
    pub quantum_m: f64,
}

impl KeyframeDepth<'_> {
    /// Rendered depth of the image's own size, as the ray caster and the renders give it.
    pub fn exact(map: &DepthMap) -> KeyframeDepth<'_> {
        KeyframeDepth {
            map,
            image_width: map.width,
            image_height: map.height,
            sigma_m: 0.0,
            quantum_m: 0.0,
        }
    }

    /// The depth map's pixel coordinates of the image's `uv_in_image` (pixel centres map to
    /// pixel centres).
    pub fn uv_in_depth(&self, uv_in_image: &Point2<f64>) -> Point2<f64> {
        if (self.map.width, self.map.height) == (self.image_width, self.image_height) {
            return *uv_in_image;
        }
        let sx = self.map.width as f64 / self.image_width as f64;
        let sy = self.map.height as f64 / self.image_height as f64;
        Point2::new(
            (uv_in_image.x + 0.5) * sx - 0.5,
            (uv_in_image.y + 0.5) * sy - 0.5,
        )
    }

    /// The planar depth at the image's `uv_in_image`, or `None` where it is not reliable.
    pub fn depth_at(&self, uv_in_image: &Point2<f64>, config: &LiftConfig) -> Option<f64> {
        let uv = self.uv_in_depth(uv_in_image);
        if self.sigma_m > 0.0 {
            let sigma = (self.sigma_m.powi(2) + self.quantum_m.powi(2) / 12.0).sqrt();
            depth_at_noisy(self.map, &uv, sigma, config)
        } else {
            depth_at(self.map, &uv, config)
        }
    }
}

/// The planar depth at subpixel `uv` of sensor depth with noise `sigma_m` (metres): inverse depth
/// fitted by least squares as an affine function of the pixel over the 5x5 window around the
/// nearest pixel (exact on planes, and averaging 25 noisy values), evaluated at `uv`. `None` when
/// too few of the window's pixels have depth, or one lies more than
/// [`NOISY_MAX_RESIDUAL_SIGMAS`] from the fit (an occlusion edge, a crease, mixed pixels).
///
/// The exact tests of [`depth_at`] refuse nearly every pixel of sensor depth: its second
/// differences of noise alone are a few per cent of the depth.
pub fn depth_at_noisy(
    depth: &DepthMap,
    uv: &Point2<f64>,
    sigma_m: f64,
    config: &LiftConfig,
) -> Option<f64> {
    let (ru, rv) = (uv.x.round() as i64, uv.y.round() as i64);
    let r = NOISY_WINDOW_RADIUS;
    let mut samples = Vec::with_capacity(((2 * r + 1) * (2 * r + 1)) as usize);
    for dv in -r..=r {
        for du in -r..=r {
            if let Some(d) = depth.at(ru + du, rv + dv) {
                samples.push((du as f64, dv as f64, d as f64));
            }
        }
    }
    let window = ((2 * r + 1) * (2 * r + 1)) as f64;
    if (samples.len() as f64) < NOISY_MIN_VALID * window {
        return None;
    }
    // Normal equations of 1/d = a + b du + c dv.
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut atb = nalgebra::Vector3::<f64>::zeros();
    for &(du, dv, d) in &samples {
        let row = nalgebra::Vector3::new(1.0, du, dv);
        ata += row * row.transpose();
        atb += row / d;
    }
    let abc = ata.try_inverse()? * atb;
    let inverse_at = |du: f64, dv: f64| abc[0] + abc[1] * du + abc[2] * dv;
    let worst = samples
        .iter()
        .map(|&(du, dv, d)| {
            let w = inverse_at(du, dv);
            if w > 0.0 {
                (d - 1.0 / w).abs()
            } else {
                f64::INFINITY
            }
        })
        .fold(0.0, f64::max);
    if worst > NOISY_MAX_RESIDUAL_SIGMAS * sigma_m {
        return None;
    }
    let w = inverse_at(uv.x - ru as f64, uv.y - rv as f64);
    if w <= 0.0 {
        return None;
    }
    let z = 1.0 / w;
    (z >= config.min_depth_m && z <= config.max_depth_m).then_some(z)
}

/// `point_in_world` of each keypoint, or `None` where it has no reliable depth.
pub fn lift_keypoints(
    uv_in_image: &[Point2<f64>],
    depth: &KeyframeDepth<'_>,
    intrinsics: &Intrinsics,
    world_from_camera: &WorldFromCamera,
    config: &LiftConfig,
) -> Vec<Option<Point3<f64>>> {
    uv_in_image
        .iter()
        .map(|uv| {
            let z = depth.depth_at(uv, config)?;
            Some(world_from_camera.point_in_world(&intrinsics.back_project(uv, z)))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane_depth(width: u32, height: u32, k: &Intrinsics) -> DepthMap {
        // Plane n . X = 2 in the camera frame, n = (0.3, 0.1, 1) normalised-ish: 1/z affine in uv.
        let mut metres = Vec::new();
        for v in 0..height {
            for u in 0..width {
                let x = (u as f64 - k.cx) / k.fx;
                let y = (v as f64 - k.cy) / k.fy;
                metres.push((2.0 / (0.3 * x + 0.1 * y + 1.0)) as f32);
            }
        }
        DepthMap {
            width,
            height,
            metres,
        }
    }

    #[test]
    fn inverse_depth_interpolation_is_exact_on_a_plane() {
        let k = Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 31.5,
            cy: 23.5,
        };
        let depth = plane_depth(64, 48, &k);
        let uv = Point2::new(20.37, 11.81);
        let z = depth_at(&depth, &uv, &LiftConfig::default()).unwrap();
        let x = (uv.x - k.cx) / k.fx;
        let y = (uv.y - k.cy) / k.fy;
        let truth = 2.0 / (0.3 * x + 0.1 * y + 1.0);
        assert!((z - truth).abs() < 1e-5, "{z} vs {truth}");
    }

    #[test]
    fn discontinuities_and_holes_are_refused() {
        let k = Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 31.5,
            cy: 23.5,
        };
        let mut depth = plane_depth(64, 48, &k);
        // A step: right half 1 m nearer.
        for v in 0..48 {
            for u in 32..64 {
                depth.metres[v * 64 + u] -= 1.0;
            }
        }
        let cfg = LiftConfig::default();
        assert!(depth_at(&depth, &Point2::new(31.6, 20.0), &cfg).is_none());
        assert!(depth_at(&depth, &Point2::new(40.0, 20.0), &cfg).is_some());
        depth.metres[10 * 64 + 10] = 0.0;
        assert!(depth_at(&depth, &Point2::new(10.2, 10.4), &cfg).is_none());
        assert!(
            depth_at(&depth, &Point2::new(0.2, 10.0), &cfg).is_none(),
            "border has no 3x3 window"
        );
    }

    #[test]
    fn creases_are_refused() {
        // Two planes meeting at u = 32 (a room corner): continuous depth, but a kink.
        let k = Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 31.5,
            cy: 23.5,
        };
        let mut metres = Vec::new();
        for _v in 0..48 {
            for u in 0..64 {
                let x = (u as f64 - k.cx) / k.fx;
                let z = if u < 32 {
                    3.0 / (1.0 + 0.5 * x)
                } else {
                    3.0 / (1.0 - 0.5 * x)
                };
                metres.push(z as f32);
            }
        }
        let depth = DepthMap {
            width: 64,
            height: 48,
            metres,
        };
        let cfg = LiftConfig::default();
        assert!(depth_at(&depth, &Point2::new(31.7, 20.0), &cfg).is_none());
        assert!(depth_at(&depth, &Point2::new(20.0, 20.0), &cfg).is_some());
        assert!(depth_at(&depth, &Point2::new(44.0, 20.0), &cfg).is_some());
    }

    /// The plane of `plane_depth` as a sensor sees it: `depth_width` x `depth_height` pixels over an
    /// image of `k`'s `width` x `height`, a step of `step_m` nearer right of image column `step_u`,
    /// Gaussian noise `sigma_m`, millimetre quantisation.
    fn sensor_depth(
        k: &Intrinsics,
        (width, depth_width, depth_height): (u32, u32, u32),
        step: Option<(f64, f64)>,
        sigma_m: f64,
        seed: u64,
    ) -> DepthMap {
        let mut rng = crate::synthetic::Rng::new(seed);
        let s = depth_width as f64 / width as f64;
        let mut metres = Vec::new();
        for v in 0..depth_height {
            for u in 0..depth_width {
                let (ui, vi) = ((u as f64 + 0.5) / s - 0.5, (v as f64 + 0.5) / s - 0.5);
                let (x, y) = ((ui - k.cx) / k.fx, (vi - k.cy) / k.fy);
                let mut z = 2.0 / (0.3 * x + 0.1 * y + 1.0);
                if let Some((step_u, step_m)) = step
                    && ui > step_u
                {
                    z -= step_m;
                }
                z += sigma_m * rng.normal();
                metres.push(((z * 1000.0).round() / 1000.0) as f32);
            }
        }
        DepthMap {
            width: depth_width,
            height: depth_height,
            metres,
        }
    }

    const SENSOR_K: Intrinsics = Intrinsics {
        fx: 260.0,
        fy: 260.0,
        cx: 159.5,
        cy: 119.5,
    };

    fn plane_truth(k: &Intrinsics, uv: &Point2<f64>) -> f64 {
        2.0 / (0.3 * (uv.x - k.cx) / k.fx + 0.1 * (uv.y - k.cy) / k.fy + 1.0)
    }

    #[test]
    fn sensor_depth_smaller_than_the_image_and_noisy_is_lifted_by_a_plane_fit() {
        // 320x240 image, 128x96 depth (a phone's 2.5x), 1 cm noise at about 2 m.
        let map = sensor_depth(&SENSOR_K, (320, 128, 96), None, 0.01, 7);
        let depth = KeyframeDepth {
            map: &map,
            image_width: 320,
            image_height: 240,
            sigma_m: 0.01,
            quantum_m: 0.001,
        };
        let cfg = LiftConfig::default();
        let mut rng = crate::synthetic::Rng::new(11);
        let uvs: Vec<Point2<f64>> = (0..500)
            .map(|_| Point2::new(rng.range(10.0, 310.0), rng.range(10.0, 230.0)))
            .collect();
        let mut errors: Vec<f64> = uvs
            .iter()
            .filter_map(|uv| Some((depth.depth_at(uv, &cfg)? - plane_truth(&SENSOR_K, uv)).abs()))
            .collect();
        assert!(errors.len() >= 475, "lifted {} of 500", errors.len());
        errors.sort_by(f64::total_cmp);
        let median = errors[errors.len() / 2];
        let p95 = errors[errors.len() * 95 / 100];
        // 25 pixels averaged: about 1 cm / 5 at the centre, more towards the fit's extrapolation.
        assert!(
            median < 0.004 && p95 < 0.01,
            "median {median} m, p95 {p95} m"
        );
        // Read as rendered depth, the same noisy map is refused nearly everywhere: why a capture
        // must declare its sigma_m.
        let exact = KeyframeDepth {
            sigma_m: 0.0,
            ..depth
        };
        let lifted = uvs
            .iter()
            .filter(|uv| exact.depth_at(uv, &cfg).is_some())
            .count();
        assert!(
            lifted < 50,
            "the exact tests lifted {lifted} of 500 noisy pixels"
        );
    }

    #[test]
    fn sensor_depth_refuses_occlusion_edges() {
        // A step 15 cm nearer right of image column 160, 5 mm noise.
        let map = sensor_depth(&SENSOR_K, (320, 128, 96), Some((160.0, 0.15)), 0.005, 3);
        let depth = KeyframeDepth {
            map: &map,
            image_width: 320,
            image_height: 240,
            sigma_m: 0.005,
            quantum_m: 0.001,
        };
        let cfg = LiftConfig::default();
        for v in [40.0, 120.0, 200.0] {
            // Within two depth pixels (5 image pixels) of the edge the window straddles it.
            for u in [156.0, 159.0, 161.0, 164.0] {
                assert!(
                    depth.depth_at(&Point2::new(u, v), &cfg).is_none(),
                    "({u}, {v})"
                );
            }
            for u in [100.0, 220.0] {
                let uv = Point2::new(u, v);
                let truth = plane_truth(&SENSOR_K, &uv) - if u > 160.0 { 0.15 } else { 0.0 };
                let z = depth.depth_at(&uv, &cfg).expect("away from the edge");
                assert!((z - truth).abs() < 0.01, "({u}, {v}): {z} vs {truth}");
            }
        }
    }

    #[test]
    fn depth_pixel_centres_map_to_image_pixel_centres() {
        let map = DepthMap {
            width: 128,
            height: 96,
            metres: vec![1.0; 128 * 96],
        };
        let depth = KeyframeDepth {
            map: &map,
            image_width: 320,
            image_height: 240,
            sigma_m: 0.01,
            quantum_m: 0.0,
        };
        // Depth pixel (0, 0) covers image pixels 0..2.5: its centre is image (0.75, 0.75).
        let uv = depth.uv_in_depth(&Point2::new(0.75, 0.75));
        assert!(uv.x.abs() < 1e-12 && uv.y.abs() < 1e-12, "{uv:?}");
        // Depth pixel (127, 95): image (318.25, 238.25).
        let uv = depth.uv_in_depth(&Point2::new(318.25, 238.25));
        assert!(
            (uv.x - 127.0).abs() < 1e-9 && (uv.y - 95.0).abs() < 1e-9,
            "{uv:?}"
        );
    }
}
