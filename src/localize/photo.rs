//! An uploaded photo: decoding with limits, EXIF orientation, and its intrinsics.

use image::metadata::Orientation;
use image::{ImageDecoder, Limits};
use serde::{Deserialize, Serialize};

use crate::geometry::Intrinsics;

/// Refusals of a photo, each with a stable code.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PhotoError {
    /// 400 `empty_image`.
    #[error("the image is empty")]
    Empty,
    /// 415 `unsupported_image_format`.
    #[error("the image is not a JPEG or PNG")]
    UnsupportedFormat,
    /// 413 `image_too_large`: over the pixel limit (decompression bombs).
    #[error("the image is {width}x{height} pixels, more than the limit of {limit} pixels")]
    TooLarge { width: u32, height: u32, limit: u64 },
    /// 422 `image_invalid`: corrupt or truncated.
    #[error("the image cannot be decoded: {0}")]
    Invalid(String),
    /// 422 `intrinsics_invalid`.
    #[error("intrinsics: {0}")]
    BadIntrinsics(String),
}

impl PhotoError {
    pub fn code(&self) -> &'static str {
        match self {
            Self::Empty => "empty_image",
            Self::UnsupportedFormat => "unsupported_image_format",
            Self::TooLarge { .. } => "image_too_large",
            Self::Invalid(_) => "image_invalid",
            Self::BadIntrinsics(_) => "intrinsics_invalid",
        }
    }
}

/// Where the intrinsics came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IntrinsicsSource {
    /// The request's `intrinsics` field.
    Request,
    /// EXIF `FocalLengthIn35mmFilm`.
    Exif,
    /// [`DEFAULT_FOCAL_FACTOR`] times the longer side.
    Default,
}

/// Without intrinsics or EXIF, fx = fy = this times the longer image side (a 53 degree
/// horizontal field of view on a landscape photo, typical of phone main cameras' crop).
pub const DEFAULT_FOCAL_FACTOR: f64 = 1.2;

/// The diagonal of a 36 x 24 mm frame, millimetres: "35 mm equivalent" focal lengths are
/// defined against it (CIPA DC-008).
const FULL_FRAME_DIAGONAL_MM: f64 = 43.266_615;

/// A decoded, upright photo with its intrinsics.
#[derive(Debug, Clone)]
pub struct Photo {
    pub rgb: image::RgbImage,
    pub intrinsics: Intrinsics,
    pub intrinsics_source: IntrinsicsSource,
}

/// Decodes `bytes` (JPEG or PNG) with at most `max_pixels` pixels, turns it upright by its EXIF
/// orientation, and settles its intrinsics: `given` (for the uploaded, un-rotated pixel grid,
/// OpenCV convention), else EXIF's 35 mm equivalent focal length, else the default.
pub fn decode(
    bytes: &[u8],
    given: Option<Intrinsics>,
    max_pixels: u64,
) -> Result<Photo, PhotoError> {
    if bytes.is_empty() {
        return Err(PhotoError::Empty);
    }
    let format = match image::guess_format(bytes) {
        Ok(f @ (image::ImageFormat::Jpeg | image::ImageFormat::Png)) => f,
        _ => return Err(PhotoError::UnsupportedFormat),
    };
    let (mut image, orientation, exif_focal_35mm, (width, height)) =
        if format == image::ImageFormat::Jpeg {
            decode_jpeg(bytes, max_pixels)?
        } else {
            decode_png(bytes, max_pixels)?
        };
    image.apply_orientation(orientation);
    let rgb = image.into_rgb8();
    let (upright_w, upright_h) = rgb.dimensions();
    let (intrinsics, intrinsics_source) = match given {
        Some(k) => {
            k.validate(width, height)
                .map_err(|e| PhotoError::BadIntrinsics(e.to_string()))?;
            (
                orient_intrinsics(&k, width, height, orientation)?,
                IntrinsicsSource::Request,
            )
        }
        None => match exif_focal_35mm {
            Some(f35) => {
                let diagonal_px = ((upright_w as f64).powi(2) + (upright_h as f64).powi(2)).sqrt();
                let f = f35 / FULL_FRAME_DIAGONAL_MM * diagonal_px;
                (centred(f, upright_w, upright_h), IntrinsicsSource::Exif)
            }
            None => (
                centred(
                    DEFAULT_FOCAL_FACTOR * upright_w.max(upright_h) as f64,
                    upright_w,
                    upright_h,
                ),
                IntrinsicsSource::Default,
            ),
        },
    };
    Ok(Photo {
        rgb,
        intrinsics,
        intrinsics_source,
    })
}

/// A decoded image, its EXIF orientation, its EXIF 35 mm focal length and its stored size.
type Decoded = (image::DynamicImage, Orientation, Option<f64>, (u32, u32));

/// A JPEG, decoded once and strictly ([`crate::jpeg::decode_strict`]: `image` alone would fill
/// a truncated one with grey).
fn decode_jpeg(bytes: &[u8], max_pixels: u64) -> Result<Decoded, PhotoError> {
    let strict = crate::jpeg::decode_strict(bytes, max_pixels).map_err(|e| match e {
        crate::jpeg::StrictError::TooLarge { width, height } => PhotoError::TooLarge {
            width,
            height,
            limit: max_pixels,
        },
        crate::jpeg::StrictError::Invalid(why) => PhotoError::Invalid(why),
    })?;
    let exif = strict.exif.as_deref();
    let orientation = exif
        .and_then(Orientation::from_exif_chunk)
        .unwrap_or(Orientation::NoTransforms);
    let size = (strict.image.width(), strict.image.height());
    Ok((
        strict.image,
        orientation,
        exif.and_then(focal_length_35mm),
        size,
    ))
}

/// A PNG, through `image` with its allocation limited.
fn decode_png(bytes: &[u8], max_pixels: u64) -> Result<Decoded, PhotoError> {
    let mut reader =
        image::ImageReader::with_format(std::io::Cursor::new(bytes), image::ImageFormat::Png);
    let mut limits = Limits::default();
    limits.max_alloc = Some(max_pixels.saturating_mul(4).max(64 << 20));
    reader.limits(limits);
    let mut decoder = reader
        .into_decoder()
        .map_err(|e| PhotoError::Invalid(e.to_string()))?;
    let (width, height) = decoder.dimensions();
    if width == 0 || height == 0 {
        return Err(PhotoError::Invalid("the image has no pixels".into()));
    }
    if width as u64 * height as u64 > max_pixels {
        return Err(PhotoError::TooLarge {
            width,
            height,
            limit: max_pixels,
        });
    }
    let orientation = decoder.orientation().unwrap_or(Orientation::NoTransforms);
    let exif_focal_35mm = decoder
        .exif_metadata()
        .ok()
        .flatten()
        .and_then(|raw| focal_length_35mm(&raw));
    let image = image::DynamicImage::from_decoder(decoder).map_err(|e| match e {
        image::ImageError::Limits(_) => PhotoError::TooLarge {
            width,
            height,
            limit: max_pixels,
        },
        other => PhotoError::Invalid(other.to_string()),
    })?;
    Ok((image, orientation, exif_focal_35mm, (width, height)))
}

fn centred(f: f64, width: u32, height: u32) -> Intrinsics {
    Intrinsics {
        fx: f,
        fy: f,
        cx: width as f64 / 2.0 - 0.5,
        cy: height as f64 / 2.0 - 0.5,
    }
}

/// Intrinsics of the stored pixel grid (`width` x `height`) carried over to the upright image.
/// Mirrored orientations have no pinhole camera behind them and are refused.
fn orient_intrinsics(
    k: &Intrinsics,
    width: u32,
    height: u32,
    orientation: Orientation,
) -> Result<Intrinsics, PhotoError> {
    let (w, h) = (width as f64, height as f64);
    Ok(match orientation {
        Orientation::NoTransforms => *k,
        // Rotated 90 degrees clockwise: new (u, v) = (h - 1 - v, u).
        Orientation::Rotate90 => Intrinsics {
            fx: k.fy,
            fy: k.fx,
            cx: h - 1.0 - k.cy,
            cy: k.cx,
        },
        Orientation::Rotate180 => Intrinsics {
            fx: k.fx,
            fy: k.fy,
            cx: w - 1.0 - k.cx,
            cy: h - 1.0 - k.cy,
        },
        // Rotated 270 degrees clockwise: new (u, v) = (v, w - 1 - u).
        Orientation::Rotate270 => Intrinsics {
            fx: k.fy,
            fy: k.fx,
            cx: k.cy,
            cy: w - 1.0 - k.cx,
        },
        _ => {
            return Err(PhotoError::BadIntrinsics(
                "the photo's EXIF orientation mirrors it; send it unmirrored".into(),
            ));
        }
    })
}

/// EXIF `FocalLengthIn35mmFilm` (tag 0xA405), millimetres, when present and positive.
fn focal_length_35mm(raw_exif: &[u8]) -> Option<f64> {
    let exif = exif::Reader::new().read_raw(raw_exif.to_vec()).ok()?;
    let field = exif.get_field(exif::Tag::FocalLengthIn35mmFilm, exif::In::PRIMARY)?;
    let value = field.value.get_uint(0)? as f64;
    (value > 0.0).then_some(value)
}

/// Minimal EXIF (little-endian TIFF) with an orientation and a 35 mm equivalent focal length,
/// for tests and examples that need photos as phones write them.
pub fn exif_with(orientation: u16, focal_35mm: u16) -> Vec<u8> {
    let mut t = Vec::new();
    t.extend_from_slice(b"II*\0");
    t.extend_from_slice(&8u32.to_le_bytes());
    let entry = |t: &mut Vec<u8>, tag: u16, kind: u16, value: u32| {
        t.extend_from_slice(&tag.to_le_bytes());
        t.extend_from_slice(&kind.to_le_bytes());
        t.extend_from_slice(&1u32.to_le_bytes());
        t.extend_from_slice(&value.to_le_bytes());
    };
    // IFD0 at 8: two entries, then the next-IFD offset; the Exif IFD follows at 8 + 2 + 24 + 4.
    t.extend_from_slice(&2u16.to_le_bytes());
    entry(&mut t, 0x0112, 3, orientation as u32);
    entry(&mut t, 0x8769, 4, 38);
    t.extend_from_slice(&0u32.to_le_bytes());
    t.extend_from_slice(&1u16.to_le_bytes());
    entry(&mut t, 0xA405, 3, focal_35mm as u32);
    t.extend_from_slice(&0u32.to_le_bytes());
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exif_orientation_and_focal_length_are_honoured() {
        // Upright 80x60: left half red, right half blue. Stored sideways (rotated 90 degrees
        // counter-clockwise), with EXIF orientation 6 ("rotate 90 clockwise to view").
        let upright = image::RgbImage::from_fn(80, 60, |x, _| {
            if x < 40 {
                image::Rgb([220, 20, 20])
            } else {
                image::Rgb([20, 20, 220])
            }
        });
        let stored = image::imageops::rotate270(&upright);
        let mut jpeg = Vec::new();
        let mut encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95);
        image::ImageEncoder::set_exif_metadata(&mut encoder, exif_with(6, 30)).unwrap();
        stored.write_with_encoder(encoder).unwrap();
        let photo = decode(&jpeg, None, 1 << 26).unwrap();
        assert_eq!(photo.rgb.dimensions(), (80, 60));
        assert!(
            photo.rgb.get_pixel(5, 30)[0] > 150,
            "left is red after rotation"
        );
        assert!(
            photo.rgb.get_pixel(75, 30)[2] > 150,
            "right is blue after rotation"
        );
        assert_eq!(photo.intrinsics_source, IntrinsicsSource::Exif);
        let expected = 30.0 / FULL_FRAME_DIAGONAL_MM * 100.0; // diagonal of 80x60 is 100 px
        assert!((photo.intrinsics.fx - expected).abs() < 1e-9);
        assert_eq!((photo.intrinsics.cx, photo.intrinsics.cy), (39.5, 29.5));
    }

    fn png(w: u32, h: u32) -> Vec<u8> {
        let mut bytes = Vec::new();
        image::RgbImage::from_pixel(w, h, image::Rgb([10, 20, 30]))
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .unwrap();
        bytes
    }

    #[test]
    fn defaults_and_given_intrinsics() {
        let photo = decode(&png(640, 480), None, 1 << 26).unwrap();
        assert_eq!(photo.intrinsics_source, IntrinsicsSource::Default);
        assert_eq!(photo.intrinsics.fx, 768.0);
        assert_eq!((photo.intrinsics.cx, photo.intrinsics.cy), (319.5, 239.5));
        let k = Intrinsics {
            fx: 500.0,
            fy: 501.0,
            cx: 320.0,
            cy: 240.0,
        };
        let photo = decode(&png(640, 480), Some(k), 1 << 26).unwrap();
        assert_eq!(photo.intrinsics, k);
        assert_eq!(photo.intrinsics_source, IntrinsicsSource::Request);
    }

    #[test]
    fn refusals_have_codes() {
        assert_eq!(
            decode(&[], None, 1 << 26).unwrap_err().code(),
            "empty_image"
        );
        assert_eq!(
            decode(b"GIF89a......", None, 1 << 26).unwrap_err().code(),
            "unsupported_image_format"
        );
        let bytes = png(640, 480);
        assert_eq!(
            decode(&bytes[..bytes.len() / 2], None, 1 << 26)
                .unwrap_err()
                .code(),
            "image_invalid"
        );
        assert_eq!(
            decode(&bytes, None, 1000).unwrap_err().code(),
            "image_too_large"
        );
        let bad = Intrinsics {
            fx: -1.0,
            fy: 1.0,
            cx: 1.0,
            cy: 1.0,
        };
        assert_eq!(
            decode(&bytes, Some(bad), 1 << 26).unwrap_err().code(),
            "intrinsics_invalid"
        );
    }

    #[test]
    fn rotating_intrinsics_keeps_the_principal_ray() {
        // A pixel at the principal point stays at the principal point after rotation.
        let k = Intrinsics {
            fx: 500.0,
            fy: 510.0,
            cx: 300.0,
            cy: 200.0,
        };
        let (w, h) = (640u32, 480u32);
        let r90 = orient_intrinsics(&k, w, h, Orientation::Rotate90).unwrap();
        assert_eq!((r90.cx, r90.cy), (h as f64 - 1.0 - 200.0, 300.0));
        assert_eq!((r90.fx, r90.fy), (510.0, 500.0));
        let r270 = orient_intrinsics(&k, w, h, Orientation::Rotate270).unwrap();
        assert_eq!((r270.cx, r270.cy), (200.0, w as f64 - 1.0 - 300.0));
        assert!(orient_intrinsics(&k, w, h, Orientation::FlipHorizontal).is_err());
    }
}
