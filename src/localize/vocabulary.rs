//! Place recognition's visual vocabulary and inverted file: which keyframes of the whole set look
//! most like the photo, for a photo that comes without a usable prior.
//!
//! - **Vocabulary.** A tree of k-means clusters of the set's own descriptors (hierarchical
//!   k-means, Nistér & Stewénius 2006): `branching` clusters of a seeded sample, each split again,
//!   `depth` levels down; the leaves are the words (up to `branching ^ depth`; 10 x 5 levels gave
//!   the Institute's 1416 keyframes 34,660 words, which ranked a place within 2 m / 45 deg among
//!   the first 50 for 45 % of its photos against 40 % with 4 levels, 9,991 words).
//!   RootSIFT clusters by Euclidean distance and means; ORB by Hamming distance and per-bit
//!   majority (k-majority, as DBoW2 does). A descriptor's word is found by descending the tree
//!   to the nearest child at each level: `branching x depth` distances, not one per word.
//! - **Inverted file.** Per word, the keyframes that have it and their weight. A keyframe's
//!   vector has, per word, `sqrt(count) x idf` (idf = ln(keyframes / keyframes with the word);
//!   the square root damps repeated texture, the "burstiness" of Jégou et al. 2009), of unit
//!   length; a photo's vector the same with the set's idf. The score of a keyframe is the cosine
//!   of the two vectors, summed over the words they share, so a query costs one pass over the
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
            Some(Self {
                centroids: Centroids::Sift(points.concat(), norms),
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

    /// The word of each descriptor of `set` (empty when its kind is not the vocabulary's).
    pub fn quantize(&self, set: &MatchSet) -> Vec<u32> {
        match (set, &self.centroids) {
            (MatchSet::Sift(v), Centroids::Sift(points, norms)) => (0..v.len())
                .map(|i| self.word_sift(v.row(i), points, norms))
                .collect(),
            (MatchSet::Orb(d), Centroids::Orb(points)) => {
                d.iter().map(|x| self.word_orb(x, points)).collect()
            }
            _ => Vec::new(),
        }
    }

    fn word_sift(&self, x: &[f32], points: &[f32], norms: &[f32]) -> u32 {
        let mut node = 0usize;
        loop {
            let (first, count) = self.children[node];
            if count == 0 {
                return self.word_of[node];
            }
            // |x - c|^2 = |x|^2 - 2 x.c + |c|^2: |x|^2 is the same for every child.
            let (mut best, mut best_d) = (first as usize, f32::INFINITY);
            for c in first as usize..(first + count) as usize {
                let d = norms[c] - 2.0 * dot(x, &points[c * SIFT_DIM..(c + 1) * SIFT_DIM]);
                if d < best_d {
                    (best, best_d) = (c, d);
                }
            }
            node = best;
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
        centroids + self.children.len() * 8 + self.word_of.len() * 4
    }
}

/// Per word, the keyframes that have it with their TF-IDF weight (see the module docs).
#[derive(Debug, Clone, Default)]
pub struct InvertedFile {
    idf: Vec<f32>,
    /// Per word, where its postings start in `postings` (one more entry than words).
    starts: Vec<u32>,
    /// (keyframe, weight), grouped by word.
    postings: Vec<(u32, f32)>,
    keyframes: usize,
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

impl InvertedFile {
    /// The inverted file of `keyframes` (the words of each keyframe's descriptors) over a
    /// vocabulary of `words` words.
    pub fn build(keyframes: &[Vec<u32>], words: usize) -> Self {
        let bags: Vec<Vec<(u32, u32)>> = keyframes.iter().map(|w| bag(w)).collect();
        let mut df = vec![0u32; words];
        for b in &bags {
            for &(w, _) in b {
                df[w as usize] += 1;
            }
        }
        let n = keyframes.len().max(1) as f32;
        let idf: Vec<f32> = df
            .iter()
            .map(|&d| if d > 0 { (n / d as f32).ln() } else { 0.0 })
            .collect();
        let mut starts = vec![0u32; words + 1];
        for (w, &d) in df.iter().enumerate() {
            starts[w + 1] = starts[w] + d;
        }
        let mut fill = starts.clone();
        let mut postings = vec![(0u32, 0f32); starts[words] as usize];
        for (k, b) in bags.iter().enumerate() {
            let weights: Vec<f32> = b
                .iter()
                .map(|&(w, c)| (c as f32).sqrt() * idf[w as usize])
                .collect();
            let norm = weights.iter().map(|x| x * x).sum::<f32>().sqrt();
            for (&(w, _), &x) in b.iter().zip(&weights) {
                let slot = &mut fill[w as usize];
                postings[*slot as usize] = (k as u32, if norm > 0.0 { x / norm } else { 0.0 });
                *slot += 1;
            }
        }
        Self {
            idf,
            starts,
            postings,
            keyframes: keyframes.len(),
        }
    }

    /// Every keyframe's score for a photo whose descriptors have `words` (cosine of the TF-IDF
    /// vectors, 0 to 1), by keyframe.
    pub fn scores(&self, words: &[u32]) -> Vec<f32> {
        let mut scores = vec![0f32; self.keyframes];
        let photo = bag(words);
        let weights: Vec<f32> = photo
            .iter()
            .map(|&(w, c)| (c as f32).sqrt() * self.idf.get(w as usize).copied().unwrap_or(0.0))
            .collect();
        let norm = weights.iter().map(|x| x * x).sum::<f32>().sqrt();
        if norm <= 0.0 {
            return scores;
        }
        for (&(w, _), &x) in photo.iter().zip(&weights) {
            let w = w as usize;
            if w + 1 >= self.starts.len() {
                continue;
            }
            let q = x / norm;
            for &(k, v) in &self.postings[self.starts[w] as usize..self.starts[w + 1] as usize] {
                scores[k as usize] += q * v;
            }
        }
        scores
    }

    /// About how many bytes it holds.
    pub fn approx_bytes(&self) -> usize {
        self.idf.len() * 4 + self.starts.len() * 4 + self.postings.len() * 8
    }
}

/// A vocabulary and the inverted file of a keyframe set.
#[derive(Debug, Clone)]
pub struct PlaceIndex {
    pub vocabulary: Vocabulary,
    pub inverted: InvertedFile,
}

impl PlaceIndex {
    /// The inverted file of the keyframes whose descriptors have `words` (in index order).
    pub fn new(vocabulary: Vocabulary, words: &[Vec<u32>]) -> Self {
        let inverted = InvertedFile::build(words, vocabulary.words());
        Self {
            vocabulary,
            inverted,
        }
    }

    /// Every keyframe's score for the photo's descriptors (see [`InvertedFile::scores`]).
    pub fn scores(&self, photo: &MatchSet) -> Vec<f32> {
        self.inverted.scores(&self.vocabulary.quantize(photo))
    }

    /// The `k` best keyframe positions for the photo's descriptors with their scores.
    pub fn rank(&self, photo: &MatchSet, k: usize) -> Vec<(usize, f32)> {
        ranked(&self.scores(photo), k)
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
            let words: Vec<Vec<u32>> = sets.iter().map(|s| vocabulary.quantize(s)).collect();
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
        assert_eq!(a.quantize(&sets[3]), b.quantize(&sets[3]));
        assert!(Vocabulary::train(std::iter::empty::<MatchSet>(), 0, &config).is_none());
    }
}
