//! Bag-of-words vocabulary of ORB descriptors (DBoW2's role): a tree of binary centres trained
//! by deterministic hierarchical k-majority, tf-idf word weights, L1-normalised bag-of-words
//! vectors and their L1 similarity score, and a keyframe database with an inverted index.
//!
//! File format (little endian): tag `NFVOC001`, `k: u32`, `levels: u32`, `nodes: u32`, then per
//! node (node 0 is the root, children after parents): `parent: u32`, `descriptor: [u8; 32]`,
//! `weight: f32` (the idf of a leaf word, 0 for an inner node).

pub mod cli;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::frame::{Descriptor, hamming};
use crate::map::KfId;

/// The vocabulary shipped with the crate (`vocab/orb_k10_l4.bin`, trained by
/// `nfslam train vocab` on synthetic images).
pub static DEFAULT_VOCABULARY: &[u8] = include_bytes!("../../vocab/orb_k10_l4.bin");

/// Errors of reading a vocabulary.
#[derive(Debug, thiserror::Error)]
pub enum VocabError {
    /// The file is not a vocabulary or is damaged.
    #[error("{path}: {msg}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Training got no descriptors.
    #[error("no training descriptors")]
    Empty,
}

#[derive(Clone, Debug)]
struct Node {
    parent: u32,
    descriptor: Descriptor,
    weight: f32,
    children: Vec<u32>,
    /// Word index for a leaf.
    word: Option<u32>,
    level: u32,
}

/// A bag-of-words vector: sorted `(word, weight)`, L1-normalised.
pub type BowVector = Vec<(u32, f32)>;

/// A vocabulary tree.
#[derive(Clone, Debug)]
pub struct Vocabulary {
    /// Branching factor.
    pub k: u32,
    /// Depth.
    pub levels: u32,
    nodes: Vec<Node>,
    words: Vec<u32>,
}

const TAG: &[u8; 8] = b"NFVOC001";

/// Level of the tree whose nodes group features for descriptor matching (DBoW2's direct index).
pub const DIRECT_INDEX_LEVEL: u32 = 2;

impl Vocabulary {
    /// Number of words (leaves).
    pub fn words(&self) -> usize {
        self.words.len()
    }

    /// The shipped default vocabulary.
    pub fn default_vocabulary() -> Self {
        Self::from_bytes(Path::new("<built-in vocabulary>"), DEFAULT_VOCABULARY)
            .expect("the shipped vocabulary parses")
    }

    fn from_nodes(k: u32, levels: u32, mut nodes: Vec<Node>) -> Self {
        for n in nodes.iter_mut() {
            n.children.clear();
        }
        for i in 1..nodes.len() {
            let p = nodes[i].parent as usize;
            nodes[p].children.push(i as u32);
            nodes[i].level = nodes[p].level + 1;
        }
        let mut words = Vec::new();
        for i in 0..nodes.len() {
            if i > 0 && nodes[i].children.is_empty() {
                nodes[i].word = Some(words.len() as u32);
                words.push(i as u32);
            } else {
                nodes[i].word = None;
            }
        }
        Self {
            k,
            levels,
            nodes,
            words,
        }
    }

    /// Parses a vocabulary; `path` names the source in errors.
    pub fn from_bytes(path: &Path, b: &[u8]) -> Result<Self, VocabError> {
        let bad = |msg: String| VocabError::Corrupt {
            path: path.to_path_buf(),
            msg,
        };
        if b.len() < 20 || &b[..8] != TAG {
            return Err(bad("not a vocabulary file (bad tag)".into()));
        }
        let u = |o: usize| u32::from_le_bytes(b[o..o + 4].try_into().unwrap());
        let (k, levels, n) = (u(8), u(12), u(16) as usize);
        if b.len() != 20 + n * 40 {
            return Err(bad(format!(
                "{} bytes for {n} nodes (expected {})",
                b.len(),
                20 + n * 40
            )));
        }
        if n == 0 {
            return Err(bad("no nodes".into()));
        }
        let mut nodes = Vec::with_capacity(n);
        for i in 0..n {
            let o = 20 + i * 40;
            let parent = u(o);
            if i > 0 && parent as usize >= i {
                return Err(bad(format!("node {i} has parent {parent} (not before it)")));
            }
            let weight = f32::from_le_bytes(b[o + 36..o + 40].try_into().unwrap());
            if !weight.is_finite() {
                return Err(bad(format!("node {i} has a non-finite weight")));
            }
            nodes.push(Node {
                parent,
                descriptor: b[o + 4..o + 36].try_into().unwrap(),
                weight,
                children: Vec::new(),
                word: None,
                level: 0,
            });
        }
        Ok(Self::from_nodes(k, levels, nodes))
    }

    /// Serialises the vocabulary.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(20 + self.nodes.len() * 40);
        b.extend_from_slice(TAG);
        b.extend_from_slice(&self.k.to_le_bytes());
        b.extend_from_slice(&self.levels.to_le_bytes());
        b.extend_from_slice(&(self.nodes.len() as u32).to_le_bytes());
        for n in &self.nodes {
            b.extend_from_slice(&n.parent.to_le_bytes());
            b.extend_from_slice(&n.descriptor);
            b.extend_from_slice(&n.weight.to_le_bytes());
        }
        b
    }

    /// Reads a vocabulary file.
    pub fn read(path: &Path) -> Result<Self, VocabError> {
        let b = std::fs::read(path).map_err(|source| VocabError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(path, &b)
    }

    /// Writes a vocabulary file.
    pub fn write(&self, path: &Path) -> Result<(), VocabError> {
        std::fs::write(path, self.to_bytes()).map_err(|source| VocabError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Trains a vocabulary: hierarchical k-majority (k-means++ seeding from a seeded RNG) on
    /// the descriptors of `images` (one slice per training image); leaf weights are
    /// `ln(N / n_i)` with `n_i` the images containing word `i`.
    pub fn train(
        images: &[Vec<Descriptor>],
        k: u32,
        levels: u32,
        seed: u64,
    ) -> Result<Self, VocabError> {
        let all: Vec<Descriptor> = images.iter().flatten().copied().collect();
        if all.is_empty() {
            return Err(VocabError::Empty);
        }
        let mut nodes = vec![Node {
            parent: 0,
            descriptor: [0; 32],
            weight: 0.0,
            children: Vec::new(),
            word: None,
            level: 0,
        }];
        // Breadth-first: (node, level, descriptor indices).
        let mut queue = std::collections::VecDeque::new();
        queue.push_back((0u32, 0u32, (0..all.len() as u32).collect::<Vec<u32>>()));
        while let Some((node, level, idx)) = queue.pop_front() {
            if level >= levels || idx.len() <= k as usize {
                if level < levels {
                    // Too few descriptors to split: each becomes its own leaf.
                    for &i in &idx {
                        nodes.push(Node {
                            parent: node,
                            descriptor: all[i as usize],
                            weight: 0.0,
                            children: Vec::new(),
                            word: None,
                            level: level + 1,
                        });
                    }
                }
                continue;
            }
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ ((node as u64) << 20) ^ 0x5eed);
            let (centres, groups) = k_majority(&all, &idx, k as usize, &mut rng);
            for (c, g) in centres.into_iter().zip(groups) {
                if g.is_empty() {
                    continue;
                }
                let id = nodes.len() as u32;
                nodes.push(Node {
                    parent: node,
                    descriptor: c,
                    weight: 0.0,
                    children: Vec::new(),
                    word: None,
                    level: level + 1,
                });
                queue.push_back((id, level + 1, g));
            }
        }
        let mut voc = Self::from_nodes(k, levels, nodes);
        // idf.
        let mut count = vec![0u32; voc.words.len()];
        for img in images {
            let mut seen: Vec<u32> = img.iter().map(|d| voc.word_of(d).0).collect();
            seen.sort_unstable();
            seen.dedup();
            for w in seen {
                count[w as usize] += 1;
            }
        }
        let n = images.len().max(1) as f64;
        for (w, &c) in count.iter().enumerate() {
            let node = voc.words[w] as usize;
            voc.nodes[node].weight = if c == 0 {
                0.0
            } else {
                (n / c as f64).ln() as f32
            };
        }
        Ok(voc)
    }

    /// Word of a descriptor and its ancestor at [`DIRECT_INDEX_LEVEL`].
    pub fn word_of(&self, d: &Descriptor) -> (u32, u32) {
        let mut node = 0usize;
        let mut direct = 0u32;
        loop {
            let n = &self.nodes[node];
            if n.children.is_empty() {
                break;
            }
            let mut best = (u32::MAX, 0u32);
            for &c in &n.children {
                let h = hamming(d, &self.nodes[c as usize].descriptor);
                if h < best.0 {
                    best = (h, c);
                }
            }
            node = best.1 as usize;
            if self.nodes[node].level == DIRECT_INDEX_LEVEL {
                direct = node as u32;
            }
        }
        if direct == 0 {
            direct = node as u32;
        }
        (self.nodes[node].word.unwrap_or(0), direct)
    }

    /// Bag-of-words vector (tf-idf, L1-normalised) and each descriptor's direct-index node.
    pub fn transform(&self, descs: &[Descriptor]) -> (BowVector, Vec<u32>) {
        let mut acc: BTreeMap<u32, f64> = BTreeMap::new();
        let mut direct = Vec::with_capacity(descs.len());
        for d in descs {
            let (w, n) = self.word_of(d);
            let wt = self.nodes[self.words[w as usize] as usize].weight as f64;
            if wt > 0.0 {
                *acc.entry(w).or_default() += wt;
            }
            direct.push(n);
        }
        let sum: f64 = acc.values().sum();
        let v = acc
            .into_iter()
            .map(|(w, x)| (w, (x / sum.max(1e-300)) as f32))
            .collect();
        (v, direct)
    }
}

/// L1 similarity of two L1-normalised vectors, in `[0, 1]` (DBoW2 `L1Scoring`).
pub fn score(a: &BowVector, b: &BowVector) -> f64 {
    let (mut i, mut j) = (0, 0);
    let mut s = 0.0f64;
    while i < a.len() && j < b.len() {
        match a[i].0.cmp(&b[j].0) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => {
                let (x, y) = (a[i].1 as f64, b[j].1 as f64);
                s += x.abs() + y.abs() - (x - y).abs();
                i += 1;
                j += 1;
            }
        }
    }
    0.5 * s
}

fn k_majority(
    all: &[Descriptor],
    idx: &[u32],
    k: usize,
    rng: &mut ChaCha8Rng,
) -> (Vec<Descriptor>, Vec<Vec<u32>>) {
    // k-means++ seeding.
    let mut centres: Vec<Descriptor> = vec![all[idx[rng.random_range(0..idx.len())] as usize]];
    let mut dmin: Vec<f64> = idx
        .iter()
        .map(|&i| {
            let h = hamming(&all[i as usize], &centres[0]) as f64;
            h * h
        })
        .collect();
    while centres.len() < k {
        let total: f64 = dmin.iter().sum();
        if total <= 0.0 {
            break;
        }
        let mut r = rng.random::<f64>() * total;
        let mut pick = idx.len() - 1;
        for (j, &d) in dmin.iter().enumerate() {
            if r < d {
                pick = j;
                break;
            }
            r -= d;
        }
        let c = all[idx[pick] as usize];
        centres.push(c);
        for (j, &i) in idx.iter().enumerate() {
            let h = hamming(&all[i as usize], &c) as f64;
            dmin[j] = dmin[j].min(h * h);
        }
    }
    let mut assign = vec![usize::MAX; idx.len()];
    for _ in 0..15 {
        let mut changed = false;
        for (j, &i) in idx.iter().enumerate() {
            let d = &all[i as usize];
            let mut best = (u32::MAX, 0);
            for (c, cd) in centres.iter().enumerate() {
                let h = hamming(d, cd);
                if h < best.0 {
                    best = (h, c);
                }
            }
            if assign[j] != best.1 {
                assign[j] = best.1;
                changed = true;
            }
        }
        if !changed {
            break;
        }
        // Majority per bit.
        let mut counts = vec![[0u32; 256]; centres.len()];
        let mut sizes = vec![0u32; centres.len()];
        for (j, &i) in idx.iter().enumerate() {
            let d = &all[i as usize];
            let c = assign[j];
            sizes[c] += 1;
            for bit in 0..256 {
                if d[bit / 8] >> (bit % 8) & 1 == 1 {
                    counts[c][bit] += 1;
                }
            }
        }
        for c in 0..centres.len() {
            if sizes[c] == 0 {
                continue;
            }
            let mut d = [0u8; 32];
            for bit in 0..256 {
                if 2 * counts[c][bit] > sizes[c] {
                    d[bit / 8] |= 1 << (bit % 8);
                }
            }
            centres[c] = d;
        }
    }
    let mut groups = vec![Vec::new(); centres.len()];
    for (j, &i) in idx.iter().enumerate() {
        groups[assign[j]].push(i);
    }
    (centres, groups)
}

/// Keyframe database: the bag-of-words vector of every keyframe and an inverted index.
#[derive(Clone, Debug, Default)]
pub struct KeyframeDatabase {
    inverted: BTreeMap<u32, Vec<KfId>>,
    vectors: BTreeMap<KfId, BowVector>,
}

impl KeyframeDatabase {
    /// Adds a keyframe.
    pub fn add(&mut self, kf: KfId, v: BowVector) {
        for &(w, _) in &v {
            self.inverted.entry(w).or_default().push(kf);
        }
        self.vectors.insert(kf, v);
    }

    /// Removes a keyframe.
    pub fn erase(&mut self, kf: KfId) {
        if let Some(v) = self.vectors.remove(&kf) {
            for (w, _) in v {
                if let Some(l) = self.inverted.get_mut(&w) {
                    l.retain(|&x| x != kf);
                }
            }
        }
    }

    /// The stored vector of a keyframe.
    pub fn vector(&self, kf: KfId) -> Option<&BowVector> {
        self.vectors.get(&kf)
    }

    /// Keyframes sharing words with `v` (not in `exclude`), with the number of shared words,
    /// sorted by id.
    pub fn sharing_words(&self, v: &BowVector, exclude: &dyn Fn(KfId) -> bool) -> Vec<(KfId, u32)> {
        let mut c: BTreeMap<KfId, u32> = BTreeMap::new();
        for (w, _) in v {
            if let Some(l) = self.inverted.get(w) {
                for &kf in l {
                    if !exclude(kf) {
                        *c.entry(kf).or_default() += 1;
                    }
                }
            }
        }
        c.into_iter().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_desc(rng: &mut ChaCha8Rng) -> Descriptor {
        let mut d = [0u8; 32];
        for b in d.iter_mut() {
            *b = rng.random();
        }
        d
    }

    #[test]
    fn trained_tree_round_trips_and_scores_self_highest() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // 20 "images", each 200 noisy copies of its own 40 prototypes.
        let images: Vec<Vec<Descriptor>> = (0..20)
            .map(|_| {
                let protos: Vec<Descriptor> = (0..40).map(|_| random_desc(&mut rng)).collect();
                (0..200)
                    .map(|j| {
                        let mut d = protos[j % 40];
                        let b = rng.random_range(0..256);
                        d[b / 8] ^= 1 << (b % 8);
                        d
                    })
                    .collect()
            })
            .collect();
        let voc = Vocabulary::train(&images, 4, 3, 1).unwrap();
        let again = Vocabulary::train(&images, 4, 3, 1).unwrap();
        assert_eq!(voc.to_bytes(), again.to_bytes(), "deterministic");
        let back = Vocabulary::from_bytes(Path::new("x"), &voc.to_bytes()).unwrap();
        assert_eq!(back.to_bytes(), voc.to_bytes());
        assert!(voc.words() > 16);
        let vecs: Vec<BowVector> = images.iter().map(|i| voc.transform(i).0).collect();
        for (i, v) in vecs.iter().enumerate() {
            assert!((score(v, v) - 1.0).abs() < 1e-5);
            let best = (0..vecs.len())
                .filter(|&j| j != i)
                .map(|j| score(v, &vecs[j]))
                .fold(0.0, f64::max);
            assert!(best < 0.9, "image {i} scores {best} against another");
        }
        // Corrupt input is an error naming the file.
        let mut b = voc.to_bytes();
        b.truncate(b.len() - 3);
        let e = Vocabulary::from_bytes(Path::new("voc.bin"), &b).unwrap_err();
        assert!(e.to_string().contains("voc.bin"), "{e}");
    }

    #[test]
    fn shipped_vocabulary_parses() {
        let v = Vocabulary::default_vocabulary();
        assert!(v.words() > 1000, "{} words", v.words());
    }
}
