//! Rigid transforms between the world and a camera, as distinct types.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Takes camera-frame points to the world: the pose of a camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldFromCamera(pub Isometry3<f64>);

/// Takes world points to the camera frame: what PnP solves for.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraFromWorld(pub Isometry3<f64>);

impl WorldFromCamera {
    /// A pose from the camera centre in the world and the camera-to-world rotation.
    pub fn new(position: Point3<f64>, orientation: UnitQuaternion<f64>) -> Self {
        Self(Isometry3::from_parts(
            Translation3::from(position.coords),
            orientation,
        ))
    }

    /// The camera centre in the world.
    pub fn position(&self) -> Point3<f64> {
        Point3::from(self.0.translation.vector)
    }

    /// The rotation taking camera-frame vectors to world-frame vectors.
    pub fn orientation(&self) -> UnitQuaternion<f64> {
        self.0.rotation
    }

    /// The camera's optical axis (+z) in the world.
    pub fn forward(&self) -> Vector3<f64> {
        self.0.rotation * Vector3::z()
    }

    pub fn inverse(&self) -> CameraFromWorld {
        CameraFromWorld(self.0.inverse())
    }

    pub fn point_in_world(&self, point_in_camera: &Point3<f64>) -> Point3<f64> {
        self.0 * point_in_camera
    }

    /// Distance between camera centres, metres.
    pub fn distance_to(&self, other: &WorldFromCamera) -> f64 {
        (self.position() - other.position()).norm()
    }

    /// Angle of the relative rotation, degrees.
    pub fn angle_to_deg(&self, other: &WorldFromCamera) -> f64 {
        angle_between_deg(&self.orientation(), &other.orientation())
    }
}

impl CameraFromWorld {
    /// From a rotation matrix and translation as OpenCV's `rvec/tvec` describe them:
    /// `point_in_camera = rotation * point_in_world + translation`.
    pub fn from_matrix(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Self {
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&rotation));
        Self(Isometry3::from_parts(
            Translation3::from(translation),
            rotation,
        ))
    }

    pub fn inverse(&self) -> WorldFromCamera {
        WorldFromCamera(self.0.inverse())
    }

    pub fn point_in_camera(&self, point_in_world: &Point3<f64>) -> Point3<f64> {
        self.0 * point_in_world
    }

    pub fn rotation_matrix(&self) -> Matrix3<f64> {
        self.0.rotation.to_rotation_matrix().into_inner()
    }

    pub fn translation(&self) -> Vector3<f64> {
        self.0.translation.vector
    }
}

/// The angle of the rotation between two orientations, degrees, in `[0, 180]`.
/// `q` and `-q` are the same rotation and give 0.
pub fn angle_between_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    let dot = a.coords.dot(&b.coords).abs().min(1.0);
    (2.0 * dot.acos()).to_degrees()
}

/// Converts the pose of an OpenGL-style camera (Blender, USD: looks down local -Z, +Y up) to the
/// pose of the same camera in OpenCV axes (+z forward, +y down): `R_cv = R_gl * diag(1, -1, -1)`.
/// The camera centre is unchanged.
pub fn opencv_from_gl_camera(world_from_gl_camera: &Isometry3<f64>) -> WorldFromCamera {
    let flip = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    WorldFromCamera(Isometry3::from_parts(
        world_from_gl_camera.translation,
        world_from_gl_camera.rotation * flip,
    ))
}

/// A quaternion as written in JSON and CSV: `{qw, qx, qy, qz}` (Hamilton, scalar first).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub qw: f64,
    pub qx: f64,
    pub qy: f64,
    pub qz: f64,
}

/// Why four numbers are not a usable rotation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QuaternionError {
    #[error("quaternion has a non-finite component")]
    NotFinite,
    #[error("quaternion norm {norm} is not within {tolerance} of 1")]
    NotUnit { norm: f64, tolerance: f64 },
}

impl Quaternion {
    /// Norms within this of 1 are normalised; others are refused.
    pub const UNIT_TOLERANCE: f64 = 1e-3;

    /// The unit quaternion, normalised when its norm is within `tolerance` of 1.
    pub fn to_unit(self, tolerance: f64) -> Result<UnitQuaternion<f64>, QuaternionError> {
        let q = nalgebra::Quaternion::new(self.qw, self.qx, self.qy, self.qz);
        if !q.coords.iter().all(|c| c.is_finite()) {
            return Err(QuaternionError::NotFinite);
        }
        let norm = q.norm();
        if (norm - 1.0).abs() > tolerance {
            return Err(QuaternionError::NotUnit { norm, tolerance });
        }
        Ok(UnitQuaternion::from_quaternion(q))
    }

    /// The canonical one of the two quaternions of the rotation: `qw >= 0` (as PoseNet's
    /// contract answers), so equal rotations read equal.
    pub fn from_unit(q: &UnitQuaternion<f64>) -> Self {
        let sign = if q.w < 0.0 { -1.0 } else { 1.0 };
        Self {
            qw: sign * q.w,
            qx: sign * q.i,
            qy: sign * q.j,
            qz: sign * q.k,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x: f64, y: f64, z: f64, roll: f64, pitch: f64, yaw: f64) -> WorldFromCamera {
        WorldFromCamera::new(
            Point3::new(x, y, z),
            UnitQuaternion::from_euler_angles(roll, pitch, yaw),
        )
    }

    #[test]
    fn inverse_round_trips_points() {
        let world_from_camera = pose(1.0, -2.0, 1.6, 0.3, -0.2, 2.0);
        let point_in_world = Point3::new(4.0, 1.0, 0.5);
        let point_in_camera = world_from_camera.inverse().point_in_camera(&point_in_world);
        let back = world_from_camera.point_in_world(&point_in_camera);
        assert!((back - point_in_world).norm() < 1e-12);
        let again = world_from_camera.inverse().inverse();
        assert!((again.position() - world_from_camera.position()).norm() < 1e-12);
    }

    #[test]
    fn angle_ignores_quaternion_sign_and_handles_extremes() {
        let a = UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3);
        let minus_a = UnitQuaternion::new_unchecked(-a.into_inner());
        assert!(angle_between_deg(&a, &minus_a) < 1e-6);
        let half_turn =
            a * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI);
        assert!((angle_between_deg(&a, &half_turn) - 180.0).abs() < 1e-6);
        let small = a * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.5f64.to_radians());
        assert!((angle_between_deg(&a, &small) - 0.5).abs() < 1e-6);
    }

    #[test]
    fn gl_camera_looking_down_minus_z_becomes_opencv_plus_z() {
        // A GL camera with identity rotation looks along world -Z with +Y up.
        let gl = Isometry3::translation(1.0, 2.0, 3.0);
        let cv = opencv_from_gl_camera(&gl);
        assert!((cv.forward() - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
        // OpenCV's +y (image down) is GL's -Y.
        let down = cv.orientation() * Vector3::y();
        assert!((down - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        assert!((cv.position() - Point3::new(1.0, 2.0, 3.0)).norm() < 1e-12);
    }

    #[test]
    fn documented_example_quaternion_looks_along_world_x_level() {
        // docs/dataset-format.md: (0.5, -0.5, 0.5, -0.5) looks along +X with image down = -Z.
        let q = Quaternion {
            qw: 0.5,
            qx: -0.5,
            qy: 0.5,
            qz: -0.5,
        }
        .to_unit(1e-9)
        .unwrap();
        assert!((q * Vector3::z() - Vector3::x()).norm() < 1e-12);
        assert!((q * Vector3::y() + Vector3::z()).norm() < 1e-12);
    }

    #[test]
    fn quaternion_tolerance() {
        let nearly = Quaternion {
            qw: 1.0005,
            qx: 0.0,
            qy: 0.0,
            qz: 0.0,
        };
        let unit = nearly.to_unit(Quaternion::UNIT_TOLERANCE).unwrap();
        assert!((unit.w - 1.0).abs() < 1e-12);
        let far = Quaternion {
            qw: 1.1,
            qx: 0.0,
            qy: 0.0,
            qz: 0.0,
        };
        assert!(matches!(
            far.to_unit(Quaternion::UNIT_TOLERANCE),
            Err(QuaternionError::NotUnit { .. })
        ));
        let nan = Quaternion {
            qw: f64::NAN,
            qx: 0.0,
            qy: 0.0,
            qz: 0.0,
        };
        assert_eq!(
            nan.to_unit(Quaternion::UNIT_TOLERANCE),
            Err(QuaternionError::NotFinite)
        );
    }

    #[test]
    fn camera_from_world_from_matrix_matches_isometry() {
        let world_from_camera = pose(0.5, 0.5, 1.5, -1.2, 0.4, 0.9);
        let camera_from_world = world_from_camera.inverse();
        let rebuilt = CameraFromWorld::from_matrix(
            camera_from_world.rotation_matrix(),
            camera_from_world.translation(),
        );
        let p = Point3::new(3.0, -1.0, 2.0);
        assert!(
            (rebuilt.point_in_camera(&p) - camera_from_world.point_in_camera(&p)).norm() < 1e-12
        );
    }
}
