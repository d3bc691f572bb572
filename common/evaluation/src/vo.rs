//! `expo vo vocabulary`: a DBoW2 vocabulary of ORB descriptors from training sequences, the file
//! ORB-SLAM3 (the table's judge) loads in place of its ORBvoc.txt.

use crate::{ensure, Context, Result};
use clap::{Args, Subcommand};
use sim::env::SequenceData;
use std::path::PathBuf;
use vision::features::{Features, Orb};
use vision::vocabulary::Vocabulary;

#[derive(Subcommand, Debug)]
pub enum VoCmd {
    /// Builds a DBoW2 text vocabulary (what ORB-SLAM3 loads) from ORB descriptors of training
    /// sequences: every `--every`-th bracket, each of its exposures. Give it training scenes
    /// only, never a sequence the table evaluates.
    Vocabulary(VocabularyArgs),
}

#[derive(Args, Debug)]
pub struct VocabularyArgs {
    /// Training sequences (repeatable).
    #[arg(long, required = true)]
    pub seq: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    /// Branching factor. With `--levels` 5, 10 gives up to 100 000 words and ORB-SLAM3's
    /// feature matching (its nodes 4 levels above the words) splits a frame's features into 10
    /// groups; ORBvoc.txt is k 10, L 6, trained on far more images than a few scenes have.
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// Depth of the tree; at least 5, since ORB-SLAM3 groups features by the node 4 levels
    /// above the words and a shallower tree leaves it no such level.
    #[arg(long, default_value_t = 5)]
    pub levels: usize,
    /// Use every n-th bracket.
    #[arg(long, default_value_t = 5)]
    pub every: usize,
    /// At most this many descriptors (an even subsample of them all).
    #[arg(long, default_value_t = 300_000)]
    pub max_descriptors: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// A summary of what was built.
#[derive(Debug, serde::Serialize)]
pub struct VocabularyReport {
    pub images: usize,
    pub descriptors: usize,
    pub nodes: usize,
    pub words: usize,
    pub k: usize,
    pub levels: usize,
}

pub fn run(cmd: VoCmd) -> Result<()> {
    match cmd {
        VoCmd::Vocabulary(a) => {
            let r = vocabulary(&a)?;
            println!(
                "{}: {} words ({} nodes, k {}, L {}) from {} descriptors of {} images",
                a.out.display(),
                r.words,
                r.nodes,
                r.k,
                r.levels,
                r.descriptors,
                r.images
            );
            Ok(())
        }
    }
}

pub fn vocabulary(a: &VocabularyArgs) -> Result<VocabularyReport> {
    use rayon::prelude::*;
    ensure!(a.every >= 1, "--every must be at least 1");
    ensure!(a.levels >= 5, "--levels {}: ORB-SLAM3 needs at least 5 (see --help)", a.levels);
    let mut images: Vec<Vec<vision::features::Descriptor>> = Vec::new();
    for seq in &a.seq {
        let data = SequenceData::load(seq, (256, 192), None).with_context(|| format!("loading {}", seq.display()))?;
        let picked: Vec<usize> = (0..data.len()).step_by(a.every).collect();
        let per: Vec<Vec<Vec<vision::features::Descriptor>>> = picked
            .par_iter()
            .map(|&b| -> Result<_> {
                // ORB-SLAM3's extractor settings: 1000 features, scale 1.2, 8 levels, FAST 20.
                let mut orb = Orb::with_levels(crate::judge::ORB_FEATURES, crate::judge::ORB_LEVELS)?;
                let mut f = Features::default();
                let mut out = Vec::new();
                for img in &data.brackets[b].images {
                    orb.detect(&img.to_u8(), &mut f)?;
                    out.push(f.descriptors.clone());
                }
                Ok(out)
            })
            .collect::<Result<_>>()?;
        images.extend(per.into_iter().flatten());
    }
    let total: usize = images.iter().map(Vec::len).sum();
    if total > a.max_descriptors {
        // Every image keeps its share, evenly spaced within it.
        let keep = a.max_descriptors as f64 / total as f64;
        for d in &mut images {
            let n = ((d.len() as f64 * keep).round() as usize).max(1).min(d.len());
            let stride = d.len() as f64 / n as f64;
            *d = (0..n).map(|i| d[(i as f64 * stride) as usize]).collect();
        }
    }
    let descriptors = images.iter().map(Vec::len).sum();
    let voc = Vocabulary::build(&images, a.k, a.levels, a.seed)?;
    if let Some(parent) = a.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    voc.write(&a.out)?;
    Ok(VocabularyReport {
        images: images.iter().filter(|d| !d.is_empty()).count(),
        descriptors,
        nodes: voc.nodes.len(),
        words: voc.words(),
        k: a.k,
        levels: a.levels,
    })
}
