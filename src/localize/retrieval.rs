//! Retrieval: the keyframes that look most like the photo, whatever the coarse pose says. Each
//! photo feature's hashed match against every keyframe feature of the set ([`super::direct`])
//! is a vote for the keyframe it came from; the most voted keyframes join the shortlist.
//!
//! The hashed index works on 256-bit codes. ORB descriptors are such codes. RootSIFT vectors
//! become codes by sign-random-projection hashing (Charikar 2002): bit `i` is the sign of the
//! vector's projection, less the set's mean vector, on the seeded Gaussian direction `i`, so
//! that two vectors at angle `a` differ in a bit with probability `a / pi`, and Hamming distance
//! between codes estimates the angle between the (centred) descriptors.

use super::direct::DirectIndex;
use super::index::ProjectIndex;
use crate::synthetic::Rng;
use crate::vision::{MatchSet, PackedDescriptor, RootSift, SIFT_DIM};

/// Bits of a code.
const CODE_BITS: usize = 256;

/// Turns RootSIFT vectors into 256-bit codes (see the module docs).
#[derive(Debug, Clone)]
pub struct SiftHasher {
    /// The set's mean RootSIFT vector.
    mean: Vec<f32>,
    /// 128 x 256, row-major: column `i` is direction `i`.
    directions: Vec<f32>,
}

impl SiftHasher {
    /// A hasher centred on the mean of `sets`, with directions drawn from `seed`.
    pub fn new<S: std::borrow::Borrow<RootSift>>(sets: impl Iterator<Item = S>, seed: u64) -> Self {
        let mut mean = vec![0f64; SIFT_DIM];
        let mut count = 0usize;
        for set in sets {
            for row in set.borrow().as_slice().chunks_exact(SIFT_DIM) {
                for (m, v) in mean.iter_mut().zip(row) {
                    *m += *v as f64;
                }
                count += 1;
            }
        }
        let mean = mean
            .into_iter()
            .map(|m| (m / count.max(1) as f64) as f32)
            .collect();
        let mut rng = Rng::new(seed);
        let directions = (0..SIFT_DIM * CODE_BITS)
            .map(|_| rng.normal() as f32)
            .collect();
        Self { mean, directions }
    }

    /// The codes of `vectors`, one per row.
    pub fn codes(&self, vectors: &RootSift) -> Vec<PackedDescriptor> {
        let n = vectors.len();
        if n == 0 {
            return Vec::new();
        }
        let mut centred = vectors.as_slice().to_vec();
        for row in centred.chunks_exact_mut(SIFT_DIM) {
            for (v, m) in row.iter_mut().zip(&self.mean) {
                *v -= m;
            }
        }
        let mut projections = vec![0f32; n * CODE_BITS];
        // SAFETY: centred is n x 128 row-major, directions 128 x 256 row-major, projections
        // n x 256 row-major; each slice has exactly that many elements.
        unsafe {
            matrixmultiply::sgemm(
                n,
                SIFT_DIM,
                CODE_BITS,
                1.0,
                centred.as_ptr(),
                SIFT_DIM as isize,
                1,
                self.directions.as_ptr(),
                CODE_BITS as isize,
                1,
                0.0,
                projections.as_mut_ptr(),
                CODE_BITS as isize,
                1,
            );
        }
        projections
            .chunks_exact(CODE_BITS)
            .map(|p| {
                let mut code = [0u64; 4];
                for (i, &v) in p.iter().enumerate() {
                    if v > 0.0 {
                        code[i / 64] |= 1 << (i % 64);
                    }
                }
                code
            })
            .collect()
    }
}

/// The codes the hashed index takes for a prepared descriptor set: ORB's own bits, RootSIFT's
/// hash (`None` for SIFT without a hasher).
pub fn codes(set: &MatchSet, hasher: Option<&SiftHasher>) -> Option<Vec<PackedDescriptor>> {
    match set {
        MatchSet::Orb(packed) => Some(packed.clone()),
        MatchSet::Sift(vectors) => hasher.map(|h| h.codes(vectors)),
    }
}

/// Retrieval adds a keyframe only with at least this many votes.
pub const MIN_VOTES: u32 = 4;

/// The positions (into `index.keyframes`) of the `k` keyframes with the most votes of the
/// photo's hashed matches, at least [`MIN_VOTES`] each, most voted first.
pub fn retrieve(index: &ProjectIndex, photo_codes: &[PackedDescriptor], k: usize) -> Vec<usize> {
    if k == 0 || index.keyframes.is_empty() {
        return Vec::new();
    }
    votes_ranked(&index.direct, index.keyframes.len(), photo_codes)
        .into_iter()
        .take(k)
        .collect()
}

fn votes_ranked(
    direct: &DirectIndex,
    keyframes: usize,
    photo_codes: &[PackedDescriptor],
) -> Vec<usize> {
    let mut votes = vec![0u32; keyframes];
    for m in direct.query(photo_codes) {
        votes[direct.owner(m.feature).0] += 1;
    }
    let mut ranked: Vec<usize> = (0..votes.len())
        .filter(|&k| votes[k] >= MIN_VOTES)
        .collect();
    ranked.sort_by_key(|&k| (std::cmp::Reverse(votes[k]), k));
    ranked
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::SiftDescriptor;

    fn random_sift(rng: &mut Rng, n: usize) -> Vec<SiftDescriptor> {
        (0..n)
            .map(|_| {
                std::array::from_fn(|_| (rng.next_u64() % 64) as u8 * (rng.next_u64() % 4) as u8)
            })
            .collect()
    }

    /// Near-identical descriptors get near-identical codes; unrelated ones about half the bits
    /// apart.
    #[test]
    fn codes_follow_the_angle() {
        let mut rng = Rng::new(21);
        let base = random_sift(&mut rng, 200);
        let near: Vec<SiftDescriptor> = base
            .iter()
            .map(|d| std::array::from_fn(|i| d[i].saturating_add((rng.next_u64() % 3) as u8)))
            .collect();
        let other = random_sift(&mut rng, 200);
        let (b, n, o) = (
            RootSift::new(&base),
            RootSift::new(&near),
            RootSift::new(&other),
        );
        let hasher = SiftHasher::new([&b, &o].into_iter(), 5);
        let (cb, cn, co) = (hasher.codes(&b), hasher.codes(&n), hasher.codes(&o));
        let apart = |a: &PackedDescriptor, c: &PackedDescriptor| -> u32 {
            a.iter().zip(c).map(|(x, y)| (x ^ y).count_ones()).sum()
        };
        let mut near_d: Vec<u32> = cb.iter().zip(&cn).map(|(a, c)| apart(a, c)).collect();
        let mut far_d: Vec<u32> = cb.iter().zip(&co).map(|(a, c)| apart(a, c)).collect();
        near_d.sort();
        far_d.sort();
        assert!(near_d[100] < 40, "near copies: median {} bits", near_d[100]);
        assert!(
            (100..156).contains(&far_d[100]),
            "unrelated: median {} bits",
            far_d[100]
        );
    }
}
