//! Seeded synthetic ground truth: a textured box room, rendered exactly.
//!
//! Tests and benchmarks need images whose poses, intrinsics and depth are known exactly. This
//! module ray-casts an axis-aligned box room (the camera stands inside) whose six faces carry
//! seeded, non-repetitive textures (overlapping rectangles and discs of random grey levels, so
//! ORB finds distinct corners), and returns RGB plus planar depth. It can write the result as a
//! keyframe dataset in format v1 (docs/dataset-format.md).

use std::path::Path;

use nalgebra::{Point2, Point3, UnitQuaternion, Vector3};

use crate::geometry::{Intrinsics, Quaternion, WorldFromCamera};

/// Texture resolution on the walls, metres per texel.
const TEXEL_M: f64 = 0.004;

/// A small deterministic generator (SplitMix64), so scenes are identical on every machine.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `[lo, hi)`.
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.unit().max(1e-300);
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// A uniformly random unit vector.
pub fn random_direction(rng: &mut Rng) -> Vector3<f64> {
    loop {
        let v = Vector3::new(
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
        );
        let n = v.norm();
        if n > 0.1 && n <= 1.0 {
            return v / n;
        }
    }
}

/// `truth` moved by up to `metres` in a random direction and turned by up to `degrees` about a
/// random axis: a prior as an app's last fix would give it.
pub fn perturb(
    truth: &WorldFromCamera,
    rng: &mut Rng,
    metres: f64,
    degrees: f64,
) -> WorldFromCamera {
    let offset = random_direction(rng) * rng.range(0.0, metres);
    let axis = nalgebra::Unit::new_normalize(random_direction(rng));
    let turn = UnitQuaternion::from_axis_angle(&axis, rng.range(0.0, degrees).to_radians());
    WorldFromCamera::new(truth.position() + offset, turn * truth.orientation())
}

/// One face's texture: a grey raster over the face's (s, t) coordinates in metres.
#[derive(Clone)]
struct FaceTexture {
    texels_s: usize,
    texels_t: usize,
    grey: Vec<u8>,
    tint: [f64; 3],
}

impl FaceTexture {
    fn generate(size_s: f64, size_t: f64, rng: &mut Rng) -> Self {
        let texels_s = (size_s / TEXEL_M).ceil() as usize + 1;
        let texels_t = (size_t / TEXEL_M).ceil() as usize + 1;
        let base = rng.range(90.0, 170.0);
        let mut grey = vec![base as u8; texels_s * texels_t];
        let area = size_s * size_t;
        let shapes = (area * 60.0) as usize;
        for _ in 0..shapes {
            let value = rng.range(20.0, 235.0) as u8;
            let cs = rng.range(0.0, size_s);
            let ct = rng.range(0.0, size_t);
            let round = rng.unit() < 0.35;
            let hs = rng.range(0.02, 0.18);
            let ht = if round { hs } else { rng.range(0.02, 0.18) };
            let s0 = ((cs - hs) / TEXEL_M).max(0.0) as usize;
            let s1 = (((cs + hs) / TEXEL_M) as usize).min(texels_s - 1);
            let t0 = ((ct - ht) / TEXEL_M).max(0.0) as usize;
            let t1 = (((ct + ht) / TEXEL_M) as usize).min(texels_t - 1);
            for t in t0..=t1 {
                for s in s0..=s1 {
                    let inside = !round || {
                        let ds = s as f64 * TEXEL_M - cs;
                        let dt = t as f64 * TEXEL_M - ct;
                        ds * ds + dt * dt <= hs * hs
                    };
                    if inside {
                        grey[t * texels_s + s] = value;
                    }
                }
            }
        }
        let tint = [
            rng.range(0.8, 1.0),
            rng.range(0.8, 1.0),
            rng.range(0.8, 1.0),
        ];
        Self {
            texels_s,
            texels_t,
            grey,
            tint,
        }
    }

    /// Bilinear sample at (s, t) metres.
    fn sample(&self, s: f64, t: f64) -> f64 {
        let fs = (s / TEXEL_M).clamp(0.0, (self.texels_s - 1) as f64);
        let ft = (t / TEXEL_M).clamp(0.0, (self.texels_t - 1) as f64);
        let s0 = (fs.floor() as usize).min(self.texels_s - 2);
        let t0 = (ft.floor() as usize).min(self.texels_t - 2);
        let (ws, wt) = (fs - s0 as f64, ft - t0 as f64);
        let at = |s: usize, t: usize| self.grey[t * self.texels_s + s] as f64;
        let top = at(s0, t0) * (1.0 - ws) + at(s0 + 1, t0) * ws;
        let bottom = at(s0, t0 + 1) * (1.0 - ws) + at(s0 + 1, t0 + 1) * ws;
        top * (1.0 - wt) + bottom * wt
    }
}

/// An axis-aligned box room `[min, max]` in world metres with textured faces.
pub struct BoxRoom {
    pub min: Point3<f64>,
    pub max: Point3<f64>,
    /// Faces in the order -x, +x, -y, +y, -z (floor), +z (ceiling).
    faces: Vec<FaceTexture>,
}

/// A rendered view: RGB (row-major, 3 bytes a pixel) and planar depth in metres.
pub struct Rendered {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    pub depth_m: Vec<f32>,
}

impl BoxRoom {
    /// A room with seeded textures.
    pub fn new(min: Point3<f64>, max: Point3<f64>, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let size = max - min;
        let faces = (0..6)
            .map(|face| {
                let (s, t) = Self::face_extent(face, &size);
                FaceTexture::generate(s, t, &mut rng)
            })
            .collect();
        Self { min, max, faces }
    }

    /// The same room with the textures of `faces` (0 -x, 1 +x, 2 -y, 3 +y, 4 floor, 5 ceiling)
    /// taken from `other`: a building whose surfaces partly do not look like its renders.
    pub fn with_faces_of(&self, other: &BoxRoom, faces: &[usize]) -> BoxRoom {
        let mut faces_now = self.faces.clone();
        for &f in faces {
            faces_now[f] = other.faces[f].clone();
        }
        BoxRoom {
            min: self.min,
            max: self.max,
            faces: faces_now,
        }
    }

    /// The room's six faces as a mesh (element 1).
    pub fn mesh(&self) -> crate::geometry::Mesh {
        let mut mesh = crate::geometry::Mesh::default();
        mesh.push_box(self.min, self.max, 1);
        mesh
    }

    /// Writes the room's mesh as `mesh.ply` into the dataset at `dir`.
    pub fn write_mesh(&self, dir: &Path) -> std::io::Result<()> {
        std::fs::write(dir.join("mesh.ply"), self.mesh().to_ply())
    }

    /// The standard test room: 6 x 4 x 3 m with its corner at the origin.
    pub fn standard(seed: u64) -> Self {
        Self::new(Point3::new(0.0, 0.0, 0.0), Point3::new(6.0, 4.0, 3.0), seed)
    }

    fn face_extent(face: usize, size: &Vector3<f64>) -> (f64, f64) {
        match face / 2 {
            0 => (size.y, size.z),
            1 => (size.x, size.z),
            _ => (size.x, size.y),
        }
    }

    /// The first surface hit by the ray `origin + t * direction`, t > 0, from inside the room:
    /// the hit point and its face.
    pub fn cast(
        &self,
        origin: &Point3<f64>,
        direction: &Vector3<f64>,
    ) -> Option<(Point3<f64>, usize)> {
        let mut best: Option<(f64, usize)> = None;
        for axis in 0..3 {
            let d = direction[axis];
            if d.abs() < 1e-12 {
                continue;
            }
            let (plane, face) = if d > 0.0 {
                (self.max[axis], axis * 2 + 1)
            } else {
                (self.min[axis], axis * 2)
            };
            let t = (plane - origin[axis]) / d;
            if t > 0.0 && best.is_none_or(|(bt, _)| t < bt) {
                best = Some((t, face));
            }
        }
        best.map(|(t, face)| (origin + direction * t, face))
    }

    /// Shade a surface point of `face`.
    fn shade(&self, point: &Point3<f64>, face: usize) -> [f64; 3] {
        let rel = point - self.min;
        let (s, t) = match face / 2 {
            0 => (rel.y, rel.z),
            1 => (rel.x, rel.z),
            _ => (rel.x, rel.y),
        };
        let texture = &self.faces[face];
        let g = texture.sample(s, t);
        [
            g * texture.tint[0],
            g * texture.tint[1],
            g * texture.tint[2],
        ]
    }

    /// Is `point` inside the room with at least `clearance` metres to every face?
    pub fn contains(&self, point: &Point3<f64>, clearance: f64) -> bool {
        (0..3).all(|a| point[a] >= self.min[a] + clearance && point[a] <= self.max[a] - clearance)
    }

    /// Renders a view with `samples_per_axis`^2 supersampling for the colour (depth is taken at
    /// the pixel centre, exact).
    pub fn render(
        &self,
        world_from_camera: &WorldFromCamera,
        intrinsics: &Intrinsics,
        width: u32,
        height: u32,
        samples_per_axis: u32,
    ) -> Rendered {
        let n = (width * height) as usize;
        let mut rgb = vec![0u8; n * 3];
        let mut depth_m = vec![0f32; n];
        let rotation = world_from_camera.orientation();
        let origin = world_from_camera.position();
        let camera_from_world = world_from_camera.inverse();
        let spp = samples_per_axis.max(1);
        for v in 0..height {
            for u in 0..width {
                let idx = (v * width + u) as usize;
                let centre = Point2::new(u as f64, v as f64);
                let ray = rotation * intrinsics.back_project(&centre, 1.0).coords;
                if let Some((hit, _)) = self.cast(&origin, &ray) {
                    depth_m[idx] = camera_from_world.point_in_camera(&hit).z as f32;
                }
                let mut acc = [0.0f64; 3];
                for sy in 0..spp {
                    for sx in 0..spp {
                        let offset_u = (sx as f64 + 0.5) / spp as f64 - 0.5;
                        let offset_v = (sy as f64 + 0.5) / spp as f64 - 0.5;
                        let uv = Point2::new(u as f64 + offset_u, v as f64 + offset_v);
                        let ray = rotation * intrinsics.back_project(&uv, 1.0).coords;
                        if let Some((hit, face)) = self.cast(&origin, &ray) {
                            let c = self.shade(&hit, face);
                            for k in 0..3 {
                                acc[k] += c[k];
                            }
                        }
                    }
                }
                let norm = (spp * spp) as f64;
                for k in 0..3 {
                    rgb[idx * 3 + k] = (acc[k] / norm).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        Rendered {
            width,
            height,
            rgb,
            depth_m,
        }
    }

    /// A camera pose at `position` looking towards `yaw` (radians from world +X towards +Y) with
    /// `pitch` (radians, positive up) and `roll` (radians about the optical axis).
    pub fn look(position: Point3<f64>, yaw: f64, pitch: f64, roll: f64) -> WorldFromCamera {
        // Level camera looking along +X: camera z -> +X, camera x -> -Y, camera y -> -Z.
        let level = UnitQuaternion::from_basis_unchecked(&[
            Vector3::new(0.0, -1.0, 0.0),
            Vector3::new(0.0, 0.0, -1.0),
            Vector3::new(1.0, 0.0, 0.0),
        ]);
        let yaw_q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
        // Pitch about camera x (right): +pitch turns +z towards -y, which is up.
        let pitch_q = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), pitch);
        let roll_q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
        WorldFromCamera::new(position, yaw_q * level * pitch_q * roll_q)
    }
}

/// One frame of a synthetic dataset.
pub struct SyntheticFrame {
    pub name: String,
    pub world_from_camera: WorldFromCamera,
    pub intrinsics: Intrinsics,
}

/// Keyframe poses on a ring inside the room: `positions` camera centres at height `z`, each with
/// `yaws_per_position` view directions. Deterministic.
pub fn ring_keyframes(
    room: &BoxRoom,
    positions: usize,
    yaws_per_position: usize,
    intrinsics: Intrinsics,
) -> Vec<SyntheticFrame> {
    let centre = Point3::from((room.min.coords + room.max.coords) / 2.0);
    let half = (room.max - room.min) / 2.0;
    let mut frames = Vec::new();
    for p in 0..positions {
        let angle = p as f64 / positions as f64 * std::f64::consts::TAU;
        let position = Point3::new(
            centre.x + 0.45 * half.x * angle.cos(),
            centre.y + 0.45 * half.y * angle.sin(),
            1.6_f64.min(room.max.z - 0.5),
        );
        for k in 0..yaws_per_position {
            let yaw = k as f64 / yaws_per_position as f64 * std::f64::consts::TAU + angle;
            let pitch = if k % 2 == 0 { -0.15 } else { 0.1 };
            frames.push(SyntheticFrame {
                name: format!("kf_{p:03}_{k}"),
                world_from_camera: BoxRoom::look(position, yaw, pitch, 0.0),
                intrinsics,
            });
        }
    }
    frames
}

/// Writes `frames` of `room` as a dataset in format v1 (png16 depth in millimetres).
pub fn write_dataset(
    dir: &Path,
    room: &BoxRoom,
    frames: &[SyntheticFrame],
    width: u32,
    height: u32,
    role: &str,
) -> anyhow::Result<()> {
    use std::fmt::Write as _;
    std::fs::create_dir_all(dir.join("rgb"))?;
    std::fs::create_dir_all(dir.join("depth"))?;
    let camera = frames.first().map(|f| f.intrinsics).unwrap_or(Intrinsics {
        fx: 1.0,
        fy: 1.0,
        cx: 0.0,
        cy: 0.0,
    });
    let manifest = serde_json::json!({
        "format": "bimloc-keyframes", "version": 1, "role": role, "units": "m",
        "camera": {"model": "pinhole", "width": width, "height": height,
                   "fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy},
        "depth": {"encoding": "png16", "scale": 0.001, "kind": "z"},
        "source": {"renderer": "bimloc synthetic box room"}
    });
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::to_vec_pretty(&manifest)?,
    )?;
    let mut csv = String::from("name,x,y,z,qw,qx,qy,qz,fx,fy,cx,cy\n");
    for frame in frames {
        let rendered = room.render(
            &frame.world_from_camera,
            &frame.intrinsics,
            width,
            height,
            2,
        );
        image::RgbImage::from_raw(width, height, rendered.rgb)
            .expect("buffer size")
            .save(dir.join("rgb").join(format!("{}.png", frame.name)))?;
        let depth_mm: Vec<u16> = rendered
            .depth_m
            .iter()
            .map(|d| (*d as f64 * 1000.0).round().clamp(0.0, 65535.0) as u16)
            .collect();
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(width, height, depth_mm)
            .expect("buffer size")
            .save(dir.join("depth").join(format!("{}.png", frame.name)))?;
        let p = frame.world_from_camera.position();
        let q = Quaternion::from_unit(&frame.world_from_camera.orientation());
        let k = frame.intrinsics;
        writeln!(
            csv,
            "{},{:.9},{:.9},{:.9},{:.12},{:.12},{:.12},{:.12},{},{},{},{}",
            frame.name, p.x, p.y, p.z, q.qw, q.qx, q.qy, q.qz, k.fx, k.fy, k.cx, k.cy
        )?;
    }
    std::fs::write(dir.join("poses.csv"), csv)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_is_planar_and_hits_the_walls() {
        let room = BoxRoom::standard(7);
        let k = Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 31.5,
            cy: 23.5,
        };
        let pose = BoxRoom::look(Point3::new(3.0, 2.0, 1.5), 0.0, 0.0, 0.0);
        let r = room.render(&pose, &k, 64, 48, 1);
        // Looking along +X from x = 3 at the wall x = 6: planar depth is 3 m everywhere on that wall.
        let centre = (23 * 64 + 31) as usize;
        assert!((r.depth_m[centre] - 3.0).abs() < 1e-5);
        let corner = 0usize;
        assert!((r.depth_m[corner] - 3.0).abs() < 1e-5 || r.depth_m[corner] < 3.0);
    }

    #[test]
    fn look_convention() {
        let pose = BoxRoom::look(Point3::origin(), std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        assert!((pose.forward() - Vector3::y()).norm() < 1e-12);
        let down = pose.orientation() * Vector3::y();
        assert!((down + Vector3::z()).norm() < 1e-12);
        let up = BoxRoom::look(Point3::origin(), 0.0, 0.3, 0.0);
        assert!(up.forward().z > 0.29);
    }
}
