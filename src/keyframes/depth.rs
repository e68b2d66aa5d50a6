//! Decoding depth files (png16 millimetres, float32 `.npy`) into planar depth in metres.

use std::path::Path;

use super::dataset::{DepthEncoding, DepthFile};

/// Planar depth (camera z) in metres, row-major; `0` = no depth.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    pub width: u32,
    pub height: u32,
    pub metres: Vec<f32>,
}

impl DepthMap {
    /// Depth at integer pixel `(u, v)`; `None` outside the image or where there is none.
    pub fn at(&self, u: i64, v: i64) -> Option<f32> {
        if u < 0 || v < 0 || u >= self.width as i64 || v >= self.height as i64 {
            return None;
        }
        let d = self.metres[(v as usize) * self.width as usize + u as usize];
        (d > 0.0 && d.is_finite()).then_some(d)
    }
}

/// Reads a depth file as described by the dataset.
pub fn read(file: &DepthFile) -> Result<DepthMap, String> {
    let bytes = std::fs::read(&file.path).map_err(|e| e.to_string())?;
    decode(&bytes, file.encoding, file.scale)
}

/// Decodes depth bytes: png16 values times `scale`, or npy float32 values times `scale`.
pub fn decode(bytes: &[u8], encoding: DepthEncoding, scale: f64) -> Result<DepthMap, String> {
    match encoding {
        DepthEncoding::Png16 => {
            let decoded = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
                .map_err(|e| format!("not a PNG: {e}"))?;
            let image::DynamicImage::ImageLuma16(gray) = decoded else {
                return Err(format!(
                    "depth must be a 16-bit one-channel PNG, found {:?}",
                    decoded.color()
                ));
            };
            let (width, height) = gray.dimensions();
            let metres = gray
                .into_raw()
                .into_iter()
                .map(|v| (v as f64 * scale) as f32)
                .collect();
            Ok(DepthMap {
                width,
                height,
                metres,
            })
        }
        DepthEncoding::Npy => {
            let (shape, data) = parse_npy_f32(bytes)?;
            let (height, width) = shape;
            let metres = data
                .into_iter()
                .map(|v| {
                    if v.is_finite() && v > 0.0 {
                        (v as f64 * scale) as f32
                    } else {
                        0.0
                    }
                })
                .collect();
            Ok(DepthMap {
                width: width as u32,
                height: height as u32,
                metres,
            })
        }
    }
}

/// `(rows, cols)` of a float32 `.npy` file, from its header alone.
pub fn npy_shape(path: &Path) -> Result<(usize, usize), String> {
    use std::io::Read;
    let mut head = vec![0u8; 4096];
    let mut file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let n = file.read(&mut head).map_err(|e| e.to_string())?;
    head.truncate(n);
    parse_npy_header(&head).map(|(shape, _)| shape)
}

/// Parses the NPY header (format 1.0/2.0/3.0): little-endian float32, C order, shape (H, W) or
/// (H, W, 1). Returns the shape and the offset of the data.
fn parse_npy_header(bytes: &[u8]) -> Result<((usize, usize), usize), String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not an .npy file".into());
    }
    let major = bytes[6];
    let (header_len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated .npy header".into());
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        _ => return Err(format!(".npy format version {major} is not supported")),
    };
    let header = bytes
        .get(start..start + header_len)
        .ok_or("truncated .npy header")?;
    let header = std::str::from_utf8(header).map_err(|_| "the .npy header is not text")?;
    let descr = dict_value(header, "descr").ok_or("the .npy header has no descr")?;
    if !descr.contains("<f4") {
        return Err(format!(
            "depth .npy must hold little-endian float32 ('<f4'), found {descr}"
        ));
    }
    if dict_value(header, "fortran_order").is_some_and(|v| v.trim().starts_with("True")) {
        return Err("depth .npy must be C-ordered".into());
    }
    let shape = dict_value(header, "shape").ok_or("the .npy header has no shape")?;
    let inner = shape.trim().trim_start_matches('(');
    let inner = &inner[..inner.find(')').ok_or("bad .npy shape")?];
    let dims: Vec<usize> = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("bad .npy shape ({inner})"))
        })
        .collect::<Result<_, _>>()?;
    let shape = match dims.as_slice() {
        [h, w] | [h, w, 1] => (*h, *w),
        _ => {
            return Err(format!(
                "depth .npy must have shape (H, W) or (H, W, 1), found ({inner})"
            ));
        }
    };
    Ok((shape, start + header_len))
}

/// The text after `'key':` in a Python dict literal, up to the next top-level comma or brace.
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header.find(&format!("'{key}'"))?;
    let rest = &header[at + key.len() + 2..];
    let rest = rest.trim_start().strip_prefix(':')?;
    let mut depth = 0i32;
    for (i, c) in rest.char_indices() {
        match c {
            '(' | '[' => depth += 1,
            ')' | ']' => depth -= 1,
            ',' | '}' if depth == 0 => return Some(&rest[..i]),
            _ => {}
        }
    }
    Some(rest)
}

fn parse_npy_f32(bytes: &[u8]) -> Result<((usize, usize), Vec<f32>), String> {
    let ((h, w), offset) = parse_npy_header(bytes)?;
    let data = &bytes[offset..];
    if data.len() != h * w * 4 {
        return Err(format!(
            "depth .npy holds {} bytes of data, shape needs {}",
            data.len(),
            h * w * 4
        ));
    }
    let values = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok(((h, w), values))
}

/// Writes a float32 `.npy` (format 1.0) of shape (height, width). For tests and converters.
pub fn write_npy_f32(
    path: &Path,
    width: usize,
    height: usize,
    values: &[f32],
) -> std::io::Result<()> {
    let mut header =
        format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({height}, {width}), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + values.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, out)
}

/// Depth as a 16-bit PNG of millimetres (0: none; beyond 65.535 m: none).
pub fn png16_millimetres(depth: &DepthMap) -> Vec<u8> {
    let values: Vec<u16> = depth
        .metres
        .iter()
        .map(|&m| {
            let mm = (m as f64 * 1000.0).round();
            if m > 0.0 && mm <= u16::MAX as f64 {
                mm as u16
            } else {
                0
            }
        })
        .collect();
    let image =
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(depth.width, depth.height, values)
            .expect("width x height values");
    let mut out = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut out, image::ImageFormat::Png)
        .expect("PNG encoding into memory");
    out.into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.npy");
        let values: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        write_npy_f32(&path, 4, 3, &values).unwrap();
        assert_eq!(npy_shape(&path).unwrap(), (3, 4));
        let map = decode(&std::fs::read(&path).unwrap(), DepthEncoding::Npy, 2.0).unwrap();
        assert_eq!((map.width, map.height), (4, 3));
        assert_eq!(map.metres[3], 3.0);
        assert_eq!(map.at(0, 0), None, "zero is no depth");
    }

    #[test]
    fn npy_rejects_float64() {
        let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (1, 1), }\n";
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(&[0u8; 8]);
        assert!(
            decode(&bytes, DepthEncoding::Npy, 1.0)
                .unwrap_err()
                .contains("float32")
        );
    }

    #[test]
    fn png16_scale() {
        let img =
            image::ImageBuffer::<image::Luma<u16>, _>::from_raw(2, 1, vec![1500u16, 0]).unwrap();
        let mut bytes = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
        let map = decode(&bytes, DepthEncoding::Png16, 0.001).unwrap();
        assert!((map.metres[0] - 1.5).abs() < 1e-6);
        assert_eq!(map.at(1, 0), None);
        let rgb = image::RgbImage::new(2, 1);
        let mut bytes = Vec::new();
        rgb.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
        assert!(decode(&bytes, DepthEncoding::Png16, 0.001).is_err());
    }
}
