//! Recorder throughput benchmark (called by `nfslam bench ipc`): stereo frames with a
//! procedural texture written to a temporary MCAP with and without zstd compression, with the
//! derived Foxglove channels as the recorder writes them.

use crate::writer::{RecordingWriter, WriterOptions};
use crate::{RecordError, RunInfo};
use nfslam_geometry::{GreyImage, StereoCamera};
use nfslam_msgs::markers::StereoFrameTopic;
use nfslam_msgs::{Header, HeaderArgs, Topic, build, flatbuffers};
use std::path::Path;
use std::time::Instant;

/// Figures of one benchmark run (both modes measured in the same run on the same frames).
#[derive(Clone, Debug, serde::Serialize)]
pub struct RecorderBench {
    /// Frames written per mode.
    pub frames: usize,
    /// Image width and height.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Bytes of one StereoFrame message.
    pub frame_bytes: usize,
    /// StereoFrame payload MB/s (10^6 bytes) with zstd chunks, wall clock, finish (and its
    /// fsync) included; on a loaded machine wall time exceeds CPU time.
    pub mb_per_s: f64,
    /// The same without compression.
    pub mb_per_s_uncompressed: f64,
    /// CPU time of the writing thread per frame (total over a round / frames, finish included)
    /// with zstd chunks.
    pub cpu_ms_per_frame_compressed: f64,
    /// The same without compression.
    pub cpu_ms_per_frame_uncompressed: f64,
    /// Zstd level used.
    pub zstd_level: u32,
    /// Rounds per mode (the figures are medians over rounds, modes alternating).
    pub rounds: usize,
    /// Fraction of one core the recorder needs at 30 Hz with zstd chunks.
    pub core_fraction_30hz_compressed: f64,
    /// Fraction of one core at 30 Hz without compression (the cost beyond compression).
    pub core_fraction_30hz_uncompressed: f64,
    /// File size ratio compressed / uncompressed.
    pub compression_ratio: f64,
    /// Whether CPU times come from the thread's scheduler statistics (else wall clock).
    pub cpu_time_from_schedstat: bool,
}

/// CPU time of the calling thread in ns (Linux schedstat), or None.
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

fn hash(mut x: u64) -> u64 {
    // splitmix64 finaliser.
    x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

/// A procedural grey image: smooth shading, blocky texture and per-pixel sensor noise, shifted
/// by `shift` pixels (a camera moving sideways) and reseeded per `seed`.
pub fn procedural_image(width: u32, height: u32, shift: u32, seed: u64) -> GreyImage {
    let mut data = Vec::with_capacity(width as usize * height as usize);
    for y in 0..height {
        for x in 0..width {
            let xs = x + shift;
            let shade = 60.0 * ((xs as f64) * 0.013).sin() * ((y as f64) * 0.021).cos();
            let block = (hash(((xs / 9) as u64) << 20 | (y / 7) as u64) % 64) as f64 - 32.0;
            let noise = (hash(seed << 40 ^ (y as u64) << 20 ^ x as u64) % 9) as f64 - 4.0;
            data.push((128.0 + shade + block + noise).clamp(0.0, 255.0) as u8);
        }
    }
    GreyImage::from_vec(width, height, data).expect("sized")
}

/// One StereoFrame message as the player would publish it (frame `k`, 10 Hz stamps).
pub fn stereo_frame_bytes(k: u64, width: u32, height: u32) -> Vec<u8> {
    let cam = StereoCamera {
        width,
        height,
        ..StereoCamera::kitti_00()
    };
    let left = procedural_image(width, height, 3 * k as u32, 2 * k);
    let right = procedural_image(width, height, 3 * k as u32 + 5, 2 * k + 1);
    let mut fbb = flatbuffers::FlatBufferBuilder::with_capacity(2 * left.data.len() + 1024);
    let producer = fbb.create_string("bench");
    let header = Header::create(
        &mut fbb,
        &HeaderArgs {
            frame_id: k,
            stamp_ns: k * 100_000_000,
            seq: k,
            producer: Some(producer),
            inputs: None,
        },
    );
    let root = build::stereo_frame(&mut fbb, header, &cam, &left, &right);
    fbb.finish(root, None);
    fbb.finished_data().to_vec()
}

struct Mode {
    wall_s: f64,
    cpu_ns_total: u64,
    file_bytes: u64,
    schedstat: bool,
}

fn run_mode(
    path: &Path,
    frames: &[Vec<u8>],
    compress: bool,
    zstd_level: u32,
) -> Result<Mode, RecordError> {
    let opts = WriterOptions {
        compress,
        zstd_level,
        ..WriterOptions::default()
    };
    let run = RunInfo {
        source: "bench".into(),
        config: String::new(),
    };
    let schedstat = thread_cpu_ns().is_some();
    let cpu = || thread_cpu_ns().unwrap_or(0);
    let start = Instant::now();
    let cpu0 = cpu();
    let mut w = RecordingWriter::create_with(path, &run, &opts)?;
    for f in frames {
        w.write(StereoFrameTopic::INFO, f)?;
    }
    let stats = w.finish()?;
    let wall_s = start.elapsed().as_secs_f64();
    let cpu_ns_total = if schedstat {
        cpu() - cpu0
    } else {
        (wall_s * 1e9) as u64
    };
    Ok(Mode {
        wall_s,
        cpu_ns_total,
        file_bytes: stats.file_bytes,
        schedstat,
    })
}

/// Rounds per mode in [`recorder_throughput`].
pub const ROUNDS: usize = 3;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Writes `frames` distinct `width`x`height` stereo frames to a temporary MCAP, with zstd
/// chunks (the recorder's default level) and without, [`ROUNDS`] rounds each, alternating, and
/// reports medians. Frames are built before the clock starts. Temporary files are removed.
pub fn recorder_throughput(
    frames: usize,
    width: u32,
    height: u32,
) -> Result<RecorderBench, RecordError> {
    recorder_throughput_with(
        frames,
        width,
        height,
        WriterOptions::default().zstd_level,
        ROUNDS,
    )
}

/// [`recorder_throughput`] with an explicit zstd level and number of rounds.
pub fn recorder_throughput_with(
    frames: usize,
    width: u32,
    height: u32,
    zstd_level: u32,
    rounds: usize,
) -> Result<RecorderBench, RecordError> {
    let frames = frames.max(1);
    let rounds = rounds.max(1);
    let data: Vec<Vec<u8>> = (0..frames as u64)
        .map(|k| stereo_frame_bytes(k, width, height))
        .collect();
    let dir = std::env::temp_dir();
    let tag = format!("nfslam-record-bench-{}", std::process::id());
    let pz = dir.join(format!("{tag}-zstd.mcap"));
    let pu = dir.join(format!("{tag}-none.mcap"));
    let mut zs = Vec::new();
    let mut us = Vec::new();
    for _ in 0..rounds {
        let z = run_mode(&pz, &data, true, zstd_level);
        let u = run_mode(&pu, &data, false, zstd_level);
        let _ = std::fs::remove_file(&pz);
        let _ = std::fs::remove_file(&pu);
        zs.push(z?);
        us.push(u?);
    }
    let payload: usize = data.iter().map(Vec::len).sum();
    let ms_per_frame = |m: &Mode| m.cpu_ns_total as f64 * 1e-6 / frames as f64;
    let cpu_z = median(zs.iter().map(ms_per_frame).collect());
    let cpu_u = median(us.iter().map(ms_per_frame).collect());
    let mbps = |v: &[Mode]| median(v.iter().map(|m| payload as f64 / m.wall_s / 1e6).collect());
    Ok(RecorderBench {
        frames,
        width,
        height,
        frame_bytes: data[0].len(),
        mb_per_s: mbps(&zs),
        mb_per_s_uncompressed: mbps(&us),
        cpu_ms_per_frame_compressed: cpu_z,
        cpu_ms_per_frame_uncompressed: cpu_u,
        zstd_level,
        rounds,
        core_fraction_30hz_compressed: cpu_z * 30.0 / 1000.0,
        core_fraction_30hz_uncompressed: cpu_u * 30.0 / 1000.0,
        compression_ratio: zs[0].file_bytes as f64 / us[0].file_bytes.max(1) as f64,
        cpu_time_from_schedstat: zs.iter().chain(&us).all(|m| m.schedstat),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn procedural_images_are_textured_and_differ_per_frame() {
        let a = procedural_image(64, 32, 0, 0);
        let b = procedural_image(64, 32, 3, 1);
        let distinct: std::collections::BTreeSet<u8> = a.data.iter().copied().collect();
        assert!(
            distinct.len() > 40,
            "texture has {} grey levels",
            distinct.len()
        );
        assert_ne!(a.data, b.data);
    }

    #[test]
    fn small_benchmark_reports_consistent_figures() {
        let b = recorder_throughput_with(3, 128, 64, 3, 1).unwrap();
        assert_eq!(b.frames, 3);
        assert!(b.frame_bytes > 2 * 128 * 64);
        assert!(b.mb_per_s > 0.0 && b.mb_per_s_uncompressed > 0.0);
        assert!(b.cpu_ms_per_frame_compressed > 0.0);
        assert!(
            b.compression_ratio > 0.0 && b.compression_ratio < 1.0,
            "{b:?}"
        );
    }
}
