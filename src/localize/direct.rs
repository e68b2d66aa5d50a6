//! Hashed matching of the photo's features against every keyframe feature of the set at once,
//! whatever the coarse pose says: localize uses it for retrieval, each match a vote for the
//! keyframe it came from (see `refine`).
//!
//! PoseNet's coarse pose is metres and tens of degrees off; keyframes shortlisted around it
//! often see none of what the photo sees. Two cheaper retrievals failed on rendered buildings,
//! where only a tenth or so of a photo's features repeat in any keyframe. Measured on FZK-Haus
//! (114 keyframes, the 5 photos that share any features with them): the best placed of the
//! three keyframes sharing most features with a photo ranked 1st to 51st under a 512-word
//! TF-IDF bag of words, 1st to 70th under ratio-test votes of the photo's 300 strongest
//! features, and 1st to 3rd (6th once) under ratio-test votes of all its features, at the cost
//! of matching against every keyframe; hashing gets those votes for a few hundred distances per
//! photo feature. The matches themselves are not used as correspondences: pooled with the
//! shortlist's they cost accuracy (3D points lifted far from the photo's viewpoint).
//!
//! - **Index.** Locality-sensitive hashing for Hamming space: `tables` hash tables, each keyed
//!   by `bits` bit positions of the 256-bit descriptor (drawn by a seeded generator). Two
//!   descriptors `d` bits apart share a table's key with probability `(1 - d/256)^bits`; with
//!   14 bits and 12 tables, a pair 30 bits apart meets in at least one table 9 times in 10.
//!   Buckets are a counting sort of the features by key (one `u32` per feature and table).
//! - **Query.** A photo feature is compared with the features of its bucket in every table.
//!   Its match is the nearest; Lowe's ratio test compares it with the nearest whose 3D point
//!   lies more than `min_separation` away, because the same wall point seen from five
//!   keyframes is not an ambiguity.
//!
//! A query costs `tables` bucket scans per photo feature: a few hundred Hamming distances, not
//! the million of matching it against every keyframe.

use nalgebra::Point3;
use rayon::prelude::*;

use crate::synthetic::Rng;
use crate::vision::PackedDescriptor;

/// How the index is built and queried.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DirectConfig {
    pub tables: usize,
    /// Bits per key (the buckets: 2^bits per table).
    pub bits: usize,
    /// Nearest / second nearest (at another 3D point) must be below this.
    pub ratio: f32,
    /// Largest Hamming distance of a match.
    pub max_distance: u32,
    /// A match without any competitor at another point must be at least this close.
    pub max_distance_alone: u32,
    /// Competitors nearer than this (metres) to the nearest's 3D point are the same point.
    pub min_separation: f64,
    /// Buckets holding more features than this are skipped: a key that common says nothing.
    pub max_bucket: usize,
    pub seed: u64,
}

impl Default for DirectConfig {
    fn default() -> Self {
        Self {
            tables: 12,
            bits: 14,
            ratio: 0.8,
            max_distance: 64,
            max_distance_alone: 40,
            min_separation: 0.15,
            max_bucket: 256,
            seed: 0x05ee_db17,
        }
    }
}

/// One direct match: the photo feature and the set-wide feature (see [`DirectIndex::owner`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DirectMatch {
    pub query: usize,
    pub feature: usize,
    pub distance: u32,
}

/// Every keyframe feature of a set, hashed.
#[derive(Debug, Default)]
pub struct DirectIndex {
    descriptors: Vec<PackedDescriptor>,
    points: Vec<Point3<f32>>,
    /// Per feature: (keyframe position in the index, feature index in that keyframe).
    owners: Vec<(u32, u32)>,
    /// Per table: its bit positions.
    keys: Vec<Vec<u8>>,
    /// Per table: the features sorted by key, and where each key's run starts.
    order: Vec<Vec<u32>>,
    starts: Vec<Vec<u32>>,
    config: DirectConfig,
}

#[inline]
fn key_of(d: &PackedDescriptor, bits: &[u8]) -> usize {
    bits.iter().enumerate().fold(0usize, |key, (i, &b)| {
        key | ((((d[(b / 64) as usize] >> (b % 64)) & 1) as usize) << i)
    })
}

#[inline(always)]
fn distance(a: &PackedDescriptor, b: &PackedDescriptor) -> u32 {
    (a[0] ^ b[0]).count_ones()
        + (a[1] ^ b[1]).count_ones()
        + (a[2] ^ b[2]).count_ones()
        + (a[3] ^ b[3]).count_ones()
}

impl DirectIndex {
    /// Hashes `keyframes`: per keyframe, its packed descriptors and their 3D points (index for
    /// index), in index order.
    pub fn build(
        keyframes: &[(&[PackedDescriptor], &[Point3<f64>])],
        config: DirectConfig,
    ) -> Self {
        let mut descriptors = Vec::new();
        let mut points = Vec::new();
        let mut owners = Vec::new();
        for (k, (descs, pts)) in keyframes.iter().enumerate() {
            for (i, (d, p)) in descs.iter().zip(pts.iter()).enumerate() {
                descriptors.push(*d);
                points.push(p.cast::<f32>());
                owners.push((k as u32, i as u32));
            }
        }
        let bits = config.bits.clamp(1, 24);
        // ORB's bits are far from fair coins: keys of biased bits crowd a few buckets. Keys
        // draw from the half of the bits whose share of ones is nearest one half.
        let mut ones = [0u64; 256];
        for d in &descriptors {
            for (w, word) in d.iter().enumerate() {
                for (b, count) in ones[w * 64..w * 64 + 64].iter_mut().enumerate() {
                    *count += (word >> b) & 1;
                }
            }
        }
        let n = descriptors.len().max(1) as f64;
        let mut balanced: Vec<u8> = (0..=255).collect();
        balanced.sort_by(|&a, &b| {
            let skew = |i: u8| (ones[i as usize] as f64 / n - 0.5).abs();
            skew(a).total_cmp(&skew(b)).then(a.cmp(&b))
        });
        balanced.truncate(128.max(bits));
        let mut rng = Rng::new(config.seed);
        let keys: Vec<Vec<u8>> = (0..config.tables)
            .map(|_| {
                // `bits` distinct positions of the balanced ones (a partial shuffle).
                let mut pool = balanced.clone();
                for i in 0..bits {
                    let j = i + (rng.next_u64() % (pool.len() - i) as u64) as usize;
                    pool.swap(i, j);
                }
                pool.truncate(bits);
                pool
            })
            .collect();
        let buckets = 1usize << bits;
        let (order, starts): (Vec<Vec<u32>>, Vec<Vec<u32>>) = keys
            .par_iter()
            .map(|table| {
                let keyed: Vec<usize> = descriptors.iter().map(|d| key_of(d, table)).collect();
                let mut starts = vec![0u32; buckets + 1];
                for &k in &keyed {
                    starts[k + 1] += 1;
                }
                for i in 0..buckets {
                    starts[i + 1] += starts[i];
                }
                let mut fill = starts.clone();
                let mut order = vec![0u32; keyed.len()];
                for (i, &k) in keyed.iter().enumerate() {
                    order[fill[k] as usize] = i as u32;
                    fill[k] += 1;
                }
                (order, starts)
            })
            .unzip();
        Self {
            descriptors,
            points,
            owners,
            keys,
            order,
            starts,
            config: DirectConfig { bits, ..config },
        }
    }

    /// Features in the index.
    pub fn len(&self) -> usize {
        self.descriptors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.descriptors.is_empty()
    }

    /// (keyframe position in the index, feature index in that keyframe) of a feature.
    pub fn owner(&self, feature: usize) -> (usize, usize) {
        let (k, i) = self.owners[feature];
        (k as usize, i as usize)
    }

    /// The match of each photo descriptor that has one.
    pub fn query(&self, photo: &[PackedDescriptor]) -> Vec<DirectMatch> {
        if self.descriptors.is_empty() {
            return Vec::new();
        }
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("popcnt") {
            // SAFETY: the CPU has popcnt, checked just above.
            return unsafe { self.query_popcnt(photo) };
        }
        self.query_body(photo)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "popcnt")]
    fn query_popcnt(&self, photo: &[PackedDescriptor]) -> Vec<DirectMatch> {
        self.query_body(photo)
    }

    #[inline(always)]
    fn query_body(&self, photo: &[PackedDescriptor]) -> Vec<DirectMatch> {
        let c = &self.config;
        let separation2 = (c.min_separation * c.min_separation) as f32;
        photo
            .par_iter()
            .enumerate()
            .filter_map(|(qi, q)| {
                // The nearest few (distance, feature), nearest first: enough to find the
                // nearest at another 3D point than the nearest's.
                const KEEP: usize = 8;
                let mut near: [(u32, u32); KEEP] = [(u32::MAX, u32::MAX); KEEP];
                for t in 0..self.keys.len() {
                    let key = key_of(q, &self.keys[t]);
                    let (lo, hi) = (
                        self.starts[t][key] as usize,
                        self.starts[t][key + 1] as usize,
                    );
                    if hi - lo > c.max_bucket {
                        continue;
                    }
                    for &f in &self.order[t][lo..hi] {
                        let d = distance(q, &self.descriptors[f as usize]);
                        if d >= near[KEEP - 1].0 || near.iter().any(|&(_, g)| g == f) {
                            continue;
                        }
                        let mut i = KEEP - 1;
                        while i > 0 && near[i - 1].0 > d {
                            near[i] = near[i - 1];
                            i -= 1;
                        }
                        near[i] = (d, f);
                    }
                }
                let (best_d, best_f) = near[0];
                if best_f == u32::MAX || best_d > c.max_distance {
                    return None;
                }
                let at = self.points[best_f as usize];
                let second = near[1..]
                    .iter()
                    .filter(|&&(_, f)| f != u32::MAX)
                    .find(|&&(_, f)| (self.points[f as usize] - at).norm_squared() > separation2)
                    .map(|&(d, _)| d);
                let best = (best_d, best_f as usize);
                let accepted = match second {
                    Some(d2) => (best.0 as f32) < c.ratio * d2 as f32,
                    None => best.0 <= c.max_distance_alone,
                };
                accepted.then_some(DirectMatch {
                    query: qi,
                    feature: best.1,
                    distance: best.0,
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_descriptors(rng: &mut Rng, n: usize) -> Vec<PackedDescriptor> {
        (0..n)
            .map(|_| std::array::from_fn(|_| rng.next_u64()))
            .collect()
    }

    /// Flips `bits` distinct random bits of `d` (a photo of the same point: a noisy descriptor).
    fn noisy(rng: &mut Rng, d: &PackedDescriptor, bits: usize) -> PackedDescriptor {
        let mut out = *d;
        let mut flipped = std::collections::HashSet::new();
        while flipped.len() < bits {
            let b = (rng.next_u64() % 256) as usize;
            if flipped.insert(b) {
                out[b / 64] ^= 1 << (b % 64);
            }
        }
        out
    }

    fn points(rng: &mut Rng, n: usize) -> Vec<Point3<f64>> {
        (0..n)
            .map(|_| {
                Point3::new(
                    rng.range(0.0, 20.0),
                    rng.range(0.0, 20.0),
                    rng.range(0.0, 3.0),
                )
            })
            .collect()
    }

    #[test]
    fn noisy_copies_find_their_features_and_noise_finds_nothing() {
        let mut rng = Rng::new(11);
        // 30 keyframes of 400 features; keyframe 7 sees the same points as keyframe 3 (the
        // same wall from elsewhere: near-copies of its descriptors at the same 3D points).
        let mut sets: Vec<(Vec<PackedDescriptor>, Vec<Point3<f64>>)> = (0..30)
            .map(|_| (random_descriptors(&mut rng, 400), points(&mut rng, 400)))
            .collect();
        let copy: Vec<PackedDescriptor> =
            sets[3].0.iter().map(|d| noisy(&mut rng, d, 10)).collect();
        sets[7] = (copy, sets[3].1.clone());
        let views: Vec<(&[PackedDescriptor], &[Point3<f64>])> = sets
            .iter()
            .map(|(d, p)| (d.as_slice(), p.as_slice()))
            .collect();
        let index = DirectIndex::build(&views, DirectConfig::default());
        assert_eq!(index.len(), 30 * 400);
        // The photo: 200 of keyframe 3's points, 25 bits off, and 200 features of nothing.
        let mut photo: Vec<PackedDescriptor> = sets[3]
            .0
            .iter()
            .take(200)
            .map(|d| noisy(&mut rng, d, 25))
            .collect();
        photo.extend(random_descriptors(&mut rng, 200));
        let matches = index.query(&photo);
        let right = matches
            .iter()
            .filter(|m| {
                let (k, i) = index.owner(m.feature);
                m.query < 200 && (k == 3 || k == 7) && i == m.query
            })
            .count();
        let wrong = matches.len() - right;
        // Recall of the hashing at 25 bits: (1 - 25/256)^14 = 0.24 per table, 96 % in 12.
        assert!(right >= 170, "{right} of 200 right");
        assert!(wrong <= 4, "{wrong} wrong");
    }

    #[test]
    fn an_empty_index_matches_nothing() {
        let index = DirectIndex::build(&[], DirectConfig::default());
        assert!(index.is_empty());
        assert!(index.query(&[[1, 2, 3, 4]]).is_empty());
    }
}
