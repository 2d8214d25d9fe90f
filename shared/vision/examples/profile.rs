//! Runs the front-end on the real pair N times on one thread (for `perf record` / `perf stat`):
//! `cargo run --release -p nfslam-vision --example profile -- [N] [PAIR_DIR]`; with
//! `STAGE=fast|pyramid|blur|detect|describe|extract` only that stage of the left image runs;
//! `THREADS=2` runs the front-end on two threads.
use nfslam_geometry::StereoCamera;
use nfslam_vision::{Frontend, FrontendConfig, OrbExtractor, Pyramid, io, read_box_json};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let n: usize = args.next().map_or(Ok(50), |s| s.parse())?;
    let dir = std::path::PathBuf::from(
        args.next()
            .unwrap_or("../shared/realdata/kitti-stereo-pair".into()),
    );
    let left = io::read_grey_png(&dir.join("left.png"))?;
    let right = io::read_grey_png(&dir.join("right.png"))?;
    let dets = read_box_json(&dir.join("cars.json"))?;
    if let Ok(stage) = std::env::var("STAGE") {
        let ex = OrbExtractor::new(FrontendConfig::default().orb)?;
        let pyr = ex.pyramid(&left);
        let maps = ex.score_maps(&pyr);
        let kps = ex.detect_with_maps(&pyr, &maps);
        let t = std::time::Instant::now();
        for _ in 0..n {
            match stage.as_str() {
                "fast" => drop(std::hint::black_box(ex.score_maps(&pyr))),
                "pyramid" => drop(std::hint::black_box(Pyramid::build_levels(
                    &left,
                    ex.scales(),
                ))),
                "blur" => drop(std::hint::black_box(Pyramid::from_levels(
                    pyr.levels.clone(),
                ))),
                "detect" => drop(std::hint::black_box(ex.detect_with_maps(&pyr, &maps))),
                "describe" => drop(std::hint::black_box(ex.describe(&pyr, kps.clone()))),
                "extract" => drop(std::hint::black_box(ex.extract(&left))),
                other => anyhow::bail!("unknown STAGE {other}"),
            }
        }
        println!(
            "{stage}: {:.3} ms per call (wall)",
            t.elapsed().as_secs_f64() * 1e3 / n as f64
        );
        return Ok(());
    }
    // THREADS=2 runs the 2-thread schedule.
    let threads = std::env::var("THREADS").map_or(Ok(1), |s| s.parse())?;
    let config = FrontendConfig {
        threads,
        ..FrontendConfig::default()
    };
    let mut fe = Frontend::new(config, StereoCamera::kitti_00())?;
    let mut stereo = 0;
    for i in 0..n {
        stereo += fe.process(i as u64, &left, &right, &dets)?.stats.n_stereo;
    }
    println!("{n} frames, {stereo} stereo matches");
    Ok(())
}
