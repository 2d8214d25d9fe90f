//! Rendering benchmark behind `nfslam bench sim` (and `benches/render.rs`).

use serde::Serialize;

use crate::render::{RenderConfig, render_stereo};
use crate::trajectory::{DriveKind, procedural};
use crate::world::{WorldConfig, build};

/// Benchmark figures (seconds).
#[derive(Clone, Debug, Serialize)]
pub struct RenderBench {
    /// Frames rendered.
    pub frames: usize,
    /// Time to build the world (car meshes included).
    pub world_build_s: f64,
    /// Median wall time of one 1241x376 stereo pair (left and right on two threads).
    pub median_stereo_s: f64,
    /// Fastest stereo pair.
    pub min_stereo_s: f64,
    /// Slowest stereo pair.
    pub max_stereo_s: f64,
}

/// Renders `frames` stereo pairs of the `small` street at KITTI size and reports the times.
/// (Wall-clock time is measured here only, never used in any result.)
pub fn render_bench(frames: usize, seed: u64) -> RenderBench {
    let frames = frames.max(1);
    let traj = procedural(seed, frames, DriveKind::Street);
    let t0 = std::time::Instant::now();
    let world = build(
        &traj.path,
        &WorldConfig {
            seed,
            car_resolution: 56,
            ..Default::default()
        },
    );
    let world_build_s = t0.elapsed().as_secs_f64();
    let cam = nfslam_geometry::StereoCamera::kitti_00();
    let cfg = RenderConfig {
        seed,
        ..Default::default()
    };
    let mut times: Vec<f64> = traj
        .poses
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let t = std::time::Instant::now();
            let pair = render_stereo(&world, &cam, p, &cfg, i as u64);
            std::hint::black_box(pair);
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    RenderBench {
        frames,
        world_build_s,
        median_stereo_s: times[times.len() / 2],
        min_stereo_s: times[0],
        max_stereo_s: times[times.len() - 1],
    }
}
