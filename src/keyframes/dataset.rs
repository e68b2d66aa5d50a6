//! Reading and validating a keyframe dataset in format v1 (docs/dataset-format.md).
//!
//! [`open`] takes a directory, finds the format (v1, or Isaac Sim Replicator output, which
//! `isaac` converts to the same form) and returns a [`Dataset`] whose every frame has been
//! checked: files present, image sizes equal to the intrinsics' image, depth in the declared
//! encoding, unit quaternions, valid intrinsics. Errors name the file and, for CSV, the line.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::geometry::{Intrinsics, Quaternion, WorldFromCamera};

/// A dataset problem, with a stable code and the file (and line) it concerns.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}", self.render())]
pub struct DatasetError {
    /// Stable snake_case code, e.g. `csv_invalid`.
    pub code: &'static str,
    /// The file, relative to the dataset root.
    pub file: Option<String>,
    /// 1-based line in `file`.
    pub line: Option<usize>,
    pub message: String,
}

impl DatasetError {
    pub fn new(
        code: &'static str,
        file: impl Into<Option<String>>,
        message: impl Into<String>,
    ) -> Self {
        Self {
            code,
            file: file.into(),
            line: None,
            message: message.into(),
        }
    }

    pub fn at_line(mut self, line: usize) -> Self {
        self.line = Some(line);
        self
    }

    fn render(&self) -> String {
        match (&self.file, self.line) {
            (Some(file), Some(line)) => format!("{file}, line {line}: {}", self.message),
            (Some(file), None) => format!("{file}: {}", self.message),
            _ => self.message.clone(),
        }
    }
}

/// `keyframes` are matched against; `queries` are evaluation photos with ground-truth poses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Keyframes,
    Queries,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraSpec {
    pub model: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl CameraSpec {
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthEncoding {
    Png16,
    Npy,
}

impl DepthEncoding {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Png16 => "png16",
            Self::Npy => "npy",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthSpec {
    pub encoding: DepthEncoding,
    /// Metres per stored unit (png16); npy stores metres, times this.
    #[serde(default = "default_depth_scale")]
    pub scale: f64,
    #[serde(default = "default_depth_kind")]
    pub kind: String,
    /// Standard deviation of the depth values in metres: `0` (the default) for rendered depth,
    /// exact up to its quantisation; a sensor's noise for a capture (a phone's LiDAR, a scanner).
    /// The lifting of keypoints fits a plane over a window of sensor depth instead of reading it
    /// pixel by pixel (`lift::depth_at_noisy`).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub sigma_m: f64,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// The largest depth noise a set may declare (metres): beyond it a plane fit over a few pixels
/// places points no better than a decimetre.
pub const MAX_DEPTH_SIGMA_M: f64 = 0.5;

fn default_depth_scale() -> f64 {
    0.001
}

fn default_depth_kind() -> String {
    "z".into()
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub role: Role,
    pub units: String,
    pub camera: CameraSpec,
    /// How `depth/` is encoded. Absent: the frames have no depth (queries, or posed photos that
    /// an import appends to a set with a mesh).
    #[serde(default)]
    pub depth: Option<DepthSpec>,
    #[serde(default)]
    pub source: serde_json::Map<String, serde_json::Value>,
    /// The building's mesh, when the dataset has one (`mesh.ply` is read without this field
    /// too).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mesh: Option<MeshSpec>,
}

/// The manifest's `mesh` field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeshSpec {
    /// The file, at the dataset's root.
    #[serde(default = "default_mesh_file")]
    pub file: String,
    /// Lower-case hex SHA-256 of the file, checked when given.
    #[serde(default)]
    pub sha256: Option<String>,
    /// Triangles, as the writer counted them (informative).
    #[serde(default)]
    pub triangles: Option<u64>,
}

fn default_mesh_file() -> String {
    MESH_FILE.into()
}

/// The mesh's file name when the manifest names none.
pub const MESH_FILE: &str = "mesh.ply";

/// Largest mesh file read, bytes.
pub const MAX_MESH_BYTES: u64 = 768 << 20;

/// The dataset's mesh, read and checked against its depth.
#[derive(Debug, Clone)]
pub struct MeshFile {
    /// Its name in the dataset.
    pub file_name: String,
    /// The file's bytes as imported.
    pub bytes: Vec<u8>,
    pub sha256: String,
    pub triangles: usize,
    /// Of the sampled pixels with depth in both, the share within [`MESH_AGREEMENT_M`] (or 1 %
    /// of the depth) of the ray-cast depth, and how many were compared.
    pub agreement: f64,
    pub compared: usize,
}

impl Manifest {
    /// The `source.bim_sha256` the frames were rendered from, lower-cased.
    pub fn bim_sha256(&self) -> Option<String> {
        self.source
            .get("bim_sha256")
            .and_then(|v| v.as_str())
            .map(|s| s.to_ascii_lowercase())
    }
}

/// Where a frame's depth is and how to read it.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthFile {
    pub path: PathBuf,
    pub encoding: DepthEncoding,
    /// Metres per stored unit.
    pub scale: f64,
    /// The manifest's `depth.sigma_m`: 0 for rendered depth.
    pub sigma_m: f64,
}

/// Does a depth image of `depth_width` x `depth_height` cover an image of `width` x `height`?
/// The same size, or smaller with the same aspect ratio (within 1 %): a phone's depth map is
/// 256x192 beside its 1920x1440 colour image. Depth pixel centres sit at
/// `uv_in_image = (uv_in_depth + 0.5) * width / depth_width - 0.5`.
pub fn depth_size_fits(depth_width: u32, depth_height: u32, width: u32, height: u32) -> bool {
    if (depth_width, depth_height) == (width, height) {
        return true;
    }
    let (sx, sy) = (
        depth_width as f64 / width as f64,
        depth_height as f64 / height as f64,
    );
    depth_width >= 8 && depth_height >= 8 && sx <= 1.0 && sy <= 1.0 && (sx - sy).abs() <= 0.01 * sx
}

/// One frame with everything checked.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub name: String,
    pub world_from_camera: WorldFromCamera,
    pub intrinsics: Intrinsics,
    pub width: u32,
    pub height: u32,
    pub rgb: PathBuf,
    pub depth: Option<DepthFile>,
    pub space: Option<String>,
    pub storey: Option<String>,
    pub path: Option<String>,
    pub index: Option<i64>,
}

/// A room, as in `spaces.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpaceRecord {
    pub number: String,
    #[serde(default)]
    pub name: String,
    #[serde(default)]
    pub storey: String,
    #[serde(default)]
    pub elevation: f64,
    pub z_min: f64,
    pub z_max: f64,
    pub footprint: Vec<[f64; 2]>,
}

#[derive(Debug, Deserialize)]
struct SpacesFile {
    spaces: Vec<SpaceRecord>,
}

/// A dataset read from a directory and validated.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    pub manifest: Manifest,
    pub frames: Vec<Frame>,
    pub spaces: Vec<SpaceRecord>,
    pub mesh: Option<MeshFile>,
}

/// Opens the dataset in `dir` (format v1 or Isaac Sim Replicator output), or in its single
/// sub-directory when `dir` holds just one, and validates every frame.
pub fn open(dir: &Path) -> Result<Dataset, DatasetError> {
    let root = dataset_root(dir)?;
    if root.join("manifest.json").is_file() {
        open_v1(&root)
    } else if super::isaac::looks_like_replicator(&root) {
        super::isaac::open_replicator(&root)
    } else {
        Err(DatasetError::new(
            "manifest_missing",
            Some("manifest.json".to_string()),
            "no manifest.json (format v1) and no Isaac Sim Replicator files (rgb_NNNN.png, camera_params_NNNN.json) found",
        ))
    }
}

fn dataset_root(dir: &Path) -> Result<PathBuf, DatasetError> {
    if dir.join("manifest.json").is_file() || super::isaac::looks_like_replicator(dir) {
        return Ok(dir.to_path_buf());
    }
    let entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| {
            DatasetError::new(
                "dataset_unreadable",
                None,
                format!("cannot read {}: {e}", dir.display()),
            )
        })?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            !p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with('.'))
        })
        .collect();
    match entries.as_slice() {
        [only] if only.is_dir() => Ok(only.clone()),
        _ => Ok(dir.to_path_buf()),
    }
}

fn rel(root: &Path, path: &Path) -> String {
    path.strip_prefix(root)
        .unwrap_or(path)
        .to_string_lossy()
        .into_owned()
}

fn open_v1(root: &Path) -> Result<Dataset, DatasetError> {
    let manifest = read_manifest(root)?;
    let frames = read_poses(root, &manifest)?;
    let spaces = read_spaces(root)?;
    let mut dataset = Dataset {
        root: root.to_path_buf(),
        manifest,
        frames,
        spaces,
        mesh: None,
    };
    validate_files(&dataset)?;
    dataset.mesh = read_mesh(&dataset)?;
    Ok(dataset)
}

/// A ray-cast depth agrees with a frame's depth within this many metres, or 1 % of the depth.
pub const MESH_AGREEMENT_M: f64 = 0.02;

/// Least share of the sampled pixels whose depth must agree with the mesh's
/// ([`MESH_AGREEMENT_M`]): a mesh in another frame or of another building agrees nowhere, while
/// the pipeline's renders agree at nearly every pixel (anti-aliased edges and png16 rounding
/// aside).
pub const MIN_MESH_AGREEMENT: f64 = 0.8;

/// Frames and pixels sampled for the mesh check: up to this many frames, evenly spread, every
/// [`MESH_CHECK_STRIDE`]-th pixel in both directions.
const MESH_CHECK_FRAMES: usize = 8;
const MESH_CHECK_STRIDE: usize = 8;

/// Reads the mesh (the manifest's `mesh.file`, else `mesh.ply` when present) and checks it
/// against the frames' depth: the depth the mesh gives along sampled pixel rays must agree with
/// the frames' own (`mesh_mismatch` otherwise), so that depth later ray-cast from it, for photos
/// kept as keyframes, is in the keyframes' frame.
fn read_mesh(dataset: &Dataset) -> Result<Option<MeshFile>, DatasetError> {
    use sha2::Digest as _;
    let spec = dataset.manifest.mesh.as_ref();
    let name = spec.map_or(MESH_FILE, |m| m.file.as_str());
    if !valid_frame_name(name) || name.starts_with('.') {
        return Err(DatasetError::new(
            "manifest_invalid",
            Some("manifest.json".to_string()),
            format!(
                "mesh.file {name:?} must be a file name at the dataset's root ([A-Za-z0-9._-])"
            ),
        ));
    }
    let path = dataset.root.join(name);
    if !path.is_file() {
        return match spec {
            Some(_) => Err(DatasetError::new(
                "file_missing",
                Some(name.to_string()),
                "the manifest names a mesh file that the dataset does not have",
            )),
            None => Ok(None),
        };
    }
    let bad = |code: &'static str, message: String| {
        DatasetError::new(code, Some(name.to_string()), message)
    };
    let size = std::fs::metadata(&path)
        .map_err(|e| bad("mesh_invalid", e.to_string()))?
        .len();
    if size > MAX_MESH_BYTES {
        return Err(bad(
            "mesh_invalid",
            format!("the mesh is {size} bytes, more than the limit of {MAX_MESH_BYTES}"),
        ));
    }
    let bytes = std::fs::read(&path).map_err(|e| bad("mesh_invalid", e.to_string()))?;
    let sha256 = hex::encode(sha2::Sha256::digest(&bytes));
    if let Some(expected) = spec.and_then(|m| m.sha256.as_deref())
        && !expected.eq_ignore_ascii_case(&sha256)
    {
        return Err(bad(
            "mesh_invalid",
            format!("its SHA-256 is {sha256}, the manifest says {expected}"),
        ));
    }
    let mesh = crate::geometry::Mesh::from_ply(&bytes).map_err(|e| bad("mesh_invalid", e.0))?;
    let (agreement, compared) = mesh_agreement(dataset, &mesh)
        .map_err(|(file, e)| DatasetError::new("depth_invalid", Some(file), e))?;
    if compared > 0 && agreement < MIN_MESH_AGREEMENT {
        return Err(bad(
            "mesh_mismatch",
            format!(
                "the mesh does not agree with the keyframes' depth: {:.0} % of {compared} sampled \
                 pixels agree within {} cm (at least {:.0} % must); is it in the poses' frame and \
                 in metres?",
                agreement * 100.0,
                MESH_AGREEMENT_M * 100.0,
                MIN_MESH_AGREEMENT * 100.0
            ),
        ));
    }
    Ok(Some(MeshFile {
        file_name: name.to_string(),
        bytes,
        sha256,
        triangles: mesh.triangles.len(),
        agreement,
        compared,
    }))
}

/// The share of sampled depth pixels that the mesh's ray-cast depth agrees with, and how many
/// were compared (pixels with depth in both).
fn mesh_agreement(
    dataset: &Dataset,
    mesh: &crate::geometry::Mesh,
) -> Result<(f64, usize), (String, String)> {
    let with_depth: Vec<&Frame> = dataset
        .frames
        .iter()
        .filter(|f| f.depth.is_some())
        .collect();
    if with_depth.is_empty() {
        return Ok((1.0, 0));
    }
    let caster = crate::geometry::RayCaster::new(mesh);
    let picks = MESH_CHECK_FRAMES.min(with_depth.len());
    let (mut agree, mut compared) = (0usize, 0usize);
    for k in 0..picks {
        let frame = with_depth[k * with_depth.len() / picks];
        let file = frame.depth.as_ref().expect("filtered");
        let depth = super::depth::read(file).map_err(|e| (rel(&dataset.root, &file.path), e))?;
        let rotation = frame.world_from_camera.orientation();
        let origin = frame.world_from_camera.position();
        // A depth map smaller than the image (a sensor's) is compared at its own pixels, a
        // noisy one within three of its standard deviations.
        let stride = (MESH_CHECK_STRIDE * depth.width as usize / frame.width as usize).max(1);
        let (sx, sy) = (
            frame.width as f64 / depth.width as f64,
            frame.height as f64 / depth.height as f64,
        );
        let tolerance = MESH_AGREEMENT_M.max(3.0 * file.sigma_m);
        for v in (stride / 2..depth.height as usize).step_by(stride) {
            for u in (stride / 2..depth.width as usize).step_by(stride) {
                let Some(d) = depth.at(u as i64, v as i64) else {
                    continue;
                };
                let uv =
                    nalgebra::Point2::new((u as f64 + 0.5) * sx - 0.5, (v as f64 + 0.5) * sy - 0.5);
                let ray = rotation * frame.intrinsics.back_project(&uv, 1.0).coords;
                compared += 1;
                // A miss where the frame has depth disagrees.
                let d = d as f64;
                if caster
                    .first_hit(&origin, &ray, 1e4)
                    .is_some_and(|hit| (hit.t - d).abs() <= tolerance.max(0.01 * d))
                {
                    agree += 1;
                }
            }
        }
    }
    Ok((
        if compared == 0 {
            1.0
        } else {
            agree as f64 / compared as f64
        },
        compared,
    ))
}

fn read_manifest(root: &Path) -> Result<Manifest, DatasetError> {
    let file = "manifest.json".to_string();
    let bytes = std::fs::read(root.join(&file))
        .map_err(|e| DatasetError::new("manifest_missing", Some(file.clone()), e.to_string()))?;
    let manifest: Manifest = serde_json::from_slice(&bytes).map_err(|e| {
        DatasetError::new("manifest_invalid", Some(file.clone()), e.to_string()).at_line(e.line())
    })?;
    let bad = |message: String| {
        Err(DatasetError::new(
            "manifest_invalid",
            Some(file.clone()),
            message,
        ))
    };
    if manifest.format != "bimloc-keyframes" {
        return bad(format!(
            "format is {:?}, expected \"bimloc-keyframes\"",
            manifest.format
        ));
    }
    if manifest.version != 1 {
        return Err(DatasetError::new(
            "unsupported_version",
            Some(file),
            format!(
                "version {} is not supported (this service reads version 1)",
                manifest.version
            ),
        ));
    }
    if manifest.units != "m" {
        return bad(format!(
            "units {:?} are not supported, only \"m\"",
            manifest.units
        ));
    }
    if manifest.camera.model != "pinhole" {
        return bad(format!(
            "camera model {:?} is not supported, only \"pinhole\"",
            manifest.camera.model
        ));
    }
    let camera = &manifest.camera;
    if camera.width == 0 || camera.height == 0 || camera.width > 16384 || camera.height > 16384 {
        return bad(format!(
            "camera size {}x{} is out of range",
            camera.width, camera.height
        ));
    }
    if let Err(e) = camera.intrinsics().validate(camera.width, camera.height) {
        return Err(DatasetError::new(
            "intrinsics_invalid",
            Some(file),
            format!("camera: {e}"),
        ));
    }
    // Keyframes without depth (posed photos) are read; an import takes them only when it
    // appends them to a set with a mesh, which gives each its depth (`import::check`).
    if let Some(depth) = &manifest.depth {
        if depth.kind != "z" {
            return bad(format!(
                "depth kind {:?} is not supported, only \"z\" (planar depth)",
                depth.kind
            ));
        }
        if !(depth.scale.is_finite() && depth.scale > 0.0) {
            return bad(format!("depth scale {} must be positive", depth.scale));
        }
        if !(depth.sigma_m.is_finite() && (0.0..=MAX_DEPTH_SIGMA_M).contains(&depth.sigma_m)) {
            return bad(format!(
                "depth sigma_m {} must be between 0 and {MAX_DEPTH_SIGMA_M} (metres)",
                depth.sigma_m
            ));
        }
    }
    Ok(manifest)
}

/// Is `name` a valid frame name (`[A-Za-z0-9._-]{1,128}`)?
pub fn valid_frame_name(name: &str) -> bool {
    (1..=128).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'))
        && name != "."
        && name != ".."
}

fn read_poses(root: &Path, manifest: &Manifest) -> Result<Vec<Frame>, DatasetError> {
    let file = "poses.csv".to_string();
    let path = root.join(&file);
    if !path.is_file() {
        return Err(DatasetError::new(
            "poses_missing",
            Some(file),
            "poses.csv is missing",
        ));
    }
    let csv_err = |line: usize, message: String| {
        DatasetError::new("csv_invalid", Some(file.clone()), message).at_line(line)
    };
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(&path)
        .map_err(|e| csv_err(1, e.to_string()))?;
    let headers = reader
        .headers()
        .map_err(|e| csv_err(1, e.to_string()))?
        .clone();
    let required = ["name", "x", "y", "z", "qw", "qx", "qy", "qz"];
    let leading: Vec<&str> = headers.iter().take(required.len()).collect();
    if leading != required {
        return Err(csv_err(
            1,
            format!(
                "header must start with {}, found {}",
                required.join(","),
                leading.join(",")
            ),
        ));
    }
    let column = |name: &str| headers.iter().position(|h| h == name);
    let intrinsic_columns: Vec<Option<usize>> =
        ["fx", "fy", "cx", "cy"].iter().map(|c| column(c)).collect();
    let per_frame_intrinsics = match intrinsic_columns.iter().filter(|c| c.is_some()).count() {
        0 => None,
        4 => Some(
            intrinsic_columns
                .iter()
                .map(|c| c.unwrap())
                .collect::<Vec<_>>(),
        ),
        _ => {
            return Err(csv_err(
                1,
                "per-frame intrinsics need all four columns fx,fy,cx,cy".into(),
            ));
        }
    };
    let (space_col, storey_col, path_col, index_col) = (
        column("space"),
        column("storey"),
        column("path"),
        column("index"),
    );
    let camera = &manifest.camera;
    let depth = manifest.depth.as_ref();
    let mut names = HashSet::new();
    let mut frames = Vec::new();
    for (row, record) in reader.records().enumerate() {
        let line = row + 2;
        let record = record.map_err(|e| csv_err(line, e.to_string()))?;
        let number = |index: usize| -> Result<f64, DatasetError> {
            let text = record.get(index).unwrap_or("");
            let value: f64 = text.parse().map_err(|_| {
                csv_err(
                    line,
                    format!("column {}: {text:?} is not a number", &headers[index]),
                )
            })?;
            if !value.is_finite() {
                return Err(DatasetError::new(
                    "pose_invalid",
                    Some(file.clone()),
                    format!("column {}: {text} is not finite", &headers[index]),
                )
                .at_line(line));
            }
            Ok(value)
        };
        let name = record.get(0).unwrap_or("").to_string();
        if !valid_frame_name(&name) {
            return Err(csv_err(
                line,
                format!("frame name {name:?} is not [A-Za-z0-9._-]{{1,128}}"),
            ));
        }
        if !names.insert(name.clone()) {
            return Err(DatasetError::new(
                "duplicate_name",
                Some(file.clone()),
                format!("frame {name} appears twice"),
            )
            .at_line(line));
        }
        let position = Point3::new(number(1)?, number(2)?, number(3)?);
        let quaternion = Quaternion {
            qw: number(4)?,
            qx: number(5)?,
            qy: number(6)?,
            qz: number(7)?,
        };
        let orientation = quaternion
            .to_unit(Quaternion::UNIT_TOLERANCE)
            .map_err(|e| {
                DatasetError::new(
                    "pose_invalid",
                    Some(file.clone()),
                    format!("frame {name}: {e}"),
                )
                .at_line(line)
            })?;
        let intrinsics = match &per_frame_intrinsics {
            Some(cols) => {
                let k = Intrinsics {
                    fx: number(cols[0])?,
                    fy: number(cols[1])?,
                    cx: number(cols[2])?,
                    cy: number(cols[3])?,
                };
                k.validate(camera.width, camera.height).map_err(|e| {
                    DatasetError::new(
                        "intrinsics_invalid",
                        Some(file.clone()),
                        format!("frame {name}: {e}"),
                    )
                    .at_line(line)
                })?;
                k
            }
            None => camera.intrinsics(),
        };
        let text = |col: Option<usize>| {
            col.and_then(|c| record.get(c))
                .filter(|s| !s.is_empty())
                .map(str::to_string)
        };
        let index = match text(index_col) {
            Some(t) => Some(
                t.parse::<i64>()
                    .map_err(|_| csv_err(line, format!("column index: {t:?} is not an integer")))?,
            ),
            None => None,
        };
        let rgb = ["png", "jpg", "jpeg"]
            .iter()
            .map(|ext| root.join("rgb").join(format!("{name}.{ext}")))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                DatasetError::new(
                    "file_missing",
                    Some(format!("rgb/{name}.png")),
                    format!("frame {name} has no image in rgb/ (.png or .jpg)"),
                )
                .at_line(line)
            })?;
        let depth = match depth {
            Some(spec) => {
                let ext = match spec.encoding {
                    DepthEncoding::Png16 => "png",
                    DepthEncoding::Npy => "npy",
                };
                let path = root.join("depth").join(format!("{name}.{ext}"));
                if path.is_file() {
                    Some(DepthFile {
                        path,
                        encoding: spec.encoding,
                        scale: spec.scale,
                        sigma_m: spec.sigma_m,
                    })
                } else if manifest.role == Role::Keyframes {
                    return Err(DatasetError::new(
                        "file_missing",
                        Some(format!("depth/{name}.{ext}")),
                        format!("keyframe {name} has no depth file"),
                    ));
                } else {
                    None
                }
            }
            None => None,
        };
        frames.push(Frame {
            name,
            world_from_camera: WorldFromCamera::new(position, orientation),
            intrinsics,
            width: camera.width,
            height: camera.height,
            rgb,
            depth,
            space: text(space_col),
            storey: text(storey_col),
            path: text(path_col),
            index,
        });
    }
    if frames.is_empty() {
        return Err(DatasetError::new(
            "dataset_empty",
            Some(file),
            "poses.csv lists no frames",
        ));
    }
    Ok(frames)
}

fn read_spaces(root: &Path) -> Result<Vec<SpaceRecord>, DatasetError> {
    let file = "spaces.json".to_string();
    let path = root.join(&file);
    if !path.is_file() {
        return Ok(Vec::new());
    }
    let bytes = std::fs::read(&path)
        .map_err(|e| DatasetError::new("spaces_invalid", Some(file.clone()), e.to_string()))?;
    let spaces: SpacesFile = serde_json::from_slice(&bytes).map_err(|e| {
        DatasetError::new("spaces_invalid", Some(file.clone()), e.to_string()).at_line(e.line())
    })?;
    for space in &spaces.spaces {
        let finite = space.footprint.iter().flatten().all(|v| v.is_finite())
            && space.z_min.is_finite()
            && space.z_max.is_finite();
        if space.footprint.len() < 3 || !finite || space.z_max < space.z_min {
            return Err(DatasetError::new(
                "spaces_invalid",
                Some(file),
                format!(
                    "space {}: footprint needs at least 3 finite vertices and z_min <= z_max",
                    space.number
                ),
            ));
        }
    }
    Ok(spaces.spaces)
}

/// Checks image sizes and depth encodings by reading file headers (cheap: no pixel decoding).
pub fn validate_files(dataset: &Dataset) -> Result<(), DatasetError> {
    for frame in &dataset.frames {
        let rgb_name = rel(&dataset.root, &frame.rgb);
        let (w, h, _) = image_header(&frame.rgb)
            .map_err(|e| DatasetError::new("image_invalid", Some(rgb_name.clone()), e))?;
        if (w, h) != (frame.width, frame.height) {
            return Err(DatasetError::new(
                "image_size_mismatch",
                Some(rgb_name),
                format!(
                    "image is {w}x{h}, the intrinsics are for {}x{}",
                    frame.width, frame.height
                ),
            ));
        }
        if let Some(depth) = &frame.depth {
            let depth_name = rel(&dataset.root, &depth.path);
            match depth.encoding {
                DepthEncoding::Png16 => {
                    let (w, h, color) = image_header(&depth.path).map_err(|e| {
                        DatasetError::new("depth_invalid", Some(depth_name.clone()), e)
                    })?;
                    if color != image::ColorType::L16 {
                        return Err(DatasetError::new(
                            "depth_encoding_mismatch",
                            Some(depth_name),
                            format!(
                                "depth must be a 16-bit one-channel PNG (png16), found {color:?}"
                            ),
                        ));
                    }
                    if !depth_size_fits(w, h, frame.width, frame.height) {
                        return Err(depth_size_error(depth_name, w, h, frame));
                    }
                }
                DepthEncoding::Npy => {
                    let (h, w) = super::depth::npy_shape(&depth.path).map_err(|e| {
                        DatasetError::new("depth_encoding_mismatch", Some(depth_name.clone()), e)
                    })?;
                    let (w, h) = (
                        u32::try_from(w).unwrap_or(u32::MAX),
                        u32::try_from(h).unwrap_or(u32::MAX),
                    );
                    if !depth_size_fits(w, h, frame.width, frame.height) {
                        return Err(depth_size_error(depth_name, w, h, frame));
                    }
                }
            }
        }
    }
    Ok(())
}

fn depth_size_error(depth_name: String, w: u32, h: u32, frame: &Frame) -> DatasetError {
    DatasetError::new(
        "image_size_mismatch",
        Some(depth_name),
        format!(
            "depth is {w}x{h}, the image {}x{}: depth must be the image's size, or smaller with \
             its aspect ratio",
            frame.width, frame.height
        ),
    )
}

fn image_header(path: &Path) -> Result<(u32, u32, image::ColorType), String> {
    use image::ImageDecoder;
    let reader = image::ImageReader::open(path)
        .map_err(|e| e.to_string())?
        .with_guessed_format()
        .map_err(|e| e.to_string())?;
    let decoder = reader
        .into_decoder()
        .map_err(|e| format!("not a readable PNG or JPEG: {e}"))?;
    let (w, h) = decoder.dimensions();
    Ok((w, h, decoder.color_type()))
}
