//! Places: for a photo without a usable prior, the keyframes the vocabulary ranks first
//! ([`super::vocabulary`]), grouped into places by what they see, best place first. Each place
//! is matched and solved alone: pooling the correspondences of keyframes that stand in other
//! rooms only dilutes RANSAC's inliers.
//!
//! Two keyframes see the same place when their 3D points (lifted from depth) fall in the same
//! cells of a 0.5 m grid: the share of the smaller set's cells that both occupy. Greedily, the
//! best ranked keyframe not yet placed opens a place, and the ranked keyframes that overlap it
//! join, up to `max_members`. A place's score is the sum of its best two members' scores (the
//! inliers of a pose fitted to their ratio-test matches with the photo, [`verified_inliers`],
//! [`super::rank_places`]): two keyframes of one place that
//! both look like the photo outweigh one that does alone, and a place is not favoured for having
//! more keyframes laid out where it is.

use nalgebra::Point3;

/// How places are formed and tried.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PlacesConfig {
    /// Keyframes ranked by the vocabulary that are grouped into places, at least
    /// ([`Self::candidates_for`]).
    pub candidates: usize,
    /// ... and at least this share of the keyframes searched (0: `candidates` alone). The
    /// vocabulary ranks a photo's place lower the more keyframes compete with it, so a fixed
    /// count finds fewer places in a denser or larger set: without a prior, the Institute at
    /// 3400 keyframes refined 15 of 20 photos with 100 candidates and 19 with a tenth (340), and
    /// 15 / 17 of 20 photos it was never tuned on; at 2177 keyframes 18 / 19 and 16 / 16. Sets
    /// under 1000 keyframes keep 100 (docs/benchmarks.md 0n).
    pub candidates_share: f64,
    /// Of the candidates, the best by distinct signature agreements
    /// ([`super::vocabulary::InvertedFile::distinct_agreements`]) that are re-ranked by
    /// matching, and grouped (0, the default: every candidate). 50 kept the place recall of
    /// three buildings' photos at about half the re-ranking's cost, but one Institute photo of
    /// 20 that refined through its second place no longer did (docs/benchmarks.md).
    pub reranked: usize,
    /// The photo's strongest features (by detector response) that re-rank the vocabulary's
    /// candidates, at most (the place's own matching uses them all).
    pub rank_features: usize,
    /// Keyframes of a place matched against at most.
    pub max_members: usize,
    /// Keyframes nearest the place's best ranked one (by the shortlist's score at its pose)
    /// matched against too.
    pub neighbours: usize,
    /// Places matched and solved at most, best first; the place of the keyframe ranked first
    /// is always among them ([`keep_tried`]).
    pub tried: usize,
    /// Two keyframes see the same place when at least this share of the smaller one's grid
    /// cells are the other's too.
    pub min_overlap: f64,
    /// A place's score is the sum of its best this many members' retrieval scores (0: of all
    /// its members). A sum over every member also counts how densely keyframes were laid out
    /// where the place is: the Institute rendered with the inner loop (1626 keyframes instead
    /// of 1416) refined 14 of 20 photos without a prior with it, 15 with the best two (FZK
    /// demo: 11 of 12 either way; docs/benchmarks.md 0c). Two keep a second keyframe's
    /// agreement in the score.
    pub members_scored: usize,
    /// Each re-ranked candidate's matches are checked by a PnP-RANSAC of at most this many
    /// samples on their 2D-3D pairs (the keyframe's points), and it is ranked by the inliers
    /// (0: by the number of matches, unchecked). See [`verified_inliers`].
    pub verify_samples: usize,
    /// With `reranked` N > 0: the N are the candidates whose distinct signature agreements,
    /// taken as matches ([`super::vocabulary::InvertedFile::signature_matches`]), one pose
    /// explains best (a PnP-RANSAC of `verify_samples` samples), instead of those with the
    /// most agreements, unchecked.
    pub verify_signatures: bool,
    /// The candidates are re-ranked in the vocabulary's order, [`RERANK_BATCH`] at a time,
    /// until one has this many verified inliers; those not reached are left out of the
    /// ranking (0: every candidate is re-ranked).
    pub rerank_stop_inliers: usize,
}

/// Candidates re-ranked at a time when `rerank_stop_inliers` is set.
pub const RERANK_BATCH: usize = 20;

impl PlacesConfig {
    /// The candidates a search among `searched` keyframes ranks: `candidates`, or
    /// `candidates_share` of them if more.
    pub fn candidates_for(&self, searched: usize) -> usize {
        let share = (self.candidates_share.max(0.0) * searched as f64).ceil() as usize;
        self.candidates.max(share)
    }
}

impl Default for PlacesConfig {
    fn default() -> Self {
        Self {
            candidates: 100,
            candidates_share: 0.1,
            reranked: 0,
            rank_features: 500,
            max_members: 6,
            neighbours: 6,
            tried: 3,
            min_overlap: 0.2,
            members_scored: 2,
            verify_samples: 200,
            verify_signatures: false,
            rerank_stop_inliers: 15,
        }
    }
}

/// Fewer inliers than this in a candidate's check counts as none.
pub const VERIFY_MIN_INLIERS: usize = 6;

/// A candidate keyframe's check: its `matches` with the photo (photo keypoint, keyframe
/// feature, Lowe's ratio) as 2D-3D pairs, the keyframe's point of each feature, solved by
/// PnP-RANSAC with `pnp`'s threshold and solver, at most `samples` samples (by ratio, PROSAC);
/// the inliers of the pose found, 0 when it has fewer than [`VERIFY_MIN_INLIERS`]. Ratio-test
/// matches count every repetition of a pattern that another room's render shares with the
/// photo; the inliers count only those that one camera pose explains.
pub fn verified_inliers(
    photo: &crate::localize::correspondences::PhotoFeatures,
    keyframe: &crate::store::keyframes::IndexedKeyframe,
    matches: impl Iterator<Item = (usize, usize, f32)>,
    pnp: &crate::vision::PnpConfig,
    samples: usize,
) -> usize {
    let (mut points, mut uv, mut quality) = (Vec::new(), Vec::new(), Vec::new());
    for (query, train, ratio) in matches {
        let [u, v] = photo.features.keypoints[query].uv_in_image;
        points.push(keyframe.features.points_in_world[train]);
        uv.push(nalgebra::Point2::new(u as f64, v as f64));
        quality.push(ratio);
    }
    verified_pairs(&points, &uv, &quality, &photo.intrinsics, pnp, samples)
}

/// [`verified_inliers`] on given pairs: `points_in_world[i] <-> uv_in_image[i]`, `quality[i]`
/// lower is better.
pub fn verified_pairs(
    points_in_world: &[Point3<f64>],
    uv_in_image: &[nalgebra::Point2<f64>],
    quality: &[f32],
    intrinsics: &crate::geometry::Intrinsics,
    pnp: &crate::vision::PnpConfig,
    samples: usize,
) -> usize {
    if points_in_world.len() < VERIFY_MIN_INLIERS {
        return 0;
    }
    let config = crate::vision::PnpConfig {
        iterations: samples.max(1) as i32,
        min_inliers: VERIFY_MIN_INLIERS,
        give_up_after: 0,
        ..*pnp
    };
    crate::vision::solve_pnp_ranked(
        points_in_world,
        uv_in_image,
        Some(quality),
        intrinsics,
        &config,
    )
    .ok()
    .flatten()
    .map_or(0, |s| s.inliers.len())
}

/// Edge of the cells that keyframes' points are counted in, metres.
pub const CELL_M: f64 = 0.5;

/// The sorted, distinct grid cells (of [`CELL_M`]) holding `points`.
pub fn cells(points: &[Point3<f64>]) -> Vec<u64> {
    let key = |v: f64| ((v / CELL_M).floor() as i64 + (1 << 20)) as u64 & 0x1f_ffff;
    let mut out: Vec<u64> = points
        .iter()
        .map(|p| (key(p.x) << 42) | (key(p.y) << 21) | key(p.z))
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

/// The share of the smaller of two sorted cell sets that the other holds too.
pub fn overlap(a: &[u64], b: &[u64]) -> f64 {
    let smaller = a.len().min(b.len());
    if smaller == 0 {
        return 0.0;
    }
    let (mut i, mut j, mut both) = (0, 0, 0usize);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => {
                both += 1;
                i += 1;
                j += 1;
            }
        }
    }
    both as f64 / smaller as f64
}

/// A place: keyframe positions (into `index.keyframes`), the best ranked first.
#[derive(Debug, Clone, PartialEq)]
pub struct Place {
    pub members: Vec<usize>,
    pub score: f32,
}

/// Groups `ranked` (keyframe positions with their retrieval scores, best first) into places,
/// best scored first; `cells` are each keyframe's grid cells ([`cells`], the index's).
pub fn group(cells: &[Vec<u64>], ranked: &[(usize, f32)], config: &PlacesConfig) -> Vec<Place> {
    let ranked = &ranked[..ranked.len().min(config.candidates)];
    let mut placed = vec![false; ranked.len()];
    let mut places = Vec::new();
    for i in 0..ranked.len() {
        if placed[i] {
            continue;
        }
        placed[i] = true;
        let seed = &cells[ranked[i].0];
        let mut place = Place {
            members: vec![ranked[i].0],
            score: ranked[i].1,
        };
        for j in i + 1..ranked.len() {
            if place.members.len() >= config.max_members {
                break;
            }
            if !placed[j] && overlap(seed, &cells[ranked[j].0]) >= config.min_overlap {
                placed[j] = true;
                place.members.push(ranked[j].0);
                // Members join best ranked first: the first `members_scored` are the best.
                if config.members_scored == 0 || place.members.len() <= config.members_scored {
                    place.score += ranked[j].1;
                }
            }
        }
        places.push(place);
    }
    places.sort_by(|a, b| b.score.total_cmp(&a.score));
    if let Some(&(first, _)) = ranked.first() {
        keep_tried(&mut places, config.tried, |p| p.members.contains(&first));
    }
    places
}

/// Moves the first item `is_it` finds to position `tried - 1` when it lies at `tried` or later,
/// so that it is among the first `tried`; the others keep their order. The place of the
/// keyframe the vocabulary ranked first is always tried: a place is scored by its best two
/// members, and the best ranked keyframe's place can score below places of two middling ones
/// (the Institute's `q00019_209`, its keyframe within 2 m / 45 deg ranked first, its place
/// fourth; docs/benchmarks.md 0c).
pub fn keep_tried<T>(items: &mut Vec<T>, tried: usize, is_it: impl Fn(&T) -> bool) {
    let Some(k) = items.iter().position(is_it) else {
        return;
    };
    if tried > 0 && k >= tried {
        let item = items.remove(k);
        items.insert(tried - 1, item);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candidates_grow_with_the_keyframes_searched_beyond_the_count() {
        let config = PlacesConfig::default();
        assert_eq!(config.candidates_for(0), 100);
        assert_eq!(config.candidates_for(404), 100);
        assert_eq!(config.candidates_for(1000), 100);
        assert_eq!(config.candidates_for(1001), 101);
        assert_eq!(config.candidates_for(2177), 218);
        let fixed = PlacesConfig {
            candidates_share: 0.0,
            ..config
        };
        assert_eq!(fixed.candidates_for(2177), 100);
    }

    /// A keyframe seen by the photo: 25 of its 60 matches true (0.5 px noise), the others
    /// pairing the photo's features with points anywhere on the keyframe's walls, as repeated
    /// texture does. The check counts the true ones (25 and at most a few chance ones); a
    /// keyframe of another room, all 60 matches by chance, gets fewer than
    /// `VERIFY_MIN_INLIERS` (0): its 60 ratio-test matches would have ranked it above.
    #[test]
    fn a_candidate_is_counted_by_the_matches_one_pose_explains() {
        use crate::geometry::{Intrinsics, WorldFromCamera};
        use crate::synthetic::Rng;
        let k = Intrinsics {
            fx: 300.0,
            fy: 300.0,
            cx: 159.5,
            cy: 119.5,
        };
        // The camera at the origin looking along +y (OpenCV: x right, y down, z forward).
        let rotation = nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0);
        let pose = WorldFromCamera::new(
            Point3::new(10.0, 20.0, 1.5),
            nalgebra::UnitQuaternion::from_matrix(&rotation),
        );
        let camera_from_world = pose.inverse();
        let mut rng = Rng::new(17);
        let mut wall = || {
            Point3::new(
                10.0 + rng.range(-3.0, 3.0),
                20.0 + rng.range(3.0, 6.0),
                rng.range(0.0, 3.0),
            )
        };
        let points: Vec<Point3<f64>> = (0..60).map(|_| wall()).collect();
        let mut rng = Rng::new(18);
        let uv: Vec<nalgebra::Point2<f64>> = points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                if i < 25 {
                    let q = k.project(&camera_from_world.point_in_camera(p)).unwrap();
                    q + nalgebra::Vector2::new(0.5 * rng.normal(), 0.5 * rng.normal())
                } else {
                    nalgebra::Point2::new(rng.range(0.0, 320.0), rng.range(0.0, 240.0))
                }
            })
            .collect();
        let quality = vec![0.7f32; 60];
        let pnp = crate::vision::PnpConfig::default();
        let seen = verified_pairs(&points, &uv, &quality, &k, &pnp, 200);
        assert!((25..=28).contains(&seen), "{seen}");
        let mut rng = Rng::new(19);
        let chance: Vec<nalgebra::Point2<f64>> = (0..60)
            .map(|_| nalgebra::Point2::new(rng.range(0.0, 320.0), rng.range(0.0, 240.0)))
            .collect();
        assert_eq!(verified_pairs(&points, &chance, &quality, &k, &pnp, 200), 0);
    }

    #[test]
    fn the_best_ranked_keyframes_place_is_among_those_tried() {
        let mut items = vec![10, 11, 12, 13, 14];
        keep_tried(&mut items, 3, |&x| x == 14);
        assert_eq!(items, vec![10, 11, 14, 12, 13]);
        keep_tried(&mut items, 3, |&x| x == 11); // already among the first 3
        assert_eq!(items, vec![10, 11, 14, 12, 13]);
        keep_tried(&mut items, 3, |&x| x == 99);
        assert_eq!(items, vec![10, 11, 14, 12, 13]);
        // group(): keyframe 8 is ranked first and alone on its wall; two walls of two middling
        // keyframes each outscore it, so it would be third of three, but with one place tried
        // it is the one.
        let wall = |x: f64| cells(&[Point3::new(x, 0.1, 1.0), Point3::new(x, 0.6, 1.0)]);
        let keyframe_cells = vec![wall(5.0), wall(5.0), wall(0.0), wall(0.0), wall(9.0)];
        let ranked = [(4, 7.0), (0, 6.0), (1, 6.0), (2, 5.0), (3, 5.0)];
        let all = group(&keyframe_cells, &ranked, &PlacesConfig::default());
        assert_eq!(all[0].members, vec![0, 1]);
        assert_eq!(all[1].members, vec![2, 3]);
        assert_eq!(all[2].members, vec![4]); // within the default 3 tried: stays third
        let one = PlacesConfig {
            tried: 1,
            ..PlacesConfig::default()
        };
        assert_eq!(group(&keyframe_cells, &ranked, &one)[0].members, vec![4]);
    }

    #[test]
    fn overlap_counts_shared_cells_of_the_smaller_set() {
        let a = cells(&[
            Point3::new(0.1, 0.1, 0.1),
            Point3::new(0.2, 0.2, 0.2),
            Point3::new(1.1, 0.1, 0.1),
        ]);
        assert_eq!(a.len(), 2);
        let b = cells(&[Point3::new(1.2, 0.3, 0.4), Point3::new(-0.1, 0.0, 0.0)]);
        assert_eq!(overlap(&a, &b), 0.5);
        assert_eq!(overlap(&a, &a), 1.0);
        assert_eq!(overlap(&a, &[]), 0.0);
    }

    /// Keyframes 0-5 see one wall (the same cells), 6-7 another, 8 a third. Summed over all
    /// members, the crowded wall's place (ranked 2nd to 7th) outscores the place of the best
    /// ranked keyframe; scored by its best two members it does not.
    #[test]
    fn a_place_is_scored_by_its_best_members_not_by_how_many_it_has() {
        let wall = |x: f64| cells(&[Point3::new(x, 0.1, 1.0), Point3::new(x, 0.6, 1.0)]);
        let mut keyframe_cells = vec![wall(5.0); 6];
        keyframe_cells.extend([wall(0.0), wall(0.0), wall(9.0)]);
        // Ranked: 6 (10), then 0..=5 (6 each), then 7 (6's wall, 5), then 8.
        let ranked = [
            (6, 10.0),
            (0, 6.0),
            (1, 6.0),
            (2, 6.0),
            (3, 6.0),
            (4, 6.0),
            (5, 6.0),
            (7, 5.0),
            (8, 1.0),
        ];
        let summed = PlacesConfig {
            members_scored: 0,
            ..PlacesConfig::default()
        };
        let places = group(&keyframe_cells, &ranked, &summed);
        assert_eq!(places[0].members, vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(places[0].score, 36.0);
        assert_eq!(places[1].members, vec![6, 7]);
        let places = group(&keyframe_cells, &ranked, &PlacesConfig::default());
        assert_eq!(places[0].members, vec![6, 7]);
        assert_eq!(places[0].score, 15.0);
        assert_eq!(places[1].members, vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(places[1].score, 12.0);
        assert_eq!(places[2].members, vec![8]);
        // Members beyond max_members are not taken.
        let few = PlacesConfig {
            max_members: 3,
            ..PlacesConfig::default()
        };
        assert_eq!(
            group(&keyframe_cells, &ranked, &few)[1].members,
            vec![0, 1, 2]
        );
    }
}
