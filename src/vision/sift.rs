//! SIFT keypoints and descriptors (OpenCV `features2d`), spread over the image like ORB's.
//!
//! The descriptors are OpenCV's, 128 values of 0-255 (`CV_8U`), stored as they are; RootSIFT is
//! taken when matching ([`super::matching`]). The contrast threshold is low (0.01 against
//! OpenCV's 0.04): rendered plaster and paint are low-contrast, and at 0.04 a 320x240 render of
//! a wall gives a few dozen keypoints.

use opencv::core::{Mat, Ptr};
use opencv::features2d::SIFT;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use super::VisionError;
use super::features::{Descriptors, FeatureKind, Features};
use super::orb::detect_describe_spread;

/// SIFT extraction settings (OpenCV `SIFT::create` parameters plus the grid).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiftConfig {
    /// At most this many keypoints per image.
    pub max_features: usize,
    /// Scale-space layers per octave.
    pub octave_layers: i32,
    /// Difference-of-Gaussians contrast threshold (OpenCV's default is 0.04).
    pub contrast_threshold: f64,
    /// Edge-response threshold (principal-curvature ratio).
    pub edge_threshold: f64,
    /// Blur of the first octave.
    pub sigma: f64,
    /// Grid over which keypoints are spread: columns x rows.
    pub grid_cols: u32,
    pub grid_rows: u32,
}

impl Default for SiftConfig {
    fn default() -> Self {
        Self {
            max_features: 2000,
            octave_layers: 3,
            contrast_threshold: 0.01,
            edge_threshold: 10.0,
            sigma: 1.6,
            grid_cols: 8,
            grid_rows: 6,
        }
    }
}

impl SiftConfig {
    /// A name that encodes the settings, e.g. `sift-n2000-l3-c0.01-e10-s1.6-g8x6`.
    pub fn name(&self) -> String {
        format!(
            "sift-n{}-l{}-c{}-e{}-s{}-g{}x{}",
            self.max_features,
            self.octave_layers,
            self.contrast_threshold,
            self.edge_threshold,
            self.sigma,
            self.grid_cols,
            self.grid_rows
        )
    }
}

impl SiftConfig {
    /// OpenCV's SIFT with these settings, all keypoints kept (the grid chooses), `CV_8U`
    /// descriptors.
    pub(super) fn opencv(&self) -> Result<Ptr<SIFT>, VisionError> {
        Ok(SIFT::create_with_descriptor_type(
            0,
            self.octave_layers,
            self.contrast_threshold,
            self.edge_threshold,
            self.sigma,
            opencv::core::CV_8U,
        )?)
    }
}

/// A grey image as an OpenCV matrix (a copy).
pub(super) fn gray_mat(gray: &image::GrayImage) -> Result<Mat, VisionError> {
    let (width, height) = gray.dimensions();
    Ok(
        Mat::new_rows_cols_with_data(height as i32, width as i32, gray.as_raw().as_slice())?
            .try_clone()?,
    )
}

/// Extracts SIFT features from a grey image.
pub fn extract_sift(gray: &image::GrayImage, config: &SiftConfig) -> Result<Features, VisionError> {
    let (width, height) = gray.dimensions();
    // SIFT describes a 16x16 cell neighbourhood; smaller images give nothing useful.
    if width < 32 || height < 32 {
        return Ok(Features::empty(FeatureKind::Sift));
    }
    let image = gray_mat(gray)?;
    let mut sift = config.opencv()?;
    let grid = (config.grid_cols, config.grid_rows);
    // One pass: SIFT's `compute` on given keypoints builds the whole scale space again, which
    // costs more than describing the detected keypoints that the grid then drops (measured on
    // an Institute photo: the same features, 20 % less time at 640x480).
    let (keypoints, descriptors) =
        detect_describe_spread::<128>(&mut sift, &image, config.max_features, grid)?;
    Ok(Features {
        keypoints,
        descriptors: Descriptors::Sift(descriptors),
    })
}
