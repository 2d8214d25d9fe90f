//! Compression of the real KITTI stereo pair in `../shared/realdata/kitti-stereo-pair` as one
//! recorded StereoFrame, per zstd level (single frame per file, so no cross-frame matches).
//! Run: `cargo run --release -p nfslam-record --example realdata_compression`.

use nfslam_msgs::markers::StereoFrameTopic;
use nfslam_msgs::{Header, HeaderArgs, Topic, build, flatbuffers};
use nfslam_record::{RecordingWriter, RunInfo, WriterOptions};
use std::path::Path;

fn main() -> anyhow::Result<()> {
    let dir =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/realdata/kitti-stereo-pair");
    let left = nfslam_kitti::read_grey_png(&dir.join("left.png"))?;
    let right = nfslam_kitti::read_grey_png(&dir.join("right.png"))?;
    let cam = nfslam_geometry::StereoCamera {
        width: left.width,
        height: left.height,
        ..nfslam_geometry::StereoCamera::kitti_00()
    };
    let mut fbb = flatbuffers::FlatBufferBuilder::new();
    let producer = fbb.create_string("realdata");
    let h = Header::create(
        &mut fbb,
        &HeaderArgs {
            producer: Some(producer),
            ..Default::default()
        },
    );
    let root = build::stereo_frame(&mut fbb, h, &cam, &left, &right);
    fbb.finish(root, None);
    let frame = fbb.finished_data();
    let out = std::env::temp_dir().join(format!("nfslam-realdata-{}.mcap", std::process::id()));
    let mut rows = Vec::new();
    for (compress, level, foxglove) in [
        (false, 0, false),
        (true, 1, false),
        (true, 3, false),
        (true, 1, true),
    ] {
        let opts = WriterOptions {
            compress,
            zstd_level: level,
            foxglove,
            ..WriterOptions::default()
        };
        let t = std::time::Instant::now();
        let mut w = RecordingWriter::create_with(&out, &RunInfo::default(), &opts)?;
        w.write(StereoFrameTopic::INFO, frame)?;
        let stats = w.finish()?;
        rows.push(serde_json::json!({
            "compress": compress, "zstd_level": level, "foxglove": foxglove,
            "file_bytes": stats.file_bytes, "frame_bytes": frame.len(),
            "ratio_vs_frame": stats.file_bytes as f64 / frame.len() as f64,
            "wall_ms": t.elapsed().as_secs_f64() * 1e3,
        }));
    }
    let _ = std::fs::remove_file(&out);
    println!("{}", serde_json::to_string_pretty(&rows)?);
    Ok(())
}
