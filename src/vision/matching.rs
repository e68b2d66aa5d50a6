//! Brute-force descriptor matching: k = 2 nearest neighbours, Lowe's ratio test, an absolute
//! distance cap, and a mutual check, for both feature kinds.
//!
//! - **ORB**: Hamming distance, four hardware `popcnt`s a pair (selected at run time). Pure Rust
//!   rather than OpenCV's `BFMatcher`: measured on 640x480 photos against 8 keyframes of 2000
//!   features, `BFMatcher::knnMatch` took 560 ms of a 610 ms localization (about 12 ns a
//!   descriptor pair on this machine); the popcount loop does the same work in a fraction of
//!   that, and the mutual check comes from the same pass.
//! - **RootSIFT**: Euclidean distance between unit vectors, `|q - t|^2 = 2 - 2 q.t`, so all the
//!   distances of a block of photo descriptors against a keyframe are one matrix product
//!   (`matrixmultiply`'s SIMD `sgemm`, chosen at run time for the CPU), followed by a scan for
//!   the two largest dot products per row and the largest per column.

use serde::{Deserialize, Serialize};

use super::features::{Descriptor, Descriptors, SiftDescriptor};

/// How descriptors are matched.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MatchConfig {
    /// Keep a match when best < ratio * second best.
    pub ratio: f32,
    /// ORB: refuse matches farther than this many bits (of 256).
    pub max_distance: f32,
    /// RootSIFT: refuse matches farther than this Euclidean distance (unit vectors: 0..sqrt 2).
    #[serde(default = "default_max_l2")]
    pub max_l2: f32,
    /// Also require that the query descriptor is the train descriptor's nearest query.
    pub mutual: bool,
}

fn default_max_l2() -> f32 {
    MatchConfig::default().max_l2
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self {
            ratio: 0.8,
            max_distance: 64.0,
            max_l2: 0.9,
            mutual: true,
        }
    }
}

/// A query-to-train descriptor match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    pub query: usize,
    pub train: usize,
    /// Hamming distance in bits (ORB), Euclidean distance of RootSIFT vectors (SIFT).
    pub distance: f32,
    /// Lowe's ratio: the distance over the second-nearest one's (lower is more distinctive).
    pub ratio: f32,
}

/// Descriptors in the form the matcher works on: packed bits (ORB) or unit RootSIFT vectors.
#[derive(Debug, Clone, PartialEq)]
pub enum MatchSet {
    Orb(Vec<PackedDescriptor>),
    Sift(RootSift),
}

impl MatchSet {
    /// Prepares `descriptors` for matching (packing, or RootSIFT).
    pub fn new(descriptors: &Descriptors) -> Self {
        match descriptors {
            Descriptors::Orb(d) => Self::Orb(pack(d)),
            Descriptors::Sift(d) => Self::Sift(RootSift::new(d)),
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

    /// The distance between query descriptor `q` of `self` and train descriptor `t` of
    /// `train`, in the kind's unit; infinite when the kinds differ.
    pub fn distance(&self, q: usize, train: &MatchSet, t: usize) -> f32 {
        match (self, train) {
            (Self::Orb(a), Self::Orb(b)) => hamming(&a[q], &b[t]) as f32,
            (Self::Sift(a), Self::Sift(b)) => {
                let dot: f32 = a.row(q).iter().zip(b.row(t)).map(|(x, y)| x * y).sum();
                (2.0 - 2.0 * dot).max(0.0).sqrt()
            }
            _ => f32::INFINITY,
        }
    }

    /// The descriptors of `rows`, in that order.
    pub fn subset(&self, rows: &[usize]) -> Self {
        match self {
            Self::Orb(d) => Self::Orb(rows.iter().map(|&r| d[r]).collect()),
            Self::Sift(v) => Self::Sift(RootSift {
                data: rows
                    .iter()
                    .flat_map(|&r| v.row(r).iter().copied())
                    .collect(),
            }),
        }
    }

    /// The cap on a match's distance that `config` sets for this kind.
    pub fn max_distance(&self, config: &MatchConfig) -> f32 {
        match self {
            Self::Orb(_) => config.max_distance,
            Self::Sift(_) => config.max_l2,
        }
    }
}

/// RootSIFT vectors, 128 `f32` a row, each of unit Euclidean length.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RootSift {
    data: Vec<f32>,
}

/// Dimensions of a SIFT descriptor.
pub const SIFT_DIM: usize = 128;

impl RootSift {
    /// L1-normalises each descriptor and takes the square root of every value.
    pub fn new(descriptors: &[SiftDescriptor]) -> Self {
        let mut data = Vec::with_capacity(descriptors.len() * SIFT_DIM);
        for d in descriptors {
            let sum: u32 = d.iter().map(|&v| v as u32).sum();
            let scale = if sum > 0 { 1.0 / sum as f32 } else { 0.0 };
            data.extend(d.iter().map(|&v| (v as f32 * scale).sqrt()));
        }
        Self { data }
    }

    pub fn len(&self) -> usize {
        self.data.len() / SIFT_DIM
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * SIFT_DIM..(i + 1) * SIFT_DIM]
    }

    /// All rows, back to back.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }
}

/// Bits in which two packed descriptors differ.
#[inline(always)]
pub fn hamming(a: &PackedDescriptor, b: &PackedDescriptor) -> u32 {
    (a[0] ^ b[0]).count_ones()
        + (a[1] ^ b[1]).count_ones()
        + (a[2] ^ b[2]).count_ones()
        + (a[3] ^ b[3]).count_ones()
}

/// Matches `query` against `train` (of the same kind; different kinds match nothing).
pub fn match_sets(query: &MatchSet, train: &MatchSet, config: &MatchConfig) -> Vec<Match> {
    match (query, train) {
        (MatchSet::Orb(q), MatchSet::Orb(t)) => match_packed(q, t, config),
        (MatchSet::Sift(q), MatchSet::Sift(t)) => match_root_sift(q, t, config),
        _ => Vec::new(),
    }
}

/// Photo rows per matrix product: 256 x (keyframe features) floats stay in the L2 cache.
const SIFT_BLOCK: usize = 256;

/// Per query: (nearest train, largest dot, second largest dot); per train: (nearest query, dot).
struct NearestDots {
    query: Vec<(u32, f32, f32)>,
    train: Vec<(u32, f32)>,
}

fn nearest_root_sift(query: &RootSift, train: &RootSift) -> NearestDots {
    let (n, m) = (query.len(), train.len());
    let mut for_query = Vec::with_capacity(n);
    let mut for_train = vec![(u32::MAX, f32::NEG_INFINITY); m];
    let mut dots = vec![0f32; SIFT_BLOCK.min(n.max(1)) * m];
    for start in (0..n).step_by(SIFT_BLOCK) {
        let rows = SIFT_BLOCK.min(n - start);
        let a = &query.data[start * SIFT_DIM..(start + rows) * SIFT_DIM];
        // SAFETY: a is rows x 128 (row stride 128), b = train^T is 128 x m (train row-major,
        // so element (k, j) is at j * 128 + k), c is rows x m row-major; all three slices are
        // exactly that long.
        unsafe {
            matrixmultiply::sgemm(
                rows,
                SIFT_DIM,
                m,
                1.0,
                a.as_ptr(),
                SIFT_DIM as isize,
                1,
                train.data.as_ptr(),
                1,
                SIFT_DIM as isize,
                0.0,
                dots.as_mut_ptr(),
                m as isize,
                1,
            );
        }
        for r in 0..rows {
            let qi = start + r;
            let row = &dots[r * m..(r + 1) * m];
            let (mut best, mut best_d, mut second_d) =
                (u32::MAX, f32::NEG_INFINITY, f32::NEG_INFINITY);
            for (ti, &d) in row.iter().enumerate() {
                if d > second_d {
                    if d > best_d {
                        second_d = best_d;
                        best_d = d;
                        best = ti as u32;
                    } else {
                        second_d = d;
                    }
                }
                let slot = &mut for_train[ti];
                if d > slot.1 {
                    *slot = (qi as u32, d);
                }
            }
            for_query.push((best, best_d, second_d));
        }
    }
    NearestDots {
        query: for_query,
        train: for_train,
    }
}

fn l2_of_dot(dot: f32) -> f32 {
    (2.0 - 2.0 * dot).max(0.0).sqrt()
}

/// Matches RootSIFT `query` vectors against `train` vectors (see [`MatchConfig`]).
pub fn match_root_sift(query: &RootSift, train: &RootSift, config: &MatchConfig) -> Vec<Match> {
    if query.is_empty() || train.len() < 2 {
        return Vec::new();
    }
    let NearestDots {
        query: for_query,
        train: for_train,
    } = nearest_root_sift(query, train);
    for_query
        .iter()
        .enumerate()
        .filter_map(|(qi, &(ti, best, second))| {
            let (best_l2, second_l2) = (l2_of_dot(best), l2_of_dot(second));
            if best_l2 > config.max_l2 || best_l2 >= config.ratio * second_l2 {
                return None;
            }
            if config.mutual && for_train[ti as usize].0 != qi as u32 {
                return None;
            }
            Some(Match {
                query: qi,
                train: ti as usize,
                distance: best_l2,
                ratio: best_l2 / second_l2.max(f32::MIN_POSITIVE),
            })
        })
        .collect()
}

/// Descriptors as four 64-bit words, the form the matcher works on.
pub type PackedDescriptor = [u64; 4];

/// Packs descriptors for [`match_packed`].
pub fn pack(descriptors: &[Descriptor]) -> Vec<PackedDescriptor> {
    descriptors
        .iter()
        .map(|d| {
            std::array::from_fn(|w| {
                u64::from_le_bytes(d[w * 8..w * 8 + 8].try_into().expect("8 bytes"))
            })
        })
        .collect()
}

/// Per query: (nearest train, its distance, second distance); per train: (nearest query, distance).
struct Nearest {
    query: Vec<(u32, u32, u32)>,
    train: Vec<(u32, u32)>,
}

#[inline(always)]
fn nearest_body(query: &[PackedDescriptor], train: &[PackedDescriptor]) -> Nearest {
    let mut for_train = vec![(u32::MAX, u32::MAX); train.len()];
    let mut for_query = Vec::with_capacity(query.len());
    for (qi, q) in query.iter().enumerate() {
        let (mut best, mut best_d, mut second_d) = (u32::MAX, u32::MAX, u32::MAX);
        for (ti, t) in train.iter().enumerate() {
            let d = hamming(q, t);
            if d < best_d {
                second_d = best_d;
                best_d = d;
                best = ti as u32;
            } else if d < second_d {
                second_d = d;
            }
            let slot = &mut for_train[ti];
            if d < slot.1 {
                *slot = (qi as u32, d);
            }
        }
        for_query.push((best, best_d, second_d));
    }
    Nearest {
        query: for_query,
        train: for_train,
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
fn nearest_popcnt(query: &[PackedDescriptor], train: &[PackedDescriptor]) -> Nearest {
    nearest_body(query, train)
}

fn nearest(query: &[PackedDescriptor], train: &[PackedDescriptor]) -> Nearest {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("popcnt") {
        // SAFETY: the CPU has popcnt, checked just above.
        return unsafe { nearest_popcnt(query, train) };
    }
    nearest_body(query, train)
}

/// Matches packed `query` descriptors against packed `train` descriptors.
pub fn match_packed(
    query: &[PackedDescriptor],
    train: &[PackedDescriptor],
    config: &MatchConfig,
) -> Vec<Match> {
    if query.is_empty() || train.len() < 2 {
        return Vec::new();
    }
    let nearest = nearest(query, train);
    nearest
        .query
        .iter()
        .enumerate()
        .filter_map(|(qi, &(ti, best, second))| {
            let (best_f, second_f) = (best as f32, second as f32);
            if best_f > config.max_distance || best_f >= config.ratio * second_f {
                return None;
            }
            if config.mutual && nearest.train[ti as usize].0 != qi as u32 {
                return None;
            }
            Some(Match {
                query: qi,
                train: ti as usize,
                distance: best_f,
                ratio: best_f / second_f.max(1.0),
            })
        })
        .collect()
}

/// Matches `query` descriptors against `train` descriptors (see [`MatchConfig`]).
pub fn match_descriptors(
    query: &[Descriptor],
    train: &[Descriptor],
    config: &MatchConfig,
) -> Vec<Match> {
    match_packed(&pack(query), &pack(train), config)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_descriptors(seed: u64, n: usize) -> Vec<Descriptor> {
        let mut rng = crate::synthetic::Rng::new(seed);
        (0..n)
            .map(|_| std::array::from_fn(|_| rng.next_u64() as u8))
            .collect()
    }

    #[test]
    fn ratio_and_mutual_checks() {
        let train = random_descriptors(3, 50);
        // Queries: exact copies of train 5 and 9, and a copy of 5 with 3 bits flipped.
        let mut near = train[5];
        near[0] ^= 0b111;
        let query = vec![train[5], train[9], near];
        let matches = match_descriptors(&query, &train, &MatchConfig::default());
        let pairs: Vec<(usize, usize)> = matches.iter().map(|m| (m.query, m.train)).collect();
        assert_eq!(
            pairs,
            vec![(0, 5), (1, 9)],
            "the near copy loses the mutual check"
        );
        assert_eq!(matches[0].distance, 0.0);
        let no_mutual = MatchConfig {
            mutual: false,
            ..MatchConfig::default()
        };
        assert_eq!(match_descriptors(&query, &train, &no_mutual).len(), 3);
    }

    #[test]
    fn distances_agree_with_a_plain_bit_count() {
        let query = random_descriptors(1, 40);
        let train = random_descriptors(2, 60);
        let packed_q = pack(&query);
        let packed_t = pack(&train);
        let nearest = nearest(&packed_q, &packed_t);
        for (qi, q) in query.iter().enumerate() {
            let mut d: Vec<u32> = train
                .iter()
                .map(|t| q.iter().zip(t).map(|(a, b)| (a ^ b).count_ones()).sum())
                .collect();
            d.sort();
            assert_eq!((nearest.query[qi].1, nearest.query[qi].2), (d[0], d[1]));
        }
    }

    fn random_sift(seed: u64, n: usize) -> Vec<SiftDescriptor> {
        let mut rng = crate::synthetic::Rng::new(seed);
        (0..n)
            .map(|_| std::array::from_fn(|_| (rng.next_u64() % 256) as u8))
            .collect()
    }

    /// The matrix-product kernel finds the same nearest and second nearest as a plain loop.
    #[test]
    fn root_sift_kernel_agrees_with_a_plain_loop() {
        // More rows than one block, and an odd train count.
        let query = RootSift::new(&random_sift(5, 300));
        let train = RootSift::new(&random_sift(6, 77));
        let nearest = nearest_root_sift(&query, &train);
        let (for_query, for_train) = (nearest.query, nearest.train);
        for (qi, found) in for_query.iter().enumerate() {
            let mut d: Vec<(f32, usize)> = (0..train.len())
                .map(|ti| {
                    let dot: f32 = query
                        .row(qi)
                        .iter()
                        .zip(train.row(ti))
                        .map(|(a, b)| a * b)
                        .sum();
                    (dot, ti)
                })
                .collect();
            d.sort_by(|a, b| b.0.total_cmp(&a.0));
            assert_eq!(found.0 as usize, d[0].1);
            assert!((found.1 - d[0].0).abs() < 1e-5);
            assert!((found.2 - d[1].0).abs() < 1e-5);
        }
        for (ti, &(qi, dot)) in for_train.iter().enumerate() {
            let plain: f32 = query
                .row(qi as usize)
                .iter()
                .zip(train.row(ti))
                .map(|(a, b)| a * b)
                .sum();
            assert!((plain - dot).abs() < 1e-5);
        }
    }

    #[test]
    fn root_sift_vectors_are_unit_length() {
        let r = RootSift::new(&random_sift(7, 10));
        for i in 0..r.len() {
            let norm: f32 = r.row(i).iter().map(|v| v * v).sum();
            assert!((norm - 1.0).abs() < 1e-5, "{norm}");
        }
    }

    #[test]
    fn root_sift_matches_perturbed_copies() {
        let train = random_sift(8, 200);
        let mut rng = crate::synthetic::Rng::new(9);
        // Copies of train 0..50 with every value moved by up to +-12 grey levels.
        let query: Vec<SiftDescriptor> = train[..50]
            .iter()
            .map(|d| {
                std::array::from_fn(|i| {
                    (d[i] as i32 + (rng.next_u64() % 25) as i32 - 12).clamp(0, 255) as u8
                })
            })
            .collect();
        let matches = match_sets(
            &MatchSet::new(&Descriptors::Sift(query)),
            &MatchSet::new(&Descriptors::Sift(train)),
            &MatchConfig::default(),
        );
        assert_eq!(matches.len(), 50);
        assert!(matches.iter().all(|m| m.query == m.train));
    }

    #[test]
    fn ambiguous_matches_fail_the_ratio_test() {
        let train = random_descriptors(4, 10);
        let mut twin = train.clone();
        twin[3] = train[7]; // two identical train descriptors: best == second
        let matches = match_descriptors(&[train[7]], &twin, &MatchConfig::default());
        assert!(matches.is_empty());
    }
}
