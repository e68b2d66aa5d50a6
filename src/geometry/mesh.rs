//! The building's surfaces as triangles, in world coordinates: what a keyframe dataset's
//! optional `mesh.ply` holds (docs/dataset-format.md).
//!
//! The reader takes PLY 1.0 `binary_little_endian` files: an element `vertex` with scalar
//! properties `x`, `y`, `z` (float or double; others are skipped), an element `face` with a list
//! property `vertex_indices` (or `vertex_index`) and optionally a scalar `element` (the BIM
//! element's index, as in the semantic images); faces of more than three vertices are split into
//! a fan. Other elements are skipped when all their properties are scalars. ASCII and big-endian
//! PLY are refused with a message that says so.

use nalgebra::Point3;

/// Triangles in world coordinates, metres.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<Point3<f64>>,
    /// Vertex indices of each triangle.
    pub triangles: Vec<[u32; 3]>,
    /// Each triangle's BIM element index (0: none).
    pub elements: Vec<u32>,
}

/// Why a PLY file is not a mesh this reader takes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("mesh.ply: {0}")]
pub struct MeshError(pub String);

fn err(message: impl Into<String>) -> MeshError {
    MeshError(message.into())
}

/// Most vertices or triangles a mesh may have (a large building's BIM is well under a few
/// million triangles; this bounds what a file can make the reader allocate).
pub const MAX_ELEMENTS: usize = 20_000_000;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    /// The value at the start of `bytes` (at least [`Self::size`] of them).
    fn read(self, bytes: &[u8]) -> f64 {
        fn le<const N: usize>(bytes: &[u8]) -> [u8; N] {
            bytes[..N].try_into().expect("the caller took size() bytes")
        }
        match self {
            Self::I8 => bytes[0] as i8 as f64,
            Self::U8 => bytes[0] as f64,
            Self::I16 => i16::from_le_bytes(le(bytes)) as f64,
            Self::U16 => u16::from_le_bytes(le(bytes)) as f64,
            Self::I32 => i32::from_le_bytes(le(bytes)) as f64,
            Self::U32 => u32::from_le_bytes(le(bytes)) as f64,
            Self::F32 => f32::from_le_bytes(le(bytes)) as f64,
            Self::F64 => f64::from_le_bytes(le(bytes)),
        }
    }
}

#[derive(Debug, Clone)]
enum Property {
    Scalar(String, Scalar),
    List(String, Scalar, Scalar),
}

#[derive(Debug, Clone)]
struct ElementSpec {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

fn parse_header(text: &str) -> Result<Vec<ElementSpec>, MeshError> {
    let mut lines = text.lines();
    if lines.next().map(str::trim_end) != Some("ply") {
        return Err(err("not a PLY file (it does not start with `ply`)"));
    }
    let mut format_seen = false;
    let mut elements: Vec<ElementSpec> = Vec::new();
    for line in lines {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", "binary_little_endian", "1.0"] => format_seen = true,
            ["format", other, ..] => {
                return Err(err(format!(
                    "format {other} is not supported: write binary_little_endian 1.0"
                )));
            }
            ["element", name, count] => {
                let count: usize = count
                    .parse()
                    .map_err(|_| err(format!("element {name}: count {count:?} is not a number")))?;
                if count > MAX_ELEMENTS {
                    return Err(err(format!(
                        "element {name} has {count} entries, more than the limit of {MAX_ELEMENTS}"
                    )));
                }
                elements.push(ElementSpec {
                    name: name.to_string(),
                    count,
                    properties: Vec::new(),
                });
            }
            ["property", "list", count_type, item_type, name] => {
                let (Some(c), Some(i)) = (Scalar::parse(count_type), Scalar::parse(item_type))
                else {
                    return Err(err(format!("property {name}: unknown type in {line:?}")));
                };
                elements
                    .last_mut()
                    .ok_or_else(|| err("a property before any element"))?
                    .properties
                    .push(Property::List(name.to_string(), c, i));
            }
            ["property", ty, name] => {
                let t = Scalar::parse(ty)
                    .ok_or_else(|| err(format!("property {name}: unknown type {ty:?}")))?;
                elements
                    .last_mut()
                    .ok_or_else(|| err("a property before any element"))?
                    .properties
                    .push(Property::Scalar(name.to_string(), t));
            }
            _ => return Err(err(format!("header line {line:?} is not understood"))),
        }
    }
    if !format_seen {
        return Err(err("the header has no `format` line"));
    }
    Ok(elements)
}

/// A cursor over the body with bounds checks.
struct Body<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Body<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], MeshError> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let end = end.ok_or_else(|| err("the file ends before its last element"))?;
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn scalar(&mut self, t: Scalar) -> Result<f64, MeshError> {
        Ok(t.read(self.take(t.size())?))
    }
}

impl Mesh {
    /// Reads a PLY file (see the module's documentation); checks that every coordinate is
    /// finite, every index in range, and that there is at least one triangle.
    pub fn from_ply(bytes: &[u8]) -> Result<Self, MeshError> {
        const END: &[u8] = b"end_header";
        let header_len = bytes
            .windows(END.len())
            .take(64 * 1024)
            .position(|w| w == END)
            .ok_or_else(|| err("no `end_header` within the first 64 KiB"))?;
        let mut body_start = header_len + END.len();
        // end_header then one line break (\n, or \r\n).
        if bytes.get(body_start) == Some(&b'\r') {
            body_start += 1;
        }
        if bytes.get(body_start) != Some(&b'\n') {
            return Err(err("`end_header` is not followed by a line break"));
        }
        body_start += 1;
        let header =
            std::str::from_utf8(&bytes[..header_len]).map_err(|_| err("the header is not text"))?;
        let specs = parse_header(header)?;
        let mut body = Body {
            bytes: &bytes[body_start..],
            at: 0,
        };
        let mut mesh = Mesh::default();
        let mut saw_vertex = false;
        let mut saw_face = false;
        for spec in &specs {
            match spec.name.as_str() {
                "vertex" => {
                    saw_vertex = true;
                    read_vertices(spec, &mut body, &mut mesh)?;
                }
                "face" => {
                    saw_face = true;
                    read_faces(spec, &mut body, &mut mesh)?;
                }
                _ => {
                    let mut size = 0usize;
                    for p in &spec.properties {
                        match p {
                            Property::Scalar(_, t) => size += t.size(),
                            Property::List(name, ..) => {
                                return Err(err(format!(
                                    "element {} has a list property {name}: only vertex and face may",
                                    spec.name
                                )));
                            }
                        }
                    }
                    body.take(size.saturating_mul(spec.count))?;
                }
            }
        }
        if !saw_vertex || !saw_face {
            return Err(err("it needs a `vertex` and a `face` element"));
        }
        let n = mesh.vertices.len();
        if let Some(t) = mesh
            .triangles
            .iter()
            .find(|t| t.iter().any(|&i| i as usize >= n))
        {
            return Err(err(format!(
                "a face refers to vertex {} of {n}",
                t.iter().max().expect("3 indices")
            )));
        }
        if mesh.triangles.is_empty() {
            return Err(err("it has no triangles"));
        }
        Ok(mesh)
    }

    /// The mesh as PLY 1.0 binary little-endian, double coordinates, with each triangle's
    /// element index: the layout docs/dataset-format.md gives.
    pub fn to_ply(&self) -> Vec<u8> {
        let mut out = format!(
            "ply\nformat binary_little_endian 1.0\ncomment bimloc mesh, world metres\n\
             element vertex {}\nproperty double x\nproperty double y\nproperty double z\n\
             element face {}\nproperty list uchar uint vertex_indices\nproperty uint element\n\
             end_header\n",
            self.vertices.len(),
            self.triangles.len()
        )
        .into_bytes();
        for v in &self.vertices {
            for c in [v.x, v.y, v.z] {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        for (t, e) in self.triangles.iter().zip(&self.elements) {
            out.push(3);
            for i in t {
                out.extend_from_slice(&i.to_le_bytes());
            }
            out.extend_from_slice(&e.to_le_bytes());
        }
        out
    }

    /// Appends an axis-aligned box's six faces (two triangles each) with element index
    /// `element`.
    pub fn push_box(&mut self, min: Point3<f64>, max: Point3<f64>, element: u32) {
        let base = self.vertices.len() as u32;
        for i in 0..8u32 {
            self.vertices.push(Point3::new(
                if i & 1 == 0 { min.x } else { max.x },
                if i & 2 == 0 { min.y } else { max.y },
                if i & 4 == 0 { min.z } else { max.z },
            ));
        }
        // Corners by bits (x, y, z); each face as two triangles.
        const FACES: [[u32; 4]; 6] = [
            [0, 2, 6, 4], // x = min
            [1, 5, 7, 3], // x = max
            [0, 4, 5, 1], // y = min
            [2, 3, 7, 6], // y = max
            [0, 1, 3, 2], // z = min
            [4, 6, 7, 5], // z = max
        ];
        for [a, b, c, d] in FACES {
            self.triangles.push([base + a, base + b, base + c]);
            self.triangles.push([base + a, base + c, base + d]);
            self.elements.extend([element, element]);
        }
    }
}

fn read_vertices(
    spec: &ElementSpec,
    body: &mut Body<'_>,
    mesh: &mut Mesh,
) -> Result<(), MeshError> {
    let mut slots = [None; 3];
    for (i, p) in spec.properties.iter().enumerate() {
        if let Property::Scalar(name, _) = p
            && let Some(axis) = ["x", "y", "z"].iter().position(|a| a == name)
        {
            slots[axis] = Some(i);
        }
        if let Property::List(name, ..) = p {
            return Err(err(format!("vertex has a list property {name}")));
        }
    }
    let [Some(ix), Some(iy), Some(iz)] = slots else {
        return Err(err("vertex needs the properties x, y and z"));
    };
    mesh.vertices.reserve(spec.count);
    let mut values = vec![0.0; spec.properties.len()];
    for n in 0..spec.count {
        for (value, p) in values.iter_mut().zip(&spec.properties) {
            if let Property::Scalar(_, t) = p {
                *value = body.scalar(*t)?;
            }
        }
        let v = Point3::new(values[ix], values[iy], values[iz]);
        if !v.coords.iter().all(|c| c.is_finite()) {
            return Err(err(format!("vertex {n} is not finite")));
        }
        mesh.vertices.push(v);
    }
    Ok(())
}

fn read_faces(spec: &ElementSpec, body: &mut Body<'_>, mesh: &mut Mesh) -> Result<(), MeshError> {
    let indices = spec
        .properties
        .iter()
        .position(|p| {
            matches!(p, Property::List(name, ..) if name == "vertex_indices" || name == "vertex_index")
        })
        .ok_or_else(|| err("face needs a list property vertex_indices"))?;
    let element = spec
        .properties
        .iter()
        .position(|p| matches!(p, Property::Scalar(name, _) if name == "element"));
    mesh.triangles.reserve(spec.count);
    mesh.elements.reserve(spec.count);
    let mut corners: Vec<u32> = Vec::with_capacity(8);
    for n in 0..spec.count {
        corners.clear();
        let mut element_index = 0u32;
        for (i, p) in spec.properties.iter().enumerate() {
            match p {
                Property::List(_, count_type, item_type) => {
                    let count = body.scalar(*count_type)?;
                    if !(0.0..=1024.0).contains(&count) {
                        return Err(err(format!("face {n} has {count} vertices")));
                    }
                    for _ in 0..count as usize {
                        let v = body.scalar(*item_type)?;
                        if i == indices {
                            if !(0.0..u32::MAX as f64).contains(&v) || v.fract() != 0.0 {
                                return Err(err(format!("face {n} has a vertex index {v}")));
                            }
                            corners.push(v as u32);
                        }
                    }
                }
                Property::Scalar(_, t) => {
                    let v = body.scalar(*t)?;
                    if Some(i) == element {
                        element_index = if (0.0..u32::MAX as f64).contains(&v) {
                            v as u32
                        } else {
                            0
                        };
                    }
                }
            }
        }
        if corners.len() < 3 {
            return Err(err(format!("face {n} has {} vertices", corners.len())));
        }
        if mesh.triangles.len() + corners.len() - 2 > MAX_ELEMENTS {
            return Err(err(format!("more than {MAX_ELEMENTS} triangles")));
        }
        for k in 1..corners.len() - 1 {
            mesh.triangles
                .push([corners[0], corners[k], corners[k + 1]]);
            mesh.elements.push(element_index);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn room() -> Mesh {
        let mut mesh = Mesh::default();
        mesh.push_box(Point3::new(-1.0, -2.0, 0.0), Point3::new(3.0, 2.5, 2.7), 7);
        mesh
    }

    #[test]
    fn ply_round_trip_keeps_vertices_triangles_and_elements() {
        let mesh = room();
        let read = Mesh::from_ply(&mesh.to_ply()).unwrap();
        assert_eq!(read, mesh);
        assert_eq!(read.triangles.len(), 12);
    }

    #[test]
    fn float_vertices_extra_properties_and_quads_are_read() {
        let mut bytes = b"ply\r\nformat binary_little_endian 1.0\r\nelement vertex 4\r\n\
            property float x\r\nproperty float y\r\nproperty float z\r\nproperty uchar red\r\n\
            element face 1\r\nproperty list uchar int vertex_indices\r\nend_header\r\n"
            .to_vec();
        for (x, y) in [(0.0f32, 0.0f32), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)] {
            for c in [x, y, 2.0] {
                bytes.extend_from_slice(&c.to_le_bytes());
            }
            bytes.push(255);
        }
        bytes.push(4);
        for i in [0i32, 1, 2, 3] {
            bytes.extend_from_slice(&i.to_le_bytes());
        }
        let mesh = Mesh::from_ply(&bytes).unwrap();
        assert_eq!(mesh.vertices[2], Point3::new(1.0, 1.0, 2.0));
        assert_eq!(mesh.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        assert_eq!(mesh.elements, vec![0, 0]);
    }

    #[test]
    fn bad_files_are_refused_with_a_reason() {
        let good = room().to_ply();
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (b"solid stl".to_vec(), "end_header"),
            (
                String::from_utf8_lossy(&good)
                    .replace("binary_little_endian", "ascii")
                    .into_bytes(),
                "ascii is not supported",
            ),
            (good[..good.len() - 3].to_vec(), "ends before"),
            (
                {
                    let mut b = good.clone();
                    // The first face's first index (after the vertices and the count byte).
                    let at = b.len() - 12 * 17 + 1;
                    b[at..at + 4].copy_from_slice(&99u32.to_le_bytes());
                    b
                },
                "refers to vertex 99",
            ),
            (
                {
                    let mut b = good.clone();
                    let at = b.len() - 12 * 17 - 8 * 24;
                    b[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
                    b
                },
                "not finite",
            ),
        ];
        for (bytes, expected) in cases {
            let e = Mesh::from_ply(&bytes).unwrap_err().to_string();
            assert!(e.contains(expected), "{e:?} should say {expected:?}");
        }
    }
}
