//! Ground-truth vehicles of a sequence: boxes, lidar points inside them, meshes (sim).
//!
//! Reads any KITTI-layout directory:
//! - tracking labels (`label_02` format): `labels.txt` (what `nfslam sim` writes), `label_02.txt`,
//!   or the only `.txt` file of `label_02/`;
//! - `poses.txt` (`T_world_camera` per frame; without it the caller passes the recording's
//!   camera poses), `calib.txt` with `Tr` (velodyne -> left camera) for the scans;
//! - `velodyne/NNNNNN.bin` scans (optional: without them there is no unidirectional chamfer);
//! - from `nfslam sim` also `objects/cars.json` (exact `T_world_object`, where each car comes
//!   from) and `objects/car_III.ply` (the ground-truth meshes in the object frame).
//!
//! A vehicle is one track id of the classes asked for (`Car`, `Van` by default). Its box is the
//! tight box of its mesh placed with the cars.json pose when there is one (the surface that was
//! rendered and scanned), else the label of its best view (least occluded, then nearest) placed
//! in the world with that frame's pose: the evaluator assumes parked cars, as the
//! object map does. Its lidar points are, for every labelled frame with a scan, the points inside
//! that frame's box expressed in the object frame and placed with the reference box, so a car
//! that moves between frames still collects a consistent point set. Points within
//! [`GROUND_MARGIN`] of the box bottom are left out: they are road returns under the car, not
//! the car.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use nalgebra::{Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
use nfslam_eval::objects::OrientedBox;
use nfslam_geometry::Se3;
use nfslam_kitti::{Calib, TrackingLabel};
use nfslam_mesh::Mesh;
use serde::Serialize;

/// Points closer than this to the bottom face of a ground-truth box are road returns (metres).
pub const GROUND_MARGIN: f64 = 0.05;

/// Where a ground-truth vehicle's shape comes from.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    /// The simulator's procedural vehicle family (what the shape model was trained on).
    Procedural,
    /// A real CAD mesh placed by `nfslam sim --car-meshes` (file name without extension).
    RealMesh(String),
    /// Not known (real KITTI labels).
    Unknown,
}

impl Source {
    /// Group name in reports: `procedural`, `real_mesh` or `unknown`.
    pub fn group(&self) -> &'static str {
        match self {
            Source::Procedural => "procedural",
            Source::RealMesh(_) => "real_mesh",
            Source::Unknown => "unknown",
        }
    }
}

/// One ground-truth vehicle.
#[derive(Clone, Debug)]
pub struct GtObject {
    /// Track id (the sim's car id).
    pub id: i32,
    /// KITTI type of the labels (`Car`, `Van`, ...).
    pub kind: String,
    /// Where its shape comes from.
    pub source: Source,
    /// `T_world_object` (rigid; origin at the box centre), ground-truth world.
    pub pose: Se3,
    /// Its box in the ground-truth world.
    pub bbox: OrientedBox,
    /// Ground-truth mesh in the object frame (sim only).
    pub mesh: Option<Mesh>,
    /// Lidar points inside the box, ground-truth world.
    pub lidar: Vec<[f64; 3]>,
    /// Labelled frames.
    pub frames: Vec<u32>,
    /// Smallest distance from a labelling camera to the box centre, metres.
    pub min_distance: f64,
    /// Whether it counts as a vehicle the system should have found (see [`RangeFilter`]).
    pub in_range: bool,
}

/// Which labelled vehicles the system is expected to find: seen at least once within
/// `max_distance` of the camera with a 2D box at least `min_height` pixels tall and occlusion at
/// most `max_occlusion` (KITTI's "moderate" difficulty uses 25 px and occlusion 1).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct RangeFilter {
    /// Metres from the camera to the box centre.
    pub max_distance: f64,
    /// Pixels of 2D box height.
    pub min_height: f64,
    /// KITTI occlusion level (0 visible, 1 partly, 2 largely occluded).
    pub max_occlusion: i32,
}

impl Default for RangeFilter {
    fn default() -> Self {
        RangeFilter {
            max_distance: 30.0,
            min_height: 25.0,
            max_occlusion: 1,
        }
    }
}

/// How to load the ground truth.
#[derive(Clone, Debug)]
pub struct TruthOptions {
    /// KITTI types that count as vehicles.
    pub classes: Vec<String>,
    /// The in-range filter.
    pub range: RangeFilter,
    /// At most this many lidar points per vehicle (evenly strided, deterministic).
    pub max_lidar_points: usize,
    /// Explicit label file (default: found in the directory).
    pub labels: Option<PathBuf>,
}

impl Default for TruthOptions {
    fn default() -> Self {
        TruthOptions {
            classes: vec!["Car".into(), "Van".into()],
            range: RangeFilter::default(),
            max_lidar_points: 20_000,
            labels: None,
        }
    }
}

/// The ground truth of one sequence.
#[derive(Clone, Debug)]
pub struct GroundTruth {
    /// The directory.
    pub dir: PathBuf,
    /// Vehicles by increasing track id.
    pub objects: Vec<GtObject>,
    /// `T_world_camera` per frame (ground truth, or the recording's when `poses.txt` is absent).
    pub poses: BTreeMap<u32, Se3>,
    /// Whether `poses` came from `poses.txt` (false: from the recording).
    pub poses_from_dir: bool,
    /// Whether velodyne scans were read.
    pub lidar: bool,
}

/// A car entry of the sim's `objects/cars.json` (fields this evaluator needs).
#[derive(Clone, Debug, serde::Deserialize)]
struct CarJson {
    id: i32,
    t_world_object: [f64; 12],
    half_extents: [f64; 3],
    /// `procedural` (default) or `mesh:<name>` (`nfslam sim --car-meshes`).
    #[serde(default)]
    source: Option<String>,
}

/// Label file of a directory: `labels.txt`, `label_02.txt` or the one file of `label_02/`.
pub fn find_labels(dir: &Path) -> anyhow::Result<PathBuf> {
    for name in ["labels.txt", "label_02.txt"] {
        let p = dir.join(name);
        if p.is_file() {
            return Ok(p);
        }
    }
    let d = dir.join("label_02");
    if d.is_dir() {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&d)
            .with_context(|| d.display().to_string())?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "txt"))
            .collect();
        files.sort();
        match files.len() {
            1 => return Ok(files.remove(0)),
            0 => {}
            n => bail!(
                "{}: {n} label files; pass the sequence's file with --labels",
                d.display()
            ),
        }
    }
    bail!(
        "{}: no tracking labels (labels.txt, label_02.txt or label_02/SSSS.txt)",
        dir.display()
    )
}

/// Box centre and rotation of a label in its camera frame.
pub fn label_pose(l: &TrackingLabel) -> Se3 {
    let h = l.dimensions[0];
    let c = Vector3::new(l.location[0], l.location[1] - 0.5 * h, l.location[2]);
    let rot = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), l.rotation_y);
    Se3::from_parts(Translation3::from(c), rot)
}

/// (length, height, width) of a label.
pub fn label_dimensions(l: &TrackingLabel) -> [f64; 3] {
    [l.dimensions[2], l.dimensions[0], l.dimensions[1]]
}

/// Upright box of a rigid object pose and dimensions.
pub fn box_of(pose: &Se3, dimensions: [f64; 3]) -> OrientedBox {
    let r: Matrix3<f64> = pose.rotation.to_rotation_matrix().into_inner();
    OrientedBox::from_rotation(pose.translation.vector, &r, dimensions)
}

fn inside_local(q: &Vector3<f64>, dims: [f64; 3]) -> bool {
    let [l, h, w] = dims;
    q.x.abs() <= 0.5 * l
        && q.z.abs() <= 0.5 * w
        && q.y >= -0.5 * h
        && q.y <= 0.5 * h - GROUND_MARGIN
}

fn stride(points: Vec<[f64; 3]>, max: usize) -> Vec<[f64; 3]> {
    if points.len() <= max || max == 0 {
        return points;
    }
    let n = points.len();
    (0..max).map(|i| points[i * n / max]).collect()
}

impl GroundTruth {
    /// Loads the ground truth of `dir`. `fallback_poses` (the recording's camera poses by
    /// frame) are used when the directory has no `poses.txt`.
    pub fn load(
        dir: &Path,
        opts: &TruthOptions,
        fallback_poses: Option<&BTreeMap<u32, Se3>>,
    ) -> anyhow::Result<GroundTruth> {
        if !dir.is_dir() {
            bail!("{}: not a directory", dir.display());
        }
        let labels_path = match &opts.labels {
            Some(p) => p.clone(),
            None => find_labels(dir)?,
        };
        let labels = nfslam_kitti::read_tracking_labels(&labels_path)?;
        let poses_path = dir.join("poses.txt");
        let (poses, poses_from_dir) = if poses_path.is_file() {
            let p = nfslam_kitti::read_poses(&poses_path)?;
            (
                p.into_iter()
                    .enumerate()
                    .map(|(i, p)| (i as u32, p))
                    .collect::<BTreeMap<_, _>>(),
                true,
            )
        } else if let Some(f) = fallback_poses {
            (f.clone(), false)
        } else {
            bail!(
                "{}: no poses.txt and no camera poses to place the labels in the world",
                dir.display()
            );
        };
        // Tracks of the chosen classes.
        let mut tracks: BTreeMap<i32, Vec<&TrackingLabel>> = BTreeMap::new();
        for l in &labels {
            if l.track_id < 0 || !opts.classes.iter().any(|c| c == &l.kind) {
                continue;
            }
            if !poses.contains_key(&l.frame) {
                bail!(
                    "{}: frame {} (track {}) has no camera pose ({} poses)",
                    labels_path.display(),
                    l.frame,
                    l.track_id,
                    poses.len()
                );
            }
            tracks.entry(l.track_id).or_default().push(l);
        }
        // The sim's exact poses, sources and meshes.
        let cars_path = dir.join("objects/cars.json");
        let cars: BTreeMap<i32, CarJson> = if cars_path.is_file() {
            let text = std::fs::read_to_string(&cars_path)
                .with_context(|| cars_path.display().to_string())?;
            let v: Vec<CarJson> = serde_json::from_str(&text)
                .with_context(|| format!("{}: not a list of cars", cars_path.display()))?;
            v.into_iter().map(|c| (c.id, c)).collect()
        } else {
            BTreeMap::new()
        };
        let mut objects = Vec::new();
        for (&id, ls) in &tracks {
            let dist = |l: &TrackingLabel| label_pose(l).translation.vector.norm();
            let best = ls
                .iter()
                .min_by(|a, b| {
                    a.occluded
                        .cmp(&b.occluded)
                        .then(dist(a).total_cmp(&dist(b)))
                        .then(a.frame.cmp(&b.frame))
                })
                .expect("a track has a label");
            let (pose, dims, source, mesh) = match cars.get(&id) {
                Some(c) => {
                    let Some(pose) = nfslam_kitti::se3_from_row_major(&c.t_world_object) else {
                        bail!(
                            "{}: car {id}: t_world_object is not a rigid transform",
                            cars_path.display()
                        );
                    };
                    let dims = [
                        2.0 * c.half_extents[0],
                        2.0 * c.half_extents[1],
                        2.0 * c.half_extents[2],
                    ];
                    let source = match c.source.as_deref() {
                        None | Some("procedural") => Source::Procedural,
                        Some(s) => Source::RealMesh(s.strip_prefix("mesh:").unwrap_or(s).into()),
                    };
                    let mp = dir.join(format!("objects/car_{id:03}.ply"));
                    let mesh = if mp.is_file() {
                        Some(Mesh::read_ply(&mp).map_err(|e| anyhow::anyhow!("{e}"))?)
                    } else {
                        None
                    };
                    (pose, dims, source, mesh)
                }
                None => (
                    poses[&best.frame] * label_pose(best),
                    label_dimensions(best),
                    Source::Unknown,
                    None,
                ),
            };
            let f = &opts.range;
            let in_range = ls.iter().any(|l| {
                dist(l) <= f.max_distance
                    && l.bbox[3] - l.bbox[1] >= f.min_height
                    && l.occluded <= f.max_occlusion
            });
            // With a mesh, the box is the mesh's tight box: the surface that was rendered and
            // scanned (the analytic extents of labels.txt differ by under a voxel).
            let bbox = match &mesh {
                Some(m) if !m.vertices.is_empty() => {
                    let (lo, hi) = m.bounds();
                    let c = pose
                        * Point3::new(
                            0.5 * (lo[0] + hi[0]),
                            0.5 * (lo[1] + hi[1]),
                            0.5 * (lo[2] + hi[2]),
                        );
                    let p = Se3::from_parts(Translation3::from(c.coords), pose.rotation);
                    box_of(&p, [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]])
                }
                _ => box_of(&pose, dims),
            };
            objects.push(GtObject {
                id,
                kind: best.kind.clone(),
                source,
                pose,
                bbox,
                mesh,
                lidar: Vec::new(),
                frames: ls.iter().map(|l| l.frame).collect(),
                min_distance: ls.iter().map(|l| dist(l)).fold(f64::INFINITY, f64::min),
                in_range,
            });
        }
        let lidar = read_lidar(dir, &tracks, &mut objects, opts.max_lidar_points)?;
        Ok(GroundTruth {
            dir: dir.to_path_buf(),
            objects,
            poses,
            poses_from_dir,
            lidar,
        })
    }
}

/// Fills every object's lidar points from the scans of its labelled frames; false when the
/// directory has no scans.
fn read_lidar(
    dir: &Path,
    tracks: &BTreeMap<i32, Vec<&TrackingLabel>>,
    objects: &mut [GtObject],
    max_points: usize,
) -> anyhow::Result<bool> {
    let velo = dir.join("velodyne");
    if !velo.is_dir() {
        return Ok(false);
    }
    let calib_path = dir.join("calib.txt");
    let calib = Calib::read(&calib_path)?;
    let Some(tr) = calib.tr else {
        bail!(
            "{}: no Tr (velodyne -> camera) to use the scans of {}",
            calib_path.display(),
            velo.display()
        );
    };
    let Some(t_cam_velo) = nfslam_kitti::se3_from_row_major(&tr) else {
        bail!("{}: Tr is not a rigid transform", calib_path.display());
    };
    // Labels by frame: (object index, label).
    let index: BTreeMap<i32, usize> = objects.iter().enumerate().map(|(i, o)| (o.id, i)).collect();
    let mut by_frame: BTreeMap<u32, Vec<(usize, &TrackingLabel)>> = BTreeMap::new();
    for (id, ls) in tracks {
        for l in ls {
            by_frame.entry(l.frame).or_default().push((index[id], l));
        }
    }
    let mut pts: Vec<Vec<[f64; 3]>> = vec![Vec::new(); objects.len()];
    for (frame, ls) in &by_frame {
        let p = velo.join(format!("{frame:06}.bin"));
        if !p.is_file() {
            continue;
        }
        let scan = nfslam_kitti::read_velodyne(&p)?;
        let boxes: Vec<(usize, Se3, [f64; 3], f64)> = ls
            .iter()
            .map(|(i, l)| {
                let d = label_dimensions(l);
                let r = 0.5 * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                (*i, label_pose(l).inverse() * t_cam_velo, d, r)
            })
            .collect();
        // Box centres in the velodyne frame (points, not vectors: the translation applies).
        let centres: Vec<Vector3<f64>> = ls
            .iter()
            .map(|(_, l)| {
                (t_cam_velo.inverse() * Point3::from(label_pose(l).translation.vector)).coords
            })
            .collect();
        for q in &scan {
            let pv = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            for (k, (i, t_obj_velo, dims, r)) in boxes.iter().enumerate() {
                if (pv - centres[k]).norm_squared() > r * r {
                    continue;
                }
                let local = t_obj_velo * Point3::from(pv);
                if inside_local(&local.coords, *dims) {
                    let w = objects[*i].pose * local;
                    pts[*i].push([w.x, w.y, w.z]);
                }
            }
        }
    }
    for (o, p) in objects.iter_mut().zip(pts) {
        o.lidar = stride(p, max_points);
    }
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_pose_and_box_follow_the_kitti_convention() {
        let l = TrackingLabel {
            frame: 0,
            track_id: 1,
            kind: "Car".into(),
            truncated: 0.0,
            occluded: 0,
            alpha: 0.0,
            bbox: [0.0; 4],
            dimensions: [1.5, 1.8, 4.2],
            location: [2.0, 1.65, 10.0],
            rotation_y: 0.3,
            score: None,
        };
        let p = label_pose(&l);
        // Centre half a height above the bottom centre (y down).
        assert!((p.translation.vector - Vector3::new(2.0, 0.9, 10.0)).norm() < 1e-12);
        // Object x axis = (cos ry, 0, -sin ry).
        let x = p.rotation * Vector3::x();
        assert!((x - Vector3::new(0.3f64.cos(), 0.0, -0.3f64.sin())).norm() < 1e-12);
        let b = box_of(&p, label_dimensions(&l));
        assert!((b.yaw - 0.3).abs() < 1e-12);
        assert_eq!(b.dimensions, [4.2, 1.5, 1.8]);
        assert!(inside_local(&Vector3::new(2.0, 0.0, 0.8), b.dimensions));
        assert!(!inside_local(&Vector3::new(0.0, 0.74, 0.0), b.dimensions));
    }
}
