//! The OpenCV adapter: ORB features, descriptor matching, PnP-RANSAC.
//!
//! Nothing opencv-typed leaves this module: callers pass and receive the project's own types
//! ([`image::GrayImage`], [`Keypoint`], [`Descriptor`], [`geometry`](crate::geometry) types).
//! Every OpenCV error becomes a [`VisionError`].

mod orb;
mod pnp;

pub use orb::{Descriptor, Features, Keypoint, OrbConfig, extract_orb};
pub use pnp::{PnpConfig, PnpSolution, PnpSolver, reprojection_errors, solve_pnp_ransac};

use opencv::core::{DMatch, Vector};
use opencv::features2d::{BFMatcher, DescriptorMatcherTraitConst};
use opencv::prelude::*;

/// An error from OpenCV, with its message.
#[derive(Debug, thiserror::Error)]
#[error("opencv: {0}")]
pub struct VisionError(pub String);

impl From<opencv::Error> for VisionError {
    fn from(e: opencv::Error) -> Self {
        Self(e.message)
    }
}

/// How descriptors are matched: brute-force Hamming k-nearest neighbours (k = 2) with Lowe's
/// ratio test, an absolute distance cap, and optionally a mutual (cross) check.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MatchConfig {
    /// Keep a match when best < ratio * second best.
    pub ratio: f32,
    /// Refuse matches farther than this many bits (of 256).
    pub max_distance: f32,
    /// Also require that the train descriptor's best match is the query descriptor.
    pub mutual: bool,
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self {
            ratio: 0.8,
            max_distance: 64.0,
            mutual: true,
        }
    }
}

/// A query-to-train descriptor match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    pub query: usize,
    pub train: usize,
    /// Hamming distance, bits.
    pub distance: f32,
}

fn descriptor_mat(descriptors: &[Descriptor]) -> Result<Mat, VisionError> {
    let flat: &[u8] = descriptors.as_flattened();
    let mat = Mat::new_rows_cols_with_data(descriptors.len() as i32, 32, flat)?;
    Ok(mat.try_clone()?)
}

/// Matches `query` descriptors against `train` descriptors (see [`MatchConfig`]).
pub fn match_descriptors(
    query: &[Descriptor],
    train: &[Descriptor],
    config: &MatchConfig,
) -> Result<Vec<Match>, VisionError> {
    if query.len() < 2 || train.len() < 2 {
        return Ok(Vec::new());
    }
    let query_mat = descriptor_mat(query)?;
    let train_mat = descriptor_mat(train)?;
    let matcher = BFMatcher::create(opencv::core::NORM_HAMMING, false)?;
    let mut knn: Vector<Vector<DMatch>> = Vector::new();
    matcher.knn_train_match_def(&query_mat, &train_mat, &mut knn, 2)?;
    let mut best_for_train: Vec<Option<(usize, f32)>> = vec![None; train.len()];
    let mut candidates = Vec::new();
    for pair in knn.iter() {
        if pair.is_empty() {
            continue;
        }
        let best = pair.get(0)?;
        if best.distance > config.max_distance {
            continue;
        }
        if pair.len() > 1 && best.distance >= config.ratio * pair.get(1)?.distance {
            continue;
        }
        let (q, t) = (best.query_idx as usize, best.train_idx as usize);
        candidates.push(Match {
            query: q,
            train: t,
            distance: best.distance,
        });
        if best_for_train[t].is_none_or(|(_, d)| best.distance < d) {
            best_for_train[t] = Some((q, best.distance));
        }
    }
    if config.mutual {
        // Keep only matches whose train descriptor has no better query among the candidates.
        candidates.retain(|m| best_for_train[m.train].is_some_and(|(q, _)| q == m.query));
    }
    Ok(candidates)
}

/// Converts an RGB buffer to grey (ITU-R BT.601 luma), the input ORB works on.
pub fn to_gray(rgb: &image::RgbImage) -> image::GrayImage {
    image::DynamicImage::ImageRgb8(rgb.clone()).into_luma8()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ratio_and_mutual_checks() {
        let mut train = Vec::new();
        let mut rng = crate::synthetic::Rng::new(3);
        for _ in 0..50 {
            let mut d = [0u8; 32];
            for b in d.iter_mut() {
                *b = rng.next_u64() as u8;
            }
            train.push(d);
        }
        // Queries: exact copies of train 5 and 9, and a copy of 5 with 3 bits flipped.
        let mut near = train[5];
        near[0] ^= 0b111;
        let query = vec![train[5], train[9], near];
        let matches = match_descriptors(&query, &train, &MatchConfig::default()).unwrap();
        let pairs: Vec<(usize, usize)> = matches.iter().map(|m| (m.query, m.train)).collect();
        assert!(pairs.contains(&(0, 5)));
        assert!(pairs.contains(&(1, 9)));
        // The near copy loses the mutual check to the exact copy.
        assert!(!pairs.contains(&(2, 5)));
        let no_mutual = MatchConfig {
            mutual: false,
            ..MatchConfig::default()
        };
        let matches = match_descriptors(&query, &train, &no_mutual).unwrap();
        assert_eq!(matches.len(), 3);
    }
}
