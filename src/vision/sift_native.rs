//! SIFT keypoints from a scale space that starts at the image's own pixels.
//!
//! OpenCV 4.6's SIFT always doubles the image (bilinear) for its first octave, and cannot be
//! told not to: detection in that octave, four times the image's pixels, is most of its time.
//! A photo with at least twice the keyframes' focal length (any phone photo; the Institute
//! queries at 640x480 against 320x240 keyframes) already has those pixels. Described at twice
//! the keyframes' focal length without the doubling, its first octave sees the world at the
//! scale of the keyframes' doubled first octave, from real pixels instead of interpolated ones,
//! for the cost of one pass at the keyframes' resolution instead of two (the resampled photo,
//! then the photo again at its own resolution for guided re-matching).
//!
//! Detection follows OpenCV's SIFT step for step (Lowe 2004, and OpenCV's `sift.simd.hpp` for
//! the constants and conventions, so that keypoints and the stored keyframes' ones mean the same
//! thing): a Gaussian pyramid of `octave_layers + 3` images per octave (grey levels times 256 in
//! 16 bits, OpenCV's fixed-point scale since 4.7; see [`FIXPT_SCALE`]), differences of Gaussians, extrema over 26
//! neighbours, a quadratic fit for the sub-pixel position and scale (at most 5 steps), the
//! contrast and edge tests, and one keypoint per peak of a 36-bin orientation histogram within
//! 80 % of its highest. Descriptors are left to OpenCV's `compute`, which builds its pyramid from
//! the keypoints' octaves (0 and up here: no doubling), so they are computed exactly as the
//! keyframes' are. [`detect`] with `upsample` reproduces OpenCV's own detection (tested against
//! it), which is what makes the native mode trustworthy.

use image::GrayImage;
use nalgebra::{Matrix3, Vector3};
use opencv::core::{self, KeyPoint, Mat, Size, Vector};
use opencv::features2d::KeyPointsFilter;
use opencv::imgproc;
use opencv::prelude::*;
use rayon::prelude::*;

use super::VisionError;
use super::features::{Descriptors, FeatureKind, Features};
use super::orb::spread_describe;
use super::sift::{SiftConfig, gray_mat};

/// Blur the input image is assumed to have (pixels).
const INIT_SIGMA: f64 = 0.5;
/// Extrema closer than this to an image side are not keypoints.
const IMG_BORDER: usize = 5;
const MAX_INTERP_STEPS: usize = 5;
const ORI_HIST_BINS: usize = 36;
/// The orientation window's Gaussian, in keypoint scales, and its radius (3 of those).
const ORI_SIG_FCTR: f32 = 1.5;
const ORI_RADIUS: f32 = 3.0 * ORI_SIG_FCTR;
const ORI_PEAK_RATIO: f32 = 0.8;
/// Grey levels are kept times this in 16 bits (as OpenCV's SIFT keeps them since 4.7). OpenCV
/// 4.6 keeps 32-bit floats: with them this detection finds exactly its keypoints (225 of 225 on
/// the test's image, both ways, within 0.01 px); with 16 bits 221 of those, and 6 more extrema on
/// plateaus the rounding makes. Kept: it refined one Institute photo more without a prior and
/// cost the same (docs/benchmarks.md, section 0i).
const FIXPT_SCALE: f64 = 256.0;

/// The Gaussian and difference-of-Gaussians pyramids of one image.
struct ScaleSpace {
    /// `octaves * (layers + 3)` images, `CV_16U`.
    gauss: Vec<Mat>,
    /// `octaves * (layers + 2)` images, `CV_32F` (in [`FIXPT_SCALE`] units).
    dog: Vec<Mat>,
    layers: usize,
    octaves: usize,
}

impl ScaleSpace {
    fn build(image: &Mat, config: &SiftConfig, upsample: bool) -> Result<Self, VisionError> {
        let mut fixed = Mat::default();
        image.convert_to(&mut fixed, core::CV_16U, FIXPT_SCALE, 0.0)?;
        let sigma = config.sigma;
        let mut base = Mat::default();
        if upsample {
            let mut doubled = Mat::default();
            imgproc::resize(
                &fixed,
                &mut doubled,
                Size::new(fixed.cols() * 2, fixed.rows() * 2),
                0.0,
                0.0,
                imgproc::INTER_LINEAR_EXACT,
            )?;
            let diff = (sigma * sigma - 4.0 * INIT_SIGMA * INIT_SIGMA)
                .max(0.01)
                .sqrt();
            blur(&doubled, &mut base, diff)?;
        } else {
            let diff = (sigma * sigma - INIT_SIGMA * INIT_SIGMA).max(0.01).sqrt();
            blur(&fixed, &mut base, diff)?;
        }
        let layers = config.octave_layers.max(1) as usize;
        let smaller = base.cols().min(base.rows()).max(1) as f64;
        let octaves = ((smaller.log2() - 2.0).round() as i64 + upsample as i64).max(1) as usize;

        // Each layer's blur on top of the one before: sigma_i^2 = sigma_total^2 - sigma_prev^2.
        let k = 2f64.powf(1.0 / layers as f64);
        let step_sigma: Vec<f64> = (0..layers + 3)
            .map(|i| {
                if i == 0 {
                    sigma
                } else {
                    let prev = k.powi(i as i32 - 1) * sigma;
                    let total = prev * k;
                    (total * total - prev * prev).sqrt()
                }
            })
            .collect();
        let per = layers + 3;
        let mut gauss: Vec<Mat> = Vec::with_capacity(octaves * per);
        for o in 0..octaves {
            for (i, &s) in step_sigma.iter().enumerate() {
                let mut dst = Mat::default();
                if o == 0 && i == 0 {
                    dst = base.try_clone()?;
                } else if i == 0 {
                    // An octave starts from the previous one's image at twice its first sigma,
                    // every second pixel.
                    let src = &gauss[(o - 1) * per + layers];
                    imgproc::resize(
                        src,
                        &mut dst,
                        Size::new(src.cols() / 2, src.rows() / 2),
                        0.0,
                        0.0,
                        imgproc::INTER_NEAREST,
                    )?;
                } else {
                    blur(&gauss[o * per + i - 1], &mut dst, s)?;
                }
                gauss.push(dst);
            }
        }
        let dog = (0..octaves * (layers + 2))
            .into_par_iter()
            .map(|a| {
                let (o, i) = (a / (layers + 2), a % (layers + 2));
                let mut dst = Mat::default();
                core::subtract(
                    &gauss[o * per + i + 1],
                    &gauss[o * per + i],
                    &mut dst,
                    &core::no_array(),
                    core::CV_32F,
                )?;
                Ok(dst)
            })
            .collect::<Result<Vec<Mat>, opencv::Error>>()?;
        Ok(Self {
            gauss,
            dog,
            layers,
            octaves,
        })
    }

    fn dog_at(&self, octave: usize, layer: usize) -> Result<Plane<'_, f32>, VisionError> {
        Plane::of(&self.dog[octave * (self.layers + 2) + layer])
    }

    fn gauss_at(&self, octave: usize, layer: usize) -> Result<Plane<'_, u16>, VisionError> {
        Plane::of(&self.gauss[octave * (self.layers + 3) + layer])
    }
}

/// OpenCV's Gaussian blur with the kernel size it picks for `sigma`, reflecting at the sides
/// (SIFT's own calls).
fn blur(src: &Mat, dst: &mut Mat, sigma: f64) -> Result<(), opencv::Error> {
    imgproc::gaussian_blur(
        src,
        dst,
        Size::new(0, 0),
        sigma,
        sigma,
        core::BORDER_DEFAULT,
    )
}

/// A continuous single-channel image as a slice.
#[derive(Clone, Copy)]
struct Plane<'a, T> {
    data: &'a [T],
    cols: usize,
    rows: usize,
}

impl<'a, T: opencv::core::DataType + Copy> Plane<'a, T> {
    fn of(mat: &'a Mat) -> Result<Self, VisionError> {
        Ok(Self {
            data: mat.data_typed::<T>()?,
            cols: mat.cols().max(0) as usize,
            rows: mat.rows().max(0) as usize,
        })
    }

    #[inline]
    fn at(&self, r: usize, c: usize) -> T {
        self.data[r * self.cols + c]
    }
}

/// A keypoint as detection finds it, in the pyramid's base pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Detected {
    x: f32,
    y: f32,
    size: f32,
    angle: f32,
    response: f32,
    /// OpenCV's packing: octave + (layer << 8) + (round((sub-layer + 0.5) * 255) << 16).
    octave: i32,
}

/// SIFT keypoints of the grey `image` as OpenCV's `SIFT::detect` finds them with `upsample`
/// (its only mode), or from a scale space whose first octave is the image itself without it; in
/// the image's pixels either way, unsorted, with duplicates.
fn detect(image: &Mat, config: &SiftConfig, upsample: bool) -> Result<Vec<Detected>, VisionError> {
    let space = ScaleSpace::build(image, config, upsample)?;
    let layers = space.layers;
    let threshold =
        (0.5 * config.contrast_threshold / layers as f64 * 255.0 * FIXPT_SCALE).floor() as f32;
    // Rows of every (octave, layer) in bands of 16, scanned in parallel.
    let mut bands = Vec::new();
    for o in 0..space.octaves {
        let rows = space.dog[o * (layers + 2)].rows().max(0) as usize;
        if rows <= 2 * IMG_BORDER {
            continue;
        }
        for i in 1..=layers {
            let mut r = IMG_BORDER;
            while r < rows - IMG_BORDER {
                let end = (r + 16).min(rows - IMG_BORDER);
                bands.push((o, i, r, end));
                r = end;
            }
        }
    }
    let found = bands
        .into_par_iter()
        .map(|(o, i, start, end)| {
            let mut out = Vec::new();
            let curr = space.dog_at(o, i)?;
            let prev = space.dog_at(o, i - 1)?;
            let next = space.dog_at(o, i + 1)?;
            if curr.cols <= 2 * IMG_BORDER {
                return Ok(out);
            }
            for r in start..end {
                for c in IMG_BORDER..curr.cols - IMG_BORDER {
                    let val = curr.at(r, c);
                    if val.abs() > threshold && is_extremum(val, [&prev, &curr, &next], r, c) {
                        refine_and_orient(&space, config, o, i, r, c, &mut out)?;
                    }
                }
            }
            Ok(out)
        })
        .collect::<Result<Vec<Vec<Detected>>, VisionError>>()?;
    let mut keypoints: Vec<Detected> = found.into_iter().flatten().collect();
    if upsample {
        // Back to the input's pixels, octave numbers one lower (the doubled image is -1).
        for kp in &mut keypoints {
            kp.x *= 0.5;
            kp.y *= 0.5;
            kp.size *= 0.5;
            kp.octave = (kp.octave & !255) | ((kp.octave - 1) & 255);
        }
    }
    Ok(keypoints)
}

/// Whether `val` at (r, c) of the middle plane is at least (or, negative, at most) all of its
/// 26 neighbours in space and scale.
#[inline]
fn is_extremum(val: f32, planes: [&Plane<'_, f32>; 3], r: usize, c: usize) -> bool {
    let positive = val > 0.0;
    // The same scale first: most pixels fail against their own plane's neighbours.
    let [prev, curr, next] = planes;
    for plane in [curr, prev, next] {
        for rr in r - 1..=r + 1 {
            let row = &plane.data[rr * plane.cols + c - 1..rr * plane.cols + c + 2];
            for &v in row {
                if (positive && val < v) || (!positive && val > v) {
                    return false;
                }
            }
        }
    }
    true
}

/// The quadratic fit of an extremum found at (r, c) of `octave`'s DoG `layer`, its contrast
/// and edge tests, and a keypoint per dominant orientation pushed to `out`.
fn refine_and_orient(
    space: &ScaleSpace,
    config: &SiftConfig,
    octave: usize,
    layer: usize,
    r: usize,
    c: usize,
    out: &mut Vec<Detected>,
) -> Result<(), VisionError> {
    let Some(fit) = fit_extremum(space, config, octave, layer, r, c)? else {
        return Ok(());
    };
    let scale_in_octave = fit.size * 0.5 / (1 << octave) as f32;
    let gauss = space.gauss_at(octave, fit.layer)?;
    let radius = (ORI_RADIUS * scale_in_octave).round_ties_even() as i64;
    let hist = orientation_histogram(
        &gauss,
        fit.r as i64,
        fit.c as i64,
        radius,
        ORI_SIG_FCTR * scale_in_octave,
    );
    let max = hist.iter().copied().fold(f32::MIN, f32::max);
    let threshold = max * ORI_PEAK_RATIO;
    let n = ORI_HIST_BINS;
    for j in 0..n {
        let l = if j > 0 { j - 1 } else { n - 1 };
        let r2 = if j < n - 1 { j + 1 } else { 0 };
        if hist[j] > hist[l] && hist[j] > hist[r2] && hist[j] >= threshold {
            let mut bin =
                j as f32 + 0.5 * (hist[l] - hist[r2]) / (hist[l] - 2.0 * hist[j] + hist[r2]);
            if bin < 0.0 {
                bin += n as f32;
            } else if bin >= n as f32 {
                bin -= n as f32;
            }
            let mut angle = 360.0 - (360.0 / n as f32) * bin;
            if (angle - 360.0).abs() < f32::EPSILON {
                angle = 0.0;
            }
            out.push(Detected {
                angle,
                ..fit.keypoint
            });
        }
    }
    Ok(())
}

struct Fit {
    keypoint: Detected,
    /// Where the fit ended, in the octave's pixels and layers.
    r: usize,
    c: usize,
    layer: usize,
    size: f32,
}

/// Lowe's quadratic fit of the DoG around (r, c, layer), moved to the neighbouring sample while
/// the offset exceeds half a sample; `None` when it leaves the octave, does not converge, or
/// fails the contrast or edge tests.
fn fit_extremum(
    space: &ScaleSpace,
    config: &SiftConfig,
    octave: usize,
    layer: usize,
    r: usize,
    c: usize,
) -> Result<Option<Fit>, VisionError> {
    let layers = space.layers;
    let img_scale = 1.0 / (255.0 * FIXPT_SCALE as f32);
    let deriv = img_scale * 0.5;
    let second = img_scale;
    let cross = img_scale * 0.25;
    let (mut r, mut c, mut layer) = (r as i64, c as i64, layer as i64);
    let mut offset = Vector3::zeros();
    let mut converged = false;
    for _ in 0..MAX_INTERP_STEPS {
        let (img, prev, next) = (
            space.dog_at(octave, layer as usize)?,
            space.dog_at(octave, layer as usize - 1)?,
            space.dog_at(octave, layer as usize + 1)?,
        );
        let (ru, cu) = (r as usize, c as usize);
        let gradient = Vector3::new(
            (img.at(ru, cu + 1) - img.at(ru, cu - 1)) * deriv,
            (img.at(ru + 1, cu) - img.at(ru - 1, cu)) * deriv,
            (next.at(ru, cu) - prev.at(ru, cu)) * deriv,
        );
        let v2 = img.at(ru, cu) * 2.0;
        let dxx = (img.at(ru, cu + 1) + img.at(ru, cu - 1) - v2) * second;
        let dyy = (img.at(ru + 1, cu) + img.at(ru - 1, cu) - v2) * second;
        let dss = (next.at(ru, cu) + prev.at(ru, cu) - v2) * second;
        let dxy = (img.at(ru + 1, cu + 1) - img.at(ru + 1, cu - 1) - img.at(ru - 1, cu + 1)
            + img.at(ru - 1, cu - 1))
            * cross;
        let dxs = (next.at(ru, cu + 1) - next.at(ru, cu - 1) - prev.at(ru, cu + 1)
            + prev.at(ru, cu - 1))
            * cross;
        let dys = (next.at(ru + 1, cu) - next.at(ru - 1, cu) - prev.at(ru + 1, cu)
            + prev.at(ru - 1, cu))
            * cross;
        let hessian = Matrix3::new(dxx, dxy, dxs, dxy, dyy, dys, dxs, dys, dss);
        let Some(solved) = hessian.lu().solve(&gradient) else {
            return Ok(None);
        };
        offset = -solved;
        if offset.iter().all(|v| v.abs() < 0.5) {
            converged = true;
            break;
        }
        if offset
            .iter()
            .any(|v| !v.is_finite() || v.abs() > (i32::MAX / 3) as f32)
        {
            return Ok(None);
        }
        c += offset[0].round_ties_even() as i64;
        r += offset[1].round_ties_even() as i64;
        layer += offset[2].round_ties_even() as i64;
        let border = IMG_BORDER as i64;
        if layer < 1
            || layer > layers as i64
            || c < border
            || c >= img.cols as i64 - border
            || r < border
            || r >= img.rows as i64 - border
        {
            return Ok(None);
        }
    }
    if !converged {
        return Ok(None);
    }
    let (ru, cu, lu) = (r as usize, c as usize, layer as usize);
    let (img, prev, next) = (
        space.dog_at(octave, lu)?,
        space.dog_at(octave, lu - 1)?,
        space.dog_at(octave, lu + 1)?,
    );
    let gradient = Vector3::new(
        (img.at(ru, cu + 1) - img.at(ru, cu - 1)) * deriv,
        (img.at(ru + 1, cu) - img.at(ru - 1, cu)) * deriv,
        (next.at(ru, cu) - prev.at(ru, cu)) * deriv,
    );
    let contrast = img.at(ru, cu) * img_scale + gradient.dot(&offset) * 0.5;
    if (contrast.abs() * layers as f32) < config.contrast_threshold as f32 {
        return Ok(None);
    }
    // Edges: the ratio of the principal curvatures from the spatial Hessian's trace and det.
    let v2 = img.at(ru, cu) * 2.0;
    let dxx = (img.at(ru, cu + 1) + img.at(ru, cu - 1) - v2) * second;
    let dyy = (img.at(ru + 1, cu) + img.at(ru - 1, cu) - v2) * second;
    let dxy = (img.at(ru + 1, cu + 1) - img.at(ru + 1, cu - 1) - img.at(ru - 1, cu + 1)
        + img.at(ru - 1, cu - 1))
        * cross;
    let (trace, det) = (dxx + dyy, dxx * dyy - dxy * dxy);
    let edge = config.edge_threshold as f32;
    if det <= 0.0 || trace * trace * edge >= (edge + 1.0) * (edge + 1.0) * det {
        return Ok(None);
    }
    let octave_scale = (1 << octave) as f32;
    let size = config.sigma as f32
        * 2f32.powf((layer as f32 + offset[2]) / layers as f32)
        * octave_scale
        * 2.0;
    let packed = octave as i32
        + ((layer as i32) << 8)
        + (((offset[2] + 0.5) * 255.0).round_ties_even() as i32) * (1 << 16);
    Ok(Some(Fit {
        keypoint: Detected {
            x: (c as f32 + offset[0]) * octave_scale,
            y: (r as f32 + offset[1]) * octave_scale,
            size,
            angle: 0.0,
            response: contrast.abs(),
            octave: packed,
        },
        r: ru,
        c: cu,
        layer: lu,
        size,
    }))
}

/// The gradient orientation histogram (36 bins of 10 degrees, weighted by magnitude and a
/// Gaussian of `sigma`) within `radius` of (r, c), smoothed with [1 4 6 4 1] / 16.
fn orientation_histogram(
    img: &Plane<'_, u16>,
    r: i64,
    c: i64,
    radius: i64,
    sigma: f32,
) -> [f32; ORI_HIST_BINS] {
    let n = ORI_HIST_BINS;
    let mut raw = [0f32; ORI_HIST_BINS];
    let exp_scale = -1.0 / (2.0 * sigma * sigma);
    let (rows, cols) = (img.rows as i64, img.cols as i64);
    for i in -radius..=radius {
        let y = r + i;
        if y <= 0 || y >= rows - 1 {
            continue;
        }
        for j in -radius..=radius {
            let x = c + j;
            if x <= 0 || x >= cols - 1 {
                continue;
            }
            let (yu, xu) = (y as usize, x as usize);
            let dx = img.at(yu, xu + 1) as f32 - img.at(yu, xu - 1) as f32;
            let dy = img.at(yu - 1, xu) as f32 - img.at(yu + 1, xu) as f32;
            let weight = (((i * i + j * j) as f32) * exp_scale).exp();
            let mut degrees = dy.atan2(dx).to_degrees();
            if degrees < 0.0 {
                degrees += 360.0;
            }
            let mut bin = ((n as f32 / 360.0) * degrees).round_ties_even() as i64;
            if bin >= n as i64 {
                bin -= n as i64;
            }
            if bin < 0 {
                bin += n as i64;
            }
            raw[bin as usize] += weight * (dx * dx + dy * dy).sqrt();
        }
    }
    let mut hist = [0f32; ORI_HIST_BINS];
    for (i, h) in hist.iter_mut().enumerate() {
        let at = |d: i64| raw[((i as i64 + d).rem_euclid(n as i64)) as usize];
        *h = (at(-2) + at(2)) * (1.0 / 16.0)
            + (at(-1) + at(1)) * (4.0 / 16.0)
            + at(0) * (6.0 / 16.0);
    }
    hist
}

fn to_cv(keypoints: &[Detected]) -> Result<Vector<KeyPoint>, VisionError> {
    keypoints
        .iter()
        .map(|k| {
            KeyPoint::new_coords(k.x, k.y, k.size, k.angle, k.response, k.octave, -1)
                .map_err(VisionError::from)
        })
        .collect()
}

/// SIFT features of `gray` (at most `config.max_features`, spread over its grid) from a scale
/// space whose first octave is the image itself: keypoints detected here, descriptors by
/// OpenCV from the same octaves. In `gray`'s pixels; what one of OpenCV's keypoints at
/// octave -1 of an image half this size describes, one at octave 0 here describes.
pub fn extract_sift_native(gray: &GrayImage, config: &SiftConfig) -> Result<Features, VisionError> {
    let (width, height) = gray.dimensions();
    if width < 32 || height < 32 {
        return Ok(Features::empty(FeatureKind::Sift));
    }
    let image = gray_mat(gray)?;
    let mut detected = to_cv(&detect(&image, config, false)?)?;
    KeyPointsFilter::remove_duplicated_sorted(&mut detected)?;
    let (keypoints, descriptors) = spread_describe::<128>(
        &mut config.opencv()?,
        &image,
        &detected,
        config.max_features,
        (config.grid_cols, config.grid_rows),
    )?;
    Ok(Features {
        keypoints,
        descriptors: Descriptors::Sift(descriptors),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A seeded image of blurred blobs and edges: texture at several scales.
    fn textured(width: u32, height: u32, seed: u64) -> GrayImage {
        let mut state = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 33) as f64) / (1u64 << 31) as f64
        };
        let blobs: Vec<(f64, f64, f64, f64)> = (0..(width * height / 100))
            .map(|_| {
                (
                    next() * width as f64,
                    next() * height as f64,
                    1.5 + next() * 6.0,
                    next() * 2.0 - 1.0,
                )
            })
            .collect();
        GrayImage::from_fn(width, height, |x, y| {
            let mut v = 128.0;
            for &(bx, by, s, a) in &blobs {
                let d2 = (x as f64 - bx).powi(2) + (y as f64 - by).powi(2);
                v += 90.0 * a * (-d2 / (2.0 * s * s)).exp();
            }
            image::Luma([v.clamp(0.0, 255.0) as u8])
        })
    }

    /// With the doubled first octave, detection here finds OpenCV's own keypoints: the same
    /// place, size and orientation for nearly all of them, both ways. (The few others are the
    /// 16-bit rounding's: a tenth of a pixel, a second orientation peak, a plateau's extremum;
    /// measured 221 of OpenCV's 225 and 227 of our 233 on this image, see [`FIXPT_SCALE`].)
    #[test]
    fn upsampled_detection_reproduces_opencv() {
        let gray = textured(240, 180, 7);
        let config = SiftConfig::default();
        let image = gray_mat(&gray).unwrap();
        let ours = detect(&image, &config, true).unwrap();
        let mut sift = config.opencv().unwrap();
        let mut theirs: Vector<KeyPoint> = Vector::new();
        sift.detect(&image, &mut theirs, &core::no_array()).unwrap();
        assert!(theirs.len() > 100, "{} OpenCV keypoints", theirs.len());
        let same = |a: &Detected, b: &KeyPoint| {
            let angle = (a.angle - b.angle()).abs();
            (a.x - b.pt().x).abs() < 0.15
                && (a.y - b.pt().y).abs() < 0.15
                && (a.size / b.size() - 1.0).abs() < 0.03
                && angle.min(360.0 - angle) < 2.0
                && (a.octave & 0xffff) == (b.octave() & 0xffff)
        };
        let found = theirs
            .iter()
            .filter(|b| ours.iter().any(|a| same(a, b)))
            .count();
        let ours_found = ours
            .iter()
            .filter(|a| theirs.iter().any(|b| same(a, &b)))
            .count();
        let share = found as f64 / theirs.len() as f64;
        let ours_share = ours_found as f64 / ours.len() as f64;
        assert!(
            share >= 0.93 && ours_share >= 0.93,
            "{found} of OpenCV's {} found, {ours_found} of ours {} in OpenCV's",
            theirs.len(),
            ours.len()
        );
    }

    /// Natively at twice the resolution, the keypoints are OpenCV's on the half-size image at
    /// the same places in the world (twice the pixel coordinates and sizes), described so
    /// that they match.
    #[test]
    fn native_features_at_twice_the_resolution_match_opencvs_at_half() {
        let fine = textured(480, 360, 11);
        let coarse =
            image::imageops::resize(&fine, 240, 180, image::imageops::FilterType::Triangle);
        let config = SiftConfig::default();
        let native = extract_sift_native(&fine, &config).unwrap();
        let reference = super::super::extract_sift(&coarse, &config).unwrap();
        assert!(native.len() > 100 && reference.len() > 100);
        let (Descriptors::Sift(a), Descriptors::Sift(b)) =
            (&native.descriptors, &reference.descriptors)
        else {
            unreachable!()
        };
        // Each reference keypoint's nearest native descriptor lies at its place (2 px of the
        // fine image) for most of those that have a native keypoint there.
        let mut placed = 0;
        let mut agreeing = 0;
        for (j, kb) in reference.keypoints.iter().enumerate() {
            let [ub, vb] = kb.uv_in_image;
            let near = native.keypoints.iter().any(|ka| {
                let [ua, va] = ka.uv_in_image;
                (ua - (2.0 * ub + 0.5)).hypot(va - (2.0 * vb + 0.5)) < 2.0
            });
            if !near {
                continue;
            }
            placed += 1;
            let best = (0..a.len())
                .min_by_key(|&i| {
                    a[i].iter()
                        .zip(&b[j])
                        .map(|(&x, &y)| (x as i32 - y as i32).pow(2))
                        .sum::<i32>()
                })
                .unwrap();
            let [ua, va] = native.keypoints[best].uv_in_image;
            if (ua - (2.0 * ub + 0.5)).hypot(va - (2.0 * vb + 0.5)) < 2.0 {
                agreeing += 1;
            }
        }
        assert!(
            placed > 50,
            "{placed} reference keypoints with a native one at their place"
        );
        assert!(
            agreeing as f64 >= 0.7 * placed as f64,
            "{agreeing} of {placed} nearest descriptors at the same place"
        );
    }
}
