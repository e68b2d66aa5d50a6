//! The OpenCV adapter: ORB features, descriptor matching, PnP-RANSAC.
//!
//! Nothing opencv-typed leaves this module: callers pass and receive the project's own types
//! ([`image::GrayImage`], [`Keypoint`], [`Descriptor`], [`geometry`](crate::geometry) types).
//! Every OpenCV error becomes a [`VisionError`].

mod matching;
mod orb;
mod pnp;

pub use matching::{Match, MatchConfig, PackedDescriptor, match_descriptors, match_packed, pack};
pub use orb::{Descriptor, Features, Keypoint, OrbConfig, extract_orb};
pub use pnp::{PnpConfig, PnpSolution, PnpSolver, reprojection_errors, solve_pnp_ransac};

/// An error from OpenCV, with its message.
#[derive(Debug, thiserror::Error)]
#[error("opencv: {0}")]
pub struct VisionError(pub String);

impl From<opencv::Error> for VisionError {
    fn from(e: opencv::Error) -> Self {
        Self(e.message)
    }
}

/// Converts an RGB buffer to grey (ITU-R BT.601 luma), the input ORB works on.
pub fn to_gray(rgb: &image::RgbImage) -> image::GrayImage {
    image::DynamicImage::ImageRgb8(rgb.clone()).into_luma8()
}
