//! The `sim` source of `nfslam run`: a synthetic KITTI-layout sequence generated on the fly by
//! `nfslam-sim`, cached in the run directory (an existing complete sequence of the same preset,
//! seed and length is reused).

use anyhow::{Context, Result};
use std::path::Path;

/// Marker written after a complete generation; holds the generating parameters.
const MARKER: &str = ".nfslam-sim-complete";

/// Generates (or reuses) the synthetic sequence `preset`/`seed` in `dir`.
pub fn generate(dir: &Path, preset: &str, seed: u64, frames: Option<usize>) -> Result<()> {
    let mut cfg = nfslam_sim::output::SimConfig::preset(preset, seed)?;
    if let Some(f) = frames {
        cfg.frames = f;
    }
    let key = format!("preset={preset} seed={seed} frames={}\n", cfg.frames);
    let marker = dir.join(MARKER);
    if std::fs::read_to_string(&marker).ok().as_deref() == Some(key.as_str()) {
        tracing::info!("reusing the synthetic sequence in {}", dir.display());
        return Ok(());
    }
    let _ = std::fs::remove_file(&marker);
    let bar = indicatif::ProgressBar::new(cfg.frames as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} frames {elapsed}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(format!("sim {preset}"));
    nfslam_sim::output::generate(&cfg, dir, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })
    .with_context(|| format!("generating the synthetic sequence in {}", dir.display()))?;
    bar.finish_and_clear();
    std::fs::write(&marker, key).with_context(|| format!("cannot write {}", marker.display()))?;
    tracing::info!(
        "generated {} synthetic frames ({preset}, seed {seed}) in {}",
        cfg.frames,
        dir.display()
    );
    Ok(())
}
