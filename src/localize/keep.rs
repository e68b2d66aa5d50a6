//! The map that learns the real building: a photo localized with confidence, kept as a keyframe
//! of its set.
//!
//! The keyframes are renders of the BIM; a real building's surfaces do not look like them. A photo
//! whose pose is confident carries what the renders lack, its real appearance, and the set's mesh
//! gives it what a photo lacks, depth: ray-cast at the refined pose, then lifted like an imported
//! keyframe's (the same features, the same discontinuity and crease tests). Later photos of the
//! same place then match real appearance.
//!
//! A wrong keyframe would poison the set (photos matching it would inherit its error), so only a
//! pose that passes every check here is kept, beyond those that made it refined:
//! - at least [`KeepConfig::min_inliers`] inliers, a camera centre determined to
//!   [`KeepConfig::max_position_std_m`] and a median reprojection error under
//!   [`KeepConfig::max_reprojection_px`];
//! - the mesh agrees: of the inliers' 3D points (lifted from the keyframes' depth), at least
//!   [`KeepConfig::min_visible_share`] are the first surface the mesh shows along the ray from the
//!   refined camera centre (within [`KeepConfig::visible_tolerance_m`]). A pose behind a wall, or
//!   in a room that the points are not in, sees other surfaces first; a mesh in another frame
//!   than the keyframes' agrees nowhere.
//!
//! What these checks cannot tell apart: a photo matched to a room that looks and is built exactly
//! like the one it was taken in (both are consistent with the mesh). Keeping is opt-in per
//! request for that reason, and a kept keyframe can be listed and removed.

use serde::{Deserialize, Serialize};

use super::correspondences::{resample_scale, rgb_at};
use super::index::ProjectIndex;
use super::photo::Photo;
use super::{Answer, LocalizeConfig};
use crate::geometry::{Point3, Sight, WorldFromCamera};
use crate::keyframes::depth::DepthMap;
use crate::store::keyframes::NewKeyframe;

/// When a refined photo is kept as a keyframe (see the module's documentation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KeepConfig {
    /// PnP inliers at least (twice the 20 a refined answer needs).
    pub min_inliers: usize,
    /// The camera centre's standard deviation along its least determined direction, at most
    /// (metres).
    pub max_position_std_m: f64,
    /// Median reprojection error of the inliers, at most (pixels of the uploaded photo).
    pub max_reprojection_px: f64,
    /// Share of the inliers' points the mesh must show first along their rays, at least.
    pub min_visible_share: f64,
    /// How far before or behind the point the mesh's first surface may be, metres (or 2 % of
    /// the distance, when more).
    pub visible_tolerance_m: f64,
    /// Lifted features the kept keyframe must have, at least.
    pub min_features: usize,
}

impl Default for KeepConfig {
    fn default() -> Self {
        Self {
            min_inliers: 40,
            max_position_std_m: 0.05,
            max_reprojection_px: 2.0,
            min_visible_share: 0.9,
            visible_tolerance_m: 0.05,
            min_features: 100,
        }
    }
}

/// The `kept` field of an answer whose request asked to keep the photo.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeptReport {
    /// The new keyframe's id (null: not kept).
    pub keyframe_id: Option<i64>,
    /// Why it was not kept: `not_refined`, `no_mesh`, `few_inliers`, `uncertain`,
    /// `inconsistent` (the inliers do not reproject at the pose), `mesh_disagrees`,
    /// `few_features`, `set_replaced`, `no_keyframes`.
    pub reason: Option<String>,
    /// Share of the inliers' points the mesh shows first from the refined pose (null when not
    /// checked).
    pub visible_share: Option<f64>,
    /// Features of the new keyframe.
    pub features: Option<usize>,
}

impl KeptReport {
    pub fn refused(reason: &str, visible_share: Option<f64>) -> Self {
        Self {
            keyframe_id: None,
            reason: Some(reason.to_string()),
            visible_share,
            features: None,
        }
    }
}

/// A keyframe made from a photo, ready to store.
pub struct PhotoKeyframe {
    /// The keyframe set it was made for (the index's).
    pub set_id: String,
    pub keyframe: NewKeyframe,
    pub visible_share: f64,
}

/// Why a photo is not kept, with the visibility share when it was measured.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    pub reason: &'static str,
    pub visible_share: Option<f64>,
}

fn refuse(reason: &'static str) -> Refusal {
    Refusal {
        reason,
        visible_share: None,
    }
}

/// Of `points_in_world`, the share that the mesh shows first along the ray from `centre`.
pub fn visible_share(
    raycaster: &crate::geometry::RayCaster,
    centre: &Point3<f64>,
    points_in_world: &[Point3<f64>],
    tolerance_m: f64,
) -> f64 {
    if points_in_world.is_empty() {
        return 0.0;
    }
    let seen = points_in_world
        .iter()
        .filter(|point| raycaster.sight(centre, point, tolerance_m, 0.02) == Sight::Seen)
        .count();
    seen as f64 / points_in_world.len() as f64
}

/// The photo of `answer` as a keyframe of `index`'s set, or why it does not qualify.
pub fn photo_keyframe(
    index: &ProjectIndex,
    photo: &Photo,
    answer: &Answer,
    localize: &LocalizeConfig,
    config: &KeepConfig,
) -> Result<PhotoKeyframe, Refusal> {
    if !answer.refined {
        return Err(refuse("not_refined"));
    }
    let Some(raycaster) = index.raycaster.as_deref() else {
        return Err(refuse("no_mesh"));
    };
    if answer.inliers < config.min_inliers {
        return Err(refuse("few_inliers"));
    }
    let certain = answer
        .position_std_m
        .is_some_and(|s| s <= config.max_position_std_m)
        && answer
            .reprojection_error_px
            .is_some_and(|e| e <= config.max_reprojection_px);
    if !certain {
        return Err(refuse("uncertain"));
    }
    let pose: WorldFromCamera = answer.pose.to_pose();
    let inliers: Vec<_> = answer
        .matches
        .iter()
        .flat_map(|m| m.inliers.iter())
        .collect();
    let points: Vec<Point3<f64>> = inliers
        .iter()
        .map(|m| Point3::from(m.point_in_world))
        .collect();
    // The inliers must agree with the pose being kept (checked here, not taken from the solver).
    let camera_from_world = pose.inverse();
    let mut errors: Vec<f64> = inliers
        .iter()
        .map(|m| {
            photo
                .intrinsics
                .project(&camera_from_world.point_in_camera(&Point3::from(m.point_in_world)))
                .map_or(f64::INFINITY, |uv| {
                    ((uv.x - m.uv_in_photo[0] as f64).powi(2)
                        + (uv.y - m.uv_in_photo[1] as f64).powi(2))
                    .sqrt()
                })
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    if errors.len() < config.min_inliers || errors[errors.len() / 2] > config.max_reprojection_px {
        return Err(refuse("inconsistent"));
    }
    let share = visible_share(
        raycaster,
        &pose.position(),
        &points,
        config.visible_tolerance_m,
    );
    if share < config.min_visible_share {
        return Err(Refusal {
            reason: "mesh_disagrees",
            visible_share: Some(share),
        });
    }
    // At the keyframes' scale, as the photo was matched.
    let (rgb, intrinsics, _) = rgb_at(photo, resample_scale(index, photo, localize));
    let (width, height) = rgb.dimensions();
    let lift = &index.feature_config.lift;
    let metres = raycaster.depth_image(&pose, &intrinsics, width, height, lift.max_depth_m);
    let depth = DepthMap {
        width,
        height,
        metres,
    };
    let features = crate::keyframes::extract_keyframe_features(
        &rgb,
        &crate::keyframes::lift::KeyframeDepth::exact(&depth),
        &intrinsics,
        &pose,
        &index.feature_config,
    )
    .map_err(|_| refuse("few_features"))?;
    if features.len() < config.min_features {
        return Err(Refusal {
            reason: "few_features",
            visible_share: Some(share),
        });
    }
    let mut image = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut image, 92)
        .encode_image(&rgb)
        .expect("JPEG encoding of an RGB image into memory");
    let depth_png = crate::keyframes::depth::png16_millimetres(&depth);
    let name = format!("photo-{}", &uuid::Uuid::new_v4().simple().to_string()[..12]);
    Ok(PhotoKeyframe {
        set_id: index.set_id.clone(),
        keyframe: NewKeyframe {
            name,
            world_from_camera: pose,
            intrinsics,
            width,
            height,
            space: answer.space.as_ref().map(|s| s.number.clone()),
            storey: answer.space.as_ref().map(|s| s.storey.clone()),
            path: None,
            path_index: None,
            image_format: "jpeg",
            image,
            depth: Some(("png16", 0.001, depth_png)),
            features,
        },
        visible_share: share,
    })
}
