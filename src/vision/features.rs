//! The feature kinds a keyframe set can be built with, and their descriptors.
//!
//! - **ORB** (`orb`): 256-bit binary descriptors matched by Hamming distance. The design's
//!   feature: cheap to extract, 32 bytes a feature.
//! - **RootSIFT** (`sift`): OpenCV's SIFT (`features2d`), whose descriptor is 128 values of
//!   0-255, stored as they come (128 bytes a feature); the matcher L1-normalises them and takes
//!   the square root (Arandjelović & Zisserman 2012), so that Euclidean distance between the
//!   results compares histograms by the Hellinger kernel. Across the gap between renders and
//!   photos (other light, noise, blur, viewpoint) it keeps far more correct matches than ORB
//!   (`docs/benchmarks.md`).

use opencv::core::KeyPoint;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

/// Which descriptor a keyframe set (and every photo matched against it) uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FeatureKind {
    /// ORB, 256-bit binary.
    Orb,
    /// RootSIFT, 128 dimensions.
    Sift,
}

impl FeatureKind {
    /// The kind imports use when they do not name one: the one `docs/benchmarks.md` found to
    /// refine the most photos within the speed budget.
    pub const fn default_kind() -> Self {
        FeatureKind::Sift
    }

    /// Whether descriptors of one point at different image scales still match: SIFT's do,
    /// ORB's only partly (its pyramid is coarse), so ORB photos are matched at the keyframes'
    /// resolution only (measured on the Institute: ORB re-matched at the photo's 640x480 against
    /// 320x240 keyframes had 15-45 % inliers, and one pose 24 cm / 6.6 deg off passed).
    pub fn is_scale_invariant(self) -> bool {
        match self {
            Self::Orb => false,
            Self::Sift => true,
        }
    }

    /// Bytes a stored descriptor takes.
    pub fn descriptor_bytes(self) -> usize {
        match self {
            Self::Orb => 32,
            Self::Sift => 128,
        }
    }

    /// The name used in the API, the configuration and the stored feature config.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Orb => "orb",
            Self::Sift => "sift",
        }
    }
}

impl std::str::FromStr for FeatureKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "orb" => Ok(Self::Orb),
            "sift" | "rootsift" => Ok(Self::Sift),
            other => Err(format!("unknown feature kind {other:?}: orb or sift")),
        }
    }
}

impl std::fmt::Display for FeatureKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A 256-bit ORB descriptor.
pub type Descriptor = [u8; 32];

/// A SIFT descriptor as OpenCV computes it: 128 values of 0-255.
pub type SiftDescriptor = [u8; 128];

/// Descriptors of one image, of one kind.
#[derive(Debug, Clone, PartialEq)]
pub enum Descriptors {
    Orb(Vec<Descriptor>),
    Sift(Vec<SiftDescriptor>),
}

impl Descriptors {
    pub fn empty(kind: FeatureKind) -> Self {
        match kind {
            FeatureKind::Orb => Self::Orb(Vec::new()),
            FeatureKind::Sift => Self::Sift(Vec::new()),
        }
    }

    pub fn kind(&self) -> FeatureKind {
        match self {
            Self::Orb(_) => FeatureKind::Orb,
            Self::Sift(_) => FeatureKind::Sift,
        }
    }

    pub fn len(&self) -> usize {
        match self {
            Self::Orb(d) => d.len(),
            Self::Sift(d) => d.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The descriptors back to back, as stored.
    pub fn to_bytes(&self) -> Vec<u8> {
        match self {
            Self::Orb(d) => d.as_flattened().to_vec(),
            Self::Sift(d) => d.as_flattened().to_vec(),
        }
    }

    /// Descriptors of `kind` from their stored bytes; `None` unless the length is a multiple of
    /// the descriptor size.
    pub fn from_bytes(kind: FeatureKind, bytes: &[u8]) -> Option<Self> {
        let size = kind.descriptor_bytes();
        if !bytes.len().is_multiple_of(size) {
            return None;
        }
        Some(match kind {
            FeatureKind::Orb => Self::Orb(
                bytes
                    .chunks_exact(size)
                    .map(|c| c.try_into().expect("32 bytes"))
                    .collect(),
            ),
            FeatureKind::Sift => Self::Sift(
                bytes
                    .chunks_exact(size)
                    .map(|c| c.try_into().expect("128 bytes"))
                    .collect(),
            ),
        })
    }

    /// Keeps the descriptors whose `keep` is true (index for index).
    pub fn retain_by(&mut self, keep: &[bool]) {
        fn retain<T>(v: &mut Vec<T>, keep: &[bool]) {
            let mut i = 0;
            v.retain(|_| {
                let k = keep.get(i).copied().unwrap_or(false);
                i += 1;
                k
            });
        }
        match self {
            Self::Orb(d) => retain(d, keep),
            Self::Sift(d) => retain(d, keep),
        }
    }
}

/// A keypoint in image pixels (OpenCV convention), with its scale and orientation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Keypoint {
    pub uv_in_image: [f32; 2],
    /// Diameter of the described patch, pixels.
    pub size: f32,
    /// Orientation, degrees.
    pub angle: f32,
    pub response: f32,
    /// Pyramid level (OpenCV's packed octave for SIFT).
    pub octave: i32,
}

impl Keypoint {
    pub(super) fn from_cv(kp: &KeyPoint) -> Self {
        let pt = kp.pt();
        Self {
            uv_in_image: [pt.x, pt.y],
            size: kp.size(),
            angle: kp.angle(),
            response: kp.response(),
            octave: kp.octave(),
        }
    }
}

/// Keypoints with their descriptors, index for index.
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    pub keypoints: Vec<Keypoint>,
    pub descriptors: Descriptors,
}

impl Features {
    pub fn empty(kind: FeatureKind) -> Self {
        Self {
            keypoints: Vec::new(),
            descriptors: Descriptors::empty(kind),
        }
    }

    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    pub fn kind(&self) -> FeatureKind {
        self.descriptors.kind()
    }
}
