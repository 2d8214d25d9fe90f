//! `nfslam train vocab [--output FILE]`: trains the bag-of-words vocabulary from the ORB
//! descriptors of a synthetic sequence (rendered by `nfslam-sim` with a seed distinct from the
//! evaluation sequences, features by `nfslam-vision`'s front-end). The default output is the
//! file the crate ships, `shared/slam/vocab/orb_k10_l4.bin` (rebuild the crate afterwards).

use std::path::PathBuf;

use super::Vocabulary;
use crate::sim_eval::{cached_observations, ensure_sequence};

/// Arguments of `nfslam train vocab`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Simulator preset of the training sequence.
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Frames of the training sequence.
    #[arg(long, default_value_t = 80)]
    pub frames: usize,
    /// Seed of the training world (the evaluation presets use seed 1).
    #[arg(long, default_value_t = 101)]
    pub sim_seed: u64,
    /// Seed of the k-means++ initialisation.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Branching factor.
    #[arg(long, default_value_t = 10)]
    pub k: u32,
    /// Depth.
    #[arg(long, default_value_t = 4)]
    pub levels: u32,
    /// Use every n-th frame as a training image.
    #[arg(long, default_value_t = 2)]
    pub stride: usize,
    /// Directory where rendered sequences are cached.
    #[arg(long, default_value = "target/sim-eval")]
    pub cache: PathBuf,
    /// Output file.
    #[arg(long, default_value = "shared/slam/vocab/orb_k10_l4.bin")]
    pub output: PathBuf,
}

/// Runs `nfslam train vocab`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let bar = indicatif::ProgressBar::new(args.frames as u64);
    let dir = ensure_sequence(
        &args.preset,
        Some(args.frames),
        args.sim_seed,
        &args.cache,
        |i, _| bar.set_position(i as u64),
    )?;
    bar.set_position(0);
    let (_, obs) = cached_observations(&dir, |i, _| bar.set_position(i as u64))?;
    bar.finish_and_clear();
    let images: Vec<Vec<[u8; 32]>> = obs
        .iter()
        .step_by(args.stride.max(1))
        .map(|o| o.keypoints.iter().map(|k| k.descriptor).collect())
        .collect();
    let n: usize = images.iter().map(Vec::len).sum();
    let voc = Vocabulary::train(&images, args.k, args.levels, args.seed)?;
    if let Some(p) = args.output.parent()
        && !p.as_os_str().is_empty()
    {
        std::fs::create_dir_all(p)?;
    }
    voc.write(&args.output)?;
    println!(
        "{} words from {n} descriptors of {} images -> {} ({} bytes)",
        voc.words(),
        images.len(),
        args.output.display(),
        voc.to_bytes().len()
    );
    Ok(())
}
