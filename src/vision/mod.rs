//! The OpenCV adapter: ORB and SIFT features, descriptor matching, PnP-RANSAC.
//!
//! Nothing opencv-typed leaves this module: callers pass and receive the project's own types
//! ([`image::GrayImage`], [`Keypoint`], [`Descriptor`], [`geometry`](crate::geometry) types).
//! Every OpenCV error becomes a [`VisionError`].

mod features;
mod matching;
mod orb;
mod pnp;
mod sift;
mod sift_native;

pub use features::{Descriptor, Descriptors, FeatureKind, Features, Keypoint, SiftDescriptor};
pub use matching::{
    Match, MatchConfig, MatchSet, PackedDescriptor, RootSift, SIFT_DIM, hamming, match_descriptors,
    match_packed, match_root_sift, match_sets, pack,
};
pub use orb::{OrbConfig, extract_orb};
pub use pnp::{
    PnpConfig, PnpSolution, PnpSolver, PnpStop,
    planar::{Distinct, Rival, planar_rival},
    refine::centre_covariance,
    reprojection_errors, solve_pnp_ranked, solve_pnp_ransac,
    support::{SupportShift, minority_shift},
};
pub use sift::{SiftConfig, extract_sift};
pub use sift_native::extract_sift_native;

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
