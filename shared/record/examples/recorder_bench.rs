//! Recorder throughput on 1241x376 stereo frames (what `nfslam bench ipc` reports).
//! Run: `cargo run --release -p nfslam-record --example recorder_bench -- [FRAMES] [ZSTD_LEVEL]`.

fn main() -> anyhow::Result<()> {
    let frames = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(60);
    let level = std::env::args().nth(2).map(|s| s.parse()).transpose()?;
    let b = match level {
        Some(level) => nfslam_record::bench::recorder_throughput_with(
            frames,
            1241,
            376,
            level,
            nfslam_record::bench::ROUNDS,
        )?,
        None => nfslam_record::bench::recorder_throughput(frames, 1241, 376)?,
    };
    println!("{}", serde_json::to_string_pretty(&b)?);
    Ok(())
}
