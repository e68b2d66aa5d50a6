//! Brute-force Hamming matching of ORB descriptors: k = 2 nearest neighbours, Lowe's ratio
//! test, an absolute distance cap, and a mutual check.
//!
//! Pure Rust rather than OpenCV's `BFMatcher`: measured on 640x480 photos against 8 keyframes of
//! 2000 features, `BFMatcher::knnMatch` took 560 ms of a 610 ms localization (about 12 ns a
//! descriptor pair on this machine); four hardware `popcnt`s a pair, selected at run time, do
//! the same work in a fraction of that, and the mutual check comes from the same pass.

use serde::{Deserialize, Serialize};

use super::Descriptor;

/// How descriptors are matched.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MatchConfig {
    /// Keep a match when best < ratio * second best.
    pub ratio: f32,
    /// Refuse matches farther than this many bits (of 256).
    pub max_distance: f32,
    /// Also require that the query descriptor is the train descriptor's nearest query.
    pub mutual: bool,
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self {
            ratio: 0.8,
            max_distance: 64.0,
            mutual: true,
        }
    }
}

/// A query-to-train descriptor match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    pub query: usize,
    pub train: usize,
    /// Hamming distance, bits.
    pub distance: f32,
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
            let d = (q[0] ^ t[0]).count_ones()
                + (q[1] ^ t[1]).count_ones()
                + (q[2] ^ t[2]).count_ones()
                + (q[3] ^ t[3]).count_ones();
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

    #[test]
    fn ambiguous_matches_fail_the_ratio_test() {
        let train = random_descriptors(4, 10);
        let mut twin = train.clone();
        twin[3] = train[7]; // two identical train descriptors: best == second
        let matches = match_descriptors(&[train[7]], &twin, &MatchConfig::default());
        assert!(matches.is_empty());
    }
}
