//! JPEG completeness: the `image` crate decodes truncated or corrupt JPEGs leniently (the missing
//! part filled grey, like a browser), which would localize, store and import broken photos.
//! [`check_complete`] refuses them.

use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;

/// Whether `bytes` start like a JPEG (SOI marker).
pub fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xFF, 0xD8, 0xFF])
}

/// Decodes `bytes` strictly (premature end of data, bad Huffman codes and markers where none
/// belong are errors, not grey) and drops the pixels: `Ok` for a complete JPEG, else why not.
/// A JPEG of more than `max_pixels` is not decoded (`Ok`: the caller's own decode refuses it
/// by its size). Costs about one decode of the luma plane; call it off the async threads.
pub fn check_complete(bytes: &[u8], max_pixels: u64) -> Result<(), String> {
    let options = DecoderOptions::default()
        .set_strict_mode(true)
        .jpeg_set_out_colorspace(ColorSpace::Luma)
        .set_max_width(1 << 16)
        .set_max_height(1 << 16);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    decoder
        .decode_headers()
        .map_err(|e| format!("the JPEG's header cannot be read: {e:?}"))?;
    if let Some((w, h)) = decoder.dimensions()
        && w as u64 * h as u64 > max_pixels
    {
        return Ok(());
    }
    decoder
        .decode()
        .map(drop)
        .map_err(|e| format!("the JPEG is truncated or corrupt: {e:?}"))
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn a_complete_jpeg_passes() {
        let bytes = jpeg(320, 240);
        assert!(is_jpeg(&bytes));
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
