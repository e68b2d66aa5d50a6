//! The shortlist: the keyframes nearest to a pose (the coarse pose, or the first solved pose
//! when re-matching), by position and viewing direction.

use crate::geometry::{WorldFromCamera, angle_between_deg};
use crate::store::keyframes::IndexedKeyframe;

use super::LocalizeConfig;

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
    scored.into_iter().take(top_k).map(|(_, kf)| kf).collect()
}
