//! Place recognition's visual vocabulary and inverted file: which keyframes of the whole set look
//! most like the photo, for a photo that comes without a usable prior.
//!
//! - **Vocabulary.** A tree of k-means clusters of the set's own descriptors (hierarchical
//!   k-means, Nistér & Stewénius 2006): `branching` clusters of a seeded sample, each split again,
//!   `depth` levels down; the leaves are the words (up to `branching ^ depth`; 10 x 5 levels gave
//!   the Institute's 1416 keyframes 34,660 words, which ranked a place within 2 m / 45 deg among
//!   the first 50 for 45 % of its photos against 40 % with 4 levels, 9,991 words, by plain
//!   TF-IDF; with Hamming embedding 70-75 %).
//!   RootSIFT clusters by Euclidean distance and means; ORB by Hamming distance and per-bit
//!   majority (k-majority, as DBoW2 does). A descriptor's word is found by descending the tree
//!   to the nearest child at each level: `branching x depth` distances, not one per word.
//! - **Inverted file with Hamming embedding.** Per word, every keyframe descriptor that has it
//!   and a 64-bit signature of where in the word it lies ([`InvertedFile`]). A photo's
//!   descriptor votes for a keyframe only through a descriptor of its word whose signature is
//!   close, weighted by `idf^2` and by how close; once per keyframe, so a repeated pattern
//!   (the "burstiness" of Jégou et al. 2009) counts once. Scores are divided by the lengths of
//!   both TF-IDF vectors (`sqrt(count) x idf` per word). A query costs one pass over the
//!   postings of the photo's words.
//!
//! Built when the index loads (seeded: the same set always gets the same vocabulary), not
//! stored: a few seconds for a large set (`ProjectIndex` logs the time).

use std::borrow::Borrow;

use rayon::prelude::*;

use crate::synthetic::Rng;
use crate::vision::{MatchSet, PackedDescriptor, SIFT_DIM, hamming};

/// How the vocabulary is trained.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VocabularyConfig {
    /// Children per node.
    pub branching: usize,
    /// Levels below the root (words: at most `branching ^ depth`).
    pub depth: usize,
    /// Descriptors the tree is trained on at most (a seeded sample of the set's).
    pub training_descriptors: usize,
    /// Lloyd iterations per node at most (fewer once no assignment changes).
    pub iterations: usize,
    pub seed: u64,
}

impl Default for VocabularyConfig {
    fn default() -> Self {
        Self {
            branching: 10,
            depth: 5,
            training_descriptors: 150_000,
            iterations: 8,
            seed: 0x0b0c_ab01,
        }
    }
}

/// A RootSIFT centroid (not of unit length: a mean of unit vectors).
type SiftPoint = [f32; SIFT_DIM];

#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight lanes of partial sums: the compiler vectorises this, not a plain `sum()`.
    let mut lanes = [0f32; 8];
    for (x, y) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for i in 0..8 {
            lanes[i] += x[i] * y[i];
        }
    }
    lanes.iter().sum()
}

/// What k-means needs of a descriptor space: distances to centroids and the centroid of a
/// cluster.
trait Space: Sync {
    type Point: Clone + Send + Sync;
    fn point(&self, i: usize) -> Self::Point;
    /// A distance that orders centroids as the space's metric does, from sample `i`.
    fn distance(&self, i: usize, c: &Self::Point) -> f32;
    fn centroid(&self, members: &[u32]) -> Self::Point;
}

/// RootSIFT samples: squared Euclidean distance, mean.
struct SiftSamples<'a>(&'a [f32]);

impl Space for SiftSamples<'_> {
    type Point = SiftPoint;
    fn point(&self, i: usize) -> SiftPoint {
        self.0[i * SIFT_DIM..(i + 1) * SIFT_DIM]
            .try_into()
            .expect("a row")
    }
    fn distance(&self, i: usize, c: &SiftPoint) -> f32 {
        let x = &self.0[i * SIFT_DIM..(i + 1) * SIFT_DIM];
        let mut lanes = [0f32; 8];
        for (a, b) in x.chunks_exact(8).zip(c.chunks_exact(8)) {
            for k in 0..8 {
                let d = a[k] - b[k];
                lanes[k] += d * d;
            }
        }
        lanes.iter().sum()
    }
    fn centroid(&self, members: &[u32]) -> SiftPoint {
        let mut sum = [0f64; SIFT_DIM];
        for &m in members {
            for (s, v) in sum.iter_mut().zip(&self.0[m as usize * SIFT_DIM..]) {
                *s += *v as f64;
            }
        }
        let n = members.len().max(1) as f64;
        std::array::from_fn(|i| (sum[i] / n) as f32)
    }
}

/// ORB samples: Hamming distance, per-bit majority.
struct OrbSamples<'a>(&'a [PackedDescriptor]);

impl Space for OrbSamples<'_> {
    type Point = PackedDescriptor;
    fn point(&self, i: usize) -> PackedDescriptor {
        self.0[i]
    }
    fn distance(&self, i: usize, c: &PackedDescriptor) -> f32 {
        hamming(&self.0[i], c) as f32
    }
    fn centroid(&self, members: &[u32]) -> PackedDescriptor {
        let mut ones = [0u32; 256];
        for &m in members {
            let d = &self.0[m as usize];
            for (bit, count) in ones.iter_mut().enumerate() {
                *count += ((d[bit / 64] >> (bit % 64)) & 1) as u32;
            }
        }
        let mut out = [0u64; 4];
        for (bit, &count) in ones.iter().enumerate() {
            if 2 * count > members.len() as u32 {
                out[bit / 64] |= 1 << (bit % 64);
            }
        }
        out
    }
}

/// A node of the tree while it is built.
struct Built<P> {
    centroid: P,
    children: Vec<Built<P>>,
}

/// Splits `members` into at most `k` clusters: k-means++ seeding (seeded), then Lloyd
/// iterations. Empty clusters are dropped.
fn kmeans<S: Space>(
    space: &S,
    members: &[u32],
    k: usize,
    iterations: usize,
    rng: &mut Rng,
) -> Vec<(S::Point, Vec<u32>)> {
    let n = members.len();
    // Seeding: each next centroid drawn with probability proportional to the squared distance
    // to the nearest one so far (for Hamming, the distance itself squared as well).
    let mut centroids = vec![space.point(members[(rng.next_u64() % n as u64) as usize] as usize)];
    let mut nearest: Vec<f32> = members
        .iter()
        .map(|&m| space.distance(m as usize, &centroids[0]))
        .collect();
    while centroids.len() < k {
        let weights: Vec<f64> = nearest.iter().map(|&d| (d as f64) * (d as f64)).collect();
        let total: f64 = weights.iter().sum();
        if total <= 0.0 {
            break;
        }
        let mut target = rng.unit() * total;
        let mut pick = n - 1;
        for (i, w) in weights.iter().enumerate() {
            if target < *w {
                pick = i;
                break;
            }
            target -= w;
        }
        let c = space.point(members[pick] as usize);
        for (d, &m) in nearest.iter_mut().zip(members) {
            *d = d.min(space.distance(m as usize, &c));
        }
        centroids.push(c);
    }
    let assign = |centroids: &[S::Point]| -> Vec<u32> {
        let nearest_of = |&m: &u32| -> u32 {
            let mut best = (f32::INFINITY, 0u32);
            for (c, centroid) in centroids.iter().enumerate() {
                let d = space.distance(m as usize, centroid);
                if d < best.0 {
                    best = (d, c as u32);
                }
            }
            best.1
        };
        if n > 4096 {
            members.par_iter().map(nearest_of).collect()
        } else {
            members.iter().map(nearest_of).collect()
        }
    };
    let mut labels = assign(&centroids);
    for _ in 0..iterations {
        let mut clusters = vec![Vec::new(); centroids.len()];
        for (&m, &l) in members.iter().zip(&labels) {
            clusters[l as usize].push(m);
        }
        for (c, cluster) in centroids.iter_mut().zip(&clusters) {
            if !cluster.is_empty() {
                *c = space.centroid(cluster);
            }
        }
        let next = assign(&centroids);
        let changed = next != labels;
        labels = next;
        if !changed {
            break;
        }
    }
    let mut clusters = vec![Vec::new(); centroids.len()];
    for (&m, &l) in members.iter().zip(&labels) {
        clusters[l as usize].push(m);
    }
    centroids
        .into_iter()
        .zip(clusters)
        .filter(|(_, members)| !members.is_empty())
        .collect()
}

/// The subtree of `members` at `level` (the root is level 0).
fn build_node<S: Space>(
    space: &S,
    centroid: S::Point,
    members: Vec<u32>,
    level: usize,
    config: &VocabularyConfig,
    seed: u64,
) -> Built<S::Point> {
    // A cluster that small is a word: splitting it would make words of one descriptor each.
    if level >= config.depth || members.len() < 2 * config.branching {
        return Built {
            centroid,
            children: Vec::new(),
        };
    }
    let mut rng = Rng::new(seed);
    let clusters = kmeans(
        space,
        &members,
        config.branching,
        config.iterations,
        &mut rng,
    );
    if clusters.len() < 2 {
        return Built {
            centroid,
            children: Vec::new(),
        };
    }
    let children = clusters
        .into_par_iter()
        .enumerate()
        .map(|(i, (c, m))| {
            let child_seed = seed
                .wrapping_mul(0x9e37_79b9_7f4a_7c15)
                .wrapping_add(i as u64 + 1);
            build_node(space, c, m, level + 1, config, child_seed)
        })
        .collect();
    Built { centroid, children }
}

/// The nodes' centroids, by kind.
#[derive(Debug, Clone)]
enum Centroids {
    /// Per node `SIFT_DIM` values, and each centroid's squared length.
    Sift(Vec<f32>, Vec<f32>),
    Orb(Vec<PackedDescriptor>),
}

/// The tree (see the module docs). Node 0 is the root; each node's children are contiguous.
#[derive(Debug, Clone)]
pub struct Vocabulary {
    centroids: Centroids,
    /// RootSIFT only: [`SIGNATURE_BITS`] orthonormal rows of `SIFT_DIM` (seeded), and per word
    /// its centroid projected on them; a descriptor's signature bit `i` is set when its
    /// projection on row `i` exceeds its word's.
    projection: Vec<f32>,
    projected_words: Vec<f32>,
    /// Per node: its first child and how many it has (0: a leaf).
    children: Vec<(u32, u32)>,
    /// Per node: its word (leaves), `u32::MAX` for inner nodes.
    word_of: Vec<u32>,
    words: usize,
}

/// A flattened tree: per node its centroid, (first child, children), word; and the word count.
type Flat<P> = (Vec<P>, Vec<(u32, u32)>, Vec<u32>, usize);

/// Flattens `root` breadth first: node i's children at `children[i].0 ..`.
fn flatten<P: Clone>(root: Built<P>) -> Flat<P> {
    let mut points = Vec::new();
    let mut children = Vec::new();
    let mut word_of = Vec::new();
    let mut words = 0u32;
    let mut queue = std::collections::VecDeque::from([root]);
    let mut next = 1u32;
    while let Some(node) = queue.pop_front() {
        points.push(node.centroid);
        let count = node.children.len() as u32;
        if count == 0 {
            children.push((0, 0));
            word_of.push(words);
            words += 1;
        } else {
            children.push((next, count));
            word_of.push(u32::MAX);
            next += count;
        }
        queue.extend(node.children);
    }
    (points, children, word_of, words as usize)
}

impl Vocabulary {
    /// Trains a vocabulary on the descriptors of `sets` (one per keyframe, all of one kind,
    /// `total` descriptors together; a seeded sample of `config.training_descriptors` of them at
    /// most, so that only the sample is held at once). `None` without descriptors.
    pub fn train<S: Borrow<MatchSet>>(
        sets: impl Iterator<Item = S>,
        total: usize,
        config: &VocabularyConfig,
    ) -> Option<Self> {
        if total == 0 {
            return None;
        }
        // Every descriptor with the same chance: a seeded Bernoulli sample of about the cap.
        let keep = (config.training_descriptors as f64 / total as f64).min(1.0);
        let mut rng = Rng::new(config.seed);
        let (mut sift, mut orb) = (Vec::new(), Vec::new());
        for set in sets {
            match set.borrow() {
                MatchSet::Sift(v) => {
                    for i in 0..v.len() {
                        if keep >= 1.0 || rng.unit() < keep {
                            sift.extend_from_slice(v.row(i));
                        }
                    }
                }
                MatchSet::Orb(d) => {
                    for x in d {
                        if keep >= 1.0 || rng.unit() < keep {
                            orb.push(*x);
                        }
                    }
                }
            }
        }
        if !sift.is_empty() {
            let members: Vec<u32> = (0..(sift.len() / SIFT_DIM) as u32).collect();
            let space = SiftSamples(&sift);
            let root = build_node(&space, [0.0; SIFT_DIM], members, 0, config, config.seed);
            let (points, children, word_of, words) = flatten(root);
            let norms = points.iter().map(|p| dot(p, p)).collect();
            let projection = projection(config.seed);
            let mut projected_words = vec![0f32; words * SIGNATURE_BITS];
            for (node, &word) in word_of.iter().enumerate() {
                if word != u32::MAX {
                    let row =
                        &mut projected_words[word as usize * SIGNATURE_BITS..][..SIGNATURE_BITS];
                    for (i, v) in row.iter_mut().enumerate() {
                        *v = dot(&projection[i * SIFT_DIM..][..SIFT_DIM], &points[node]);
                    }
                }
            }
            Some(Self {
                centroids: Centroids::Sift(points.concat(), norms),
                projection,
                projected_words,
                children,
                word_of,
                words,
            })
        } else if !orb.is_empty() {
            let members: Vec<u32> = (0..orb.len() as u32).collect();
            let space = OrbSamples(&orb);
            let root = build_node(&space, [0; 4], members, 0, config, config.seed);
            let (points, children, word_of, words) = flatten(root);
            Some(Self {
                centroids: Centroids::Orb(points),
                projection: Vec::new(),
                projected_words: Vec::new(),
                children,
                word_of,
                words,
            })
        } else {
            None
        }
    }

    /// How many words (leaves) the tree has.
    pub fn words(&self) -> usize {
        self.words
    }

    /// The word and the Hamming-embedding signature of each descriptor of `set` (empty when
    /// its kind is not the vocabulary's). RootSIFT: the signs of the descriptor's residual from
    /// its word's centroid along [`SIGNATURE_BITS`] seeded orthonormal directions (Jégou et
    /// al. 2008 threshold on per-word medians; the centroid is the mean of the word's training
    /// descriptors, and a projection of the mean is the mean of the projections). ORB: the
    /// descriptor's first 64 bits (rBRIEF orders its tests by variance and decorrelation).
    pub fn embed(&self, set: &MatchSet) -> (Vec<u32>, Vec<u64>) {
        match (set, &self.centroids) {
            (MatchSet::Sift(v), Centroids::Sift(points, norms)) => (0..v.len())
                .map(|i| {
                    let x = v.row(i);
                    let word = self.word_sift(x, points, norms);
                    (word, self.signature_sift(x, word))
                })
                .unzip(),
            (MatchSet::Orb(d), Centroids::Orb(points)) => {
                d.iter().map(|x| (self.word_orb(x, points), x[0])).unzip()
            }
            _ => (Vec::new(), Vec::new()),
        }
    }

    /// [`Self::embed`] of a photo's descriptors, each RootSIFT descriptor also given the other
    /// words among its last level's siblings whose centroid is within `ratio` times the nearest
    /// one's distance, `assign` words at most (multiple assignment, Jégou et al. 2010: a match
    /// that the tree puts one leaf over still counts).
    pub fn embed_query(&self, set: &MatchSet, assign: usize, ratio: f32) -> PhotoWords {
        let single = |(words, signatures): (Vec<u32>, Vec<u64>)| PhotoWords {
            owners: (0..words.len() as u32).collect(),
            words,
            signatures,
        };
        let (MatchSet::Sift(v), Centroids::Sift(points, norms)) = (set, &self.centroids) else {
            return single(self.embed(set));
        };
        if assign <= 1 {
            return single(self.embed(set));
        }
        let (mut words, mut signatures, mut owners) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..v.len() {
            let x = v.row(i);
            let (parent, nearest) = self.descend_sift(x, points, norms);
            let Some(parent) = parent else {
                words.push(self.word_of[nearest]);
                signatures.push(self.signature_sift(x, self.word_of[nearest]));
                owners.push(i as u32);
                continue;
            };
            // Squared distances to the parent's leaves, nearest (`nearest` itself) first.
            let self_length = dot(x, x);
            let (first, count) = self.children[parent];
            let mut leaves: Vec<(f32, usize)> = (first as usize..(first + count) as usize)
                .filter(|&c| self.children[c].1 == 0)
                .map(|c| (self_length + self.distance_sift(x, c, points, norms), c))
                .collect();
            leaves.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let limit = leaves[0].0.max(0.0) * ratio * ratio;
            for &(d, c) in leaves.iter().take(assign) {
                if d > limit && c != nearest {
                    break;
                }
                words.push(self.word_of[c]);
                signatures.push(self.signature_sift(x, self.word_of[c]));
                owners.push(i as u32);
            }
        }
        PhotoWords {
            words,
            signatures,
            owners,
        }
    }

    /// The signature of RootSIFT descriptor `x` in `word` (see [`Self::embed`]).
    fn signature_sift(&self, x: &[f32], word: u32) -> u64 {
        let centre = &self.projected_words[word as usize * SIGNATURE_BITS..][..SIGNATURE_BITS];
        let mut signature = 0u64;
        for (bit, c) in centre.iter().enumerate() {
            if dot(&self.projection[bit * SIFT_DIM..][..SIFT_DIM], x) > *c {
                signature |= 1 << bit;
            }
        }
        signature
    }

    fn word_sift(&self, x: &[f32], points: &[f32], norms: &[f32]) -> u32 {
        self.word_of[self.descend_sift(x, points, norms).1]
    }

    /// `|x - c|^2 - |x|^2` for descriptor `x` and node `c`'s centroid: `|x|^2` is the same for
    /// every node, so this orders nodes as their distances do.
    fn distance_sift(&self, x: &[f32], c: usize, points: &[f32], norms: &[f32]) -> f32 {
        norms[c] - 2.0 * dot(x, &points[c * SIFT_DIM..(c + 1) * SIFT_DIM])
    }

    /// The leaf that descending the tree to the nearest child at each level reaches for `x`,
    /// and its parent (none when the root is a leaf).
    fn descend_sift(&self, x: &[f32], points: &[f32], norms: &[f32]) -> (Option<usize>, usize) {
        let (mut parent, mut node) = (None, 0usize);
        loop {
            let (first, count) = self.children[node];
            if count == 0 {
                return (parent, node);
            }
            let (mut best, mut best_d) = (first as usize, f32::INFINITY);
            for c in first as usize..(first + count) as usize {
                let d = self.distance_sift(x, c, points, norms);
                if d < best_d {
                    (best, best_d) = (c, d);
                }
            }
            (parent, node) = (Some(node), best);
        }
    }

    fn word_orb(&self, x: &PackedDescriptor, points: &[PackedDescriptor]) -> u32 {
        let mut node = 0usize;
        loop {
            let (first, count) = self.children[node];
            if count == 0 {
                return self.word_of[node];
            }
            let (first, count) = (first as usize, count as usize);
            let (mut best, mut best_d) = (first, u32::MAX);
            for (c, point) in points.iter().enumerate().skip(first).take(count) {
                let d = hamming(x, point);
                if d < best_d {
                    (best, best_d) = (c, d);
                }
            }
            node = best;
        }
    }

    /// About how many bytes the tree holds.
    pub fn approx_bytes(&self) -> usize {
        let centroids = match &self.centroids {
            Centroids::Sift(p, n) => (p.len() + n.len()) * 4,
            Centroids::Orb(p) => p.len() * 32,
        };
        centroids
            + (self.projection.len() + self.projected_words.len()) * 4
            + self.children.len() * 8
            + self.word_of.len() * 4
    }
}

/// Bits of a Hamming-embedding signature.
pub const SIGNATURE_BITS: usize = 64;
/// Two descriptors of one word agree when their signatures differ in at most this many bits
/// (of [`SIGNATURE_BITS`]; two unrelated ones differ in 32 on average).
pub const AGREE_BITS: u32 = 24;
/// A photo's RootSIFT descriptor is filed under this many words at most, the nearest and the
/// siblings within [`QUERY_ASSIGNMENT_RATIO`] times its distance ([`Vocabulary::embed_query`]).
/// On the Institute's 20 photos without a prior, place recall @10 was 60 % with one and 70 % with
/// three (`docs/benchmarks.md`).
pub const QUERY_ASSIGNMENTS: usize = 3;
pub const QUERY_ASSIGNMENT_RATIO: f32 = 1.2;
/// A distinct agreement ([`InvertedFile::distinct_agreements`]): the nearest signature of the
/// word within this many bits, the second nearest [`DISTINCT_MARGIN`] bits farther at least.
pub const DISTINCT_BITS: u32 = 16;
pub const DISTINCT_MARGIN: u32 = 4;
/// Width of an agreement's weight `exp(-(bits / sigma)^2)`, bits.
const AGREE_SIGMA: f32 = 16.0;

/// [`SIGNATURE_BITS`] orthonormal directions in RootSIFT space, row after row: seeded Gaussian
/// rows, Gram-Schmidt orthonormalised.
fn projection(seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed ^ 0x4845_6d62_6564);
    let mut rows: Vec<[f64; SIFT_DIM]> = Vec::with_capacity(SIGNATURE_BITS);
    while rows.len() < SIGNATURE_BITS {
        let mut v: [f64; SIFT_DIM] = std::array::from_fn(|_| rng.normal());
        for r in &rows {
            let along: f64 = v.iter().zip(r).map(|(a, b)| a * b).sum();
            for (x, y) in v.iter_mut().zip(r) {
                *x -= along * y;
            }
        }
        let length = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if length > 1e-6 {
            v.iter_mut().for_each(|x| *x /= length);
            rows.push(v);
        }
    }
    rows.iter().flatten().map(|&x| x as f32).collect()
}

/// Per word, every keyframe descriptor that has it, with its signature (Hamming embedding,
/// Jégou, Douze & Schmid 2008): a photo's descriptor counts for a keyframe only when one of the
/// keyframe's descriptors of the same word has a signature within [`AGREE_BITS`] of its own.
/// A coarse word alone cannot tell apart the near-identical local patches that one procedural
/// texture gives every room of a rendered building; the signature places a descriptor within
/// its word, which is what a ratio-test match sees.
///
/// A keyframe's score is the sum, over the photo's descriptors, of `idf(word)^2` times the best
/// agreement weight (`exp(-(bits/16)^2)`) among the keyframe's descriptors of that word (one per
/// photo descriptor and keyframe: a repeated pattern counts once, not once per repetition),
/// divided by the lengths of the two TF-IDF vectors (`sqrt(count) x idf` per word).
#[derive(Debug, Clone, Default)]
pub struct InvertedFile {
    idf: Vec<f32>,
    /// Per word, where its postings start (one more entry than words).
    starts: Vec<u32>,
    /// Per posting (a keyframe descriptor), grouped by word, by keyframe within a word.
    keyframe_of: Vec<u32>,
    /// Per posting, the descriptor's position among its keyframe's.
    feature_of: Vec<u32>,
    signature: Vec<u64>,
    /// Per keyframe, 1 / the length of its TF-IDF vector (0 for a keyframe without words).
    inverse_length: Vec<f32>,
}

/// A bag of words: (word, count), by word.
fn bag(words: &[u32]) -> Vec<(u32, u32)> {
    let mut sorted = words.to_vec();
    sorted.sort_unstable();
    let mut out: Vec<(u32, u32)> = Vec::new();
    for w in sorted {
        match out.last_mut() {
            Some((last, count)) if *last == w => *count += 1,
            _ => out.push((w, 1)),
        }
    }
    out
}

/// The length of a TF-IDF vector of `sqrt(count) x idf` per word.
fn length(bag: &[(u32, u32)], idf: &[f32]) -> f32 {
    bag.iter()
        .map(|&(w, c)| c as f32 * idf.get(w as usize).map_or(0.0, |x| x * x))
        .sum::<f32>()
        .sqrt()
}

impl InvertedFile {
    /// The inverted file of `keyframes` (per keyframe, the words and signatures of its
    /// descriptors, [`Vocabulary::embed`]) over a vocabulary of `words` words.
    pub fn build(keyframes: &[(Vec<u32>, Vec<u64>)], words: usize) -> Self {
        let bags: Vec<Vec<(u32, u32)>> = keyframes.iter().map(|(w, _)| bag(w)).collect();
        let mut df = vec![0u32; words];
        let mut postings = vec![0u32; words];
        for (b, (w, _)) in bags.iter().zip(keyframes) {
            for &(word, _) in b {
                df[word as usize] += 1;
            }
            for &word in w {
                postings[word as usize] += 1;
            }
        }
        let n = keyframes.len().max(1) as f32;
        let idf: Vec<f32> = df
            .iter()
            .map(|&d| if d > 0 { (n / d as f32).ln() } else { 0.0 })
            .collect();
        let mut starts = vec![0u32; words + 1];
        for (w, &count) in postings.iter().enumerate() {
            starts[w + 1] = starts[w] + count;
        }
        let total = starts[words] as usize;
        let mut fill = starts.clone();
        let (mut keyframe_of, mut signature) = (vec![0u32; total], vec![0u64; total]);
        let mut feature_of = vec![0u32; total];
        // Keyframes in order, so that each word's postings are by keyframe.
        for (k, (w, s)) in keyframes.iter().enumerate() {
            for (f, (&word, &sig)) in w.iter().zip(s).enumerate() {
                let slot = &mut fill[word as usize];
                keyframe_of[*slot as usize] = k as u32;
                feature_of[*slot as usize] = f as u32;
                signature[*slot as usize] = sig;
                *slot += 1;
            }
        }
        let inverse_length = bags
            .iter()
            .map(|b| {
                let l = length(b, &idf);
                if l > 0.0 { 1.0 / l } else { 0.0 }
            })
            .collect();
        Self {
            idf,
            starts,
            keyframe_of,
            feature_of,
            signature,
            inverse_length,
        }
    }

    /// For each of the photo's descriptors (`words`, `signatures`; the `i`-th entry) and each
    /// keyframe that has its word: `visit(i, word, keyframe, nearest, second, feature)`, the
    /// Hamming distances from its signature to the nearest and second nearest of the
    /// keyframe's descriptors of that word (65 when there is none) and the nearest one's
    /// position among the keyframe's descriptors.
    fn walk(
        &self,
        words: &[u32],
        signatures: &[u64],
        mut visit: impl FnMut(usize, usize, u32, u32, u32, u32),
    ) {
        for (i, (&w, &sig)) in words.iter().zip(signatures).enumerate() {
            let w = w as usize;
            if w + 1 >= self.starts.len() {
                continue;
            }
            let range = self.starts[w] as usize..self.starts[w + 1] as usize;
            // Postings are by keyframe: one visit per keyframe's run.
            let (mut current, mut best, mut second, mut feature) = (u32::MAX, 65u32, 65u32, 0u32);
            for ((&k, &s), &f) in self.keyframe_of[range.clone()]
                .iter()
                .zip(&self.signature[range.clone()])
                .zip(&self.feature_of[range])
            {
                if k != current {
                    if current != u32::MAX {
                        visit(i, w, current, best, second, feature);
                    }
                    (current, best, second) = (k, 65, 65);
                }
                let h = (sig ^ s).count_ones();
                if h < best {
                    (best, second, feature) = (h, best, f);
                } else if h < second {
                    second = h;
                }
            }
            if current != u32::MAX {
                visit(i, w, current, best, second, feature);
            }
        }
    }

    /// Every keyframe's score for a photo whose descriptors have `words` and `signatures`
    /// (see the type's docs; 0 to about 1), by keyframe.
    pub fn scores(&self, words: &[u32], signatures: &[u64]) -> Vec<f32> {
        let mut scores = vec![0f32; self.inverse_length.len()];
        let photo_length = length(&bag(words), &self.idf);
        if photo_length <= 0.0 {
            return scores;
        }
        // The weight falls with the distance: the nearest descriptor's is the best agreement.
        let weights: Vec<f32> = (0..=SIGNATURE_BITS as u32 + 1)
            .map(|h| {
                if h <= AGREE_BITS {
                    (-(h as f32 / AGREE_SIGMA).powi(2)).exp()
                } else {
                    0.0
                }
            })
            .collect();
        self.walk(words, signatures, |_, w, k, nearest, _, _| {
            scores[k as usize] += self.idf[w] * self.idf[w] * weights[nearest as usize];
        });
        for (s, inv) in scores.iter_mut().zip(&self.inverse_length) {
            *s *= inv / photo_length;
        }
        scores
    }

    /// Per keyframe of `keyframes` (positions, any order): how many of the photo's descriptors
    /// (`words`, `signatures`; one photo descriptor under several words counts once per word)
    /// have, among the keyframe's descriptors of the same word, a nearest signature within
    /// `bits` whose second nearest is at least `margin` bits farther (none counts as 65): a
    /// ratio test in signature space, within the word.
    pub fn distinct_agreements(
        &self,
        words: &[u32],
        signatures: &[u64],
        keyframes: &[usize],
        bits: u32,
        margin: u32,
    ) -> Vec<u32> {
        let mut counts = vec![0u32; keyframes.len()];
        self.walk_distinct(words, signatures, keyframes, bits, margin, |at, _, _, _| {
            counts[at] += 1;
        });
        counts
    }

    /// [`Self::walk`] over the keyframes of `keyframes` only, for the agreements that
    /// [`Self::distinct_agreements`] counts: `visit(at, entry, feature, nearest)`, `at` the
    /// keyframe's position in `keyframes`, `entry` the photo descriptor's in `words`.
    fn walk_distinct(
        &self,
        words: &[u32],
        signatures: &[u64],
        keyframes: &[usize],
        bits: u32,
        margin: u32,
        mut visit: impl FnMut(usize, usize, u32, u32),
    ) {
        let mut slot = vec![u32::MAX; self.inverse_length.len()];
        for (i, &k) in keyframes.iter().enumerate() {
            slot[k] = i as u32;
        }
        self.walk(
            words,
            signatures,
            |entry, _, k, nearest, second, feature| {
                let at = slot[k as usize];
                if at != u32::MAX && nearest <= bits && second >= nearest + margin {
                    visit(at as usize, entry, feature, nearest);
                }
            },
        );
    }

    /// Per keyframe of `keyframes` (positions, any order): the agreements that
    /// [`Self::distinct_agreements`] counts, as matches `(photo descriptor, keyframe
    /// descriptor, bits)`: `owners[i]` is the photo descriptor of entry `i` of `words` and
    /// `signatures`. One per photo descriptor (its nearest in bits, over its words) and one per
    /// keyframe descriptor (its nearest photo descriptor), by photo descriptor. Matching a
    /// photo with a keyframe through the inverted file costs one pass over the postings of the
    /// photo's words for all candidates at once, against a descriptor matching per candidate.
    pub fn signature_matches(
        &self,
        photo: &PhotoWords,
        keyframes: &[usize],
        bits: u32,
        margin: u32,
    ) -> Vec<Vec<(u32, u32, u32)>> {
        let mut found: Vec<Vec<(u32, u32, u32)>> = vec![Vec::new(); keyframes.len()];
        self.walk_distinct(
            &photo.words,
            &photo.signatures,
            keyframes,
            bits,
            margin,
            |at, entry, feature, nearest| {
                found[at].push((photo.owners[entry], feature, nearest));
            },
        );
        for matches in &mut found {
            // The nearest per keyframe descriptor, then per photo descriptor.
            matches.sort_unstable_by_key(|&(q, f, h)| (f, h, q));
            matches.dedup_by_key(|m| m.1);
            matches.sort_unstable_by_key(|&(q, f, h)| (q, h, f));
            matches.dedup_by_key(|m| m.0);
        }
        found
    }

    /// About how many bytes it holds.
    pub fn approx_bytes(&self) -> usize {
        (self.idf.len() + self.starts.len() + self.inverse_length.len()) * 4
            + self.keyframe_of.len() * 16
    }
}

/// A photo's descriptors in a vocabulary: a word and a signature per entry.
#[derive(Debug, Clone, Default)]
pub struct PhotoWords {
    pub words: Vec<u32>,
    pub signatures: Vec<u64>,
    /// Per entry, the photo descriptor it is of (a descriptor can have several words).
    pub owners: Vec<u32>,
}

/// A vocabulary and the inverted file of a keyframe set.
#[derive(Debug, Clone)]
pub struct PlaceIndex {
    pub vocabulary: Vocabulary,
    pub inverted: InvertedFile,
}

impl PlaceIndex {
    /// The inverted file of the keyframes whose descriptors have `words` and signatures
    /// ([`Vocabulary::embed`], in index order).
    pub fn new(vocabulary: Vocabulary, words: &[(Vec<u32>, Vec<u64>)]) -> Self {
        let inverted = InvertedFile::build(words, vocabulary.words());
        Self {
            vocabulary,
            inverted,
        }
    }

    /// The photo's descriptors as the inverted file reads them: their words (up to
    /// [`QUERY_ASSIGNMENTS`] each) and signatures ([`Vocabulary::embed_query`]).
    pub fn embed(&self, photo: &MatchSet) -> PhotoWords {
        self.vocabulary
            .embed_query(photo, QUERY_ASSIGNMENTS, QUERY_ASSIGNMENT_RATIO)
    }

    /// Every keyframe's score for the photo (see [`InvertedFile::scores`]).
    pub fn scores(&self, photo: &PhotoWords) -> Vec<f32> {
        self.inverted.scores(&photo.words, &photo.signatures)
    }

    /// The `k` best keyframe positions for the photo's descriptors with their scores.
    pub fn rank(&self, photo: &MatchSet, k: usize) -> Vec<(usize, f32)> {
        ranked(&self.scores(&self.embed(photo)), k)
    }

    /// [`InvertedFile::distinct_agreements`] of the photo with `keyframes`.
    pub fn distinct_agreements(
        &self,
        photo: &PhotoWords,
        keyframes: &[usize],
        bits: u32,
        margin: u32,
    ) -> Vec<u32> {
        self.inverted
            .distinct_agreements(&photo.words, &photo.signatures, keyframes, bits, margin)
    }

    /// [`InvertedFile::signature_matches`] of the photo with `keyframes`.
    pub fn signature_matches(
        &self,
        photo: &PhotoWords,
        keyframes: &[usize],
        bits: u32,
        margin: u32,
    ) -> Vec<Vec<(u32, u32, u32)>> {
        self.inverted
            .signature_matches(photo, keyframes, bits, margin)
    }

    pub fn approx_bytes(&self) -> usize {
        self.vocabulary.approx_bytes() + self.inverted.approx_bytes()
    }
}

/// The `k` best of `scores` (by keyframe position) with their scores, best first; keyframes
/// that share no word with the photo (score 0) are left out.
pub fn ranked(scores: &[f32], k: usize) -> Vec<(usize, f32)> {
    let mut ranked: Vec<(usize, f32)> = scores
        .iter()
        .copied()
        .enumerate()
        .filter(|&(_, s)| s > 0.0)
        .collect();
    ranked.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    ranked.truncate(k);
    ranked
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::{RootSift, SiftDescriptor};

    fn sift_keyframes(rng: &mut Rng, keyframes: usize, each: usize) -> Vec<Vec<SiftDescriptor>> {
        (0..keyframes)
            .map(|_| {
                (0..each)
                    .map(|_| {
                        std::array::from_fn(|_| {
                            (rng.next_u64() % 64) as u8 * (rng.next_u64() % 3) as u8
                        })
                    })
                    .collect()
            })
            .collect()
    }

    /// The RootSIFT match sets of `raw` and a vocabulary trained on all of them.
    fn sift_sets_and_vocabulary(raw: &[Vec<SiftDescriptor>]) -> (Vec<MatchSet>, Vocabulary) {
        let sets: Vec<MatchSet> = raw
            .iter()
            .map(|d| MatchSet::Sift(RootSift::new(d)))
            .collect();
        let total = sets.iter().map(|s| s.len()).sum();
        let vocabulary =
            Vocabulary::train(sets.iter(), total, &VocabularyConfig::default()).expect("trained");
        (sets, vocabulary)
    }

    /// A photo made of noisy copies of half of one keyframe's descriptors (and as many unrelated
    /// ones) ranks that keyframe first, for RootSIFT and ORB vocabularies alike.
    #[test]
    fn a_keyframe_seen_again_ranks_first() {
        let mut rng = Rng::new(3);
        let raw = sift_keyframes(&mut rng, 40, 300);
        let sets: Vec<MatchSet> = raw
            .iter()
            .map(|d| MatchSet::Sift(RootSift::new(d)))
            .collect();
        let orb: Vec<MatchSet> = (0..40)
            .map(|_| {
                MatchSet::Orb(
                    (0..300)
                        .map(|_| std::array::from_fn(|_| rng.next_u64()))
                        .collect(),
                )
            })
            .collect();
        for sets in [&sets, &orb] {
            let config = VocabularyConfig::default();
            let total = sets.iter().map(|s| s.len()).sum();
            let vocabulary = Vocabulary::train(sets.iter(), total, &config).expect("trained");
            assert!(vocabulary.words() > 1000, "{} words", vocabulary.words());
            let words: Vec<_> = sets.iter().map(|s| vocabulary.embed(s)).collect();
            let index = PlaceIndex::new(vocabulary, &words);
            let seen = 17;
            let photo = match &sets[seen] {
                MatchSet::Sift(_) => {
                    let mut d: Vec<SiftDescriptor> = raw[seen][..150]
                        .iter()
                        .map(|x| {
                            std::array::from_fn(|i| x[i].saturating_add((rng.next_u64() % 2) as u8))
                        })
                        .collect();
                    d.extend(sift_keyframes(&mut rng, 1, 150).remove(0));
                    MatchSet::Sift(RootSift::new(&d))
                }
                MatchSet::Orb(d) => {
                    let mut p: Vec<PackedDescriptor> = d[..150]
                        .iter()
                        .map(|x| {
                            let mut y = *x;
                            y[(rng.next_u64() % 4) as usize] ^= 1 << (rng.next_u64() % 64);
                            y
                        })
                        .collect();
                    p.extend((0..150).map(|_| std::array::from_fn(|_| rng.next_u64())));
                    MatchSet::Orb(p)
                }
            };
            let ranked = index.rank(&photo, 5);
            assert_eq!(ranked[0].0, seen, "{ranked:?}");
            assert!(ranked[0].1 > 2.0 * ranked[1].1, "{ranked:?}");
        }
    }

    /// Two keyframes of one repeated pattern (the same patches, each with its own variation,
    /// so their descriptors mostly share words): the photo of one ranks it first by a clear
    /// margin, because signatures tell apart what words cannot.
    #[test]
    fn signatures_tell_apart_keyframes_that_share_words() {
        let mut rng = Rng::new(5);
        let pattern = sift_keyframes(&mut rng, 1, 400).remove(0);
        let vary = |rng: &mut Rng, d: &SiftDescriptor, by: u64| -> SiftDescriptor {
            std::array::from_fn(|i| {
                let step = (rng.next_u64() % (2 * by + 1)) as i32 - by as i32;
                (d[i] as i32 + step).clamp(0, 255) as u8
            })
        };
        let mut raw = sift_keyframes(&mut rng, 30, 400);
        let (a, b) = (7, 21);
        raw[a] = pattern.iter().map(|d| vary(&mut rng, d, 6)).collect();
        raw[b] = pattern.iter().map(|d| vary(&mut rng, d, 6)).collect();
        let (sets, vocabulary) = sift_sets_and_vocabulary(&raw);
        let embedded: Vec<_> = sets.iter().map(|s| vocabulary.embed(s)).collect();
        let shared = embedded[a]
            .0
            .iter()
            .zip(&embedded[b].0)
            .filter(|(x, y)| x == y)
            .count();
        assert!(shared > 100, "{shared} of 400 words shared");
        let index = PlaceIndex::new(vocabulary, &embedded);
        let photo: Vec<SiftDescriptor> = raw[a].iter().map(|d| vary(&mut rng, d, 1)).collect();
        let photo = MatchSet::Sift(RootSift::new(&photo));
        let ranked = index.rank(&photo, 3);
        assert_eq!(ranked[0].0, a, "{ranked:?}");
        assert_eq!(ranked[1].0, b, "{ranked:?}");
        assert!(ranked[0].1 > 1.5 * ranked[1].1, "{ranked:?}");
        // Distinct agreements, in the order asked: the seen keyframe has the most, its twin
        // fewer (16 bits are coarser than the weighted score: it is a filter, not the ranking),
        // an unrelated keyframe hardly any.
        let counts = index.distinct_agreements(
            &index.embed(&photo),
            &[b, 3, a],
            DISTINCT_BITS,
            DISTINCT_MARGIN,
        );
        assert!(counts[2] > 200 && counts[2] > counts[0], "{counts:?}");
        assert!(counts[1] * 10 < counts[2], "{counts:?}");
        // The same agreements as matches: one per photo descriptor and per keyframe
        // descriptor, and with the seen keyframe nearly all of them its own descriptor (the
        // photo's i-th descriptor is keyframe a's i-th, varied).
        let matches = index.signature_matches(
            &index.embed(&photo),
            &[b, 3, a],
            DISTINCT_BITS,
            DISTINCT_MARGIN,
        );
        for (m, &c) in matches.iter().zip(&counts) {
            assert!(m.len() <= c as usize, "{} {c}", m.len());
            let mut photo_side: Vec<u32> = m.iter().map(|x| x.0).collect();
            let mut keyframe_side: Vec<u32> = m.iter().map(|x| x.1).collect();
            photo_side.dedup();
            keyframe_side.sort_unstable();
            keyframe_side.dedup();
            assert_eq!((photo_side.len(), keyframe_side.len()), (m.len(), m.len()));
            assert!(m.iter().all(|&(_, _, bits)| bits <= DISTINCT_BITS));
        }
        let own = matches[2].iter().filter(|&&(q, f, _)| q == f).count();
        assert!(
            matches[2].len() > 200 && own * 100 >= 98 * matches[2].len(),
            "{own} of {}",
            matches[2].len()
        );
        assert!(matches[1].len() * 10 < matches[2].len());
    }

    /// One assignment is the keyframes' own ([`Vocabulary::embed`]); three give more words (at
    /// most three times as many), among which the single assignment's come in order.
    #[test]
    fn multiple_assignment_keeps_the_nearest_word() {
        let mut rng = Rng::new(6);
        let raw = sift_keyframes(&mut rng, 20, 300);
        let (sets, vocabulary) = sift_sets_and_vocabulary(&raw);
        let (single, single_signatures) = vocabulary.embed(&sets[2]);
        let one = vocabulary.embed_query(&sets[2], 1, 1.2);
        assert_eq!((&one.words, &one.signatures), (&single, &single_signatures));
        assert_eq!(one.owners, (0..single.len() as u32).collect::<Vec<_>>());
        let query = vocabulary.embed_query(&sets[2], 3, 1.2);
        // Each descriptor's words follow one another, the nearest first.
        assert!(
            query
                .owners
                .windows(2)
                .all(|w| w[1] == w[0] || w[1] == w[0] + 1)
        );
        let multi = query.words;
        assert!(multi.len() > single.len() && multi.len() <= 3 * single.len());
        // The single assignment's words are a subsequence of the multiple one's.
        let mut own = single.iter().peekable();
        let mut firsts = 0;
        for w in &multi {
            if own.peek() == Some(&w) {
                own.next();
                firsts += 1;
            }
        }
        assert_eq!(firsts, single.len());
    }

    /// The same descriptors give the same vocabulary (seeded), and an empty set none.
    #[test]
    fn training_is_seeded_and_needs_descriptors() {
        let mut rng = Rng::new(4);
        let raw = sift_keyframes(&mut rng, 10, 200);
        let sets: Vec<MatchSet> = raw
            .iter()
            .map(|d| MatchSet::Sift(RootSift::new(d)))
            .collect();
        let config = VocabularyConfig::default();
        let a = Vocabulary::train(sets.iter(), 2000, &config).unwrap();
        let b = Vocabulary::train(sets.iter(), 2000, &config).unwrap();
        assert_eq!(a.embed(&sets[3]), b.embed(&sets[3]));
        assert!(Vocabulary::train(std::iter::empty::<MatchSet>(), 0, &config).is_none());
    }
}
