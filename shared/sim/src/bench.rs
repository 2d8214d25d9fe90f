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
    /// Median process CPU time (both threads) per stereo pair, where `/proc` exists
    /// (on a loaded machine this, halved, estimates the wall time on two idle cores).
    pub median_stereo_cpu_s: Option<f64>,
}

/// CPU time (user + system) of this process in seconds, from `/proc/self/stat`.
fn process_cpu_s() -> Option<f64> {
    let st = std::fs::read_to_string("/proc/self/stat").ok()?;
    let f: Vec<&str> = st.rsplit(')').next()?.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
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
    let mut cpu = Vec::new();
    let mut times: Vec<f64> = traj
        .poses
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let c0 = process_cpu_s();
            let t = std::time::Instant::now();
            let pair = render_stereo(&world, &cam, p, &cfg, i as u64);
            std::hint::black_box(pair);
            let dt = t.elapsed().as_secs_f64();
            if let (Some(a), Some(b)) = (c0, process_cpu_s()) {
                cpu.push(b - a);
            }
            dt
        })
        .collect();
    times.sort_by(f64::total_cmp);
    cpu.sort_by(f64::total_cmp);
    RenderBench {
        frames,
        world_build_s,
        median_stereo_s: times[times.len() / 2],
        min_stereo_s: times[0],
        max_stereo_s: times[times.len() - 1],
        median_stereo_cpu_s: (!cpu.is_empty()).then(|| cpu[cpu.len() / 2]),
    }
}
