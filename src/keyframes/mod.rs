//! Keyframe databases: reading datasets (format v1, Isaac Sim Replicator), extracting ORB
//! features and lifting them to 3D, and the compact form they are stored in.

pub mod archive;
pub mod dataset;
pub mod depth;
pub mod import;
pub mod isaac;
pub mod lift;

use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

pub use dataset::{Dataset, DatasetError, Frame, open};

use crate::vision::{self, Descriptor, Keypoint, OrbConfig};

/// Everything that decides which features a keyframe gets. Stored with each keyframe set, and
/// applied to photos too (ORB part), so both sides see the same features.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct FeatureConfig {
    pub orb: OrbConfig,
    pub lift: lift::LiftConfig,
}

/// A keyframe's features that have a 3D point, index for index.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct KeyframeFeatures {
    pub keypoints: Vec<Keypoint>,
    pub descriptors: Vec<Descriptor>,
    pub points_in_world: Vec<Point3<f64>>,
}

impl KeyframeFeatures {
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

    pub fn descriptor_blob(&self) -> Vec<u8> {
        self.descriptors.as_flattened().to_vec()
    }

    /// points_in_world as little-endian f64 triples.
    pub fn points_blob(&self) -> Vec<u8> {
        self.points_in_world
            .iter()
            .flat_map(|p| [p.x, p.y, p.z])
            .flat_map(f64::to_le_bytes)
            .collect()
    }

    /// Rebuilds features from their stored blobs; `None` when the blobs disagree in length.
    pub fn from_blobs(
        count: usize,
        uv: &[u8],
        meta: &[u8],
        descriptors: &[u8],
        points: &[u8],
    ) -> Option<Self> {
        if uv.len() != count * 8
            || meta.len() != count * 16
            || descriptors.len() != count * 32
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
        let descriptors = descriptors
            .chunks_exact(32)
            .map(|c| c.try_into().unwrap())
            .collect();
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

/// ORB on the keyframe image, each keypoint lifted with the keyframe's depth; keypoints without
/// reliable depth are dropped.
pub fn extract_keyframe_features(
    rgb: &image::RgbImage,
    depth: &depth::DepthMap,
    frame: &Frame,
    config: &FeatureConfig,
) -> Result<KeyframeFeatures, String> {
    if (depth.width, depth.height) != rgb.dimensions() {
        return Err(format!(
            "depth is {}x{}, image {}x{}",
            depth.width,
            depth.height,
            rgb.width(),
            rgb.height()
        ));
    }
    let gray = vision::to_gray(rgb);
    let features = vision::extract_orb(&gray, &config.orb).map_err(|e| e.to_string())?;
    let uv: Vec<Point2<f64>> = features
        .keypoints
        .iter()
        .map(|k| Point2::new(k.uv_in_image[0] as f64, k.uv_in_image[1] as f64))
        .collect();
    let lifted = lift::lift_keypoints(
        &uv,
        depth,
        &frame.intrinsics,
        &frame.world_from_camera,
        &config.lift,
    );
    let mut out = KeyframeFeatures::default();
    for ((keypoint, descriptor), point) in features
        .keypoints
        .into_iter()
        .zip(features.descriptors)
        .zip(lifted)
    {
        if let Some(point_in_world) = point {
            out.keypoints.push(keypoint);
            out.descriptors.push(descriptor);
            out.points_in_world.push(point_in_world);
        }
    }
    Ok(out)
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
