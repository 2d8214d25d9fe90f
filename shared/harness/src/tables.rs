//! `nfslam eval tables`: the paper's Tables III (3D IoU) and IV (d_UCD x 100) on synthetic
//! sequences, for the shape-loss configurations, from one command.
//!
//! 1. **Sequences** (generated once, cached under `--work-dir`): the sim's street built along the
//!    first `--frames` camera poses of KITTI odometry sequences 00, 02, 03, ..., 10
//!    (`../shared/realdata/kitti-poses/NN.txt`; 01 is a motorway without parked cars), seed
//!    `1300 + NN`, parked cars on both sides of the road (the camera drives past them), a share
//!    of them real CAD cars (`--car-meshes`, `--car-mesh-share`). [`SEQUENCES`] is the list.
//! 2. **Runs**: for every configuration and sequence, the whole graph (`nfslam run` with a launch
//!    config written here: the sequence as a KITTI source, the sim's masks through the detector,
//!    front-end, mapper with the object pipeline in that configuration, shape workers,
//!    recorder, lockstep), its wall time measured around the process.
//! 3. **Evaluation**: `nfslam eval objects` on each recording (camera frame, IoU threshold 0.1).
//! 4. **Tables**: rows = sequences (+ their mean, as the paper's last row), columns =
//!    configuration x (median, mean, std), procedural and real-mesh cars separately, as
//!    Markdown and CSV; counts and run times per configuration; `--plot DIR` writes a top view
//!    per sequence with a panel per configuration.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context as _, bail};
use indicatif::{ProgressBar, ProgressStyle};
use nfslam_eval::objects::Summary;
use serde::Serialize;

use crate::estimates::Estimates;
use crate::evaluate::{EvalOptions, ObjectsReport, evaluate, placed_meshes};
use crate::plot::{GT_PROCEDURAL, GT_REAL, Panel, write_top_view};
use crate::truth::{GroundTruth, Source, TruthOptions};

/// The synthetic sequences: (KITTI odometry poses file, world seed). 01 (a motorway with no
/// parked cars) is left out so that the first ten have streets.
pub const SEQUENCES: [(&str, u64); 10] = [
    ("00", 1300),
    ("02", 1302),
    ("03", 1303),
    ("04", 1304),
    ("05", 1305),
    ("06", 1306),
    ("07", 1307),
    ("08", 1308),
    ("09", 1309),
    ("10", 1310),
];

/// Bumped when the generated sequences change meaning (invalidates the cache).
const CACHE_VERSION: u32 = 1;

/// The configurations of the shape-loss issue (ARCHITECTURE.md, ShapeJob `config`).
pub const CONFIGS: [&str; 4] = ["nf", "nf-mask", "dsp", "dsp-stereo"];

/// Arguments of `nfslam eval tables`.
#[derive(Debug, Clone, clap::Args)]
pub struct TablesArgs {
    /// Number of sequences (the first N of the list in the docs).
    #[arg(long, default_value_t = 10)]
    pub sequences: usize,
    /// Configurations (comma separated): nf, nf-mask, dsp, dsp-stereo.
    #[arg(
        long,
        default_value = "nf,nf-mask,dsp,dsp-stereo",
        value_delimiter = ','
    )]
    pub configs: Vec<String>,
    /// Frames per sequence.
    #[arg(long, default_value_t = 120)]
    pub frames: usize,
    /// Print everything as JSON on stdout (the Markdown tables are still written).
    #[arg(long)]
    pub json: bool,
    /// Write a top-view PNG per sequence into this directory.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Cache and output directory (sequences, runs, reports, tables).
    #[arg(long, default_value = "target/nfslam-tables")]
    pub work_dir: PathBuf,
    /// KITTI odometry poses the sequences drive along.
    #[arg(long, default_value = "../shared/realdata/kitti-poses")]
    pub poses_dir: PathBuf,
    /// Real CAD cars placed among the procedural ones (`nfslam sim --car-meshes`).
    #[arg(
        long,
        default_value = "../shared/realdata/car-meshes/modelnet-car-test"
    )]
    pub car_meshes: PathBuf,
    /// Only procedural cars.
    #[arg(long)]
    pub no_car_meshes: bool,
    /// Share of parking slots given a CAD car.
    #[arg(long, default_value_t = 0.35)]
    pub car_mesh_share: f64,
    /// Regenerate the sequences even when cached.
    #[arg(long)]
    pub regenerate: bool,
    /// Evaluate the recordings of a previous invocation instead of running again.
    #[arg(long)]
    pub reuse_runs: bool,
    /// Shape workers per run.
    #[arg(long, default_value_t = 2)]
    pub shape_workers: usize,
    /// Run the object pipeline's libraries in this process (front-end, tracker, object map,
    /// shape worker; no IPC) instead of `nfslam run`; `dsp` reads the sequence's scans.
    #[arg(long)]
    pub in_process: bool,
    /// The `nfslam` binary to run (default: this executable).
    #[arg(long)]
    pub nfslam: Option<PathBuf>,
}

/// One run of one configuration on one sequence.
#[derive(Clone, Debug, Serialize)]
pub struct RunRecord {
    /// Sequence name (`00`, `02`, ...).
    pub sequence: String,
    /// Configuration.
    pub config: String,
    /// The recording.
    pub recording: PathBuf,
    /// Wall time of `nfslam run`, seconds.
    pub seconds: f64,
    /// Whether every service ended cleanly.
    pub ok: bool,
    /// The evaluation.
    pub report: ObjectsReport,
}

/// A cell group of a table: median / mean / std of one sequence and configuration.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Cell {
    /// Statistics over the matched objects (None: no matched object with a mesh).
    pub summary: Option<Summary>,
}

/// Everything `nfslam eval tables` produced.
#[derive(Clone, Debug, Serialize)]
pub struct TablesReport {
    /// Sequences in order.
    pub sequences: Vec<String>,
    /// Configurations in order.
    pub configs: Vec<String>,
    /// Frames per sequence.
    pub frames: usize,
    /// Every run with its evaluation.
    pub runs: Vec<RunRecord>,
    /// Wall time of the whole command, seconds (generation, runs, evaluation).
    pub total_seconds: f64,
    /// Seconds spent generating sequences (0 when cached).
    pub generation_seconds: f64,
    /// The Markdown tables.
    pub markdown: String,
}

fn bar(total: usize) -> ProgressBar {
    let pb = ProgressBar::new(total as u64);
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} ({elapsed}, eta {eta})")
            .expect("progress template")
            .progress_chars("=> "),
    );
    pb
}

fn fnv(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Generates (or finds cached) sequence `name`; returns its directory.
fn sequence(
    a: &TablesArgs,
    name: &str,
    seed: u64,
    pb: &ProgressBar,
) -> anyhow::Result<(PathBuf, bool)> {
    let poses_path = a.poses_dir.join(format!("{name}.txt"));
    let poses = nfslam_kitti::read_poses(&poses_path)?;
    if poses.len() < a.frames {
        bail!(
            "{}: {} poses, {} frames asked",
            poses_path.display(),
            poses.len(),
            a.frames
        );
    }
    let meshes = (!a.no_car_meshes).then(|| a.car_meshes.clone());
    let key = format!(
        "v{CACHE_VERSION} poses={name} seed={seed} frames={} meshes={:?} share={}",
        a.frames, meshes, a.car_mesh_share
    );
    let dir = a
        .work_dir
        .join("sequences")
        .join(format!("{name}-{:016x}", fnv(&key)));
    let marker = dir.join("complete.txt");
    if !a.regenerate && std::fs::read_to_string(&marker).is_ok_and(|k| k == key) {
        return Ok((dir, false));
    }
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| dir.display().to_string())?;
    }
    let mut cfg = nfslam_sim::output::SimConfig::preset("small", seed)?;
    cfg.frames = a.frames;
    cfg.drive = nfslam_sim::output::Drive::Poses(poses[..a.frames].to_vec());
    if let Some(m) = &meshes {
        cfg.car_meshes = Some(nfslam_sim::output::CarMeshes {
            dir: m.clone(),
            share: a.car_mesh_share,
        });
    }
    pb.set_message(format!("generating sequence {name}"));
    nfslam_sim::output::generate(&cfg, &dir, |_, _| pb.tick())?;
    std::fs::write(&marker, &key).with_context(|| marker.display().to_string())?;
    Ok((dir, true))
}

/// The launch config of one run: the sequence as a KITTI source (its `instance_0/` masks
/// through the detector), lockstep on the mapper's camera poses, `workers` shape workers and
/// `[objects] config` selecting the shape-fit configuration (ARCHITECTURE.md, ShapeJob
/// `config`); `dsp` also names the sequence's `velodyne/` as `[objects] lidar`.
pub fn launch_config(
    config: &str,
    seq: &Path,
    out_dir: &Path,
    run_name: &str,
    workers: usize,
) -> String {
    let lidar = if config == "dsp" {
        format!("lidar = {:?}\n", seq.join("velodyne").display().to_string())
    } else {
        String::new()
    };
    format!(
        r#"# Written by `nfslam eval tables`.
[run]
name = {run_name:?}
prefix = "auto"
out_dir = {out:?}
rate = "lockstep"
lockstep_topic = "camera_pose"
heartbeat_timeout_s = 120
shape_workers = {workers}

[source]
kind = "kitti"
path = {seq:?}

[objects]
config = {config:?}
{lidar}
[[service]]
name = "recorder"
restart = "never"

[[service]]
name = "detector"
restart = "never"

[[service]]
name = "frontend"
restart = "never"

[[service]]
name = "mapper"
restart = "never"

[[service]]
name = "shape-worker"
restart = "never"

[[service]]
name = "player"
restart = "never"
"#,
        out = out_dir.display().to_string(),
        seq = seq.display().to_string(),
    )
}

/// Directory of the run of `config` on sequence `seq` under `work_dir`: `launch.toml`,
/// `run.log`, `run.json` (`recording`, `seconds`, `ok`; what `--reuse-runs` reads) and the
/// recording's run directory.
pub fn run_dir(work_dir: &Path, config: &str, seq: &str) -> PathBuf {
    work_dir.join("runs").join(config).join(seq)
}

#[derive(serde::Deserialize)]
struct RunSummaryJson {
    recording: PathBuf,
    ok: bool,
}

fn run_one(
    a: &TablesArgs,
    config: &str,
    seq_name: &str,
    seq_dir: &Path,
) -> anyhow::Result<(PathBuf, f64, bool)> {
    let run_dir = run_dir(&a.work_dir, config, seq_name);
    let done = run_dir.join("run.json");
    if a.reuse_runs
        && let Ok(text) = std::fs::read_to_string(&done)
    {
        let v: serde_json::Value = serde_json::from_str(&text)?;
        let rec = PathBuf::from(v["recording"].as_str().unwrap_or_default());
        if rec.is_file() {
            return Ok((
                rec,
                v["seconds"].as_f64().unwrap_or(f64::NAN),
                v["ok"].as_bool().unwrap_or(false),
            ));
        }
    }
    std::fs::create_dir_all(&run_dir).with_context(|| run_dir.display().to_string())?;
    let toml = run_dir.join("launch.toml");
    let abs = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    std::fs::write(
        &toml,
        launch_config(
            config,
            &abs(seq_dir),
            &abs(&run_dir),
            &format!("{config}-{seq_name}"),
            a.shape_workers,
        ),
    )
    .with_context(|| toml.display().to_string())?;
    let exe = match &a.nfslam {
        Some(p) => p.clone(),
        None => std::env::current_exe().context("locating the nfslam executable")?,
    };
    let log = run_dir.join("run.log");
    let t0 = Instant::now();
    let out = Command::new(&exe)
        .args(["run", "--config"])
        .arg(&toml)
        .arg("--json")
        .stderr(std::fs::File::create(&log).with_context(|| log.display().to_string())?)
        .output()
        .with_context(|| format!("starting {}", exe.display()))?;
    let seconds = t0.elapsed().as_secs_f64();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let summary: RunSummaryJson = match serde_json::from_str(&stdout) {
        Ok(s) => s,
        Err(_) => {
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            let lines: Vec<&str> = text.lines().collect();
            let tail = lines[lines.len().saturating_sub(6)..].join("\n  ");
            bail!(
                "nfslam run on {} ({config}) exited with {} and printed no run summary; {}:\n  {tail}",
                seq_dir.display(),
                out.status,
                log.display()
            );
        }
    };
    std::fs::write(
        &done,
        serde_json::to_string_pretty(&serde_json::json!({
            "recording": summary.recording,
            "seconds": seconds,
            "ok": summary.ok && out.status.success(),
        }))?,
    )?;
    Ok((
        summary.recording,
        seconds,
        summary.ok && out.status.success(),
    ))
}

/// Generates (or finds cached) the first `--sequences` sequences; returns (name, directory)
/// pairs and the seconds spent generating (0 when all were cached).
pub fn prepare_sequences(
    a: &TablesArgs,
    pb: &ProgressBar,
) -> anyhow::Result<(Vec<(String, PathBuf)>, f64)> {
    if a.sequences == 0 || a.sequences > SEQUENCES.len() {
        bail!("--sequences must be 1..={}", SEQUENCES.len());
    }
    std::fs::create_dir_all(&a.work_dir).with_context(|| a.work_dir.display().to_string())?;
    let t_gen = Instant::now();
    let mut out = Vec::new();
    let mut generated = false;
    for (name, seed) in &SEQUENCES[..a.sequences] {
        let (d, g) = sequence(a, name, *seed, pb)?;
        generated |= g;
        out.push((name.to_string(), d));
        pb.inc(1);
    }
    Ok((
        out,
        if generated {
            t_gen.elapsed().as_secs_f64()
        } else {
            0.0
        },
    ))
}

/// Runs `nfslam eval tables` and prints the tables (or the JSON report).
pub fn run(a: TablesArgs) -> anyhow::Result<()> {
    let report = tables(&a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.markdown);
        println!(
            "\ntotal {:.0} s (generation {:.0} s); tables.md, tables.csv, tables.json in {}",
            report.total_seconds,
            report.generation_seconds,
            a.work_dir.display()
        );
    }
    Ok(())
}

/// Generates the sequences, runs (or, with `--reuse-runs`, reuses) every configuration on
/// each, evaluates the recordings and writes `tables.md`, `tables.csv`, `tables.json` (and the
/// plots) into the work directory.
pub fn tables(a: &TablesArgs) -> anyhow::Result<TablesReport> {
    let t_all = Instant::now();
    for c in &a.configs {
        if !CONFIGS.contains(&c.as_str()) {
            bail!(
                "unknown configuration {c:?} (known: {})",
                CONFIGS.join(", ")
            );
        }
    }
    let pb = bar(a.sequences.min(SEQUENCES.len()) * (1 + a.configs.len()));
    let (seqs, generation_seconds) = prepare_sequences(a, &pb)?;
    let mut runs = Vec::new();
    let mut panels: BTreeMap<String, Vec<Panel>> = BTreeMap::new();
    let mut trajectories: BTreeMap<String, Vec<[f64; 2]>> = BTreeMap::new();
    for (name, dir) in &seqs {
        for config in &a.configs {
            pb.set_message(format!("{config} on {name}"));
            let (rec, seconds, ok, est) = if a.in_process {
                let t0 = Instant::now();
                let est = crate::inprocess::run_in_process(dir, config)
                    .with_context(|| format!("{config} on sequence {name} (in-process)"))?;
                (
                    PathBuf::from("(in-process)"),
                    t0.elapsed().as_secs_f64(),
                    true,
                    est,
                )
            } else {
                let (rec, seconds, ok) = run_one(a, config, name, dir)?;
                let est = Estimates::read(&rec)?;
                (rec, seconds, ok, est)
            };
            let gt = GroundTruth::load(dir, &TruthOptions::default(), None)?;
            let opts = EvalOptions::default();
            let report = evaluate(rec.clone(), &est, &gt, &opts);
            if a.plot.is_some() {
                trajectories.entry(name.to_string()).or_insert_with(|| {
                    gt.poses
                        .values()
                        .map(|p| [p.translation.x, p.translation.z])
                        .collect()
                });
                let meshes = placed_meshes(&est, &gt, &opts)
                    .into_iter()
                    .map(|(_, m)| m)
                    .filter(|m| !m.triangles.is_empty())
                    .collect();
                let iou = report.groups["all"]
                    .iou
                    .map_or("-".into(), |s| format!("{:.3}", s.mean));
                panels.entry(name.to_string()).or_default().push(Panel {
                    label: format!("{config}: mean IoU {iou}"),
                    truth: gt
                        .objects
                        .iter()
                        .filter(|g| g.in_range)
                        .map(|g| {
                            (
                                g.bbox,
                                if matches!(g.source, Source::RealMesh(_)) {
                                    GT_REAL
                                } else {
                                    GT_PROCEDURAL
                                },
                            )
                        })
                        .collect(),
                    estimates: report
                        .objects
                        .iter()
                        .filter_map(|r| r.estimated_box)
                        .collect(),
                    meshes,
                });
            }
            let path = a
                .work_dir
                .join("reports")
                .join(config)
                .join(format!("{name}.json"));
            if let Some(p) = path.parent() {
                std::fs::create_dir_all(p).with_context(|| p.display().to_string())?;
            }
            std::fs::write(&path, serde_json::to_string_pretty(&report)?)
                .with_context(|| path.display().to_string())?;
            runs.push(RunRecord {
                sequence: name.to_string(),
                config: config.clone(),
                recording: rec,
                seconds,
                ok,
                report,
            });
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    if let Some(dir) = &a.plot {
        std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
        for (name, ps) in &panels {
            let p = dir.join(format!("seq-{name}.png"));
            write_top_view(
                &p,
                &format!("sequence {name}"),
                &trajectories[name],
                ps,
                6.0,
            )?;
        }
    }
    let sequences: Vec<String> = seqs.iter().map(|(n, _)| n.clone()).collect();
    let markdown = markdown(&sequences, &a.configs, &runs);
    let csv = csv(&runs);
    std::fs::write(a.work_dir.join("tables.md"), &markdown)?;
    std::fs::write(a.work_dir.join("tables.csv"), &csv)?;
    let report = TablesReport {
        sequences,
        configs: a.configs.clone(),
        frames: a.frames,
        runs,
        total_seconds: t_all.elapsed().as_secs_f64(),
        generation_seconds,
        markdown,
    };
    std::fs::write(
        a.work_dir.join("tables.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    Ok(report)
}

/// The statistic of one metric and group of a report.
fn pick(r: &ObjectsReport, metric: &str, group: &str) -> Option<Summary> {
    let g = r.groups.get(group)?;
    match metric {
        "iou" => g.iou,
        "chamfer_uni_x100" => g.chamfer_uni_x100,
        "chamfer_bi_x100" => g.chamfer_bi_x100,
        _ => None,
    }
}

fn f4(v: Option<f64>) -> String {
    v.filter(|x| x.is_finite())
        .map_or("-".into(), |x| format!("{x:.4}"))
}

/// Tables III and IV analogues (procedural and real-mesh cars), the counts and the run times.
pub fn markdown(sequences: &[String], configs: &[String], runs: &[RunRecord]) -> String {
    use std::fmt::Write as _;
    let find = |s: &str, c: &str| runs.iter().find(|r| r.sequence == s && r.config == c);
    let mut out = String::new();
    let tables = [
        ("iou", "Table III analogue: 3D IoU"),
        (
            "chamfer_uni_x100",
            "Table IV analogue: unidirectional chamfer d_UCD x 100 (m²)",
        ),
        (
            "chamfer_bi_x100",
            "Bidirectional chamfer d_CD x 100 against the ground-truth mesh (m²)",
        ),
    ];
    for (metric, title) in tables {
        for (group, gname) in [
            ("procedural", "procedural cars"),
            ("real_mesh", "real CAD cars"),
        ] {
            let any = runs.iter().any(|r| r.report.groups.contains_key(group));
            if !any {
                continue;
            }
            let _ = writeln!(out, "\n#### {title}, {gname}\n");
            let mut head = "| Seq |".to_string();
            let mut rule = "|---|".to_string();
            for c in configs {
                let _ = write!(head, " {c} median | {c} mean | {c} std |");
                rule.push_str("---:|---:|---:|");
            }
            let _ = writeln!(out, "{head}\n{rule}");
            let mut col_sums: Vec<Vec<Vec<f64>>> = vec![vec![Vec::new(); 3]; configs.len()];
            for s in sequences {
                let mut line = format!("| {s} |");
                for (ci, c) in configs.iter().enumerate() {
                    let sm = find(s, c).and_then(|r| pick(&r.report, metric, group));
                    let v = [sm.map(|x| x.median), sm.map(|x| x.mean), sm.map(|x| x.std)];
                    for k in 0..3 {
                        if let Some(x) = v[k] {
                            col_sums[ci][k].push(x);
                        }
                        let _ = write!(line, " {} |", f4(v[k]));
                    }
                }
                let _ = writeln!(out, "{line}");
            }
            let mut line = "| **Mean** |".to_string();
            for cs in &col_sums {
                for v in cs {
                    let m = (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
                    let _ = write!(line, " {} |", f4(m));
                }
            }
            let _ = writeln!(out, "{line}");
        }
    }
    let _ = writeln!(
        out,
        "\n#### Counts and run time (all sequences)\n\n| Config | GT in range (procedural / real) | matched | missed | estimates without a match | matched without a mesh | run time s (total, median per sequence) |\n|---|---:|---:|---:|---:|---:|---:|"
    );
    for c in configs {
        let rs: Vec<&RunRecord> = runs.iter().filter(|r| &r.config == c).collect();
        let sum = |g: &str, f: &dyn Fn(&crate::evaluate::GroupReport) -> usize| {
            rs.iter()
                .filter_map(|r| r.report.groups.get(g))
                .map(f)
                .sum::<usize>()
        };
        let mut times: Vec<f64> = rs.iter().map(|r| r.seconds).collect();
        times.sort_by(f64::total_cmp);
        let median = times.get(times.len() / 2).copied().unwrap_or(f64::NAN);
        let _ = writeln!(
            out,
            "| {c} | {} ({} / {}) | {} | {} | {} | {} | {:.0} ({:.0}) |",
            sum("all", &|g| g.gt_in_range),
            sum("procedural", &|g| g.gt_in_range),
            sum("real_mesh", &|g| g.gt_in_range),
            sum("all", &|g| g.matched),
            sum("all", &|g| g.missed),
            rs.iter()
                .map(|r| r.report.unmatched_estimates)
                .sum::<usize>(),
            sum("all", &|g| g.matched_unfitted),
            times.iter().sum::<f64>(),
            median
        );
    }
    out
}

/// All figures in long form: `metric,group,sequence,config,count,median,mean,std,seconds`.
pub fn csv(runs: &[RunRecord]) -> String {
    let mut out = String::from("metric,group,sequence,config,count,median,mean,std,run_seconds\n");
    for r in runs {
        for (group, g) in &r.report.groups {
            for (metric, s) in [
                ("iou", g.iou),
                ("chamfer_uni_x100", g.chamfer_uni_x100),
                ("chamfer_bi_x100", g.chamfer_bi_x100),
                ("center_error_m", g.center_error_m),
                ("yaw_error_deg", g.yaw_error_deg),
            ] {
                let (n, md, mn, sd) = s.map_or((0, f64::NAN, f64::NAN, f64::NAN), |s| {
                    (s.count, s.median, s.mean, s.std)
                });
                out.push_str(&format!(
                    "{metric},{group},{},{},{n},{md},{mn},{sd},{}\n",
                    r.sequence, r.config, r.seconds
                ));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluate::{FrameMode, GroupReport};

    fn report(mean_iou: f64) -> ObjectsReport {
        let s = Summary {
            count: 3,
            median: mean_iou + 0.01,
            mean: mean_iou,
            std: 0.05,
        };
        let g = GroupReport {
            gt_in_range: 4,
            matched: 3,
            missed: 1,
            iou: Some(s),
            ..Default::default()
        };
        ObjectsReport {
            recording: "r.mcap".into(),
            gt: "gt".into(),
            options: EvalOptions {
                frame: FrameMode::Camera,
                ..Default::default()
            },
            gt_poses_from_dir: true,
            gt_lidar: true,
            gt_vehicles: 4,
            estimates: 3,
            estimates_fitted: 3,
            unmatched_estimates: 0,
            removed: 0,
            groups: [
                ("all".to_string(), g.clone()),
                ("procedural".to_string(), g),
            ]
            .into_iter()
            .collect(),
            objects: Vec::new(),
        }
    }

    #[test]
    fn markdown_tables_have_the_paper_layout() {
        let runs: Vec<RunRecord> = [("00", "nf", 0.8), ("02", "nf", 0.6), ("00", "dsp", 0.7)]
            .iter()
            .map(|(s, c, m)| RunRecord {
                sequence: s.to_string(),
                config: c.to_string(),
                recording: "r.mcap".into(),
                seconds: 10.0,
                ok: true,
                report: report(*m),
            })
            .collect();
        let seqs = vec!["00".to_string(), "02".to_string()];
        let configs = vec!["nf".to_string(), "dsp".to_string()];
        let md = markdown(&seqs, &configs, &runs);
        assert!(md.contains("Table III analogue: 3D IoU, procedural cars"));
        assert!(
            !md.contains("real CAD cars"),
            "no real-mesh group in these reports"
        );
        let header = md.lines().find(|l| l.starts_with("| Seq |")).unwrap();
        assert_eq!(header.matches('|').count(), 1 + 1 + 6, "{header}");
        let row00 = md.lines().find(|l| l.starts_with("| 00 |")).unwrap();
        assert_eq!(
            row00,
            "| 00 | 0.8100 | 0.8000 | 0.0500 | 0.7100 | 0.7000 | 0.0500 |"
        );
        // Sequence 02 has no dsp run: dashes, and the mean row averages what exists.
        let row02 = md.lines().find(|l| l.starts_with("| 02 |")).unwrap();
        assert!(row02.ends_with("| - | - | - |"), "{row02}");
        let mean = md.lines().find(|l| l.starts_with("| **Mean** |")).unwrap();
        assert!(mean.starts_with("| **Mean** | 0.7100 | 0.7000 |"), "{mean}");
        assert!(
            md.contains("| nf | 8 (8 / 0) | 6 | 2 | 0 | 0 | 20 (10) |"),
            "{md}"
        );
        let c = csv(&runs);
        assert!(
            c.lines()
                .next()
                .unwrap()
                .starts_with("metric,group,sequence,config")
        );
        assert!(c.contains("iou,procedural,02,nf,3,0.61,0.6,0.05,10"));
    }

    #[test]
    fn launch_configs_name_the_configuration_and_lidar_for_dsp() {
        let t = launch_config("dsp", Path::new("/s/seq"), Path::new("/o"), "dsp-00", 2);
        assert!(t.contains("config = \"dsp\""));
        let v: toml::Value = toml::from_str(&t).unwrap();
        assert_eq!(v["objects"]["lidar"].as_str(), Some("/s/seq/velodyne"));
        assert_eq!(v["run"]["shape_workers"].as_integer(), Some(2));
        assert_eq!(v["run"]["rate"].as_str(), Some("lockstep"));
        let services: Vec<&str> = v["service"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["name"].as_str().unwrap())
            .collect();
        assert_eq!(
            services,
            [
                "recorder",
                "detector",
                "frontend",
                "mapper",
                "shape-worker",
                "player"
            ]
        );
        let t = launch_config("nf-mask", Path::new("/s/seq"), Path::new("/o"), "x", 1);
        let v: toml::Value = toml::from_str(&t).unwrap();
        assert_eq!(v["objects"]["config"].as_str(), Some("nf-mask"));
        assert!(v["objects"].get("lidar").is_none());
        assert_eq!(v["source"]["path"].as_str(), Some("/s/seq"));
        assert_eq!(v["source"]["kind"].as_str(), Some("kitti"));
    }
}
