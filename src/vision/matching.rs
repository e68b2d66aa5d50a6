//! Brute-force descriptor matching: k = 2 nearest neighbours, Lowe's ratio test, an absolute
//! distance cap, and a mutual check, for both feature kinds.
//!
//! - **ORB**: Hamming distance, four hardware `popcnt`s a pair (selected at run time). Pure Rust
//!   rather than OpenCV's `BFMatcher`: measured on 640x480 photos against 8 keyframes of 2000
//!   features, `BFMatcher::knnMatch` took 560 ms of a 610 ms localization (about 12 ns a
//!   descriptor pair on this machine); the popcount loop does the same work in a fraction of
//!   that, and the mutual check comes from the same pass.
//! - **RootSIFT**: Euclidean distance between unit vectors, `|q - t|^2 = 2 - 2 q.t`. The dot
//!   products of every photo descriptor with every keyframe descriptor are computed on 7-bit
//!   codes of the vectors ([`CODE_SCALE`]), with AVX2's 8-bit multiply-adds where the CPU has
//!   them (32 products an instruction, a quarter of the floats' bytes), exactly in 16-bit
//!   integers; a scan keeps each photo descriptor's three best keyframe descriptors and each
//!   keyframe descriptor's two best photo descriptors by those products, and the decisions
//!   (nearest, second nearest, the mutual check) are taken on the exact float products of those
//!   few. The codes only choose which few: a pair whose float product would have won but
//!   whose code product falls out of the top three (two for a column) is lost, which needs two
//!   rivals within the codes' rounding (about 0.002 in the product) of it.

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
                codes: std::sync::OnceLock::new(),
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

/// RootSIFT vectors, 128 `f32` a row, each of unit Euclidean length, and their codes for the
/// matching kernel: `round(CODE_SCALE * v)`, at most 127, one byte a value, made on first use
/// (guided re-matching compares a few pairs in floats and needs none).
#[derive(Debug, Clone, Default)]
pub struct RootSift {
    data: Vec<f32>,
    codes: std::sync::OnceLock<Vec<u8>>,
}

/// Equal vectors are equal sets, whether or not their codes are made yet.
impl PartialEq for RootSift {
    fn eq(&self, other: &Self) -> bool {
        self.data == other.data
    }
}

/// The scale of [`RootSift`]'s codes. Two codes' rows multiply and sum to at most
/// `CODE_SCALE^2 (v.w) + CODE_SCALE / 2 (|v|_1 + |w|_1) + 128 / 4`, with `v.w <= 1` and
/// `|v|_1 <= sqrt(128)` for unit vectors: 30625 + 1980 + 32 = 32637 at 175, so every partial
/// sum of their products (all are non-negative) fits an `i16`, and the kernel's 16-bit lanes
/// never wrap. A value above 127 / 175 (a descriptor with nearly all its mass in one or two
/// bins) is clamped to 127, which only lowers the sums.
pub const CODE_SCALE: f32 = 175.0;

/// `round(CODE_SCALE * v)` at most 127, for `v >= 0` (a truncating cast of `x + 0.5`: the
/// baseline x86-64 target calls libm for `f32::round`).
fn code_of(v: f32) -> u8 {
    ((v * CODE_SCALE + 0.5) as u8).min(127)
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
        Self {
            data,
            codes: std::sync::OnceLock::new(),
        }
    }

    /// Every row's codes, back to back.
    fn codes(&self) -> &[u8] {
        self.codes
            .get_or_init(|| self.data.iter().map(|&v| code_of(v)).collect())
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

    /// Row `i`'s codes (see [`CODE_SCALE`]).
    #[cfg(test)]
    fn code_row(&self, i: usize) -> &[u8] {
        &self.codes()[i * SIFT_DIM..(i + 1) * SIFT_DIM]
    }

    /// The exact product of row `q` of `self` with row `t` of `train`.
    fn dot(&self, q: usize, train: &RootSift, t: usize) -> f32 {
        self.row(q)
            .iter()
            .zip(train.row(t))
            .map(|(a, b)| a * b)
            .sum()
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

/// Photo rows whose code products are computed, then scanned, at a time.
const SIFT_BLOCK: usize = 256;

/// Keyframe rows per pass over the photo rows: 128 rows of codes (16 KiB) stay in the L1 cache.
const TRAIN_BLOCK: usize = 128;

/// Per query: (nearest train, largest dot, second largest dot); per train: its two best
/// queries by code product (`u32::MAX` for none), to be decided exactly ([`Self::best_query`]).
struct NearestDots {
    query: Vec<(u32, f32, f32)>,
    train: Vec<[u32; 2]>,
}

impl NearestDots {
    /// The query whose exact product with train row `t` is the largest of its two candidates.
    fn best_query(&self, query: &RootSift, train: &RootSift, t: usize) -> u32 {
        let [a, b] = self.train[t];
        if b == u32::MAX {
            return a;
        }
        let (da, db) = (
            query.dot(a as usize, train, t),
            query.dot(b as usize, train, t),
        );
        // Ties go to the lower row, as a scan in row order keeps the first.
        if db > da || (db == da && b < a) { b } else { a }
    }
}

/// `out[r * m + j]` = the product of query row `r`'s codes with train row `j`'s, for the
/// `rows` query rows of `query` and the `m` train rows of `train` (exact: see [`CODE_SCALE`]).
fn code_dots(query: &[u8], rows: usize, train: &[u8], m: usize, out: &mut [i16]) {
    assert!(query.len() >= rows * SIFT_DIM && train.len() >= m * SIFT_DIM && out.len() >= rows * m);
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above; the lengths are asserted above.
        unsafe { code_dots_avx2(query, rows, train, m, out) };
        return;
    }
    code_dots_plain(query, rows, train, m, out, 0);
}

/// [`code_dots`] in plain integer arithmetic, for train rows `from..m`.
fn code_dots_plain(
    query: &[u8],
    rows: usize,
    train: &[u8],
    m: usize,
    out: &mut [i16],
    from: usize,
) {
    for r in 0..rows {
        let q = &query[r * SIFT_DIM..(r + 1) * SIFT_DIM];
        for j in from..m {
            let t = &train[j * SIFT_DIM..(j + 1) * SIFT_DIM];
            let dot: i32 = q.iter().zip(t).map(|(&a, &b)| a as i32 * b as i32).sum();
            out[r * m + j] = dot as i16;
        }
    }
}

/// [`code_dots`] with AVX2: a query row's 128 codes in four registers against eight train rows
/// at a time, `vpmaddubsw` (products of byte pairs summed in 16-bit lanes), the four partial
/// vectors added, and the eight rows' 16 lanes summed by three rounds of `vphaddw`. The train
/// rows are taken `TRAIN_BLOCK` at a time so that they stay in the L1 cache across the query
/// rows; the rows past the last multiple of eight are done in plain arithmetic.
///
/// # Safety
/// The CPU must have AVX2, and the slices must be as long as [`code_dots`] asserts.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn code_dots_avx2(query: &[u8], rows: usize, train: &[u8], m: usize, out: &mut [i16]) {
    use std::arch::x86_64::*;
    let whole = m - m % 8;
    for block in (0..whole).step_by(TRAIN_BLOCK) {
        let end = (block + TRAIN_BLOCK).min(whole);
        for r in 0..rows {
            // SAFETY (all loads and stores below): query row r, train rows j..j + 8 < m and
            // out[r * m + j..r * m + j + 8] lie within the asserted lengths.
            unsafe {
                let q = query.as_ptr().add(r * SIFT_DIM) as *const __m256i;
                let (q0, q1, q2, q3) = (
                    _mm256_loadu_si256(q),
                    _mm256_loadu_si256(q.add(1)),
                    _mm256_loadu_si256(q.add(2)),
                    _mm256_loadu_si256(q.add(3)),
                );
                // A macro, not a closure: the body is compiled with this function's AVX2.
                macro_rules! product {
                    ($j:expr) => {{
                        let t = train.as_ptr().add($j * SIFT_DIM) as *const __m256i;
                        let a = _mm256_maddubs_epi16(q0, _mm256_loadu_si256(t));
                        let b = _mm256_maddubs_epi16(q1, _mm256_loadu_si256(t.add(1)));
                        let c = _mm256_maddubs_epi16(q2, _mm256_loadu_si256(t.add(2)));
                        let d = _mm256_maddubs_epi16(q3, _mm256_loadu_si256(t.add(3)));
                        _mm256_add_epi16(_mm256_add_epi16(a, b), _mm256_add_epi16(c, d))
                    }};
                }
                let mut j = block;
                while j < end {
                    let h01 = _mm256_hadd_epi16(product!(j), product!(j + 1));
                    let h23 = _mm256_hadd_epi16(product!(j + 2), product!(j + 3));
                    let h45 = _mm256_hadd_epi16(product!(j + 4), product!(j + 5));
                    let h67 = _mm256_hadd_epi16(product!(j + 6), product!(j + 7));
                    // Each 128-bit half now holds, in order, rows j..j + 8's sums over its
                    // half of the lanes; the two halves added are the whole products.
                    let h =
                        _mm256_hadd_epi16(_mm256_hadd_epi16(h01, h23), _mm256_hadd_epi16(h45, h67));
                    let sums =
                        _mm_add_epi16(_mm256_castsi256_si128(h), _mm256_extracti128_si256::<1>(h));
                    _mm_storeu_si128(out.as_mut_ptr().add(r * m + j) as *mut __m128i, sums);
                    j += 8;
                }
            }
        }
    }
    code_dots_plain(query, rows, train, m, out, whole);
}

/// The best code products seen so far: a row's three best train rows, and every train row's
/// two best query rows (`u32::MAX` and `i16::MIN` for none yet).
struct Scan {
    col_best_d: Vec<i16>,
    col_second_d: Vec<i16>,
    col_best_q: Vec<u32>,
    col_second_q: Vec<u32>,
}

impl Scan {
    fn new(m: usize) -> Self {
        Self {
            col_best_d: vec![i16::MIN; m],
            col_second_d: vec![i16::MIN; m],
            col_best_q: vec![u32::MAX; m],
            col_second_q: vec![u32::MAX; m],
        }
    }

    /// Takes product `d` of query row `qi` with train row `ti` into the row's `top` and the
    /// column's best two (strictly greater wins: the first seen keeps a tie).
    #[inline(always)]
    fn take(&mut self, top: &mut [(u32, i16); 3], qi: u32, ti: usize, d: i16) {
        if d > top[2].1 {
            if d > top[1].1 {
                top[2] = top[1];
                if d > top[0].1 {
                    top[1] = top[0];
                    top[0] = (ti as u32, d);
                } else {
                    top[1] = (ti as u32, d);
                }
            } else {
                top[2] = (ti as u32, d);
            }
        }
        if d > self.col_second_d[ti] {
            if d > self.col_best_d[ti] {
                self.col_second_d[ti] = self.col_best_d[ti];
                self.col_second_q[ti] = self.col_best_q[ti];
                self.col_best_d[ti] = d;
                self.col_best_q[ti] = qi;
            } else {
                self.col_second_d[ti] = d;
                self.col_second_q[ti] = qi;
            }
        }
    }

    /// One query row's products with every train row, in order.
    fn row(&mut self, qi: u32, row: &[i16]) -> [(u32, i16); 3] {
        let mut top = [(u32::MAX, i16::MIN); 3];
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            unsafe { self.row_avx2(qi, row, &mut top) };
            return top;
        }
        for (ti, &d) in row.iter().enumerate() {
            self.take(&mut top, qi, ti, d);
        }
        top
    }

    /// [`Self::row`] with AVX2: sixteen products at a time are compared with the row's third
    /// best and with their columns' second best, and only those greater than either are taken
    /// (in order, so the result is the plain scan's). After the first few, few are.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn row_avx2(&mut self, qi: u32, row: &[i16], top: &mut [(u32, i16); 3]) {
        use std::arch::x86_64::*;
        let m = row.len();
        assert!(self.col_second_d.len() == m);
        let whole = m - m % 16;
        let mut j = 0;
        while j < whole {
            // SAFETY: j + 16 <= m, the length of `row` and of the column arrays.
            let (v, second) = unsafe {
                (
                    _mm256_loadu_si256(row.as_ptr().add(j) as *const __m256i),
                    _mm256_loadu_si256(self.col_second_d.as_ptr().add(j) as *const __m256i),
                )
            };
            let above = _mm256_or_si256(
                _mm256_cmpgt_epi16(v, _mm256_set1_epi16(top[2].1)),
                _mm256_cmpgt_epi16(v, second),
            );
            // Two mask bits a 16-bit lane; the even ones name the lanes.
            let mut mask = _mm256_movemask_epi8(above) as u32 & 0x5555_5555;
            while mask != 0 {
                let ti = j + (mask.trailing_zeros() / 2) as usize;
                self.take(top, qi, ti, row[ti]);
                mask &= mask - 1;
            }
            j += 16;
        }
        for (ti, &d) in row.iter().enumerate().skip(whole) {
            self.take(top, qi, ti, d);
        }
    }
}

fn nearest_root_sift(query: &RootSift, train: &RootSift) -> NearestDots {
    let (n, m) = (query.len(), train.len());
    let mut for_query = Vec::with_capacity(n);
    let mut scan = Scan::new(m);
    let mut dots = vec![0i16; SIFT_BLOCK.min(n.max(1)) * m];
    for start in (0..n).step_by(SIFT_BLOCK) {
        let rows = SIFT_BLOCK.min(n - start);
        code_dots(
            &query.codes()[start * SIFT_DIM..(start + rows) * SIFT_DIM],
            rows,
            train.codes(),
            m,
            &mut dots,
        );
        for r in 0..rows {
            let qi = (start + r) as u32;
            let top = scan.row(qi, &dots[r * m..(r + 1) * m]);
            // Decided on the exact products of the three best by code.
            let (mut best, mut best_d, mut second_d) =
                (u32::MAX, f32::NEG_INFINITY, f32::NEG_INFINITY);
            for &(ti, _) in top.iter().filter(|c| c.0 != u32::MAX) {
                let d = query.dot(qi as usize, train, ti as usize);
                if d > best_d || (d == best_d && ti < best) {
                    second_d = best_d;
                    best_d = d;
                    best = ti;
                } else if d > second_d {
                    second_d = d;
                }
            }
            for_query.push((best, best_d, second_d));
        }
    }
    NearestDots {
        query: for_query,
        train: scan
            .col_best_q
            .iter()
            .zip(&scan.col_second_q)
            .map(|(&a, &b)| [a, b])
            .collect(),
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
    let nearest = nearest_root_sift(query, train);
    nearest
        .query
        .iter()
        .enumerate()
        .filter_map(|(qi, &(ti, best, second))| {
            let (best_l2, second_l2) = (l2_of_dot(best), l2_of_dot(second));
            if best_l2 > config.max_l2 || best_l2 >= config.ratio * second_l2 {
                return None;
            }
            if config.mutual && nearest.best_query(query, train, ti as usize) != qi as u32 {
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

    /// Copies of `descriptors` with every value moved by up to +-`spread` (seeded).
    fn perturbed(descriptors: &[SiftDescriptor], seed: u64, spread: i32) -> Vec<SiftDescriptor> {
        let mut rng = crate::synthetic::Rng::new(seed);
        let width = (2 * spread + 1) as u64;
        descriptors
            .iter()
            .map(|d| {
                std::array::from_fn(|i| {
                    (d[i] as i32 + (rng.next_u64() % width) as i32 - spread).clamp(0, 255) as u8
                })
            })
            .collect()
    }

    fn random_sift(seed: u64, n: usize) -> Vec<SiftDescriptor> {
        let mut rng = crate::synthetic::Rng::new(seed);
        (0..n)
            .map(|_| std::array::from_fn(|_| (rng.next_u64() % 256) as u8))
            .collect()
    }

    /// Plain float matching: every product, the ratio test and the mutual check.
    fn plain_root_sift(
        query: &RootSift,
        train: &RootSift,
        config: &MatchConfig,
    ) -> Vec<(usize, usize)> {
        let dots: Vec<Vec<f32>> = (0..query.len())
            .map(|q| (0..train.len()).map(|t| query.dot(q, train, t)).collect())
            .collect();
        let mut out = Vec::new();
        for (q, row) in dots.iter().enumerate() {
            let mut order: Vec<usize> = (0..row.len()).collect();
            order.sort_by(|&a, &b| row[b].total_cmp(&row[a]).then(a.cmp(&b)));
            let (t, best, second) = (order[0], l2_of_dot(row[order[0]]), l2_of_dot(row[order[1]]));
            if best > config.max_l2 || best >= config.ratio * second {
                continue;
            }
            let column_best = (0..dots.len())
                .max_by(|&a, &b| dots[a][t].total_cmp(&dots[b][t]).then(b.cmp(&a)))
                .unwrap();
            if config.mutual && column_best != q {
                continue;
            }
            out.push((q, t));
        }
        out
    }

    /// Descriptors shaped like SIFT's (most bins small, a few large), and some that put all
    /// their mass in one or two bins (codes clamped at 127).
    fn sift_like(seed: u64, n: usize) -> Vec<SiftDescriptor> {
        let mut rng = crate::synthetic::Rng::new(seed);
        let mut out: Vec<SiftDescriptor> = (0..n)
            .map(|_| {
                std::array::from_fn(|_| {
                    let u = rng.unit();
                    (u * u * u * 255.0) as u8
                })
            })
            .collect();
        let mut one = [0u8; 128];
        one[17] = 255;
        let mut two = [0u8; 128];
        two[3] = 255;
        two[90] = 255;
        out.extend([one, two, [255; 128], [0; 128]]);
        out
    }

    /// The AVX2 kernel's products are the plain integer ones, and within `i16` as
    /// [`CODE_SCALE`] says (rows past one train block and not a multiple of eight).
    #[test]
    fn code_products_are_exact_and_fit_sixteen_bits() {
        let query = RootSift::new(&sift_like(5, 70));
        let train = RootSift::new(&sift_like(6, 301));
        let (n, m) = (query.len(), train.len());
        let mut fast = vec![0i16; n * m];
        let mut plain = vec![0i16; n * m];
        code_dots(query.codes(), n, train.codes(), m, &mut fast);
        code_dots_plain(query.codes(), n, train.codes(), m, &mut plain, 0);
        assert_eq!(fast, plain);
        let mut largest = 0;
        for q in 0..n {
            for t in 0..m {
                let wide: i32 = query
                    .code_row(q)
                    .iter()
                    .zip(train.code_row(t))
                    .map(|(&a, &b)| a as i32 * b as i32)
                    .sum();
                assert_eq!(wide, plain[q * m + t] as i32);
                largest = largest.max(wide);
            }
        }
        // The single-bin descriptor against itself: 127^2, the bound's worst real case.
        assert!(
            largest >= 127 * 127 && largest <= i16::MAX as i32,
            "{largest}"
        );
    }

    /// The vectorised scan keeps what the plain scan keeps, ties included (products drawn
    /// from a few values; a row length not a multiple of sixteen).
    #[test]
    fn vectorised_scan_equals_the_plain_scan() {
        let mut rng = crate::synthetic::Rng::new(11);
        let m = 203;
        let rows: Vec<Vec<i16>> = (0..60)
            .map(|_| (0..m).map(|_| (rng.next_u64() % 12) as i16 * 100).collect())
            .collect();
        let mut fast = Scan::new(m);
        let mut plain = Scan::new(m);
        for (qi, row) in rows.iter().enumerate() {
            let top_fast = fast.row(qi as u32, row);
            let mut top_plain = [(u32::MAX, i16::MIN); 3];
            for (ti, &d) in row.iter().enumerate() {
                plain.take(&mut top_plain, qi as u32, ti, d);
            }
            assert_eq!(top_fast, top_plain, "row {qi}");
        }
        assert_eq!(fast.col_best_q, plain.col_best_q);
        assert_eq!(fast.col_second_q, plain.col_second_q);
        assert_eq!(fast.col_best_d, plain.col_best_d);
        assert_eq!(fast.col_second_d, plain.col_second_d);
    }

    /// Matching on the codes gives the plain float matching's answer: on perturbed copies
    /// exactly, on unrelated descriptors (near-ties everywhere) nearly always.
    #[test]
    fn root_sift_kernel_agrees_with_plain_float_matching() {
        let config = MatchConfig::default();
        let train = sift_like(8, 600);
        let copies = perturbed(&train[..300], 9, 20);
        let train = RootSift::new(&train);
        let copies = RootSift::new(&copies);
        let pairs = |m: Vec<Match>| m.iter().map(|m| (m.query, m.train)).collect::<Vec<_>>();
        assert_eq!(
            pairs(match_root_sift(&copies, &train, &config)),
            plain_root_sift(&copies, &train, &config)
        );
        // Unrelated descriptors, the ratio test off so that every nearest neighbour counts.
        let loose = MatchConfig {
            ratio: 1.0,
            max_l2: 2.0,
            mutual: false,
            ..config
        };
        let query = RootSift::new(&sift_like(10, 400));
        let fast = pairs(match_root_sift(&query, &train, &loose));
        let plain = plain_root_sift(&query, &train, &loose);
        let agree = fast.iter().filter(|p| plain.contains(p)).count();
        assert!(plain.len() > 100, "{}", plain.len());
        assert!(
            agree as f64 >= 0.98 * plain.len().max(fast.len()) as f64,
            "{agree} of {} / {}",
            plain.len(),
            fast.len()
        );
        // The products reported are the exact ones, and each column's best query is the
        // plain one nearly always.
        let nearest = nearest_root_sift(&query, &train);
        for (qi, &(ti, best, _)) in nearest.query.iter().enumerate() {
            assert_eq!(best, query.dot(qi, &train, ti as usize));
        }
        let columns_agree = (0..train.len())
            .filter(|&t| {
                let plain = (0..query.len())
                    .max_by(|&a, &b| {
                        query
                            .dot(a, &train, t)
                            .total_cmp(&query.dot(b, &train, t))
                            .then(b.cmp(&a))
                    })
                    .unwrap();
                nearest.best_query(&query, &train, t) == plain as u32
            })
            .count();
        assert!(
            columns_agree as f64 >= 0.98 * train.len() as f64,
            "{columns_agree}"
        );
    }

    #[test]
    fn sets_are_equal_whether_or_not_their_codes_are_made() {
        let a = RootSift::new(&sift_like(12, 5));
        let b = a.clone();
        assert_eq!(a.code_row(0).len(), SIFT_DIM);
        assert_eq!(a, b);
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
        // Copies of train 0..50 with every value moved by up to +-12 grey levels.
        let query = perturbed(&train[..50], 9, 12);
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
