//! Places: for a photo without a usable prior, the keyframes the vocabulary ranks first
//! ([`super::vocabulary`]), grouped into places by what they see, best place first. Each place
//! is matched and solved alone: pooling the correspondences of keyframes that stand in other
//! rooms only dilutes RANSAC's inliers.
//!
//! Two keyframes see the same place when their 3D points (lifted from depth) fall in the same
//! cells of a 0.5 m grid: the share of the smaller set's cells that both occupy. Greedily, the
//! best ranked keyframe not yet placed opens a place, and the ranked keyframes that overlap it
//! join, up to `max_members`. A place's score is the sum of its members' scores (their
//! ratio-test matches with the photo, [`super::rank_places`]): many keyframes of one place that
//! all look like the photo outweigh one keyframe that does alone.

use nalgebra::Point3;

use super::index::ProjectIndex;

/// How places are formed and tried.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PlacesConfig {
    /// Keyframes ranked by the vocabulary that are grouped into places.
    pub candidates: usize,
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
    /// Places matched and solved at most, best first.
    pub tried: usize,
    /// Two keyframes see the same place when at least this share of the smaller one's grid
    /// cells are the other's too.
    pub min_overlap: f64,
}

impl Default for PlacesConfig {
    fn default() -> Self {
        Self {
            candidates: 100,
            reranked: 0,
            rank_features: 500,
            max_members: 6,
            neighbours: 6,
            tried: 3,
            min_overlap: 0.2,
        }
    }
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
/// best scored first.
pub fn group(index: &ProjectIndex, ranked: &[(usize, f32)], config: &PlacesConfig) -> Vec<Place> {
    let ranked = &ranked[..ranked.len().min(config.candidates)];
    let mut placed = vec![false; ranked.len()];
    let mut places = Vec::new();
    for i in 0..ranked.len() {
        if placed[i] {
            continue;
        }
        placed[i] = true;
        let seed = &index.cells[ranked[i].0];
        let mut place = Place {
            members: vec![ranked[i].0],
            score: ranked[i].1,
        };
        for j in i + 1..ranked.len() {
            if place.members.len() >= config.max_members {
                break;
            }
            if !placed[j] && overlap(seed, &index.cells[ranked[j].0]) >= config.min_overlap {
                placed[j] = true;
                place.members.push(ranked[j].0);
                place.score += ranked[j].1;
            }
        }
        places.push(place);
    }
    places.sort_by(|a, b| b.score.total_cmp(&a.score));
    places
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
