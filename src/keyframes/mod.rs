//! Keyframe databases: reading datasets (format v1, Isaac Sim Replicator), extracting features
//! (ORB or SIFT, one kind per set) and lifting them to 3D, and the compact form they are stored
//! in.

pub mod archive;
pub mod dataset;
pub mod depth;
pub mod import;
pub mod isaac;
pub mod lift;
pub mod queue;

use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

pub use dataset::{Dataset, DatasetError, Frame, open};

use crate::vision::{self, Descriptors, FeatureKind, Features, Keypoint, OrbConfig, SiftConfig};

/// Everything that decides which features a keyframe gets. Stored with each keyframe set (JSON
/// in `keyframe_set.feature_config`), and applied to photos too, so both sides see the same
/// features: `kind` says which extractor runs, with its settings (`orb` or `sift`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureConfig {
    /// Absent in sets stored before SIFT existed: those are ORB.
    #[serde(default = "stored_before_sift")]
    pub kind: FeatureKind,
    pub orb: OrbConfig,
    #[serde(default)]
    pub sift: SiftConfig,
    pub lift: lift::LiftConfig,
}

fn stored_before_sift() -> FeatureKind {
    FeatureKind::Orb
}

/// The default kind ([`FeatureKind::default_kind`]) with every extractor's defaults.
impl Default for FeatureConfig {
    fn default() -> Self {
        Self::of_kind(FeatureKind::default_kind())
    }
}

impl FeatureConfig {
    /// The defaults with features of `kind`.
    pub fn of_kind(kind: FeatureKind) -> Self {
        Self {
            kind,
            orb: OrbConfig::default(),
            sift: SiftConfig::default(),
            lift: lift::LiftConfig::default(),
        }
    }

    /// The extractor's name with its settings, e.g. `orb-n2000-s1.2-l8-f7-p19-g8x6`.
    pub fn name(&self) -> String {
        match self.kind {
            FeatureKind::Orb => self.orb.name(),
            FeatureKind::Sift => self.sift.name(),
        }
    }

    /// Parses a stored config; a config that does not parse is an error, never a default.
    /// (A config without `kind`, as sets stored before SIFT have, is ORB.)
    pub fn from_stored(json: &str) -> Result<Self, String> {
        serde_json::from_str(json).map_err(|e| format!("stored feature config {json:?}: {e}"))
    }

    /// Extracts this config's features from a grey image, at most `max_features` of them when
    /// given (photos), else the config's own number.
    pub fn extract(
        &self,
        gray: &image::GrayImage,
        max_features: Option<usize>,
    ) -> Result<Features, vision::VisionError> {
        match self.kind {
            FeatureKind::Orb => {
                let mut orb = self.orb;
                if let Some(n) = max_features {
                    orb.max_features = n;
                }
                vision::extract_orb(gray, &orb)
            }
            FeatureKind::Sift => {
                let mut sift = self.sift;
                if let Some(n) = max_features {
                    sift.max_features = n;
                }
                vision::extract_sift(gray, &sift)
            }
        }
    }
}

/// A keyframe's features that have a 3D point, index for index.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeFeatures {
    pub keypoints: Vec<Keypoint>,
    pub descriptors: Descriptors,
    pub points_in_world: Vec<Point3<f64>>,
}

impl KeyframeFeatures {
    pub fn empty(kind: FeatureKind) -> Self {
        Self {
            keypoints: Vec::new(),
            descriptors: Descriptors::empty(kind),
            points_in_world: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// `uv_in_image` as little-endian f32 pairs.
    pub fn uv_blob(&self) -> Vec<u8> {
        self.keypoints
            .iter()
            .flat_map(|k| k.uv_in_image)
            .flat_map(f32::to_le_bytes)
            .collect()
    }

    /// size, angle, response, octave as little-endian f32 quadruples.
    pub fn meta_blob(&self) -> Vec<u8> {
        self.keypoints
            .iter()
            .flat_map(|k| [k.size, k.angle, k.response, k.octave as f32])
            .flat_map(f32::to_le_bytes)
            .collect()
    }

    /// The descriptors back to back: 32 bytes each (ORB), 128 (SIFT).
    pub fn descriptor_blob(&self) -> Vec<u8> {
        self.descriptors.to_bytes()
    }

    /// points_in_world as little-endian f64 triples.
    pub fn points_blob(&self) -> Vec<u8> {
        self.points_in_world
            .iter()
            .flat_map(|p| [p.x, p.y, p.z])
            .flat_map(f64::to_le_bytes)
            .collect()
    }

    /// Rebuilds features of `kind` from their stored blobs; `None` when the blobs disagree in
    /// length.
    pub fn from_blobs(
        kind: FeatureKind,
        count: usize,
        uv: &[u8],
        meta: &[u8],
        descriptors: &[u8],
        points: &[u8],
    ) -> Option<Self> {
        if uv.len() != count * 8
            || meta.len() != count * 16
            || descriptors.len() != count * kind.descriptor_bytes()
            || points.len() != count * 24
        {
            return None;
        }
        let f32s = |b: &[u8]| {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect::<Vec<_>>()
        };
        let uv = f32s(uv);
        let meta = f32s(meta);
        let keypoints = (0..count)
            .map(|i| Keypoint {
                uv_in_image: [uv[2 * i], uv[2 * i + 1]],
                size: meta[4 * i],
                angle: meta[4 * i + 1],
                response: meta[4 * i + 2],
                octave: meta[4 * i + 3] as i32,
            })
            .collect();
        let descriptors = Descriptors::from_bytes(kind, descriptors)?;
        let p: Vec<f64> = points
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let points_in_world = (0..count)
            .map(|i| Point3::new(p[3 * i], p[3 * i + 1], p[3 * i + 2]))
            .collect();
        Some(Self {
            keypoints,
            descriptors,
            points_in_world,
        })
    }
}

/// The config's features on the keyframe image, each keypoint lifted with the keyframe's depth
/// (the image's size or smaller with its aspect ratio; rendered or sensor depth, `depth.sigma_m`);
/// keypoints without reliable depth are dropped.
pub fn extract_keyframe_features(
    rgb: &image::RgbImage,
    depth: &lift::KeyframeDepth<'_>,
    intrinsics: &crate::geometry::Intrinsics,
    world_from_camera: &crate::geometry::WorldFromCamera,
    config: &FeatureConfig,
) -> Result<KeyframeFeatures, String> {
    let (width, height) = rgb.dimensions();
    if (depth.image_width, depth.image_height) != (width, height)
        || !dataset::depth_size_fits(depth.map.width, depth.map.height, width, height)
    {
        return Err(format!(
            "depth is {}x{}, image {width}x{height}: depth must be the image's size, or smaller \
             with its aspect ratio",
            depth.map.width, depth.map.height,
        ));
    }
    let gray = vision::to_gray(rgb);
    let features = config.extract(&gray, None).map_err(|e| e.to_string())?;
    let uv: Vec<Point2<f64>> = features
        .keypoints
        .iter()
        .map(|k| Point2::new(k.uv_in_image[0] as f64, k.uv_in_image[1] as f64))
        .collect();
    let lifted = lift::lift_keypoints(&uv, depth, intrinsics, world_from_camera, &config.lift);
    let keep: Vec<bool> = lifted.iter().map(Option::is_some).collect();
    let mut descriptors = features.descriptors;
    descriptors.retain_by(&keep);
    let keypoints = features
        .keypoints
        .into_iter()
        .zip(&keep)
        .filter_map(|(k, &kept)| kept.then_some(k))
        .collect();
    Ok(KeyframeFeatures {
        keypoints,
        descriptors,
        points_in_world: lifted.into_iter().flatten().collect(),
    })
}

/// Decodes a frame's RGB file (PNG or JPEG; alpha dropped, grey expanded).
pub fn read_rgb(path: &std::path::Path) -> Result<image::RgbImage, String> {
    let image = image::ImageReader::open(path)
        .map_err(|e| e.to_string())?
        .with_guessed_format()
        .map_err(|e| e.to_string())?
        .decode()
        .map_err(|e| e.to_string())?;
    Ok(image.into_rgb8())
}
