//! `nfslam eval diagnose SEQ [--config nf]`: where the object IoU of a run is lost, measured
//! against the sim's ground truth.
//!
//! The object pipeline runs in-process ([`crate::inprocess`]) with every shape job and result
//! kept. Each estimated object is matched to a ground-truth car (the `eval objects` match, else
//! the car its last fit overlaps most, else the nearest centre within 3 m) and followed through
//! the chain, every box placed in the ground-truth world through the camera of the job's newest
//! view (`C = T_gt_cam(f) T_est_cam(f)^-1`, as `eval objects --frame camera`):
//!
//! - `iou_first_init`: the 3D box initialisation (the first job's pose and dimensions);
//! - `iou_last_init`: the last job's starting box (the joint graph's pose, earlier fits);
//! - `iou_last_fit`: the last fit as the worker returned it (mesh box at the fitted pose);
//! - `iou_best_fit`: the best of all the object's fits;
//! - `iou_final`: the `eval objects` figure (the object map's last update: the fit after the
//!   joint graph, placed through the nearest observing keyframe);
//! - oracle re-fits of the last job with the same worker and configuration: from the true box
//!   (`iou_oracle_init`: the true centre, rotation and normalisation scale, zero code), with the
//!   true relative camera poses of the views (`iou_oracle_cameras`: every view's pose replaced
//!   by `C^-1 T_gt_cam`, so only the drift among the views changes), and both.
//!
//! Beside them, the data the fit had: distance of the newest view's camera to the true centre,
//! map points and how many lie within 0.3 m of the true surface, stereo depths, mask pixels,
//! views whose box touches the image border (truncated), the labels' worst occlusion level in
//! the views' frames, and the largest camera drift among the views against the truth. Missed
//! in-range cars are split into "no object near" (detection, association, confirmation) and
//! "an object near but IoU under the threshold".

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use nalgebra::{Point3, Translation3, Vector3};
use nfslam_eval::objects::{OrientedBox, Summary};
use nfslam_geometry::{Se3, Sim3};
use nfslam_mesh::SurfaceDistance;
use nfslam_objects::box3d::normalisation_scale;
use nfslam_objects::{ShapeJob, ShapeResult};
use serde::Serialize;

use crate::evaluate::{EvalOptions, evaluate, gt_world_mesh};
use crate::inprocess::{JobTrace, run_in_process_traced};
use crate::truth::{GroundTruth, GtObject, TruthOptions, box_of};

/// Arguments of `nfslam eval diagnose`.
#[derive(Debug, Clone, clap::Args)]
pub struct DiagnoseArgs {
    /// A sequence written by `nfslam sim` (for instance a cached `eval tables` sequence).
    pub sequence: PathBuf,
    /// Shape-fit configuration (nf, nf-mask, dsp, dsp-stereo).
    #[arg(long, default_value = "nf")]
    pub config: String,
    /// Fit first jobs from the initial heading only (the worker's behaviour before
    /// `both_headings`), to measure what the second heading gives.
    #[arg(long)]
    pub single_heading: bool,
    /// Leave out the oracle re-fits (four fits per object).
    #[arg(long)]
    pub no_oracles: bool,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Also write the JSON report to this file.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The chain of one estimated object.
#[derive(Clone, Debug, Serialize)]
pub struct ObjectDiagnosis {
    /// Estimated object id.
    pub object: u64,
    /// Ground-truth car it follows (None: nothing within 3 m).
    pub truth: Option<i32>,
    /// Whether `eval objects` matched it to that car.
    pub matched: bool,
    /// `procedural` or `real_mesh`.
    pub group: Option<String>,
    /// Whether the car counts as in range.
    pub in_range: bool,
    /// Jobs issued for it.
    pub jobs: usize,
    /// Of those, results that were not usable (diverged, failed, invalid input).
    pub unusable: usize,
    /// Views of the last job.
    pub views: usize,
    /// Distance of the last job's newest camera to the true centre, metres.
    pub distance_m: f64,
    /// Map points of the last job.
    pub points: usize,
    /// Share of them within 0.3 m of the true surface.
    pub points_on_surface: f64,
    /// Stereo depths over the last job's views.
    pub depths: usize,
    /// Median mask pixels per view.
    pub mask_pixels: f64,
    /// Views whose 2D box touches the image border (within 2 px).
    pub truncated_views: usize,
    /// Worst KITTI occlusion level of the car's labels in the views' frames (-1: unlabelled).
    pub max_occlusion: i32,
    /// Largest camera-position discrepancy among the views against the truth, metres.
    pub camera_drift_m: f64,
    /// 3D IoU of the first job's initial box.
    pub iou_first_init: f64,
    /// 3D IoU of the last job's initial box.
    pub iou_last_init: f64,
    /// 3D IoU of the last fit as returned (its starting box when unusable).
    pub iou_last_fit: f64,
    /// Best 3D IoU over the object's usable fits.
    pub iou_best_fit: f64,
    /// The `eval objects` 3D IoU (None: not matched there).
    pub iou_final: Option<f64>,
    /// Last job re-fitted from the true box.
    pub iou_oracle_init: Option<f64>,
    /// Last job re-fitted with the true camera poses of its views.
    pub iou_oracle_cameras: Option<f64>,
    /// Both.
    pub iou_oracle_both: Option<f64>,
    /// The first job fitted again from the opposite heading (oracles only).
    pub flip: Option<FlipTrial>,
    /// Centre error of the first initial box, metres.
    pub init_center_error_m: f64,
    /// Yaw error of the first initial box, degrees (0-180).
    pub init_yaw_error_deg: f64,
    /// First initial box volume over the true one.
    pub init_volume_ratio: f64,
    /// Centre error of the last fit, metres.
    pub center_error_m: f64,
    /// Yaw error of the last fit, degrees (0-180).
    pub yaw_error_deg: f64,
    /// Fitted box volume over the true one.
    pub volume_ratio: f64,
    /// First initial box (length, height, width) over the true one's.
    pub init_size_ratio: [f64; 3],
    /// Last fit's box (length, height, width) over the true one's.
    pub size_ratio: [f64; 3],
    /// Share of the last job's points more than 0.1 m outside the true box, by the axis they
    /// leave it along (length, height, width).
    pub points_outside: [f64; 3],
}

/// The first job of an object fitted from its initial heading and from the opposite one.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct FlipTrial {
    /// Yaw error of the fit from the job's heading, degrees.
    pub yaw_error_deg: f64,
    /// Yaw error of the fit from the opposite heading, degrees.
    pub flipped_yaw_error_deg: f64,
    /// Final cost from the job's heading.
    pub cost: f64,
    /// Final cost from the opposite heading.
    pub flipped_cost: f64,
    /// 3D IoU from the job's heading.
    pub iou: f64,
    /// 3D IoU from the opposite heading.
    pub flipped_iou: f64,
}

/// A missed in-range car.
#[derive(Clone, Debug, Serialize)]
pub struct MissedCar {
    /// Track id.
    pub truth: i32,
    /// `procedural` or `real_mesh`.
    pub group: String,
    /// Nearest distance from a labelling camera, metres.
    pub min_distance_m: f64,
    /// Nearest estimated object centre, metres (None: no estimate).
    pub nearest_object_m: Option<f64>,
}

/// Everything `nfslam eval diagnose` measured on one sequence.
#[derive(Clone, Debug, Serialize)]
pub struct DiagnoseReport {
    /// The sequence.
    pub sequence: PathBuf,
    /// The configuration.
    pub config: String,
    /// Per estimated object.
    pub objects: Vec<ObjectDiagnosis>,
    /// Missed in-range cars.
    pub missed: Vec<MissedCar>,
    /// Estimates `eval objects` did not match.
    pub unmatched_estimates: usize,
}

/// A box of a pose in the estimated world, placed in the ground-truth world by `c`.
fn placed_box(c: &Se3, pose: &Se3, offset: Vector3<f64>, dims: [f64; 3]) -> OrientedBox {
    let p = c * pose;
    let centre = p * Point3::from(offset);
    box_of(&Se3::from_parts(centre.coords.into(), p.rotation), dims)
}

/// Box of a fit result (mesh box, else the result's dimensions) placed by `c`.
fn result_box(c: &Se3, r: &ShapeResult) -> OrientedBox {
    if r.mesh_vertices.is_empty() {
        let d = r.dimensions;
        return placed_box(c, &r.pose.isometry, Vector3::zeros(), [d.x, d.y, d.z]);
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for v in &r.mesh_vertices {
        for k in 0..3 {
            lo[k] = lo[k].min(v[k] as f64);
            hi[k] = hi[k].max(v[k] as f64);
        }
    }
    let off = Vector3::new(
        0.5 * (lo[0] + hi[0]),
        0.5 * (lo[1] + hi[1]),
        0.5 * (lo[2] + hi[2]),
    );
    placed_box(
        c,
        &r.pose.isometry,
        off,
        [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]],
    )
}

/// Each dimension of `b` over the same dimension of `truth`.
fn size_ratio(b: &OrientedBox, truth: &OrientedBox) -> [f64; 3] {
    std::array::from_fn(|k| b.dimensions[k] / truth.dimensions[k])
}

/// Share of `points` more than 0.1 m outside `b`, by the axis they leave it along (length,
/// height, width).
fn points_outside(points: &[[f64; 3]], b: &OrientedBox) -> [f64; 3] {
    let mut n = [0usize; 3];
    for p in points {
        let l = b.to_local(*p);
        let e: [f64; 3] = std::array::from_fn(|k| l[k].abs() - 0.5 * b.dimensions[k]);
        let k = (0..3).max_by(|&a, &b| e[a].total_cmp(&e[b])).unwrap_or(0);
        if e[k] > 0.1 {
            n[k] += 1;
        }
    }
    n.map(|c| c as f64 / points.len().max(1) as f64)
}

fn init_box(c: &Se3, j: &ShapeJob) -> OrientedBox {
    let d = j.dimensions;
    placed_box(c, &j.init_pose.isometry, Vector3::zeros(), [d.x, d.y, d.z])
}

/// The job's correction into the ground-truth world: through its newest view.
fn correction(j: &ShapeJob, gt: &GroundTruth) -> Option<Se3> {
    let v = j.views.last()?;
    let t_gt = gt.poses.get(&u32::try_from(v.frame_id).ok()?)?;
    Some(t_gt * v.pose_wc.inverse())
}

/// The true box of a car as a `T_world_object` in the estimated world (scale = the
/// normalisation scale of its dimensions) and its dimensions.
fn true_init(c: &Se3, g: &GtObject) -> (Sim3, Vector3<f64>) {
    let b = &g.bbox;
    let centre_gt = Vector3::new(b.center[0], b.center[1], b.center[2]);
    let pose_gt = Se3::from_parts(Translation3::from(centre_gt), g.pose.rotation);
    let pose = c.inverse() * pose_gt;
    let dims = Vector3::new(b.dimensions[0], b.dimensions[1], b.dimensions[2]);
    (Sim3::from_isometry(pose, normalisation_scale(&dims)), dims)
}

/// The job with every view's camera at its true pose relative to the newest view.
fn true_cameras(j: &ShapeJob, c: &Se3, gt: &GroundTruth) -> ShapeJob {
    let mut out = j.clone();
    for v in &mut out.views {
        if let Some(t) = u32::try_from(v.frame_id)
            .ok()
            .and_then(|f| gt.poses.get(&f))
        {
            v.pose_wc = c.inverse() * t;
        }
    }
    out
}

fn camera_drift(j: &ShapeJob, c: &Se3, gt: &GroundTruth) -> f64 {
    j.views
        .iter()
        .filter_map(|v| {
            let t = gt.poses.get(&u32::try_from(v.frame_id).ok()?)?;
            let est = c * v.pose_wc;
            Some((est.translation.vector - t.translation.vector).norm())
        })
        .fold(0.0, f64::max)
}

fn truncated(j: &ShapeJob) -> usize {
    j.views
        .iter()
        .filter(|v| {
            let (w, h) = (v.camera.width as f32, v.camera.height as f32);
            let b = v.bbox;
            b[0] <= 2.0 || b[1] <= 2.0 || b[2] >= w - 3.0 || b[3] >= h - 3.0
        })
        .count()
}

fn median(v: &mut [f64]) -> f64 {
    Summary::of(v).map_or(f64::NAN, |s| s.median)
}

/// The car an object follows: the `eval objects` match, else the largest IoU of its last
/// fit, else the nearest centre within 3 m.
fn follow(bx: &OrientedBox, gt: &GroundTruth) -> Option<usize> {
    let best = gt
        .objects
        .iter()
        .enumerate()
        .map(|(i, g)| (i, g.bbox.iou(bx)))
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    if best.1 > 0.0 {
        return Some(best.0);
    }
    gt.objects
        .iter()
        .enumerate()
        .map(|(i, g)| (i, g.bbox.center_distance(bx)))
        .filter(|(_, d)| *d < 3.0)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
}

/// Diagnoses a traced run: `refit` re-fits a job (None: no oracles).
pub fn diagnose_trace(
    sequence: &Path,
    config: &str,
    est: &crate::Estimates,
    trace: &JobTrace,
    gt: &GroundTruth,
    mut refit: Option<&mut dyn FnMut(&ShapeJob) -> ShapeResult>,
) -> DiagnoseReport {
    let report = evaluate(
        sequence.join("in-process"),
        est,
        gt,
        &EvalOptions::default(),
    );
    let matched: BTreeMap<u64, (i32, f64)> = report
        .objects
        .iter()
        .filter_map(|r| Some((r.estimate?, (r.truth?, r.iou?))))
        .collect();
    let index: BTreeMap<i32, usize> = gt
        .objects
        .iter()
        .enumerate()
        .map(|(i, g)| (g.id, i))
        .collect();
    let mut by_object: BTreeMap<u64, Vec<&(ShapeJob, ShapeResult)>> = BTreeMap::new();
    for t in trace {
        by_object.entry(t.0.object_id).or_default().push(t);
    }
    let labels = crate::truth::find_labels(sequence)
        .ok()
        .and_then(|p| nfslam_kitti::read_tracking_labels(&p).ok())
        .unwrap_or_default();
    let mut occlusion: BTreeMap<(i32, u32), i32> = BTreeMap::new();
    for l in &labels {
        occlusion.insert((l.track_id, l.frame), l.occluded);
    }
    let surfaces: BTreeMap<i32, SurfaceDistance> = gt
        .objects
        .iter()
        .filter_map(|g| Some((g.id, SurfaceDistance::new(&gt_world_mesh(g)?))))
        .collect();
    let mut objects = Vec::new();
    for (id, jobs) in &by_object {
        let (first, last) = (jobs[0], jobs[jobs.len() - 1]);
        let Some(c_last) = correction(&last.0, gt) else {
            continue;
        };
        let c_first = correction(&first.0, gt).unwrap_or(c_last);
        let last_fit = if last.1.status.usable() {
            result_box(&c_last, &last.1)
        } else {
            init_box(&c_last, &last.0)
        };
        let gi = match matched.get(id) {
            Some((t, _)) => index.get(t).copied(),
            None => follow(&last_fit, gt),
        };
        let Some(gi) = gi else {
            continue;
        };
        let g = &gt.objects[gi];
        let iou_fit = |j: &ShapeJob, r: &ShapeResult| {
            correction(j, gt).map_or(0.0, |c| result_box(&c, r).iou(&g.bbox))
        };
        let iou_best_fit = jobs
            .iter()
            .filter(|(_, r)| r.status.usable())
            .map(|(j, r)| iou_fit(j, r))
            .fold(0.0, f64::max);
        let (mut o_init, mut o_cams, mut o_both, mut flip) = (None, None, None, None);
        if let Some(f) = refit.as_mut() {
            let (pose, dims) = true_init(&c_last, g);
            let mut j1 = last.0.clone();
            j1.init_pose = pose;
            j1.dimensions = dims;
            j1.init_code.clear();
            let score = |j: &ShapeJob, r: &ShapeResult| {
                if r.status.usable() {
                    result_box(&c_last, r).iou(&g.bbox)
                } else {
                    init_box(&c_last, j).iou(&g.bbox)
                }
            };
            o_init = Some(score(&j1, &f(&j1)));
            let j2 = true_cameras(&last.0, &c_last, gt);
            o_cams = Some(score(&j2, &f(&j2)));
            let mut j3 = true_cameras(&j1, &c_last, gt);
            j3.init_pose = pose;
            o_both = Some(score(&j3, &f(&j3)));
            // The first job from the other heading: does the fit's cost pick the right one?
            let mut jf = first.0.clone();
            jf.init_pose = nfslam_objects::worker::turned_round(&jf.init_pose);
            let rf = f(&jf);
            if rf.status.usable() && first.1.status.usable() {
                let yaw_of =
                    |r: &ShapeResult| result_box(&c_first, r).yaw_error(&g.bbox).to_degrees();
                flip = Some(FlipTrial {
                    yaw_error_deg: yaw_of(&first.1),
                    flipped_yaw_error_deg: yaw_of(&rf),
                    cost: first.1.final_cost,
                    flipped_cost: rf.final_cost,
                    iou: result_box(&c_first, &first.1).iou(&g.bbox),
                    flipped_iou: result_box(&c_first, &rf).iou(&g.bbox),
                });
            }
        }
        let j = &last.0;
        let init0 = init_box(&c_first, &first.0);
        let newest = j.views.last().map(|v| v.frame_id).unwrap_or(0);
        let cam = gt
            .poses
            .get(&(newest as u32))
            .map(|t| t.translation.vector)
            .unwrap_or_default();
        let centre = Vector3::new(g.bbox.center[0], g.bbox.center[1], g.bbox.center[2]);
        // The last job's points in the world frame of the ground truth.
        let points: Vec<[f64; 3]> = j
            .points
            .iter()
            .map(|p| {
                let q = c_last * Point3::from(*p);
                [q.x, q.y, q.z]
            })
            .collect();
        let on_surface = surfaces.get(&g.id).map_or(f64::NAN, |s| {
            let near = points.iter().filter(|q| s.sq_distance(**q) < 0.09).count();
            near as f64 / points.len().max(1) as f64
        });
        let mut px: Vec<f64> = j
            .views
            .iter()
            .map(|v| v.mask.as_ref().map_or(0.0, |m| m.area() as f64))
            .collect();
        objects.push(ObjectDiagnosis {
            object: *id,
            truth: Some(g.id),
            matched: matched.contains_key(id),
            group: Some(g.source.group().into()),
            in_range: g.in_range,
            jobs: jobs.len(),
            unusable: jobs.iter().filter(|(_, r)| !r.status.usable()).count(),
            views: j.views.len(),
            distance_m: (cam - centre).norm(),
            points: j.points.len(),
            points_on_surface: on_surface,
            depths: j.views.iter().map(|v| v.depths.len()).sum(),
            mask_pixels: median(&mut px),
            truncated_views: truncated(j),
            max_occlusion: j
                .views
                .iter()
                .filter_map(|v| occlusion.get(&(g.id, v.frame_id as u32)).copied())
                .max()
                .unwrap_or(-1),
            camera_drift_m: camera_drift(j, &c_last, gt),
            iou_first_init: init0.iou(&g.bbox),
            init_center_error_m: init0.center_distance(&g.bbox),
            init_yaw_error_deg: init0.yaw_error(&g.bbox).to_degrees(),
            init_volume_ratio: init0.volume() / g.bbox.volume(),
            iou_last_init: init_box(&c_last, &last.0).iou(&g.bbox),
            iou_last_fit: last_fit.iou(&g.bbox),
            iou_best_fit,
            iou_final: matched.get(id).map(|m| m.1),
            iou_oracle_init: o_init,
            iou_oracle_cameras: o_cams,
            iou_oracle_both: o_both,
            flip,
            center_error_m: last_fit.center_distance(&g.bbox),
            yaw_error_deg: last_fit.yaw_error(&g.bbox).to_degrees(),
            volume_ratio: last_fit.volume() / g.bbox.volume(),
            init_size_ratio: size_ratio(&init0, &g.bbox),
            size_ratio: size_ratio(&last_fit, &g.bbox),
            points_outside: points_outside(&points, &g.bbox),
        });
    }
    let centres: Vec<[f64; 3]> = report
        .objects
        .iter()
        .filter_map(|r| r.estimated_box.map(|b| b.center))
        .collect();
    let missed = report
        .objects
        .iter()
        .filter(|r| r.estimate.is_none() && r.in_range)
        .filter_map(|r| {
            let g = &gt.objects[*index.get(&r.truth?)?];
            let c = g.bbox.center;
            let nearest = centres
                .iter()
                .map(|e| {
                    ((e[0] - c[0]).powi(2) + (e[1] - c[1]).powi(2) + (e[2] - c[2]).powi(2)).sqrt()
                })
                .min_by(f64::total_cmp);
            Some(MissedCar {
                truth: g.id,
                group: g.source.group().into(),
                min_distance_m: g.min_distance,
                nearest_object_m: nearest,
            })
        })
        .collect();
    DiagnoseReport {
        sequence: sequence.to_path_buf(),
        config: config.into(),
        objects,
        missed,
        unmatched_estimates: report.unmatched_estimates,
    }
}

/// Runs the pipeline on a sequence and diagnoses it.
pub fn diagnose(a: &DiagnoseArgs) -> anyhow::Result<DiagnoseReport> {
    let (est, trace) = run_in_process_traced(&a.sequence, &a.config, !a.single_heading)?;
    let gt = GroundTruth::load(&a.sequence, &TruthOptions::default(), None)
        .with_context(|| format!("ground truth {}", a.sequence.display()))?;
    let mut worker = crate::inprocess::SequenceWorker::new(&a.sequence, &a.config)?;
    // Oracle and heading trials fit from the heading they are given.
    worker.set_both_headings(false);
    let mut f = |j: &ShapeJob| worker.run(j);
    Ok(diagnose_trace(
        &a.sequence,
        &a.config,
        &est,
        &trace,
        &gt,
        (!a.no_oracles).then_some(&mut f as &mut dyn FnMut(&ShapeJob) -> ShapeResult),
    ))
}

fn mean_of(v: impl Iterator<Item = f64>) -> String {
    let v: Vec<f64> = v.filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return "-".into();
    }
    format!("{:.3}", v.iter().sum::<f64>() / v.len() as f64)
}

impl DiagnoseReport {
    /// Human-readable report: per object, then the means of the chain per group and by the
    /// data's conditions.
    pub fn to_text(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{} ({}): {} objects followed, {} missed in range, {} estimates unmatched",
            self.sequence.display(),
            self.config,
            self.objects.len(),
            self.missed.len(),
            self.unmatched_estimates
        );
        let _ = writeln!(
            s,
            "{:>4} {:>4} {:<10} {:>3} {:>4} {:>5} {:>4} {:>5} {:>5} {:>4} {:>3} {:>5} | {:>5} {:>5} {:>5} | {:>5} {:>5} {:>5} {:>5} {:>5} | {:>5} {:>5} {:>5} | {:>5} {:>5} {:>5}",
            "obj",
            "gt",
            "group",
            "rng",
            "jobs",
            "dist",
            "pts",
            "onsf",
            "mask",
            "trnc",
            "occ",
            "drift",
            "ctr0",
            "yaw0",
            "vol0",
            "init0",
            "initL",
            "fitL",
            "best",
            "final",
            "o-ini",
            "o-cam",
            "o-both",
            "ctr",
            "yaw",
            "vol"
        );
        let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.3}"));
        for o in &self.objects {
            let _ = writeln!(
                s,
                "{:>4} {:>4} {:<10} {:>3} {:>4} {:>5.1} {:>4} {:>5.2} {:>5.0} {:>4} {:>3} {:>5.2} | {:>5.2} {:>5.1} {:>5.2} | {:>5.3} {:>5.3} {:>5.3} {:>5.3} {:>5} | {:>5} {:>5} {:>5} | {:>5.2} {:>5.1} {:>5.2}",
                o.object,
                o.truth.map_or("-".into(), |t| t.to_string()),
                o.group.as_deref().unwrap_or("-"),
                if o.in_range { "y" } else { "n" },
                o.jobs,
                o.distance_m,
                o.points,
                o.points_on_surface,
                o.mask_pixels,
                o.truncated_views,
                o.max_occlusion,
                o.camera_drift_m,
                o.init_center_error_m,
                o.init_yaw_error_deg,
                o.init_volume_ratio,
                o.iou_first_init,
                o.iou_last_init,
                o.iou_last_fit,
                o.iou_best_fit,
                f(o.iou_final),
                f(o.iou_oracle_init),
                f(o.iou_oracle_cameras),
                f(o.iou_oracle_both),
                o.center_error_m,
                o.yaw_error_deg,
                o.volume_ratio,
            );
        }
        for m in &self.missed {
            let _ = writeln!(
                s,
                "missed car {} ({}), nearest view {:.1} m, nearest object {}",
                m.truth,
                m.group,
                m.min_distance_m,
                m.nearest_object_m
                    .map_or("none".into(), |d| format!("{d:.1} m"))
            );
        }
        s.push_str(&chain_table(&self.objects));
        s.push_str(&flip_summary(&self.objects));
        s
    }
}

/// Means of the chain over the matched objects, per group and by condition.
pub fn chain_table(objects: &[ObjectDiagnosis]) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\n| subset | n | first init | last init | last fit | best fit | final (eval) | oracle init | oracle cameras | oracle both |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    );
    type Pred = Box<dyn Fn(&ObjectDiagnosis) -> bool>;
    let subsets: Vec<(&str, Pred)> = vec![
        ("all matched", Box::new(|_| true)),
        (
            "procedural",
            Box::new(|o| o.group.as_deref() == Some("procedural")),
        ),
        (
            "real CAD",
            Box::new(|o| o.group.as_deref() == Some("real_mesh")),
        ),
        ("in range", Box::new(|o| o.in_range)),
        ("out of range", Box::new(|o| !o.in_range)),
        ("newest view < 15 m", Box::new(|o| o.distance_m < 15.0)),
        (
            "newest view 15-25 m",
            Box::new(|o| (15.0..25.0).contains(&o.distance_m)),
        ),
        ("newest view >= 25 m", Box::new(|o| o.distance_m >= 25.0)),
        ("a truncated view", Box::new(|o| o.truncated_views > 0)),
        ("no truncated view", Box::new(|o| o.truncated_views == 0)),
        ("occluded (level >= 1)", Box::new(|o| o.max_occlusion >= 1)),
        ("not occluded", Box::new(|o| o.max_occlusion == 0)),
        ("views < 3", Box::new(|o| o.views < 3)),
        ("views >= 3", Box::new(|o| o.views >= 3)),
    ];
    for (name, p) in subsets {
        let sel: Vec<&ObjectDiagnosis> = objects.iter().filter(|o| o.matched && p(o)).collect();
        if sel.is_empty() {
            continue;
        }
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            sel.len(),
            mean_of(sel.iter().map(|o| o.iou_first_init)),
            mean_of(sel.iter().map(|o| o.iou_last_init)),
            mean_of(sel.iter().map(|o| o.iou_last_fit)),
            mean_of(sel.iter().map(|o| o.iou_best_fit)),
            mean_of(sel.iter().filter_map(|o| o.iou_final)),
            mean_of(sel.iter().filter_map(|o| o.iou_oracle_init)),
            mean_of(sel.iter().filter_map(|o| o.iou_oracle_cameras)),
            mean_of(sel.iter().filter_map(|o| o.iou_oracle_both)),
        );
    }
    s
}

/// How often the lower final cost of the two headings picks the right one.
pub fn flip_summary(objects: &[ObjectDiagnosis]) -> String {
    let trials: Vec<&FlipTrial> = objects.iter().filter_map(|o| o.flip.as_ref()).collect();
    if trials.is_empty() {
        return String::new();
    }
    let wrong = trials.iter().filter(|t| t.yaw_error_deg > 90.0).count();
    let picked_right = trials
        .iter()
        .filter(|t| {
            let pick_flip = t.flipped_cost < t.cost;
            let flip_right = t.flipped_yaw_error_deg < 90.0;
            let orig_right = t.yaw_error_deg < 90.0;
            if pick_flip { flip_right } else { orig_right }
        })
        .count();
    let best_iou: Vec<f64> = trials
        .iter()
        .map(|t| {
            if t.flipped_cost < t.cost {
                t.flipped_iou
            } else {
                t.iou
            }
        })
        .collect();
    format!(
        "\nheading: first fits facing the wrong way {wrong} of {}; the lower cost of both headings faces the right way in {picked_right} of {}; first-fit IoU mean {} as issued, {} with the lower-cost heading\n",
        trials.len(),
        trials.len(),
        mean_of(trials.iter().map(|t| t.iou)),
        mean_of(best_iou.into_iter()),
    )
}

/// Runs `nfslam eval diagnose`.
pub fn run(a: DiagnoseArgs) -> anyhow::Result<()> {
    let r = diagnose(&a)?;
    let json = serde_json::to_string_pretty(&r)?;
    if let Some(p) = &a.out {
        std::fs::write(p, &json).with_context(|| p.display().to_string())?;
    }
    if a.json {
        println!("{json}");
    } else {
        print!("{}", r.to_text());
    }
    Ok(())
}
