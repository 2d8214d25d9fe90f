//! `nfslam eval objects`: the estimated object map of a recording against the ground truth.
//!
//! For every estimated object (not Removed): its box is the tight box of its reconstructed mesh
//! in the object frame (the paper's "estimated 3D bounding box"), or the map's box while it has
//! no mesh. The estimate is brought into the ground-truth world either directly
//! ([`FrameMode::World`]) or through the camera of a reference keyframe
//! ([`FrameMode::Camera`], the default): `C = T_gt_world_cam(f) * T_est_world_cam(f)^-1` with
//! `f` the observing keyframe nearest to the object. That measures the object relative to the
//! camera that saw it, as the paper's Tables III/IV do per frame, so trajectory drift (which
//! `nfslam eval traj` measures) does not count twice. Estimates are matched one to one to the
//! ground-truth vehicles on 3D IoU ([`nfslam_eval::objects::match_boxes`]); per matched object
//! it reports the 3D IoU, d_UCD x 100 (ground-truth lidar points in the ground-truth box to the
//! reconstructed surface), d_CD x 100 against the ground-truth mesh (sim), the centre distance
//! and the yaw difference. Statistics (median / mean / std) are over matched objects with a
//! mesh, per group of ground truth (all, procedural, real CAD meshes).

use std::collections::BTreeMap;
use std::path::PathBuf;

use nalgebra::{Point3, Vector3};
use nfslam_eval::objects::{
    OrientedBox, Summary, bidirectional_chamfer, match_boxes, unidirectional_chamfer,
};
use nfslam_geometry::Se3;
use nfslam_mesh::{Mesh, SurfaceDistance};
use serde::Serialize;

use crate::estimates::{EstObject, Estimates};
use crate::truth::{GroundTruth, GtObject, box_of};

/// In which frame estimates are compared with the ground truth.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum FrameMode {
    /// Through the camera of the nearest observing keyframe (drift-free object accuracy).
    Camera,
    /// The estimated world frame taken as the ground-truth world (includes trajectory drift).
    World,
}

/// Evaluation settings.
#[derive(Clone, Debug, Serialize)]
pub struct EvalOptions {
    /// IoU a match needs.
    pub iou_threshold: f64,
    /// Comparison frame.
    pub frame: FrameMode,
    /// Surface samples per mesh for d_CD.
    pub chamfer_samples: usize,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            iou_threshold: nfslam_eval::objects::DEFAULT_IOU_THRESHOLD,
            frame: FrameMode::Camera,
            chamfer_samples: 10_000,
        }
    }
}

/// One row of the report: a matched pair, a missed vehicle or an estimate without a match.
#[derive(Clone, Debug, Serialize)]
pub struct ObjectRow {
    /// Estimated object id.
    pub estimate: Option<u64>,
    /// Ground-truth track id.
    pub truth: Option<i32>,
    /// Ground-truth group (`procedural`, `real_mesh`, `unknown`).
    pub group: Option<String>,
    /// CAD mesh name of a real-mesh car.
    pub mesh_name: Option<String>,
    /// Whether the ground-truth vehicle counts as in range.
    pub in_range: bool,
    /// Whether the estimate has a reconstructed mesh.
    pub fitted: bool,
    /// 3D IoU of the matched pair.
    pub iou: Option<f64>,
    /// d_UCD x 100 (m^2 x 100).
    pub chamfer_uni_x100: Option<f64>,
    /// d_CD x 100 against the ground-truth mesh (m^2 x 100).
    pub chamfer_bi_x100: Option<f64>,
    /// Distance between the box centres, metres.
    pub center_error_m: Option<f64>,
    /// Yaw difference in [0, 180], degrees.
    pub yaw_error_deg: Option<f64>,
    /// Ground-truth lidar points used for d_UCD.
    pub lidar_points: usize,
    /// Frame of the reference keyframe (camera mode).
    pub reference_frame: Option<u64>,
    /// Estimated box in the ground-truth world.
    pub estimated_box: Option<OrientedBox>,
    /// Ground-truth box.
    pub truth_box: Option<OrientedBox>,
}

/// Statistics of one group of ground-truth vehicles.
#[derive(Clone, Debug, Default, Serialize)]
pub struct GroupReport {
    /// Ground-truth vehicles in range.
    pub gt_in_range: usize,
    /// In-range vehicles matched by an estimate.
    pub matched: usize,
    /// In-range vehicles without a match.
    pub missed: usize,
    /// Matches to vehicles outside the range (still evaluated).
    pub matched_out_of_range: usize,
    /// Matches whose estimate has no mesh (not in the statistics).
    pub matched_unfitted: usize,
    /// 3D IoU over matched objects with a mesh.
    pub iou: Option<Summary>,
    /// d_UCD x 100.
    pub chamfer_uni_x100: Option<Summary>,
    /// d_CD x 100 against the ground-truth mesh.
    pub chamfer_bi_x100: Option<Summary>,
    /// Centre distance, metres.
    pub center_error_m: Option<Summary>,
    /// Yaw difference, degrees.
    pub yaw_error_deg: Option<Summary>,
}

/// The whole report of `nfslam eval objects`.
#[derive(Clone, Debug, Serialize)]
pub struct ObjectsReport {
    /// The recording.
    pub recording: PathBuf,
    /// The ground-truth directory.
    pub gt: PathBuf,
    /// Settings.
    pub options: EvalOptions,
    /// Whether the ground-truth camera poses came from `poses.txt` (false: the recording's).
    pub gt_poses_from_dir: bool,
    /// Whether ground-truth lidar was available.
    pub gt_lidar: bool,
    /// Ground-truth vehicles labelled in the sequence.
    pub gt_vehicles: usize,
    /// Estimated objects (not Removed) at the end of the run.
    pub estimates: usize,
    /// Of those, with a reconstructed mesh.
    pub estimates_fitted: usize,
    /// Estimates without a match.
    pub unmatched_estimates: usize,
    /// Objects removed during the run.
    pub removed: usize,
    /// Per group: `all`, then `procedural`, `real_mesh`, `unknown` when present.
    pub groups: BTreeMap<String, GroupReport>,
    /// Per object: matches (by estimate id), then missed vehicles, then unmatched estimates.
    pub objects: Vec<ObjectRow>,
}

/// An estimate placed in the ground-truth world.
struct Placed {
    bbox: OrientedBox,
    /// Mesh in the ground-truth world (empty when unfitted).
    world_mesh: Mesh,
    reference_frame: Option<u64>,
}

/// Box of an estimate in its object frame: the mesh's tight box, or the map's box.
fn object_frame_box(o: &EstObject) -> (Vector3<f64>, [f64; 3]) {
    if o.mesh.vertices.is_empty() {
        return (Vector3::zeros(), o.dimensions);
    }
    let (lo, hi) = o.mesh.bounds();
    (
        Vector3::new(
            0.5 * (lo[0] + hi[0]),
            0.5 * (lo[1] + hi[1]),
            0.5 * (lo[2] + hi[2]),
        ),
        [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]],
    )
}

/// The correction `C` that maps the estimated world into the ground-truth world, and the
/// reference frame it came from.
fn correction(
    o: &EstObject,
    est: &Estimates,
    gt: &GroundTruth,
    mode: FrameMode,
) -> (Se3, Option<u64>) {
    if mode == FrameMode::World {
        return (Se3::identity(), None);
    }
    let centre = o.pose.translation.vector;
    // Candidate cameras: the observing keyframes, else every keyframe, else every frame.
    let mut cands: Vec<(u64, Se3)> = o
        .observations
        .iter()
        .filter_map(|k| est.keyframes.get(k).copied())
        .collect();
    if cands.is_empty() {
        cands = est.keyframes.values().copied().collect();
    }
    if cands.is_empty() {
        cands = est.camera_poses.iter().map(|(f, p)| (*f, *p)).collect();
    }
    let score = |(_, t): &(u64, Se3)| {
        let c = t.inverse() * Point3::from(centre);
        // Cameras that have the object in front of them first, then the nearest.
        (c.z <= 0.0, c.coords.norm())
    };
    let best = cands
        .iter()
        .filter(|(f, _)| u32::try_from(*f).is_ok_and(|f| gt.poses.contains_key(&f)))
        .min_by(|a, b| {
            let (sa, sb) = (score(a), score(b));
            sa.0.cmp(&sb.0)
                .then(sa.1.total_cmp(&sb.1))
                .then(a.0.cmp(&b.0))
        });
    match best {
        Some((f, t_est)) => (gt.poses[&(*f as u32)] * t_est.inverse(), Some(*f)),
        None => (Se3::identity(), None),
    }
}

fn place(o: &EstObject, est: &Estimates, gt: &GroundTruth, mode: FrameMode) -> Placed {
    let (c, reference_frame) = correction(o, est, gt, mode);
    let pose = c * o.pose;
    let (offset, dims) = object_frame_box(o);
    let centre = pose * Point3::from(offset);
    let box_pose = Se3::from_parts(centre.coords.into(), pose.rotation);
    let world_mesh = Mesh {
        vertices: o
            .mesh
            .vertices
            .iter()
            .map(|v| {
                let p = pose * Point3::new(v[0], v[1], v[2]);
                [p.x, p.y, p.z]
            })
            .collect(),
        normals: Vec::new(),
        triangles: o.mesh.triangles.clone(),
    };
    Placed {
        bbox: box_of(&box_pose, dims),
        world_mesh,
        reference_frame,
    }
}

/// The reconstructed meshes of the estimates in the ground-truth world (as the evaluation
/// places them), by object id; unfitted objects have empty meshes.
pub fn placed_meshes(est: &Estimates, gt: &GroundTruth, opts: &EvalOptions) -> Vec<(u64, Mesh)> {
    est.objects
        .iter()
        .map(|o| (o.id, place(o, est, gt, opts.frame).world_mesh))
        .collect()
}

/// The ground-truth mesh of a vehicle in the world (sim only).
pub fn gt_world_mesh(g: &GtObject) -> Option<Mesh> {
    let m = g.mesh.as_ref()?;
    Some(Mesh {
        vertices: m
            .vertices
            .iter()
            .map(|v| {
                let p = g.pose * Point3::new(v[0], v[1], v[2]);
                [p.x, p.y, p.z]
            })
            .collect(),
        normals: Vec::new(),
        triangles: m.triangles.clone(),
    })
}

fn mesh_name(g: &GtObject) -> Option<String> {
    match &g.source {
        crate::truth::Source::RealMesh(n) => Some(n.clone()),
        _ => None,
    }
}

/// Evaluates the estimates of a recording against the ground truth.
pub fn evaluate(
    recording: PathBuf,
    est: &Estimates,
    gt: &GroundTruth,
    opts: &EvalOptions,
) -> ObjectsReport {
    let placed: Vec<Placed> = est
        .objects
        .iter()
        .map(|o| place(o, est, gt, opts.frame))
        .collect();
    let est_boxes: Vec<OrientedBox> = placed.iter().map(|p| p.bbox).collect();
    let gt_boxes: Vec<OrientedBox> = gt.objects.iter().map(|g| g.bbox).collect();
    let m = match_boxes(&est_boxes, &gt_boxes, opts.iou_threshold);
    let mut rows = Vec::new();
    for mm in &m.matches {
        let (o, p, g) = (
            &est.objects[mm.estimate],
            &placed[mm.estimate],
            &gt.objects[mm.truth],
        );
        let fitted = !o.mesh.triangles.is_empty();
        let (uni, bi) = if fitted {
            let surface = SurfaceDistance::new(&p.world_mesh);
            let uni = unidirectional_chamfer(&g.lidar, &surface);
            let bi = gt_world_mesh(g).and_then(|gm| {
                bidirectional_chamfer(&p.world_mesh, &gm, opts.chamfer_samples, o.id)
            });
            (uni, bi)
        } else {
            (None, None)
        };
        rows.push(ObjectRow {
            estimate: Some(o.id),
            truth: Some(g.id),
            group: Some(g.source.group().into()),
            mesh_name: mesh_name(g),
            in_range: g.in_range,
            fitted,
            iou: Some(mm.iou),
            chamfer_uni_x100: uni.map(|v| 100.0 * v),
            chamfer_bi_x100: bi.map(|v| 100.0 * v),
            center_error_m: Some(p.bbox.center_distance(&g.bbox)),
            yaw_error_deg: Some(p.bbox.yaw_error(&g.bbox).to_degrees()),
            lidar_points: g.lidar.len(),
            reference_frame: p.reference_frame,
            estimated_box: Some(p.bbox),
            truth_box: Some(g.bbox),
        });
    }
    for &t in &m.unmatched_truth {
        let g = &gt.objects[t];
        rows.push(ObjectRow {
            estimate: None,
            truth: Some(g.id),
            group: Some(g.source.group().into()),
            mesh_name: mesh_name(g),
            in_range: g.in_range,
            fitted: false,
            iou: None,
            chamfer_uni_x100: None,
            chamfer_bi_x100: None,
            center_error_m: None,
            yaw_error_deg: None,
            lidar_points: g.lidar.len(),
            reference_frame: None,
            estimated_box: None,
            truth_box: Some(g.bbox),
        });
    }
    for &e in &m.unmatched_estimates {
        let (o, p) = (&est.objects[e], &placed[e]);
        rows.push(ObjectRow {
            estimate: Some(o.id),
            truth: None,
            group: None,
            mesh_name: None,
            in_range: false,
            fitted: !o.mesh.triangles.is_empty(),
            iou: None,
            chamfer_uni_x100: None,
            chamfer_bi_x100: None,
            center_error_m: None,
            yaw_error_deg: None,
            lidar_points: 0,
            reference_frame: p.reference_frame,
            estimated_box: Some(p.bbox),
            truth_box: None,
        });
    }
    let mut groups: BTreeMap<String, GroupReport> = BTreeMap::new();
    let mut names: Vec<&str> = vec!["all"];
    for g in &gt.objects {
        if !names.contains(&g.source.group()) {
            names.push(g.source.group());
        }
    }
    for name in names {
        let sel = |r: &&ObjectRow| {
            r.truth.is_some() && (name == "all" || r.group.as_deref() == Some(name))
        };
        let rs: Vec<&ObjectRow> = rows.iter().filter(sel).collect();
        let stat = |f: &dyn Fn(&ObjectRow) -> Option<f64>| {
            let v: Vec<f64> = rs
                .iter()
                .filter(|r| r.estimate.is_some() && r.fitted)
                .filter_map(|r| f(r))
                .collect();
            Summary::of(&v)
        };
        groups.insert(
            name.to_string(),
            GroupReport {
                gt_in_range: rs.iter().filter(|r| r.in_range).count(),
                matched: rs
                    .iter()
                    .filter(|r| r.in_range && r.estimate.is_some())
                    .count(),
                missed: rs
                    .iter()
                    .filter(|r| r.in_range && r.estimate.is_none())
                    .count(),
                matched_out_of_range: rs
                    .iter()
                    .filter(|r| !r.in_range && r.estimate.is_some())
                    .count(),
                matched_unfitted: rs
                    .iter()
                    .filter(|r| r.estimate.is_some() && !r.fitted)
                    .count(),
                iou: stat(&|r| r.iou),
                chamfer_uni_x100: stat(&|r| r.chamfer_uni_x100),
                chamfer_bi_x100: stat(&|r| r.chamfer_bi_x100),
                center_error_m: stat(&|r| r.center_error_m),
                yaw_error_deg: stat(&|r| r.yaw_error_deg),
            },
        );
    }
    ObjectsReport {
        recording,
        gt: gt.dir.clone(),
        options: opts.clone(),
        gt_poses_from_dir: gt.poses_from_dir,
        gt_lidar: gt.lidar,
        gt_vehicles: gt.objects.len(),
        estimates: est.objects.len(),
        estimates_fitted: est
            .objects
            .iter()
            .filter(|o| !o.mesh.triangles.is_empty())
            .count(),
        unmatched_estimates: m.unmatched_estimates.len(),
        removed: est.removed,
        groups,
        objects: rows,
    }
}

fn fmt_summary(s: &Option<Summary>, digits: usize) -> String {
    match s {
        Some(s) => format!(
            "{:.d$} / {:.d$} / {:.d$}",
            s.median,
            s.mean,
            s.std,
            d = digits
        ),
        None => "-".into(),
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

impl ObjectsReport {
    /// Human-readable report.
    pub fn to_text(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{} vs {} ({} frame, IoU threshold {})",
            self.recording.display(),
            self.gt.display(),
            match self.options.frame {
                FrameMode::Camera => "camera",
                FrameMode::World => "world",
            },
            self.options.iou_threshold
        );
        let _ = writeln!(
            s,
            "ground truth: {} vehicles{}{}",
            self.gt_vehicles,
            if self.gt_lidar { "" } else { ", no lidar" },
            if self.gt_poses_from_dir {
                ""
            } else {
                ", placed with the recording's camera poses (no poses.txt)"
            }
        );
        let _ = writeln!(
            s,
            "estimates: {} objects ({} with a mesh), {} without a match, {} removed",
            self.estimates, self.estimates_fitted, self.unmatched_estimates, self.removed
        );
        let _ = writeln!(
            s,
            "{:<11} {:>8} {:>7} {:>6} {:>9}  {:<24} {:<24} {:<24} {:<20} {:<20}",
            "group",
            "in range",
            "matched",
            "missed",
            "no mesh",
            "3D IoU med/mean/std",
            "d_UCD x100",
            "d_CD x100",
            "centre err m",
            "yaw err deg"
        );
        for (name, g) in &self.groups {
            let _ = writeln!(
                s,
                "{:<11} {:>8} {:>7} {:>6} {:>9}  {:<24} {:<24} {:<24} {:<20} {:<20}",
                name,
                g.gt_in_range,
                g.matched,
                g.missed,
                g.matched_unfitted,
                fmt_summary(&g.iou, 4),
                fmt_summary(&g.chamfer_uni_x100, 4),
                fmt_summary(&g.chamfer_bi_x100, 4),
                fmt_summary(&g.center_error_m, 3),
                fmt_summary(&g.yaw_error_deg, 2),
            );
        }
        let _ = writeln!(
            s,
            "\n{:>8} {:>6} {:<11} {:>5} {:>7} {:>10} {:>10} {:>8} {:>8} {:>7}",
            "estimate",
            "truth",
            "group",
            "range",
            "IoU",
            "d_UCD x100",
            "d_CD x100",
            "centre",
            "yaw",
            "lidar"
        );
        for r in &self.objects {
            let _ = writeln!(
                s,
                "{:>8} {:>6} {:<11} {:>5} {:>7} {:>10} {:>10} {:>8} {:>8} {:>7}",
                r.estimate.map_or("-".into(), |e| e.to_string()),
                r.truth.map_or("-".into(), |t| t.to_string()),
                r.group.as_deref().unwrap_or("-"),
                if r.in_range { "yes" } else { "no" },
                opt(r.iou, 4),
                opt(r.chamfer_uni_x100, 4),
                opt(r.chamfer_bi_x100, 4),
                opt(r.center_error_m, 3),
                opt(r.yaw_error_deg, 1),
                r.lidar_points,
            );
        }
        s
    }
}
