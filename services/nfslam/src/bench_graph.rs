//! `nfslam bench graph`: the whole process graph (player, detector, front-end, mapper,
//! recorder) on a fixed synthetic sequence at the maximum rate, as `nfslam run` starts it.
//! Reports frames per second, CPU per frame per service and over all processes, end-to-end
//! latency (the player's publish of a frame to the mapper's publish of its camera pose),
//! the mapper's tracking time and MB/s written. With `--objects` the same sequence runs a
//! second time with the object pipeline and two shape workers, in the same invocation, so
//! the two are compared under the same load, and then a third time with the object pipeline
//! at the sensor's real rate (`--rate realtime`: the capture stamps, 10 Hz for the sim;
//! `--no-realtime` leaves it out): frames published against frames recorded and posed,
//! whether tracking waited for the shape workers, and the latency of a shape job from its
//! issue to its result being applied, in wall time and in frames / keyframes
//! (`nfslam_harness::realtime`; reported for the max-rate run with objects too).
//!
//! The sequence is rendered once and cached (`<out-dir>/<preset>-seed<S>-<N>/`); rendering
//! is not part of the figures.

use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Arguments of `nfslam bench graph`.
#[derive(clap::Args, Debug)]
pub struct GraphArgs {
    /// Frames of the sequence.
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// Sim preset (KITTI-size 1241x376 stereo).
    #[arg(long, default_value = "kitti-like")]
    pub preset: String,
    /// Sim seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Also run with the object pipeline and two shape workers: at max rate (beside the run
    /// without) and at the sensor's real rate (frames dropped, tracking waits, shape-job
    /// latency from issue to applied).
    #[arg(long)]
    pub objects: bool,
    /// With `--objects`: leave out the realtime run.
    #[arg(long)]
    pub no_realtime: bool,
    /// Where the sequence, the recordings and the traces go.
    #[arg(long, default_value = "target/nfslam-bench/graph")]
    pub out_dir: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// CPU of one service in one run.
#[derive(Debug, Serialize)]
pub struct ServiceCpu {
    /// Service.
    pub service: String,
    /// CPU milliseconds per frame.
    pub cpu_ms_per_frame: f64,
    /// Share of one core over the run.
    pub core_share: f64,
}

/// One run of the graph.
#[derive(Debug, Serialize)]
pub struct GraphRun {
    /// With the object pipeline.
    pub objects: bool,
    /// The player's rate: `max` or `realtime`.
    pub rate: String,
    /// Frames published.
    pub frames: u64,
    /// Seconds from the first frame published to the last camera pose published.
    pub graph_s: f64,
    /// Frames per second over `graph_s`.
    pub fps: f64,
    /// CPU milliseconds per frame over all processes (launcher included).
    pub cpu_ms_per_frame: f64,
    /// Per service.
    pub services: Vec<ServiceCpu>,
    /// End-to-end latency p50, milliseconds.
    pub latency_p50_ms: Option<f64>,
    /// End-to-end latency p99, milliseconds.
    pub latency_p99_ms: Option<f64>,
    /// The mapper's `Tracker::track` per frame (local mapping runs beside it): p50, p99,
    /// largest, milliseconds.
    pub track_ms: Option<(f64, f64, f64)>,
    /// Recording size, MB.
    pub recording_mb: f64,
    /// MB written per second of graph time.
    pub mb_per_s: f64,
    /// The recording.
    pub recording: PathBuf,
    /// The trace (Chrome trace JSON).
    pub trace: PathBuf,
    /// With objects: frames dropped, waits, shape-job latency (`nfslam_harness::realtime`).
    pub pipeline: Option<nfslam_harness::realtime::RealtimeReport>,
}

/// The report.
#[derive(Debug, Serialize)]
pub struct GraphReport {
    /// Load average (1, 5, 15 min) before the first run.
    pub load_average: Option<[f64; 3]>,
    /// The runs: without objects, then with them when asked.
    pub runs: Vec<GraphRun>,
    /// Why there is no run with objects, when asked for and not possible.
    pub objects_note: Option<String>,
}

/// The load average from `/proc/loadavg`.
pub fn load_average() -> Option<[f64; 3]> {
    let t = std::fs::read_to_string("/proc/loadavg").ok()?;
    let v: Vec<f64> = t
        .split_whitespace()
        .take(3)
        .filter_map(|x| x.parse().ok())
        .collect();
    (v.len() == 3).then(|| [v[0], v[1], v[2]])
}

fn config_text(args: &GraphArgs, name: &str, objects: bool) -> String {
    let base = include_str!("../../../deploy/default.toml");
    let mut text = String::new();
    for line in base.lines() {
        let l = line.trim_start();
        let line = if l.starts_with("name = \"default\"") {
            format!("name = \"{name}\"")
        } else if l.starts_with("preset = ") {
            format!("preset = \"{}\"", args.preset)
        } else if l.starts_with("seed = ") {
            format!("seed = {}", args.seed)
        } else if l.starts_with("shape_workers = ") {
            format!("shape_workers = {}", if objects { 2 } else { 0 })
        } else {
            line.to_string()
        };
        text.push_str(&line);
        text.push('\n');
    }
    text
}

fn f64_at(v: &serde_json::Value, path: &[&str]) -> Option<f64> {
    let mut x = v;
    for p in path {
        x = x.get(p)?;
    }
    x.as_f64()
}

fn run_once(args: &GraphArgs, objects: bool, rate: &str) -> Result<GraphRun> {
    let name = match (objects, rate) {
        (false, _) => "plain",
        (true, "max") => "objects",
        (true, _) => "realtime",
    };
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("cannot create {}", args.out_dir.display()))?;
    let cfg = args.out_dir.join(format!("{name}.toml"));
    std::fs::write(&cfg, config_text(args, name, objects))
        .with_context(|| format!("cannot write {}", cfg.display()))?;
    let exe = std::env::current_exe().context("locating the nfslam binary")?;
    let out = std::process::Command::new(exe)
        .args(["run", "--config"])
        .arg(&cfg)
        .args(["--rate", rate, "--json", "--frames"])
        .arg(args.frames.to_string())
        .arg("--out-dir")
        .arg(&args.out_dir)
        .stderr(std::process::Stdio::inherit())
        .output()
        .context("starting nfslam run")?;
    if !out.status.success() {
        bail!(
            "nfslam run ({name}) failed ({}); logs in {}",
            out.status,
            args.out_dir.join(name).join("logs").display()
        );
    }
    let summary: serde_json::Value =
        serde_json::from_slice(&out.stdout).context("reading the run summary (JSON)")?;
    let run_dir = args.out_dir.join(name);
    let profiles = nfslam_profile::read_profiles(&run_dir.join("profile"))?;
    let recording = PathBuf::from(summary["recording"].as_str().unwrap_or_default());
    let mut run = graph_run(&summary, &profiles, &recording, &run_dir, objects)?;
    run.rate = rate.to_string();
    if objects {
        run.pipeline = Some(nfslam_harness::realtime::analyse(
            &recording, &profiles, run.frames,
        )?);
    }
    Ok(run)
}

/// The figures of one run from its summary and profiles.
fn graph_run(
    summary: &serde_json::Value,
    profiles: &[nfslam_profile::Profile],
    recording: &Path,
    run_dir: &Path,
    objects: bool,
) -> Result<GraphRun> {
    let frames = summary["frames_published"].as_u64().unwrap_or(0);
    let first = profiles
        .iter()
        .filter(|p| p.service == "player")
        .flat_map(|p| p.spans.iter().filter(|s| s.name == "publish"))
        .map(|s| s.start_us)
        .min();
    let last = profiles
        .iter()
        .filter(|p| p.service == "mapper")
        .flat_map(|p| p.spans.iter().filter(|s| s.name == "publish"))
        .map(|s| s.start_us + s.dur_us)
        .max();
    let graph_s = match (first, last) {
        (Some(a), Some(b)) if b > a => (b - a) as f64 / 1e6,
        _ => bail!("the run's profiles hold no player and mapper publish spans"),
    };
    let profile = &summary["profile"];
    let services = profile["services"]
        .as_array()
        .map(|v| {
            v.iter()
                .map(|s| ServiceCpu {
                    service: s["service"].as_str().unwrap_or("?").to_string(),
                    cpu_ms_per_frame: s["cpu_ms_per_frame"].as_f64().unwrap_or(f64::NAN),
                    core_share: s["core_share"].as_f64().unwrap_or(f64::NAN),
                })
                .collect()
        })
        .unwrap_or_default();
    let mut track: Vec<f64> = profiles
        .iter()
        .filter(|p| p.service == "mapper")
        .flat_map(|p| p.spans.iter().filter(|s| s.name == "track"))
        .map(|s| s.dur_us as f64 / 1000.0)
        .collect();
    track.sort_by(f64::total_cmp);
    let q = nfslam_profile::summary::quantile;
    let bytes = std::fs::metadata(recording)
        .with_context(|| format!("{}", recording.display()))?
        .len() as f64;
    Ok(GraphRun {
        objects,
        rate: "max".into(),
        frames,
        graph_s,
        fps: frames as f64 / graph_s,
        cpu_ms_per_frame: f64_at(profile, &["cpu_ms_per_frame"]).unwrap_or(f64::NAN),
        services,
        latency_p50_ms: f64_at(profile, &["latency", "p50_ms"]),
        latency_p99_ms: f64_at(profile, &["latency", "p99_ms"]),
        track_ms: (!track.is_empty())
            .then(|| (q(&track, 0.5), q(&track, 0.99), *track.last().unwrap())),
        recording_mb: bytes / 1e6,
        mb_per_s: bytes / 1e6 / graph_s,
        recording: recording.to_path_buf(),
        trace: run_dir.join("trace.json"),
        pipeline: None,
    })
}

/// Runs `nfslam bench graph`.
pub fn run(args: GraphArgs) -> Result<()> {
    let load_average = load_average();
    let mut runs = vec![run_once(&args, false, "max")?];
    let mut objects_note = None;
    if args.objects {
        if crate::graph::spec("shape-worker").is_some() {
            runs.push(run_once(&args, true, "max")?);
            if !args.no_realtime {
                runs.push(run_once(&args, true, "realtime")?);
            }
        } else {
            objects_note = Some(
                "the object pipeline (shape workers) is not wired yet: only the run without objects".into(),
            );
        }
    }
    let report = GraphReport {
        load_average,
        runs,
        objects_note,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    if let Some(l) = report.load_average {
        println!("load average {:.2} {:.2} {:.2}", l[0], l[1], l[2]);
    }
    for r in &report.runs {
        println!(
            "{}: {} frames in {:.1} s = {:.1} Hz; {:.1} ms CPU per frame over all processes; latency p50 {} ms, p99 {} ms; {:.1} MB/s ({:.0} MB)",
            match (r.objects, r.rate.as_str()) {
                (false, _) => "without objects",
                (true, "max") => "with objects (2 shape workers)",
                (true, _) => "realtime, with objects (2 shape workers)",
            },
            r.frames,
            r.graph_s,
            r.fps,
            r.cpu_ms_per_frame,
            r.latency_p50_ms.map_or("-".into(), |x| format!("{x:.1}")),
            r.latency_p99_ms.map_or("-".into(), |x| format!("{x:.1}")),
            r.mb_per_s,
            r.recording_mb
        );
        for s in &r.services {
            println!(
                "  {:<10} {:>6.1} ms CPU/frame ({:>3.0} % of a core)",
                s.service,
                s.cpu_ms_per_frame,
                100.0 * s.core_share
            );
        }
        if let Some((p50, p99, max)) = r.track_ms {
            println!("  tracking per frame: p50 {p50:.1} ms, p99 {p99:.1} ms, max {max:.1} ms");
        }
        if let Some(p) = &r.pipeline {
            print_pipeline(p);
        }
        println!("  trace: {}", r.trace.display());
    }
    if let Some(n) = &report.objects_note {
        println!("note: {n}");
    }
    Ok(())
}

fn ms(q: &Option<nfslam_harness::realtime::Quantiles>) -> String {
    q.map_or("-".into(), |q| {
        format!("p50 {:.1}, p90 {:.1}, max {:.1}", q.p50, q.p90, q.max)
    })
}

fn print_pipeline(p: &nfslam_harness::realtime::RealtimeReport) {
    println!(
        "  frames: {} published, {} stereo frames and {} camera poses recorded ({} not tracked Ok): dropped {}; {} messages missing in sequence gaps",
        p.frames_published,
        p.stereo_frames_recorded,
        p.camera_poses_recorded,
        p.poses_not_ok,
        p.dropped,
        p.gap_messages
    );
    println!(
        "  player behind the capture schedule, ms: {}",
        ms(&p.player_late_ms)
    );
    let blocked: Vec<String> = p
        .mapper_blocked
        .iter()
        .map(|(t, n)| format!("{n} on {t}"))
        .collect();
    println!(
        "  mapper: {} frames held for shape results ({:.0} ms); {} of {} heartbeats blocked in a publish{}",
        p.mapper_holds.0,
        p.mapper_holds.1,
        p.mapper_blocked.values().sum::<u64>(),
        p.mapper_beats,
        if blocked.is_empty() {
            String::new()
        } else {
            format!(" ({})", blocked.join(", "))
        }
    );
    println!(
        "  mapper, ms: features to tracking {}; apply results {}; track {}; publish {}",
        ms(&p.mapper_queue_ms),
        ms(&p.mapper_apply_ms),
        ms(&p.mapper_track_ms),
        ms(&p.mapper_publish_ms)
    );
    println!(
        "  shape jobs: {} issued, {} answered, {} applied ({} results contradict their job)",
        p.jobs, p.answered, p.applied, p.mismatched
    );
    let n = |q: &Option<nfslam_harness::realtime::Quantiles>| {
        q.map_or("-".into(), |q| {
            format!("median {:.0}, p90 {:.0}", q.p50, q.p90)
        })
    };
    println!(
        "  job issue to result applied: {} ms; {} frames; {} keyframes",
        ms(&p.latency_ms),
        n(&p.latency_frames),
        n(&p.latency_keyframes)
    );
    println!(
        "  job issue to result published by the worker: {} ms; fits {} ms",
        ms(&p.answer_ms),
        ms(&p.fit_ms)
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_takes_preset_seed_name_and_workers() {
        let a = GraphArgs {
            frames: 10,
            preset: "kitti-like".into(),
            seed: 4,
            objects: false,
            no_realtime: false,
            out_dir: "x".into(),
            json: false,
        };
        let t = config_text(&a, "plain", false);
        let c: crate::config::LaunchConfig = toml::from_str(&t).unwrap();
        assert_eq!(c.run.name, "plain");
        assert_eq!(c.run.shape_workers, 0);
        assert_eq!(c.source.preset.as_deref(), Some("kitti-like"));
        assert_eq!(c.source.seed, Some(4));
        let t = config_text(&a, "objects", true);
        let c: crate::config::LaunchConfig = toml::from_str(&t).unwrap();
        assert_eq!(c.run.shape_workers, 2);
    }
}
