//! Pure, typed geometry shared by every stage: frames, poses, intrinsics.
//!
//! Frames, written down once:
//! - **world**: the IFC project's coordinates, metres, Z up;
//! - **camera**: OpenCV axes, +x right, +y down, +z forward (the optical axis);
//! - **image**: pixels, OpenCV convention, the centre of the top-left pixel is `(0, 0)`, `u` to the
//!   right, `v` down.
//!
//! A pose is [`WorldFromCamera`]: it takes `point_in_camera` to `point_in_world`; its position is
//! the camera centre in the world and its rotation takes camera-frame vectors to world-frame
//! vectors. PnP solvers return [`CameraFromWorld`]; [`CameraFromWorld::inverse`] is the one place
//! that turns one into the other.

mod camera;
pub mod mesh;
mod pose;
pub mod raycast;

pub use camera::{Intrinsics, IntrinsicsError};
pub use mesh::{Mesh, MeshError};
pub use pose::{
    CameraFromWorld, Quaternion, QuaternionError, WorldFromCamera, angle_between_deg,
    opencv_from_gl_camera,
};
pub use raycast::{RayCaster, Sight};

pub use nalgebra::{Point2, Point3, UnitQuaternion, Vector3};
