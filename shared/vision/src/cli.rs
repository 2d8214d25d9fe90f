//! `nfslam bench frontend`: timing of the front-end on the real KITTI pair against OpenCV's ORB,
//! and the densification gain on the cars of `cars.json`.

use std::path::PathBuf;

use clap::Args as ClapArgs;
use nfslam_geometry::StereoCamera;

use crate::bench::{
    SideStages, compare_extraction, densification_gain, read_masked_frame,
    sequence_densification_gain, sim_sequence, stage_timing, time_frontend,
};
use crate::frontend::FrontendConfig;

/// Arguments of `nfslam bench frontend`.
#[derive(Debug, Clone, ClapArgs)]
pub struct Args {
    /// Directory with left.png, right.png and cars.json (KITTI 00-02 calibration).
    #[arg(long, default_value = "../shared/realdata/kitti-stereo-pair")]
    pub pair: PathBuf,
    /// Iterations per measurement (medians are reported).
    #[arg(long, default_value_t = 30)]
    pub iterations: usize,
    /// The OpenCV comparison script; skipped with --no-opencv.
    #[arg(long, default_value = "scripts/bench_orb_opencv.py")]
    pub opencv_script: PathBuf,
    /// Python interpreter with opencv-python-headless.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Rounds of the OpenCV comparison: ours and OpenCV's alternate, `iterations / rounds`
    /// each per round, samples pooled (a change of load during the run hits both alike).
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Skip the OpenCV comparison.
    #[arg(long)]
    pub no_opencv: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// A sequence written by `nfslam sim` (e.g. `target/sim-small`): also measure the
    /// densification gain on its cars, by their ground-truth instance masks.
    #[arg(long)]
    pub sim: Option<PathBuf>,
    /// Frames of the `--sim` sequence to measure.
    #[arg(long, default_value_t = 20)]
    pub sim_frames: usize,
    /// Only the `--sim` densification measurement (no timing, no real pair).
    #[arg(long, requires = "sim")]
    pub sim_only: bool,
}

/// Runs the benchmark.
pub fn run(args: Args) -> anyhow::Result<()> {
    let config = FrontendConfig::default();
    let sim_gain = match &args.sim {
        Some(dir) => {
            let (camera, frames) = sim_sequence(dir, args.sim_frames)?;
            let bar = indicatif::ProgressBar::new(frames.len() as u64);
            if args.json {
                bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
            }
            let g = sequence_densification_gain(
                &config,
                camera,
                frames.iter().map(read_masked_frame),
                || bar.inc(1),
            )?;
            bar.finish_and_clear();
            Some(g)
        }
        None => None,
    };
    if args.sim_only {
        let g = sim_gain.expect("--sim-only requires --sim");
        if args.json {
            println!("{}", serde_json::to_string_pretty(&g)?);
        } else {
            print_sim_gain(&g);
        }
        return Ok(());
    }
    let left_path = args.pair.join("left.png");
    let left = crate::io::read_grey_png(&left_path)?;
    let right = crate::io::read_grey_png(&args.pair.join("right.png"))?;
    let dets = crate::detection::read_box_json(&args.pair.join("cars.json"))?;
    let camera = StereoCamera::kitti_00();
    let n = args.iterations.max(1);
    let bar = indicatif::ProgressBar::new((n * 5) as u64);
    if args.json {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    bar.set_length((n * 6) as u64);
    let timing = time_frontend(&config, camera, &left, &right, &dets, n, || bar.inc(1))?;
    let stages = stage_timing(&config, camera, &left, &right, &dets, n, || bar.inc(1))?;
    bar.finish_and_clear();
    let opencv = if args.no_opencv {
        None
    } else {
        Some(compare_extraction(
            &config,
            &left,
            &args.python,
            &args.opencv_script,
            &left_path,
            args.rounds,
            n.div_ceil(args.rounds.max(1)),
            || {},
        )?)
    };
    // The front-end's wall time on an idle 2-core machine, from thread CPU times (robust to
    // load): per parallel phase of the 2-thread schedule the busier thread, plus the serial part.
    let two_core_estimate_ms = timing.schedule.critical_path_ms;
    let ratio = opencv.as_ref().map(|o| o.ratio);
    let ratio_cpu = opencv.as_ref().map(|o| o.ratio_cpu);
    let gain = densification_gain(&config, camera, &left, &right, &dets)?;
    if args.json {
        let v = serde_json::json!({
            "timing": timing,
            "stages": stages,
            "frontend_two_core_estimate_ms": two_core_estimate_ms,
            "opencv": opencv,
            "extract_ratio_vs_opencv": ratio,
            "extract_cpu_ratio_vs_opencv": ratio_cpu,
            "densification": gain,
            "densification_sim": sim_gain,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "ORB extraction (1 thread): {:.2} ms median wall, {:.2} ms CPU, {} keypoints",
            timing.extract_ms, timing.extract_cpu_ms, timing.extract_keypoints
        );
        if let (Some(o), Some(r), Some(rc)) = (&opencv, ratio, ratio_cpu) {
            println!(
                "alternating with OpenCV ({} rounds of {}): ours {:.2} ms wall, {:.2} ms CPU, {} keypoints; OpenCV {} ORB (1 thread) {:.2} ms wall, {:.2} ms CPU, {} keypoints; ratio ours/OpenCV {:.2} wall, {:.2} CPU",
                o.rounds,
                o.iterations_per_round,
                o.ours_ms,
                o.ours_cpu_ms,
                o.ours_keypoints,
                o.opencv_version,
                o.opencv_ms,
                o.opencv_cpu_ms,
                o.opencv_keypoints,
                r,
                rc
            );
        }
        println!(
            "stereo matching:           {:.2} ms median wall, {:.2} ms CPU",
            timing.stereo_ms, timing.stereo_cpu_ms
        );
        println!(
            "front-end per stereo frame: {:.2} ms (2 threads), {:.2} ms (1 thread; {:.2} ms CPU), {:.2} ms without densification; {} stereo matches",
            timing.frontend_ms,
            timing.frontend_1thread_ms,
            timing.frontend_1thread_cpu_ms,
            timing.frontend_plain_ms,
            timing.stereo_matches
        );
        let sc = &timing.schedule;
        println!(
            "front-end per stereo frame, idle 2-core estimate from CPU times: {two_core_estimate_ms:.2} ms (2-thread schedule, ms CPU calling/helper thread: pyramids {:.2}/{:.2}, level tasks {:.2}/{:.2}, assembly {:.2}/{:.2}, stereo {:.2}/{:.2}, serial {:.2}; total {:.2})",
            sc.pyramid_cpu_ms[0],
            sc.pyramid_cpu_ms[1],
            sc.levels_cpu_ms[0],
            sc.levels_cpu_ms[1],
            sc.assembly_cpu_ms[0],
            sc.assembly_cpu_ms[1],
            sc.stereo_cpu_ms[0],
            sc.stereo_cpu_ms[1],
            sc.serial_cpu_ms,
            sc.total_cpu_ms
        );
        let row = |name: &str, f: &dyn Fn(&SideStages) -> f64| {
            println!(
                "  {name:<13} {:>7.2} {:>7.2}",
                f(&stages.left),
                f(&stages.right)
            );
        };
        println!("stages, ms CPU (1 thread, medians): left / right");
        row("pyramid", &|s| s.pyramid_ms);
        row("blur", &|s| s.blur_ms);
        row("FAST", &|s| s.fast_ms);
        row("cells+octree", &|s| s.octree_ms);
        row("orientation", &|s| s.orientation_ms);
        row("ROI", &|s| s.roi_ms);
        row("descriptors", &|s| s.descriptors_ms);
        row("side total", &|s| s.total_ms);
        println!(
            "  stereo {:.2}, frame total {:.2}",
            stages.stereo_ms, stages.total_ms
        );
        println!(
            "cars: keypoints {} -> {}, stereo matches {} -> {}, close points {} -> {}",
            gain.without.keypoints_in_boxes,
            gain.with.keypoints_in_boxes,
            gain.without.stereo_in_boxes,
            gain.with.stereo_in_boxes,
            gain.without.close_in_boxes,
            gain.with.close_in_boxes
        );
        if let Some(g) = &sim_gain {
            print_sim_gain(g);
        }
    }
    Ok(())
}

fn print_sim_gain(g: &crate::bench::SequenceGain) {
    println!(
        "synthetic ({} frames, {} with cars, {} car masks), on the cars' masks without -> with densification:",
        g.frames, g.frames_with_cars, g.cars
    );
    println!(
        "  keypoints {} -> {} (x{:.2}), stereo matches {} -> {} (x{:.2}), close points {} -> {} (x{:.2})",
        g.without.keypoints_on_cars,
        g.with.keypoints_on_cars,
        g.keypoint_gain,
        g.without.stereo_on_cars,
        g.with.stereo_on_cars,
        g.stereo_gain,
        g.without.close_on_cars,
        g.with.close_on_cars,
        g.close_gain
    );
}
