//! SIFT keypoints from a scale space that starts at the image's own pixels.
//!
//! OpenCV 4.6's SIFT always doubles the image (bilinear) for its first octave, and cannot be
//! told not to: detection in that octave, four times the image's pixels, is most of its time.
//! A photo with at least twice the keyframes' focal length (any phone photo; the Institute
//! queries at 640x480 against 320x240 keyframes) already has those pixels. Described at twice
//! the keyframes' focal length without the doubling, its first octave sees the world at the
//! scale of the keyframes' doubled first octave, from real pixels instead of interpolated ones,
//! for the cost of one pass at the keyframes' resolution instead of two (the resampled photo,
//! then the photo again at its own resolution for guided re-matching). The service describes
//! photos at 1.5 times the keyframes' focal length by default (`sift_native_scale`): a third
//! of an octave coarser than that, at 0.56 times the pixels, for as many refined photos on the
//! Institute and the Duplex (docs/benchmarks.md 0o).
//!
//! Detection follows OpenCV's SIFT step for step (Lowe 2004, and OpenCV's `sift.simd.hpp` for
//! the constants and conventions, so that keypoints and the stored keyframes' ones mean the same
//! thing): a Gaussian pyramid of `octave_layers + 3` images per octave (grey levels times 256 in
//! 16 bits, OpenCV's fixed-point scale since 4.7; see [`FIXPT_SCALE`]), differences of Gaussians, extrema over 26
//! neighbours, a quadratic fit for the sub-pixel position and scale (at most 5 steps), the
//! contrast and edge tests, and one keypoint per peak of a 36-bin orientation histogram within
//! 80 % of its highest. Descriptors are computed here too, from the same scale space, as
//! OpenCV 4.6's `compute` computes them for keypoints of those octaves and layers (the keyframes'
//! descriptors are OpenCV's: tested equal but for the 16-bit rounding). OpenCV's `compute` would
//! build the whole pyramid again (it was half of this stage's time). [`detect`] with `upsample`
//! reproduces OpenCV's own detection (tested against it), which is what makes the native mode
//! trustworthy. Orientation histograms and descriptors sample gradient maps computed once per
//! layer, with the polynomial atan2 that OpenCV's SIFT uses ([`fast_atan2_deg`]).

use image::GrayImage;
use nalgebra::{Matrix3, Vector3};
use opencv::core::{self, KeyPoint, Mat, Size, Vector};
use opencv::features2d::KeyPointsFilter;
use opencv::imgproc;
use opencv::prelude::*;
use rayon::prelude::*;

use super::VisionError;
use super::features::{Descriptors, FeatureKind, Features, Keypoint};
use super::orb::spread_over_grid;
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

/// The difference-of-Gaussians pyramid of one image, and the gradients of the Gaussian
/// pyramid's layers that keypoints are found in (`octaves * (layers + 3)` Gaussian images are
/// made, in 16 bits, and dropped once those are taken).
struct ScaleSpace {
    /// `octaves * (layers + 2)` images, `CV_32F` (in [`FIXPT_SCALE`] units).
    dog: Vec<Mat>,
    /// `octaves * layers`: the gradients of Gaussian layers 1 to `layers` of each octave, the
    /// layers keypoints are found in (orientation histograms and descriptors sample them).
    gradients: Vec<Gradients>,
    layers: usize,
    octaves: usize,
}

/// The gradient of a Gaussian image at each pixel inside its one-pixel border, by central
/// differences as SIFT takes it (dx to the right, dy upwards): magnitude and angle in degrees
/// in [0, 360) ([`fast_atan2_deg`]). Zero on the border, which no window samples.
struct Gradients {
    magnitude: Vec<f32>,
    degrees: Vec<f32>,
    cols: usize,
    rows: usize,
}

impl Gradients {
    fn of(img: &Plane<'_, u16>) -> Self {
        let (cols, rows) = (img.cols, img.rows);
        let mut magnitude = vec![0f32; cols * rows];
        let mut degrees = vec![0f32; cols * rows];
        if cols >= 3 && rows >= 3 {
            for r in 1..rows - 1 {
                let row = &img.data[r * cols..(r + 1) * cols];
                let above = &img.data[(r - 1) * cols..r * cols];
                let below = &img.data[(r + 1) * cols..(r + 2) * cols];
                let mag = &mut magnitude[r * cols + 1..(r + 1) * cols - 1];
                let deg = &mut degrees[r * cols + 1..(r + 1) * cols - 1];
                for (k, (m, d)) in mag.iter_mut().zip(deg.iter_mut()).enumerate() {
                    let dx = row[k + 2] as f32 - row[k] as f32;
                    let dy = above[k + 1] as f32 - below[k + 1] as f32;
                    *m = (dx * dx + dy * dy).sqrt();
                    *d = fast_atan2_deg(dy, dx);
                }
            }
        }
        Self {
            magnitude,
            degrees,
            cols,
            rows,
        }
    }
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
        let gradients = (0..octaves * layers)
            .into_par_iter()
            .map(|a| {
                Ok(Gradients::of(&Plane::of(
                    &gauss[(a / layers) * per + a % layers + 1],
                )?))
            })
            .collect::<Result<Vec<Gradients>, VisionError>>()?;
        Ok(Self {
            dog,
            gradients,
            layers,
            octaves,
        })
    }

    fn dog_at(&self, octave: usize, layer: usize) -> Result<Plane<'_, f32>, VisionError> {
        Plane::of(&self.dog[octave * (self.layers + 2) + layer])
    }

    /// The gradients of Gaussian `layer` (1 to `layers`) of `octave`.
    fn gradients_at(&self, octave: usize, layer: usize) -> Result<&Gradients, VisionError> {
        if layer == 0 || layer > self.layers || octave >= self.octaves {
            return Err(VisionError(format!(
                "no gradients for octave {octave} layer {layer}"
            )));
        }
        Ok(&self.gradients[octave * self.layers + layer - 1])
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
#[cfg(test)]
fn detect(image: &Mat, config: &SiftConfig, upsample: bool) -> Result<Vec<Detected>, VisionError> {
    detect_in(
        &ScaleSpace::build(image, config, upsample)?,
        config,
        upsample,
    )
}

/// [`detect`] in a scale space already built (with `upsample` as it was built).
fn detect_in(
    space: &ScaleSpace,
    config: &SiftConfig,
    upsample: bool,
) -> Result<Vec<Detected>, VisionError> {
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
            let cols = curr.cols;
            let (mut highest, mut lowest) = (vec![0f32; cols], vec![0f32; cols]);
            for r in start..end {
                // The 3 x 3 x 3 neighbourhood's extremes: per column over the three rows of
                // the three planes, then over three columns (branch-free, so vectorised). A
                // pixel is an extremum when it is its neighbourhood's extreme (it is in it).
                column_extremes([&prev, &curr, &next], r, &mut highest, &mut lowest);
                let row = &curr.data[r * cols..(r + 1) * cols];
                for (c, &val) in row
                    .iter()
                    .enumerate()
                    .take(cols - IMG_BORDER)
                    .skip(IMG_BORDER)
                {
                    if is_neighbourhood_extreme(val, &highest, &lowest, c, threshold) {
                        debug_assert!(is_extremum(val, [&prev, &curr, &next], r, c));
                        refine_and_orient(space, config, o, i, r, c, &mut out)?;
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

/// The highest and lowest value of each column over rows r - 1 to r + 1 of the three
/// `planes`.
fn column_extremes(
    planes: [&Plane<'_, f32>; 3],
    r: usize,
    highest: &mut [f32],
    lowest: &mut [f32],
) {
    let cols = planes[1].cols;
    let first = &planes[0].data[(r - 1) * cols..r * cols];
    highest.copy_from_slice(first);
    lowest.copy_from_slice(first);
    for (k, plane) in planes.iter().enumerate() {
        for rr in r - 1..=r + 1 {
            if k == 0 && rr == r - 1 {
                continue;
            }
            let row = &plane.data[rr * cols..(rr + 1) * cols];
            for ((h, l), &v) in highest.iter_mut().zip(lowest.iter_mut()).zip(row) {
                *h = if v > *h { v } else { *h };
                *l = if v < *l { v } else { *l };
            }
        }
    }
}

/// Whether `val`, at column `c` of the row whose [`column_extremes`] are `highest` and
/// `lowest`, is beyond `threshold` in magnitude and the highest (positive) or lowest (negative)
/// value of its 3 x 3 x 3 neighbourhood, itself included: [`is_extremum`] from the row's
/// extremes.
#[inline]
fn is_neighbourhood_extreme(
    val: f32,
    highest: &[f32],
    lowest: &[f32],
    c: usize,
    threshold: f32,
) -> bool {
    let hi = highest[c - 1].max(highest[c]).max(highest[c + 1]);
    let lo = lowest[c - 1].min(lowest[c]).min(lowest[c + 1]);
    (val > threshold && val >= hi) || (val < -threshold && val <= lo)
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
    let gradients = space.gradients_at(octave, fit.layer)?;
    let radius = (ORI_RADIUS * scale_in_octave).round_ties_even() as i64;
    let hist = orientation_histogram(
        gradients,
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
/// Gaussian of `sigma`) within `radius` of (r, c), smoothed with [1 4 6 4 1] / 16. The
/// Gaussian is separable (a row's weight times a column's), and the angle is [`fast_atan2_deg`],
/// the polynomial OpenCV's SIFT uses here too.
fn orientation_histogram(
    gradients: &Gradients,
    r: i64,
    c: i64,
    radius: i64,
    sigma: f32,
) -> [f32; ORI_HIST_BINS] {
    let n = ORI_HIST_BINS;
    let mut raw = [0f32; ORI_HIST_BINS];
    let exp_scale = -1.0 / (2.0 * sigma * sigma);
    let (rows, cols) = (gradients.rows as i64, gradients.cols as i64);
    let weights: Vec<f32> = (-radius..=radius)
        .map(|d| ((d * d) as f32 * exp_scale).exp())
        .collect();
    // Columns inside the image's inner part (x in 1..cols-1), as one run per row.
    let (x0, x1) = ((c - radius).max(1), (c + radius).min(cols - 2));
    if x0 > x1 {
        return raw;
    }
    let bins_per_degree = n as f32 / 360.0;
    let wx = &weights[(x0 - c + radius) as usize..=(x1 - c + radius) as usize];
    for i in -radius..=radius {
        let y = r + i;
        if y <= 0 || y >= rows - 1 {
            continue;
        }
        let wy = weights[(i + radius) as usize];
        let at = y as usize * gradients.cols;
        let span = at + x0 as usize..=at + x1 as usize;
        let (mag, deg) = (&gradients.magnitude[span.clone()], &gradients.degrees[span]);
        for ((&m, &d), &w) in mag.iter().zip(deg).zip(wx) {
            // Non-negative: rounding by truncation (a tie is the only difference from
            // round-half-even, and the baseline x86-64 target has no rounding instruction).
            let mut bin = (bins_per_degree * d + 0.5) as usize;
            if bin >= n {
                bin -= n;
            }
            raw[bin] += wy * w * m;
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

/// atan2(y, x) in degrees, in [0, 360), within about 0.01 degrees: the odd minimax polynomial
/// of degree 7 for atan on [0, 1] (the coefficients OpenCV's `fastAtan2` uses, so orientations
/// here and in the keyframes' OpenCV descriptions agree), folded to the other octants.
#[inline]
fn fast_atan2_deg(y: f32, x: f32) -> f32 {
    const P1: f32 = 0.999_787_84 * (180.0 / std::f32::consts::PI);
    const P3: f32 = -0.325_808_4 * (180.0 / std::f32::consts::PI);
    const P5: f32 = 0.155_578_65 * (180.0 / std::f32::consts::PI);
    const P7: f32 = -0.044_326_556 * (180.0 / std::f32::consts::PI);
    let (ax, ay) = (x.abs(), y.abs());
    let (num, den) = if ax >= ay { (ay, ax) } else { (ax, ay) };
    let t = num / (den + f64::EPSILON as f32);
    let t2 = t * t;
    let mut a = (((P7 * t2 + P5) * t2 + P3) * t2 + P1) * t;
    if ax < ay {
        a = 90.0 - a;
    }
    if x < 0.0 {
        a = 180.0 - a;
    }
    if y < 0.0 {
        a = 360.0 - a;
    }
    a
}

/// Descriptor layout (Lowe 2004, as OpenCV lays it out): a 4 x 4 grid of 8-bin orientation
/// histograms over a window of 3 keypoint scales per cell, entries clipped at 0.2 of the
/// norm, scaled by 512 to bytes.
const DESCR_WIDTH: usize = 4;
const DESCR_BINS: usize = 8;
const DESCR_SCL_FCTR: f32 = 3.0;
const DESCR_MAG_THR: f32 = 0.2;
const INT_DESCR_FCTR: f32 = 512.0;

/// The SIFT descriptor of `kp` from the Gaussian image of its octave and layer in `space`,
/// computed as OpenCV 4.6's `SIFT::compute` computes it for a keypoint of that octave and layer
/// (same window, rotation, Gaussian weight, trilinear interpolation into the 4 x 4 x 8 bins,
/// clipping and scaling), so that it matches the keyframes' descriptors, which OpenCV made.
/// The only difference is the pyramid's 16-bit fixed point (see [`FIXPT_SCALE`]).
fn describe(space: &ScaleSpace, kp: &Detected) -> Result<[u8; 128], VisionError> {
    let (d, n) = (DESCR_WIDTH, DESCR_BINS);
    let octave = (kp.octave & 255) as i8;
    let layer = ((kp.octave >> 8) & 255) as usize;
    if octave < 0 {
        return Err(VisionError(format!(
            "keypoint octave {octave} below the scale space's first"
        )));
    }
    let img = space.gradients_at(octave as usize, layer)?;
    let scale = 1.0 / (1u32 << octave) as f32;
    let (ptx, pty) = (kp.x * scale, kp.y * scale);
    let scl = kp.size * scale * 0.5;
    let mut ori = 360.0 - kp.angle;
    if (ori - 360.0).abs() < f32::EPSILON {
        ori = 0.0;
    }
    let (px, py) = (ptx.round_ties_even() as i64, pty.round_ties_even() as i64);
    let (sin_t, cos_t) = ori.to_radians().sin_cos();
    let bins_per_degree = n as f32 / 360.0;
    let exp_scale = -1.0 / (d as f32 * d as f32 * 0.5);
    let hist_width = DESCR_SCL_FCTR * scl;
    let (rows, cols) = (img.rows as i64, img.cols as i64);
    let diagonal = ((cols * cols + rows * rows) as f64).sqrt() as i64;
    let radius =
        ((hist_width * std::f32::consts::SQRT_2 * (d as f32 + 1.0) * 0.5).round_ties_even() as i64)
            .min(diagonal);
    let (cos_t, sin_t) = (cos_t / hist_width, sin_t / hist_width);
    let half = (d / 2) as f32 - 0.5;
    // The Gaussian of the rotated offset is that of the offset (a rotation keeps its length),
    // and separable: exp(a (i^2 + j^2)) = exp(a i^2) exp(a j^2).
    let a = exp_scale / (hist_width * hist_width);
    let weights: Vec<f32> = (-radius..=radius)
        .map(|t| ((t * t) as f32 * a).exp())
        .collect();
    // (d + 2) x (d + 2) cells of n + 2 bins: room for the interpolation's spill on every side.
    let mut hist = [0f32; (DESCR_WIDTH + 2) * (DESCR_WIDTH + 2) * (DESCR_BINS + 2)];
    let (row_stride, cell) = ((d + 2) * (n + 2), n + 2);
    for i in -radius..=radius {
        let r = py + i;
        if r <= 0 || r >= rows - 1 {
            continue;
        }
        let fi = i as f32;
        // The columns whose rotated offset falls in the grid: both bins are linear in the
        // column offset, so the row's samples form one run (one sample of slack each side;
        // the test below decides).
        let (lo_r, hi_r) = linear_run(sin_t, fi * cos_t + half, d as f32);
        let (lo_c, hi_c) = linear_run(cos_t, -fi * sin_t + half, d as f32);
        let (lo, hi) = (lo_r.max(lo_c), hi_r.min(hi_c));
        if lo > hi {
            continue;
        }
        let x0 = (px - radius).max(1).max(px + lo.ceil() as i64 - 1);
        let x1 = (px + radius).min(cols - 2).min(px + hi.floor() as i64 + 1);
        if x0 > x1 {
            continue;
        }
        let wi = weights[(i + radius) as usize];
        let at = r as usize * img.cols;
        let span = at + x0 as usize..=at + x1 as usize;
        let (mags, degs) = (&img.magnitude[span.clone()], &img.degrees[span]);
        let wj = &weights[(x0 - px + radius) as usize..=(x1 - px + radius) as usize];
        for (k, ((&m, &deg), &w)) in mags.iter().zip(degs).zip(wj).enumerate() {
            let fj = (x0 - px) as f32 + k as f32;
            let c_rot = fj * cos_t - fi * sin_t;
            let r_rot = fj * sin_t + fi * cos_t;
            let rbin = r_rot + half;
            let cbin = c_rot + half;
            if !(rbin > -1.0 && rbin < d as f32 && cbin > -1.0 && cbin < d as f32) {
                continue;
            }
            let mag = m * wi * w;
            // The angle relative to the keypoint's, in [0, 360] (a select, not a branch: the
            // sign is a coin toss from sample to sample); bin n, at 360, is bin 0 once the
            // histogram is folded below.
            let relative = deg - ori;
            let relative = relative + if relative < 0.0 { 360.0 } else { 0.0 };
            let obin = relative * bins_per_degree;
            let (r0, c0, o0) = (
                floor_above_minus_one(rbin),
                floor_above_minus_one(cbin),
                obin as i32,
            );
            let (rf, cf, of) = (rbin - r0 as f32, cbin - c0 as f32, obin - o0 as f32);
            let v_r1 = mag * rf;
            let v_r0 = mag - v_r1;
            let v_rc11 = v_r1 * cf;
            let v_rc10 = v_r1 - v_rc11;
            let v_rc01 = v_r0 * cf;
            let v_rc00 = v_r0 - v_rc01;
            let idx = ((r0 + 1) as usize * (d + 2) + (c0 + 1) as usize) * cell + o0 as usize;
            for (base, v) in [
                (idx, v_rc00),
                (idx + cell, v_rc01),
                (idx + row_stride, v_rc10),
                (idx + row_stride + cell, v_rc11),
            ] {
                let v1 = v * of;
                hist[base] += v - v1;
                hist[base + 1] += v1;
            }
        }
    }
    // The orientation bins are circular: bins n and n + 1 are 0 and 1.
    let mut raw = [0f32; 128];
    for i in 0..d {
        for j in 0..d {
            let idx = ((i + 1) * (d + 2) + (j + 1)) * cell;
            hist[idx] += hist[idx + n];
            hist[idx + 1] += hist[idx + n + 1];
            raw[(i * d + j) * n..(i * d + j + 1) * n].copy_from_slice(&hist[idx..idx + n]);
        }
    }
    let norm = raw.iter().map(|v| v * v).sum::<f32>().sqrt();
    let threshold = norm * DESCR_MAG_THR;
    let mut clipped_sq = 0.0;
    for v in &mut raw {
        *v = v.min(threshold);
        clipped_sq += *v * *v;
    }
    let factor = INT_DESCR_FCTR / clipped_sq.sqrt().max(f32::EPSILON);
    let mut out = [0u8; 128];
    for (o, v) in out.iter_mut().zip(&raw) {
        *o = (v * factor).round_ties_even().clamp(0.0, 255.0) as u8;
    }
    Ok(out)
}

/// The floor of `x` for -1 < x < 2^31, without the libm call that `f32::floor` is on the
/// baseline x86-64 target: truncation, less one in (-1, 0). (Truncating `x + 1` and subtracting
/// 1 is not it: the sum rounds up to the next integer for `x` just below one.)
#[inline]
fn floor_above_minus_one(x: f32) -> i32 {
    x as i32 - (x < 0.0) as i32
}

/// The interval of t with -1 < slope * t + offset < width (t in -1e6..1e6 when `slope` is 0
/// and the offset inside; empty, low above high, when it is outside).
fn linear_run(slope: f32, offset: f32, width: f32) -> (f32, f32) {
    if slope.abs() < 1e-12 {
        return if offset > -1.0 && offset < width {
            (-1e6, 1e6)
        } else {
            (1.0, -1.0)
        };
    }
    let (a, b) = ((-1.0 - offset) / slope, (width - offset) / slope);
    (a.min(b), a.max(b))
}

fn from_cv(kp: &KeyPoint) -> Detected {
    let pt = kp.pt();
    Detected {
        x: pt.x,
        y: pt.y,
        size: kp.size(),
        angle: kp.angle(),
        response: kp.response(),
        octave: kp.octave(),
    }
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
    let space = ScaleSpace::build(&image, config, false)?;
    let mut detected = to_cv(&detect_in(&space, config, false)?)?;
    KeyPointsFilter::remove_duplicated_sorted(&mut detected)?;
    let kept = spread_over_grid(
        &detected,
        width,
        height,
        config.max_features,
        (config.grid_cols, config.grid_rows),
    );
    let kept: Vec<KeyPoint> = kept
        .iter()
        .map(|&i| detected.get(i))
        .collect::<Result<_, _>>()?;
    let described: Vec<Detected> = kept.iter().map(from_cv).collect();
    let descriptors = described
        .par_iter()
        .map(|kp| describe(&space, kp))
        .collect::<Result<Vec<_>, VisionError>>()?;
    Ok(Features {
        keypoints: kept.iter().map(Keypoint::from_cv).collect(),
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

    #[test]
    fn floor_is_the_floor_next_to_integers() {
        for x in [
            3.999_999_8f32,
            -0.999_999_94,
            -1e-8,
            0.0,
            -0.0,
            7.999_999_5,
            0.999_999_94,
            2.5,
            -0.5,
        ] {
            assert_eq!(floor_above_minus_one(x), x.floor() as i32, "{x}");
        }
    }

    /// The row scan's extremes find the pixels the direct 26-neighbour test finds, plateaus
    /// (ties) included, on seeded planes quantised to a few levels.
    #[test]
    fn extrema_scan_agrees_with_the_direct_test() {
        let (cols, rows) = (37, 23);
        let mut state = 99u64;
        let mut planes_data: Vec<Vec<f32>> = Vec::new();
        for _ in 0..3 {
            planes_data.push(
                (0..cols * rows)
                    .map(|_| {
                        state = state
                            .wrapping_mul(6364136223846793005)
                            .wrapping_add(1442695040888963407);
                        ((state >> 60) as f32) - 7.5
                    })
                    .collect(),
            );
        }
        let planes: Vec<Plane<'_, f32>> = planes_data
            .iter()
            .map(|data| Plane { data, cols, rows })
            .collect();
        let (mut highest, mut lowest) = (vec![0f32; cols], vec![0f32; cols]);
        let (mut direct, mut scanned) = (0, 0);
        for r in 1..rows - 1 {
            column_extremes(
                [&planes[0], &planes[1], &planes[2]],
                r,
                &mut highest,
                &mut lowest,
            );
            for c in 1..cols - 1 {
                let val = planes[1].at(r, c);
                let scan = is_neighbourhood_extreme(val, &highest, &lowest, c, 0.4);
                let test =
                    val.abs() > 0.4 && is_extremum(val, [&planes[0], &planes[1], &planes[2]], r, c);
                assert_eq!(scan, test, "at ({r}, {c})");
                direct += test as usize;
                scanned += scan as usize;
            }
        }
        assert!(direct > 5 && direct == scanned, "{direct} extrema");
    }

    /// The descriptors computed here from the detection's scale space are OpenCV's `compute`
    /// on the same keypoints (the keyframes' descriptors are OpenCV's): each one's nearest
    /// OpenCV descriptor is its own, and they differ by the 16-bit pyramid's rounding only.
    #[test]
    fn descriptors_are_opencvs_on_the_same_keypoints() {
        let gray = textured(480, 360, 5);
        let config = SiftConfig::default();
        let image = gray_mat(&gray).unwrap();
        let space = ScaleSpace::build(&image, &config, false).unwrap();
        let mut keypoints = to_cv(&detect_in(&space, &config, false).unwrap()).unwrap();
        KeyPointsFilter::remove_duplicated_sorted(&mut keypoints).unwrap();
        assert!(keypoints.len() > 200, "{} keypoints", keypoints.len());
        let ours: Vec<[u8; 128]> = keypoints
            .iter()
            .map(|kp| describe(&space, &from_cv(&kp)).unwrap())
            .collect();
        let mut given = keypoints.clone();
        let mut descriptors = Mat::default();
        config
            .opencv()
            .unwrap()
            .compute(&image, &mut given, &mut descriptors)
            .unwrap();
        assert_eq!(given.len(), keypoints.len());
        let theirs: Vec<&[u8]> = (0..given.len())
            .map(|i| &descriptors.at_row::<u8>(i as i32).unwrap()[..128])
            .collect();
        let distance = |a: &[u8], b: &[u8]| {
            a.iter()
                .zip(b)
                .map(|(&x, &y)| (x as f32 - y as f32).powi(2))
                .sum::<f32>()
                .sqrt()
        };
        let mut relative: Vec<f32> = ours
            .iter()
            .zip(&theirs)
            .map(|(a, b)| distance(a, b) / distance(b, &[0u8; 128]))
            .collect();
        let own_nearest = ours
            .iter()
            .enumerate()
            .filter(|(i, a)| {
                let own = distance(&a[..], theirs[*i]);
                theirs.iter().all(|b| distance(&a[..], b) >= own)
            })
            .count();
        relative.sort_by(f32::total_cmp);
        let (median, p95) = (
            relative[relative.len() / 2],
            relative[relative.len() * 95 / 100],
        );
        eprintln!(
            "{} keypoints: relative difference median {median:.4}, 95th {p95:.4}, own nearest {own_nearest}",
            ours.len()
        );
        assert!(median < 0.005 && p95 < 0.02, "median {median}, 95th {p95}");
        assert!(
            own_nearest as f64 >= 0.99 * ours.len() as f64,
            "{own_nearest}"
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
