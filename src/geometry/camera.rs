//! Pinhole intrinsics in OpenCV's pixel convention (centre of the top-left pixel is `(0, 0)`).

use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

/// Pinhole camera intrinsics, pixels. No distortion.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IntrinsicsError {
    #[error("focal lengths must be finite and positive (fx = {fx}, fy = {fy})")]
    BadFocal { fx: f64, fy: f64 },
    #[error("principal point ({cx}, {cy}) lies outside the {width}x{height} image")]
    BadPrincipalPoint {
        cx: f64,
        cy: f64,
        width: u32,
        height: u32,
    },
}

impl Intrinsics {
    /// Checks the intrinsics against an image of `width` x `height` pixels.
    pub fn validate(&self, width: u32, height: u32) -> Result<(), IntrinsicsError> {
        let Self { fx, fy, cx, cy } = *self;
        if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
            return Err(IntrinsicsError::BadFocal { fx, fy });
        }
        let inside = cx.is_finite()
            && cy.is_finite()
            && (-0.5..width as f64 - 0.5).contains(&cx)
            && (-0.5..height as f64 - 0.5).contains(&cy);
        if !inside {
            return Err(IntrinsicsError::BadPrincipalPoint {
                cx,
                cy,
                width,
                height,
            });
        }
        Ok(())
    }

    /// Projects a camera-frame point to pixels; `None` behind the camera.
    pub fn project(&self, point_in_camera: &Point3<f64>) -> Option<Point2<f64>> {
        (point_in_camera.z > 1e-9).then(|| {
            Point2::new(
                self.fx * point_in_camera.x / point_in_camera.z + self.cx,
                self.fy * point_in_camera.y / point_in_camera.z + self.cy,
            )
        })
    }

    /// The camera-frame point at planar depth `z` (metres along the optical axis) seen at `uv`.
    pub fn back_project(&self, uv_in_image: &Point2<f64>, z: f64) -> Point3<f64> {
        Point3::new(
            (uv_in_image.x - self.cx) / self.fx * z,
            (uv_in_image.y - self.cy) / self.fy * z,
            z,
        )
    }

    /// The same camera for an image resampled by `scale` (new size = old size * scale), keeping
    /// pixel centres consistent in OpenCV's convention.
    pub fn scaled(&self, scale: f64) -> Self {
        Self {
            fx: self.fx * scale,
            fy: self.fy * scale,
            cx: (self.cx + 0.5) * scale - 0.5,
            cy: (self.cy + 0.5) * scale - 0.5,
        }
    }

    /// Row-major 3x3 camera matrix `K`.
    pub fn matrix(&self) -> [[f64; 3]; 3] {
        [
            [self.fx, 0.0, self.cx],
            [0.0, self.fy, self.cy],
            [0.0, 0.0, 1.0],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_and_back_project_round_trip() {
        let k = Intrinsics {
            fx: 500.0,
            fy: 480.0,
            cx: 319.5,
            cy: 239.5,
        };
        let p = Point3::new(0.3, -0.2, 2.5);
        let uv = k.project(&p).unwrap();
        let back = k.back_project(&uv, p.z);
        assert!((back - p).norm() < 1e-12);
        assert!(k.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn scaling_keeps_pixel_centres() {
        // A 640x480 image halved: pixel 0 and 1 (centres 0, 1) merge into pixel 0 (centre 0.5 old).
        let k = Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 319.5,
            cy: 239.5,
        };
        let half = k.scaled(0.5);
        assert!((half.cx - 159.5).abs() < 1e-12);
        assert!((half.cy - 119.5).abs() < 1e-12);
        let p = Point3::new(0.1, 0.2, 3.0);
        let uv = k.project(&p).unwrap();
        let uv_half = half.project(&p).unwrap();
        assert!(((uv.x + 0.5) * 0.5 - 0.5 - uv_half.x).abs() < 1e-9);
    }

    #[test]
    fn validation() {
        let k = Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 319.5,
            cy: 239.5,
        };
        assert!(k.validate(640, 480).is_ok());
        assert!(k.validate(320, 240).is_err());
        assert!(Intrinsics { fx: 0.0, ..k }.validate(640, 480).is_err());
        assert!(Intrinsics { fy: f64::NAN, ..k }.validate(640, 480).is_err());
    }
}
