//! JPEG completeness: the `image` crate decodes truncated or corrupt JPEGs leniently (the missing
//! part filled grey, like a browser), which would localize, store and import broken photos.
//! [`decode_strict`] decodes them once, strictly, and refuses them.

use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;

/// A JPEG decoded strictly: its pixels and its EXIF block.
pub struct Strict {
    pub image: image::DynamicImage,
    pub exif: Option<Vec<u8>>,
}

/// Why [`decode_strict`] refused a JPEG.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StrictError {
    /// More than the pixel limit (not decoded).
    #[error("the JPEG is {width}x{height} pixels, more than the limit")]
    TooLarge { width: u32, height: u32 },
    /// Unreadable, truncated or corrupt: why, in words.
    #[error("{0}")]
    Invalid(String),
}

/// Decodes `bytes` strictly (premature end of data, bad Huffman codes and markers where none
/// belong are errors, not grey), in the colours `image` would give (grey, grey with alpha,
/// RGB or RGBA; other colour spaces as RGB). A JPEG of more than `max_pixels` is not decoded.
/// CPU-heavy: call it off the async threads.
pub fn decode_strict(bytes: &[u8], max_pixels: u64) -> Result<Strict, StrictError> {
    let headers = |out: ColorSpace| {
        let options = DecoderOptions::default()
            .set_strict_mode(true)
            .jpeg_set_out_colorspace(out)
            .set_max_width(1 << 16)
            .set_max_height(1 << 16);
        let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
        decoder.decode_headers().map_err(|e| {
            StrictError::Invalid(format!("the JPEG's header cannot be read: {e:?}"))
        })?;
        Ok::<_, StrictError>(decoder)
    };
    let probe = headers(ColorSpace::RGB)?;
    let (width, height) = probe
        .dimensions()
        .map(|(w, h)| (w as u32, h as u32))
        .ok_or_else(|| StrictError::Invalid("the JPEG has no frame header".into()))?;
    if width == 0 || height == 0 {
        return Err(StrictError::Invalid("the image has no pixels".into()));
    }
    if width as u64 * height as u64 > max_pixels {
        return Err(StrictError::TooLarge { width, height });
    }
    let out = match probe.input_colorspace() {
        Some(c @ (ColorSpace::RGB | ColorSpace::RGBA | ColorSpace::Luma | ColorSpace::LumaA)) => c,
        _ => ColorSpace::RGB,
    };
    let exif = probe.exif().cloned();
    let mut decoder = if out == ColorSpace::RGB {
        probe
    } else {
        headers(out)?
    };
    let pixels = decoder
        .decode()
        .map_err(|e| StrictError::Invalid(format!("the JPEG is truncated or corrupt: {e:?}")))?;
    let short = || StrictError::Invalid("the JPEG decoded to fewer pixels than its size".into());
    let image = match out {
        ColorSpace::Luma => image::GrayImage::from_raw(width, height, pixels).map(Into::into),
        ColorSpace::LumaA => image::GrayAlphaImage::from_raw(width, height, pixels).map(Into::into),
        ColorSpace::RGBA => image::RgbaImage::from_raw(width, height, pixels).map(Into::into),
        _ => image::RgbImage::from_raw(width, height, pixels).map(Into::into),
    }
    .ok_or_else(short)?;
    Ok(Strict { image, exif })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`decode_strict`]'s verdict in words, the pixels dropped.
    fn check_complete(bytes: &[u8], max_pixels: u64) -> Result<(), String> {
        decode_strict(bytes, max_pixels)
            .map(drop)
            .map_err(|e| e.to_string())
    }

    fn jpeg(width: u32, height: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(width, height, |x, y| {
            image::Rgb([
                (x * 7 % 256) as u8,
                (y * 13 % 256) as u8,
                ((x + y) % 256) as u8,
            ])
        });
        let mut bytes = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        bytes
    }

    /// The strict decode gives `image`'s pixels, for colour and grey JPEGs.
    #[test]
    fn strict_decoding_gives_the_lenient_decoders_pixels() {
        let colour = jpeg(97, 61);
        let strict = decode_strict(&colour, u64::MAX).unwrap().image;
        assert_eq!(strict, image::load_from_memory(&colour).unwrap());
        let grey =
            image::GrayImage::from_fn(64, 48, |x, y| image::Luma([((x * 5 + y * 3) % 256) as u8]));
        let mut bytes = Vec::new();
        grey.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        let strict = decode_strict(&bytes, u64::MAX).unwrap().image;
        assert_eq!(strict, image::load_from_memory(&bytes).unwrap());
        // A photo of the committed demo (a camera-like JPEG, written by the pipeline).
        let demo = std::fs::read(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/demo/queries/rgb/q00000_2.jpg"
        ))
        .unwrap();
        let strict = decode_strict(&demo, u64::MAX).unwrap().image;
        assert_eq!(strict, image::load_from_memory(&demo).unwrap());
        assert!(matches!(
            decode_strict(&colour, 97 * 61 - 1),
            Err(StrictError::TooLarge {
                width: 97,
                height: 61
            })
        ));
    }

    #[test]
    fn a_complete_jpeg_passes() {
        let bytes = jpeg(320, 240);
        check_complete(&bytes, u64::MAX).unwrap();
    }

    #[test]
    fn a_truncated_jpeg_is_refused() {
        let bytes = jpeg(320, 240);
        assert!(
            image::load_from_memory(&bytes[..bytes.len() / 2]).is_ok(),
            "image is lenient"
        );
        let err = check_complete(&bytes[..bytes.len() / 2], u64::MAX).unwrap_err();
        assert!(err.contains("truncated or corrupt"), "{err}");
    }

    #[test]
    fn garbled_entropy_data_is_refused() {
        let mut bytes = jpeg(320, 240);
        let n = bytes.len();
        // Overwrite a stretch in the middle of the scan with marker-like garbage.
        for b in &mut bytes[n / 2..n / 2 + 64] {
            *b = 0xFF;
        }
        bytes[n / 2 + 64] = 0xC4;
        assert!(check_complete(&bytes, u64::MAX).is_err());
    }
}
