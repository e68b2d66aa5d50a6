//! The shortlist: the keyframes nearest to a pose (the coarse pose, or the first solved pose
//! when re-matching), by position and viewing direction, those that see what a camera at the
//! pose would see first.

use crate::geometry::{Intrinsics, WorldFromCamera, angle_between_deg};
use crate::store::keyframes::IndexedKeyframe;

use super::LocalizeConfig;

/// The image a camera at the shortlist's pose takes: its intrinsics and size in pixels (the
/// photo's, as resampled for matching).
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    pub intrinsics: &'a Intrinsics,
    pub width: u32,
    pub height: u32,
}

/// Keyframes ranked by score that are tested for what they see, per keyframe taken.
const SEEING_POOL: usize = 4;
/// Keyframe points tested per keyframe, at most (evenly strided over its features).
const SEEING_SAMPLES: usize = 64;
/// A point counts as seen when it projects within this share of the image's width and height
/// beyond its sides: a prior 10 deg off moves projections by 17 % of a 60 deg image.
const SEEING_MARGIN: f64 = 0.25;

/// The `top_k` keyframes nearest to `pose` by the shortlist score (position distance in metres,
/// its vertical part times `vertical_weight`, plus viewing-angle difference over
/// `degrees_per_metre`), among those looking at most `max_view_angle_deg` away from its
/// direction; nearest first.
///
/// Height weighs more than plan distance because floors are opaque: measured on the FZK demo,
/// the six keyframes nearest (by plain distance) to both attic photos were on the ground floor
/// 2.6-3.7 m below them and saw none of what the photos see, while the attic's own keyframes
/// were farther along the plan.
pub fn shortlist<'a>(
    keyframes: &'a [IndexedKeyframe],
    pose: &WorldFromCamera,
    config: &LocalizeConfig,
    top_k: usize,
) -> Vec<&'a IndexedKeyframe> {
    let mut scored = scored(keyframes, pose, config);
    scored.truncate(top_k);
    scored
}

/// [`shortlist`], but with `view` and `config.shortlist_min_seen` > 0, of the
/// `SEEING_POOL * top_k` nearest those whose 3D points a camera at `pose` sees (at least that
/// share of a sample of them project into `view`'s image, widened by a quarter on each side)
/// come first, each group nearest first. Near is not the same as seeing the same thing: a
/// keyframe a metre away can look the other way or stand behind a wall in the next room,
/// and a photo a metre from a wall sees little that the keyframes nearest it see.
pub fn shortlist_seeing<'a>(
    keyframes: &'a [IndexedKeyframe],
    pose: &WorldFromCamera,
    view: Option<View<'_>>,
    config: &LocalizeConfig,
    top_k: usize,
) -> Vec<&'a IndexedKeyframe> {
    let min_seen = config.shortlist_min_seen;
    let Some(view) = view.filter(|_| min_seen > 0.0) else {
        return shortlist(keyframes, pose, config, top_k);
    };
    let mut pool = scored(keyframes, pose, config);
    pool.truncate(top_k.saturating_mul(SEEING_POOL));
    let camera_from_world = pose.inverse();
    let (seeing, blind): (Vec<_>, Vec<_>) = pool
        .into_iter()
        .partition(|kf| seen_share(kf, &camera_from_world, &view) >= min_seen);
    seeing.into_iter().chain(blind).take(top_k).collect()
}

/// The share of a sample of `keyframe`'s 3D points that a camera at `camera_from_world` sees
/// within `view`'s widened image (0 for a keyframe without points).
pub fn seen_share(
    keyframe: &IndexedKeyframe,
    camera_from_world: &crate::geometry::CameraFromWorld,
    view: &View<'_>,
) -> f64 {
    let points = &keyframe.features.points_in_world;
    if points.is_empty() {
        return 0.0;
    }
    let stride = points.len().div_ceil(SEEING_SAMPLES).max(1);
    let (w, h) = (view.width as f64, view.height as f64);
    let (mx, my) = (SEEING_MARGIN * w, SEEING_MARGIN * h);
    let (mut tested, mut seen) = (0usize, 0usize);
    for point_in_world in points.iter().step_by(stride) {
        tested += 1;
        let point_in_camera = camera_from_world.point_in_camera(point_in_world);
        if point_in_camera.z < 0.1 {
            continue;
        }
        if let Some(uv) = view.intrinsics.project(&point_in_camera)
            && uv.x >= -mx
            && uv.x < w + mx
            && uv.y >= -my
            && uv.y < h + my
        {
            seen += 1;
        }
    }
    seen as f64 / tested as f64
}

/// Every keyframe looking at most `max_view_angle_deg` away from `pose`'s direction, nearest
/// by the shortlist score first (ties by id).
fn scored<'a>(
    keyframes: &'a [IndexedKeyframe],
    pose: &WorldFromCamera,
    config: &LocalizeConfig,
) -> Vec<&'a IndexedKeyframe> {
    let forward = pose.forward();
    let mut scored: Vec<(f64, &IndexedKeyframe)> = keyframes
        .iter()
        .filter(|kf| {
            let cos = kf
                .world_from_camera
                .forward()
                .dot(&forward)
                .clamp(-1.0, 1.0);
            cos.acos().to_degrees() <= config.max_view_angle_deg
        })
        .map(|kf| {
            let d = kf.world_from_camera.position() - pose.position();
            let distance = (d.x * d.x
                + d.y * d.y
                + (config.vertical_weight * d.z) * (config.vertical_weight * d.z))
                .sqrt();
            let angle = angle_between_deg(&kf.world_from_camera.orientation(), &pose.orientation());
            (distance + angle / config.degrees_per_metre, kf)
        })
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.id.cmp(&b.1.id)));
    scored.into_iter().map(|(_, kf)| kf).collect()
}

#[cfg(test)]
mod tests {
    use nalgebra::{Point3, UnitQuaternion, Vector3};

    use super::*;
    use crate::keyframes::KeyframeFeatures;
    use crate::vision::{Descriptors, FeatureKind};

    /// A camera at `position` looking along world `dir` (horizontal), OpenCV frame: z forward,
    /// y down (world -Z).
    fn looking(position: Point3<f64>, dir: Vector3<f64>) -> WorldFromCamera {
        let z = dir.normalize();
        let y = Vector3::new(0.0, 0.0, -1.0);
        let x = y.cross(&z);
        let rotation = nalgebra::Matrix3::from_columns(&[x, y, z]);
        WorldFromCamera::new(
            position,
            UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(
                rotation,
            )),
        )
    }

    fn keyframe(
        id: i64,
        pose: WorldFromCamera,
        points_in_world: Vec<Point3<f64>>,
    ) -> IndexedKeyframe {
        IndexedKeyframe {
            id,
            name: format!("k{id}"),
            world_from_camera: pose,
            intrinsics: INTRINSICS,
            features: KeyframeFeatures {
                keypoints: Vec::new(),
                descriptors: Descriptors::empty(FeatureKind::Sift),
                points_in_world,
            },
        }
    }

    const INTRINSICS: Intrinsics = Intrinsics {
        fx: 277.0,
        fy: 277.0,
        cx: 160.0,
        cy: 120.0,
    };

    /// Points on the wall x = `x`, y in -2..2, z in 0..3.
    fn wall_x(x: f64) -> Vec<Point3<f64>> {
        (0..100)
            .map(|i| Point3::new(x, -2.0 + 0.4 * (i % 10) as f64, 0.3 * (i / 10) as f64))
            .collect()
    }

    #[test]
    fn keyframes_that_see_what_the_pose_sees_come_first() {
        // The pose looks at the wall x = 2 from a metre before it. Keyframe 1 stands beside the
        // pose turned 60 deg (the nearer by the plain score: 0.3 m + 60 / 30) and sees the wall
        // y = 5, out of the pose's view; keyframe 2 stands 2.5 m back, looking at the pose's wall.
        let pose = looking(Point3::new(1.0, 0.0, 1.5), Vector3::x());
        let beside = keyframe(
            1,
            looking(Point3::new(1.0, 0.3, 1.5), Vector3::new(0.5, 0.866, 0.0)),
            (0..100)
                .map(|i| Point3::new(1.5 + 0.3 * (i % 10) as f64, 5.0, 0.3 * (i / 10) as f64))
                .collect(),
        );
        let back = keyframe(
            2,
            looking(Point3::new(-1.5, 0.0, 1.5), Vector3::x()),
            wall_x(2.0),
        );
        let keyframes = vec![beside, back];
        let config = LocalizeConfig {
            shortlist_min_seen: 0.1,
            ..LocalizeConfig::default()
        };
        let view = View {
            intrinsics: &INTRINSICS,
            width: 320,
            height: 240,
        };
        let camera_from_world = pose.inverse();
        assert_eq!(seen_share(&keyframes[0], &camera_from_world, &view), 0.0);
        // A fifth of the sampled wall points lie in the widened image a metre before it.
        assert!(seen_share(&keyframes[1], &camera_from_world, &view) >= 0.15);

        let by_distance = shortlist(&keyframes, &pose, &config, 1);
        assert_eq!(
            by_distance[0].id, 1,
            "the nearer keyframe by the plain score"
        );
        let seeing = shortlist_seeing(&keyframes, &pose, Some(view), &config, 1);
        assert_eq!(seeing[0].id, 2);
        // Blind keyframes still fill the shortlist when too few see, and 0 turns it off.
        let both = shortlist_seeing(&keyframes, &pose, Some(view), &config, 2);
        assert_eq!(both.iter().map(|k| k.id).collect::<Vec<_>>(), vec![2, 1]);
        let off = LocalizeConfig {
            shortlist_min_seen: 0.0,
            ..config
        };
        assert_eq!(
            shortlist_seeing(&keyframes, &pose, Some(view), &off, 1)[0].id,
            1
        );
        assert_eq!(
            shortlist_seeing(&keyframes, &pose, None, &config, 1)[0].id,
            1
        );
    }
}
