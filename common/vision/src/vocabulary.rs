//! A bag-of-words vocabulary of ORB descriptors in DBoW2's text format: what ORB-SLAM3 loads in
//! place of its `ORBvoc.txt` (which cannot be downloaded here).
//!
//! Made as DBoW2 makes one: hierarchical k-means with branching `k` and depth `levels`
//! (k-means++ seeding, Hamming distance, a centroid's bit set when more than half its members
//! have it), a node with at most `k` descriptors split into one child each, every childless node
//! a word, and TF-IDF weights: a word's weight is `ln(N / n_i)`, N the training images and
//! `n_i` those in which the word occurs. The file is DBoW2's `saveToTextFile`: a header
//! `k L scoring weighting` (0 0: L1 norm, TF-IDF, as ORBvoc.txt), then one node a line in id
//! order (parents first): parent id, 1 for a word else 0, the 32 descriptor bytes as integers,
//! the weight. No newline after the last node: ORB-SLAM3's reader loops on `!eof()` and would
//! make a node of an empty last line.
//!
//! Every random draw comes from one seeded ChaCha stream and children are made in order, so the
//! same descriptors and seed give the same file.

use crate::features::{hamming, Descriptor};
use imaging::{Error, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::fmt::Write as _;
use std::path::Path;

/// k-means rounds per node at most (DBoW2 iterates to convergence; a cap keeps the time bounded,
/// and a binary centroid rarely moves after a few rounds).
pub const MAX_ROUNDS: usize = 20;
/// Nodes with more descriptors than this assign them to centres in parallel.
const PARALLEL_FROM: usize = 20_000;

#[derive(Clone, Debug, PartialEq)]
pub struct Node {
    pub parent: usize,
    pub children: Vec<usize>,
    pub descriptor: Descriptor,
    /// The word's TF-IDF weight (0 for inner nodes and for words no training image has).
    pub weight: f64,
}

/// A vocabulary tree; node 0 is the root.
#[derive(Clone, Debug, PartialEq)]
pub struct Vocabulary {
    pub k: usize,
    pub levels: usize,
    pub nodes: Vec<Node>,
}

/// The bitwise majority of `members` (a bit is set when more than half have it), as DBoW2's
/// `FORB::meanValue`.
fn majority(members: &[Descriptor]) -> Descriptor {
    let mut counts = [0u32; 256];
    for d in members {
        for (w, word) in d.iter().enumerate() {
            let mut v = *word;
            while v != 0 {
                let b = v.trailing_zeros() as usize;
                counts[64 * w + b] += 1;
                v &= v - 1;
            }
        }
    }
    let half = (members.len() / 2) as u32;
    let mut out = [0u64; 4];
    for (i, &c) in counts.iter().enumerate() {
        if c > half {
            out[i / 64] |= 1 << (i % 64);
        }
    }
    out
}

/// k-means++ seeds: the first uniformly, each next with probability proportional to the squared
/// distance to the nearest seed so far.
fn seeds(points: &[Descriptor], k: usize, rng: &mut ChaCha8Rng) -> Vec<Descriptor> {
    let mut centres = vec![points[rng.gen_range(0..points.len())]];
    let mut nearest: Vec<f64> = points.iter().map(|p| f64::from(hamming(p, &centres[0]))).collect();
    while centres.len() < k {
        let weights: Vec<f64> = nearest.iter().map(|d| d * d).collect();
        let total: f64 = weights.iter().sum();
        if total <= 0.0 {
            break; // every point equals a seed: fewer distinct centres than k
        }
        let mut pick = rng.gen::<f64>() * total;
        let mut chosen = points.len() - 1;
        for (i, w) in weights.iter().enumerate() {
            if pick < *w {
                chosen = i;
                break;
            }
            pick -= w;
        }
        let c = points[chosen];
        for (n, p) in nearest.iter_mut().zip(points) {
            *n = n.min(f64::from(hamming(p, &c)));
        }
        centres.push(c);
    }
    centres
}

/// Clusters `points` into at most `k` groups: each group's centroid and its members.
fn kmeans(points: &[Descriptor], k: usize, rng: &mut ChaCha8Rng) -> Vec<(Descriptor, Vec<Descriptor>)> {
    if points.len() <= k {
        return points.iter().map(|p| (*p, vec![*p])).collect();
    }
    let mut centres = seeds(points, k, rng);
    let mut assign = vec![usize::MAX; points.len()];
    for _ in 0..MAX_ROUNDS {
        use rayon::prelude::*;
        let nearest = |p: &Descriptor| (0..centres.len()).min_by_key(|&c| (hamming(p, &centres[c]), c)).unwrap_or(0);
        let next: Vec<usize> = if points.len() > PARALLEL_FROM {
            points.par_iter().map(nearest).collect()
        } else {
            points.iter().map(nearest).collect()
        };
        if next == assign {
            break;
        }
        assign = next;
        let mut members: Vec<Vec<Descriptor>> = vec![Vec::new(); centres.len()];
        for (p, &a) in points.iter().zip(&assign) {
            members[a].push(*p);
        }
        for (centre, m) in centres.iter_mut().zip(&members) {
            if !m.is_empty() {
                *centre = majority(m);
            }
        }
    }
    let mut groups: Vec<(Descriptor, Vec<Descriptor>)> = centres.iter().map(|c| (*c, Vec::new())).collect();
    for (p, &a) in points.iter().zip(&assign) {
        groups[a].1.push(*p);
    }
    groups.retain(|g| !g.1.is_empty());
    groups
}

struct Tree {
    centre: Descriptor,
    children: Vec<Tree>,
}

/// The children of a node at `level` holding `members`.
fn grow(members: &[Descriptor], level: usize, levels: usize, k: usize, seed: u64) -> Vec<Tree> {
    use rayon::prelude::*;
    if level == levels || members.len() <= 1 {
        return Vec::new();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    kmeans(members, k, &mut rng)
        .into_par_iter()
        .enumerate()
        .map(|(i, (centre, group))| {
            let child_seed = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(i as u64 + 1);
            Tree { centre, children: grow(&group, level + 1, levels, k, child_seed) }
        })
        .collect()
}

impl Vocabulary {
    /// Builds a vocabulary from the descriptors of each training image (`images[i]` holds image
    /// i's descriptors; images without any are skipped).
    pub fn build(images: &[Vec<Descriptor>], k: usize, levels: usize, seed: u64) -> Result<Self> {
        // DBoW2's reader accepts k up to 20 and L up to 10.
        if !(2..=20).contains(&k) {
            return Err(Error::invalid("k", format!("{k}: DBoW2 takes a branching factor of 2 to 20")));
        }
        if !(1..=10).contains(&levels) {
            return Err(Error::invalid("levels", format!("{levels}: DBoW2 takes 1 to 10 levels")));
        }
        let all: Vec<Descriptor> = images.iter().flatten().copied().collect();
        if all.len() < k {
            return Err(Error::invalid(
                "training descriptors",
                format!("{} descriptors cannot make a vocabulary with k = {k}", all.len()),
            ));
        }
        // Each subtree grows from its own seed (its parent's and its place), so subtrees grow
        // in parallel and the tree is the same however rayon schedules them.
        let top = grow(&all, 0, levels, k, seed);
        let mut nodes = vec![Node { parent: 0, children: Vec::new(), descriptor: [0; 4], weight: 0.0 }];
        // Breadth first, parents before children, as DBoW2's reader needs.
        let mut queue = std::collections::VecDeque::from([(0usize, top)]);
        while let Some((id, children)) = queue.pop_front() {
            for t in children {
                let child = nodes.len();
                nodes.push(Node { parent: id, children: Vec::new(), descriptor: t.centre, weight: 0.0 });
                nodes[id].children.push(child);
                queue.push_back((child, t.children));
            }
        }
        let mut voc = Vocabulary { k, levels, nodes };
        // TF-IDF: in how many images each word occurs.
        let mut seen_in = vec![0usize; voc.nodes.len()];
        let mut last_image = vec![usize::MAX; voc.nodes.len()];
        let n_images = images.iter().filter(|d| !d.is_empty()).count();
        for (i, descs) in images.iter().enumerate() {
            for d in descs {
                let w = voc.word(d);
                if last_image[w] != i {
                    last_image[w] = i;
                    seen_in[w] += 1;
                }
            }
        }
        for (node, &n) in voc.nodes.iter_mut().zip(&seen_in) {
            if n > 0 && node.children.is_empty() {
                node.weight = (n_images as f64 / n as f64).ln();
            }
        }
        Ok(voc)
    }

    /// The word (node id) a descriptor falls into: down the tree to the nearest child each
    /// level (lowest id on ties), as DBoW2's `transform`.
    pub fn word(&self, d: &Descriptor) -> usize {
        let mut id = 0;
        while !self.nodes[id].children.is_empty() {
            let ch = &self.nodes[id].children;
            id = *ch.iter().min_by_key(|&&c| (hamming(d, &self.nodes[c].descriptor), c)).unwrap_or(&ch[0]);
        }
        id
    }

    pub fn words(&self) -> usize {
        self.nodes.iter().skip(1).filter(|n| n.children.is_empty()).count()
    }

    /// DBoW2's text format (see the module's docs).
    pub fn to_text(&self) -> String {
        let mut s = format!("{} {} 0 0", self.k, self.levels);
        for node in &self.nodes[1..] {
            let _ = write!(s, "\n{} {}", node.parent, u8::from(node.children.is_empty()));
            for byte in 0..32 {
                let _ = write!(s, " {}", (node.descriptor[byte / 8] >> (8 * (byte % 8))) & 0xff);
            }
            let _ = write!(s, " {}", node.weight);
        }
        s
    }

    /// Reads DBoW2's text format, checking what ORB-SLAM3's reader assumes: the header's ranges,
    /// a parent that exists before its child, 32 bytes and a finite weight per node.
    pub fn parse(text: &str, origin: &Path) -> Result<Self> {
        let perr = |line: usize, msg: String| Error::Parse { path: origin.into(), line, msg };
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap_or("").split_whitespace().collect();
        let num = |s: Option<&&str>, what: &str| -> Result<usize> {
            s.and_then(|v| v.parse().ok()).ok_or_else(|| perr(1, format!("header: {what} is not a number")))
        };
        let (k, levels) = (num(header.first(), "k")?, num(header.get(1), "L")?);
        let (scoring, weighting) = (num(header.get(2), "scoring")?, num(header.get(3), "weighting")?);
        if header.len() != 4 || !(2..=20).contains(&k) || !(1..=10).contains(&levels) || scoring > 5 || weighting > 3 {
            return Err(perr(1, format!("header `{}` is not DBoW2's `k L scoring weighting`", header.join(" "))));
        }
        let mut nodes = vec![Node { parent: 0, children: Vec::new(), descriptor: [0; 4], weight: 0.0 }];
        let mut leaf_flags = vec![false];
        for (i, line) in lines.enumerate() {
            let lineno = i + 2;
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() != 35 {
                return Err(perr(
                    lineno,
                    format!("{} fields, a node has 35 (parent, leaf, 32 bytes, weight)", f.len()),
                ));
            }
            let parent: usize = f[0].parse().map_err(|_| perr(lineno, format!("parent `{}`", f[0])))?;
            if parent >= nodes.len() {
                return Err(perr(lineno, format!("parent {parent} comes after its child {}", nodes.len())));
            }
            let leaf = match f[1] {
                "0" => false,
                "1" => true,
                other => return Err(perr(lineno, format!("leaf flag `{other}` is not 0 or 1"))),
            };
            let mut descriptor = [0u64; 4];
            for (byte, v) in f[2..34].iter().enumerate() {
                let b: u8 = v.parse().map_err(|_| perr(lineno, format!("byte {byte} `{v}` is not 0-255")))?;
                descriptor[byte / 8] |= u64::from(b) << (8 * (byte % 8));
            }
            let weight: f64 = f[34].parse().map_err(|_| perr(lineno, format!("weight `{}`", f[34])))?;
            if !weight.is_finite() || weight < 0.0 {
                return Err(perr(lineno, format!("weight {weight} is not a finite non-negative number")));
            }
            let id = nodes.len();
            nodes.push(Node { parent, children: Vec::new(), descriptor, weight });
            nodes[parent].children.push(id);
            leaf_flags.push(leaf);
        }
        for (id, (node, leaf)) in nodes.iter().zip(&leaf_flags).enumerate().skip(1) {
            if *leaf != node.children.is_empty() {
                return Err(perr(
                    id + 1,
                    format!(
                        "node {id} is marked {} but has {} children",
                        if *leaf { "a word" } else { "inner" },
                        node.children.len()
                    ),
                ));
            }
        }
        if nodes.len() < 2 {
            return Err(perr(1, "no nodes after the header".into()));
        }
        Ok(Vocabulary { k, levels, nodes })
    }

    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse(&text, path)
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        std::fs::write(path, self.to_text()).map_err(|e| Error::io(path, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_descriptors(n: usize, seed: u64) -> Vec<Descriptor> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| [rng.gen(), rng.gen(), rng.gen(), rng.gen()]).collect()
    }

    #[test]
    fn majority_sets_a_bit_held_by_more_than_half() {
        let a = [0b111u64, 0, 0, 1 << 63];
        let b = [0b011u64, 0, 0, 1 << 63];
        let c = [0b001u64, 0, 0, 0];
        assert_eq!(majority(&[a, b, c]), [0b011, 0, 0, 1 << 63]);
        // Two of four is not more than half.
        assert_eq!(majority(&[a, b, c, c]), [0b001, 0, 0, 0]);
    }

    #[test]
    fn a_tree_of_clusters_sends_each_member_to_its_own_word_and_round_trips() {
        // Four tight clusters around far-apart centres: each must become one branch.
        let centres = random_descriptors(4, 1);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let images: Vec<Vec<Descriptor>> = (0..8)
            .map(|i| {
                (0..50)
                    .map(|_| {
                        let mut d = centres[i % 4];
                        d[rng.gen_range(0..4)] ^= 1 << rng.gen_range(0..64); // one bit flipped
                        d
                    })
                    .collect()
            })
            .collect();
        let voc = Vocabulary::build(&images, 4, 2, 7).unwrap();
        let top: Vec<usize> = voc.nodes[0].children.clone();
        assert_eq!(top.len(), 4);
        for c in &centres {
            let w = voc.word(c);
            let mut branch = w;
            while voc.nodes[branch].parent != 0 {
                branch = voc.nodes[branch].parent;
            }
            assert!(hamming(c, &voc.nodes[branch].descriptor) <= 2, "the branch's centroid is the cluster's centre");
        }
        // Every word seen in 2 of the 8 images: weight ln(8/2) for those on a cluster's branch.
        let w = voc.word(&centres[0]);
        assert!(voc.nodes[w].weight > 0.0 && voc.nodes[w].weight <= (8.0f64).ln() + 1e-12);
        let text = voc.to_text();
        assert!(!text.ends_with('\n'), "no empty last line for ORB-SLAM3's reader");
        assert!(text.starts_with("4 2 0 0\n"));
        let back = Vocabulary::parse(&text, Path::new("voc.txt")).unwrap();
        assert_eq!(back.nodes.len(), voc.nodes.len());
        for (a, b) in back.nodes.iter().zip(&voc.nodes) {
            assert_eq!((a.parent, &a.children, a.descriptor), (b.parent, &b.children, b.descriptor));
            assert!((a.weight - b.weight).abs() < 1e-9);
        }
        // The same input and seed: the same file.
        assert_eq!(Vocabulary::build(&images, 4, 2, 7).unwrap().to_text(), text);
    }

    #[test]
    fn bad_files_name_the_line() {
        let p = Path::new("v.txt");
        let good = Vocabulary::build(&[random_descriptors(40, 3)], 3, 2, 1).unwrap().to_text();
        assert!(Vocabulary::parse(&good, p).is_ok());
        let err = |t: &str| Vocabulary::parse(t, p).unwrap_err().to_string();
        assert!(err("30 6 0 0\n0 1 0").starts_with("v.txt:1:"));
        let mut lines: Vec<&str> = good.lines().collect();
        lines[2] = "999 1 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0.5";
        assert!(err(&lines.join("\n")).starts_with("v.txt:3:"), "{}", err(&lines.join("\n")));
        lines[2] = "0 1 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 300 0.5";
        assert!(err(&lines.join("\n")).contains("byte 31"));
        assert!(Vocabulary::build(&[random_descriptors(2, 3)], 3, 2, 1).is_err());
        assert!(Vocabulary::build(&[random_descriptors(20, 3)], 30, 2, 1).is_err());
    }
}
