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

/// `point_in_world` of each keypoint, or `None` where it has no reliable depth.
pub fn lift_keypoints(
    uv_in_image: &[Point2<f64>],
    depth: &DepthMap,
    intrinsics: &Intrinsics,
    world_from_camera: &WorldFromCamera,
    config: &LiftConfig,
) -> Vec<Option<Point3<f64>>> {
    uv_in_image
        .iter()
        .map(|uv| {
            let z = depth_at(depth, uv, config)?;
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
}
