//! ORB keypoints and descriptors, distributed over the image.
//!
//! Building interiors are low-contrast (plaster, paint): with OpenCV's default FAST threshold
//! (20) ORB finds a few dozen keypoints on a rendered wall. [`OrbConfig`] lowers the threshold and
//! spreads the keypoints over a grid of cells, keeping the strongest per cell (the idea of
//! ORB-SLAM's per-cell extraction), so that matches cover the image and PnP is well conditioned.

use opencv::core::{KeyPoint, Mat, Vector};
use opencv::features2d::{ORB, ORB_ScoreType};
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use super::VisionError;
use super::features::{Descriptors, FeatureKind, Features, Keypoint};

/// ORB extraction settings (OpenCV `ORB::create` parameters plus the grid).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OrbConfig {
    /// At most this many keypoints per image.
    pub max_features: usize,
    /// Pyramid decimation ratio (> 1).
    pub scale_factor: f32,
    /// Pyramid levels.
    pub levels: i32,
    /// FAST threshold: low, for low-contrast interiors.
    pub fast_threshold: i32,
    /// Border without keypoints, and the descriptor patch size, pixels.
    pub patch_size: i32,
    /// Grid over which keypoints are spread: columns x rows.
    pub grid_cols: u32,
    pub grid_rows: u32,
    /// Contrast-limited adaptive histogram equalisation (CLAHE, 8x8 tiles) before ORB, with this
    /// clip limit; 0 turns it off. Evens out lighting between renders and photos.
    #[serde(default)]
    pub clahe_clip: f32,
}

impl Default for OrbConfig {
    fn default() -> Self {
        Self {
            max_features: 2000,
            scale_factor: 1.2,
            levels: 8,
            fast_threshold: 7,
            patch_size: 19,
            grid_cols: 8,
            grid_rows: 6,
            clahe_clip: 0.0,
        }
    }
}

impl OrbConfig {
    /// A name that encodes the settings, e.g. `orb-n2000-s1.2-l8-f7-p19-g8x6`.
    pub fn name(&self) -> String {
        let clahe = if self.clahe_clip > 0.0 {
            format!("-c{}", self.clahe_clip)
        } else {
            String::new()
        };
        format!(
            "orb-n{}-s{}-l{}-f{}-p{}-g{}x{}{clahe}",
            self.max_features,
            self.scale_factor,
            self.levels,
            self.fast_threshold,
            self.patch_size,
            self.grid_cols,
            self.grid_rows
        )
    }
}

/// Extracts ORB features from a grey image.
pub fn extract_orb(gray: &image::GrayImage, config: &OrbConfig) -> Result<Features, VisionError> {
    let (width, height) = gray.dimensions();
    if width < 2 * config.patch_size as u32 || height < 2 * config.patch_size as u32 {
        return Ok(Features::empty(FeatureKind::Orb));
    }
    let raw = Mat::new_rows_cols_with_data(height as i32, width as i32, gray.as_raw().as_slice())?;
    let image = if config.clahe_clip > 0.0 {
        let mut clahe =
            opencv::imgproc::create_clahe(config.clahe_clip as f64, opencv::core::Size::new(8, 8))?;
        let mut equalized = Mat::default();
        opencv::imgproc::CLAHETrait::apply(&mut clahe, &raw, &mut equalized)?;
        equalized
    } else {
        raw.try_clone()?
    };
    // Over-detect, then keep the strongest keypoints of each grid cell.
    let mut orb = ORB::create(
        (config.max_features * 3) as i32,
        config.scale_factor,
        config.levels,
        config.patch_size,
        0,
        2,
        ORB_ScoreType::HARRIS_SCORE,
        config.patch_size,
        config.fast_threshold,
    )?;
    let (keypoints, descriptors) = detect_spread_describe::<32>(
        &mut orb,
        &image,
        config.max_features,
        (config.grid_cols, config.grid_rows),
    )?;
    Ok(Features {
        keypoints,
        descriptors: Descriptors::Orb(descriptors),
    })
}

/// Detects keypoints with `detector` on `image`, keeps at most `max_features` of them spread
/// over a `cols x rows` grid ([`spread_over_grid`]), and describes those: keypoints and their
/// `N`-byte descriptors (`CV_8U` rows), index for index.
pub(super) fn detect_spread_describe<const N: usize>(
    detector: &mut impl opencv::features2d::Feature2DTrait,
    image: &Mat,
    max_features: usize,
    grid: (u32, u32),
) -> Result<(Vec<Keypoint>, Vec<[u8; N]>), VisionError> {
    let mut detected: Vector<KeyPoint> = Vector::new();
    detector.detect_def(image, &mut detected)?;
    spread_describe(detector, image, &detected, max_features, grid)
}

/// Keeps at most `max_features` of `detected` spread over a `cols x rows` grid
/// ([`spread_over_grid`]) and describes those with `describer` on `image`: keypoints and their
/// `N`-byte descriptors, index for index (the describer may drop some, as ORB does near the
/// sides).
pub(super) fn spread_describe<const N: usize>(
    describer: &mut impl opencv::features2d::Feature2DTrait,
    image: &Mat,
    detected: &Vector<KeyPoint>,
    max_features: usize,
    grid: (u32, u32),
) -> Result<(Vec<Keypoint>, Vec<[u8; N]>), VisionError> {
    let (width, height) = (image.cols().max(0) as u32, image.rows().max(0) as u32);
    let kept = spread_over_grid(detected, width, height, max_features, grid);
    let mut keypoints: Vector<KeyPoint> = kept
        .iter()
        .map(|&i| detected.get(i))
        .collect::<Result<_, _>>()?;
    let mut descriptors = Mat::default();
    describer.compute(image, &mut keypoints, &mut descriptors)?;
    Ok((
        keypoints.iter().map(|kp| Keypoint::from_cv(&kp)).collect(),
        descriptor_rows::<N>(&descriptors, 0..keypoints.len())?,
    ))
}

/// As [`detect_spread_describe`], but detecting and describing in one pass (one scale space
/// instead of two: SIFT's `compute` builds its Gaussian pyramid again), then keeping the spread
/// keypoints' descriptors. Cheaper when most detected keypoints are kept.
pub(super) fn detect_describe_spread<const N: usize>(
    detector: &mut impl opencv::features2d::Feature2DTrait,
    image: &Mat,
    max_features: usize,
    grid: (u32, u32),
) -> Result<(Vec<Keypoint>, Vec<[u8; N]>), VisionError> {
    let (width, height) = (image.cols().max(0) as u32, image.rows().max(0) as u32);
    let mut detected: Vector<KeyPoint> = Vector::new();
    let mut descriptors = Mat::default();
    detector.detect_and_compute(
        image,
        &Mat::default(),
        &mut detected,
        &mut descriptors,
        false,
    )?;
    let kept = spread_over_grid(&detected, width, height, max_features, grid);
    let keypoints = kept
        .iter()
        .map(|&i| detected.get(i).map(|kp| Keypoint::from_cv(&kp)))
        .collect::<Result<_, _>>()?;
    Ok((keypoints, descriptor_rows::<N>(&descriptors, kept)?))
}

/// The `rows` of a `CV_8U` descriptor matrix as arrays.
fn descriptor_rows<const N: usize>(
    descriptors: &Mat,
    rows: impl IntoIterator<Item = usize>,
) -> Result<Vec<[u8; N]>, VisionError> {
    let mut out = Vec::new();
    for i in rows {
        let row = descriptors.at_row::<u8>(i as i32)?;
        let mut descriptor = [0u8; N];
        descriptor.copy_from_slice(&row[..N]);
        out.push(descriptor);
    }
    Ok(out)
}

/// Keeps at most `max_features` keypoints, an equal share per cell of a `cols x rows` grid by
/// response, handing the share of sparse cells to the others: their indices in `detected`.
pub(super) fn spread_over_grid(
    detected: &Vector<KeyPoint>,
    width: u32,
    height: u32,
    max_features: usize,
    (cols, rows): (u32, u32),
) -> Vec<usize> {
    let (cols, rows) = (cols.max(1), rows.max(1));
    let mut buckets: Vec<Vec<(f32, usize)>> = vec![Vec::new(); (cols * rows) as usize];
    for (i, kp) in detected.iter().enumerate() {
        let pt = kp.pt();
        let col = ((pt.x / width as f32 * cols as f32).max(0.0) as u32).min(cols - 1);
        let row = ((pt.y / height as f32 * rows as f32).max(0.0) as u32).min(rows - 1);
        buckets[(row * cols + col) as usize].push((kp.response(), i));
    }
    for bucket in &mut buckets {
        bucket.sort_by(|a, b| b.0.total_cmp(&a.0));
    }
    // Round-robin by rank: every cell's best first, then every cell's second, ...
    let mut kept = Vec::with_capacity(max_features);
    let mut rank = 0;
    while kept.len() < max_features {
        let mut any = false;
        for bucket in &buckets {
            if let Some(&(_, i)) = bucket.get(rank) {
                any = true;
                kept.push(i);
                if kept.len() == max_features {
                    break;
                }
            }
        }
        if !any {
            break;
        }
        rank += 1;
    }
    kept
}
