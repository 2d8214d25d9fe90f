//! Lidar points of a shape job for the `dsp` configuration (DSP-SLAM with lidar): the scans of
//! the job's views, placed in the world with each view's camera pose and the velodyne-to-camera
//! extrinsics, kept where they fall inside the object's box.
//!
//! The box is the job's (its `init_pose` and `dimensions`), grown by [`BOX_MARGIN`] on every
//! side but the bottom, where the [`GROUND_CLEARANCE`] above the box bottom is cut (road
//! returns under the car). At most [`MAX_POINTS_PER_VIEW`] points per view (DSP-SLAM's
//! `num_lidar_max`), evenly strided in scan order: deterministic.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::Point3;
use nfslam_geometry::Se3;

use crate::messages::ShapeJob;

/// Metres the box is grown by (sides and top) to select lidar points.
pub const BOX_MARGIN: f64 = 0.3;
/// Metres above the box bottom whose points are left out (road returns).
pub const GROUND_CLEARANCE: f64 = 0.1;
/// Points per view at most (DSP-SLAM's `num_lidar_max` for KITTI).
pub const MAX_POINTS_PER_VIEW: usize = 250;

/// The points of one scan (velodyne frame) inside the job's grown box, in the world.
pub fn points_in_box(
    scan: &[[f32; 4]],
    t_world_velo: &Se3,
    job: &ShapeJob,
    max_points: usize,
) -> Vec<[f64; 3]> {
    let t_object_velo = job.init_pose.isometry.inverse() * t_world_velo;
    let h = 0.5 * job.dimensions;
    let inside: Vec<[f64; 3]> = scan
        .iter()
        .filter_map(|q| {
            let pv = Point3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            let o = t_object_velo * pv;
            // Object frame: x forward, y down, z left; the box bottom is y = +h.y.
            let ok = o.x.abs() <= h.x + BOX_MARGIN
                && o.z.abs() <= h.z + BOX_MARGIN
                && o.y >= -h.y - BOX_MARGIN
                && o.y <= h.y - GROUND_CLEARANCE;
            ok.then(|| {
                let w = t_world_velo * pv;
                [w.x, w.y, w.z]
            })
        })
        .collect();
    if max_points == 0 || inside.len() <= max_points {
        return inside;
    }
    let n = inside.len();
    (0..max_points)
        .map(|i| inside[i * n / max_points])
        .collect()
}

/// A sequence's velodyne scans (`NNNNNN.bin` by frame id) with the velodyne-to-camera
/// extrinsics (`Tr` of the sequence's `calib.txt`).
#[derive(Clone, Debug)]
pub struct LidarScans {
    dir: PathBuf,
    t_cam_velo: Se3,
    cache: BTreeMap<u64, Vec<[f32; 4]>>,
}

/// Scans kept in memory at most (the newest frames: a job's views are recent keyframes).
const CACHED_SCANS: usize = 16;

impl LidarScans {
    /// Scans in `dir` with the extrinsics `t_cam_velo` (velodyne -> left camera).
    pub fn new(dir: &Path, t_cam_velo: Se3) -> Self {
        LidarScans {
            dir: dir.to_path_buf(),
            t_cam_velo,
            cache: BTreeMap::new(),
        }
    }

    /// The scans of a KITTI-layout `velodyne/` directory, `Tr` from `calib.txt` beside it.
    pub fn open(dir: &Path) -> Result<Self, String> {
        if !dir.is_dir() {
            return Err(format!("{}: no lidar scans directory", dir.display()));
        }
        let calib_path = dir
            .parent()
            .map(|p| p.join("calib.txt"))
            .ok_or_else(|| format!("{}: no parent directory with calib.txt", dir.display()))?;
        let calib = nfslam_kitti::Calib::read(&calib_path).map_err(|e| e.to_string())?;
        let tr = calib.tr.ok_or_else(|| {
            format!(
                "{}: no Tr (velodyne -> camera) for the scans of {}",
                calib_path.display(),
                dir.display()
            )
        })?;
        let t = nfslam_kitti::se3_from_row_major(&tr)
            .ok_or_else(|| format!("{}: Tr is not a rigid transform", calib_path.display()))?;
        Ok(Self::new(dir, t))
    }

    fn scan(&mut self, frame: u64) -> Result<&[[f32; 4]], String> {
        if !self.cache.contains_key(&frame) {
            let p = self.dir.join(format!("{frame:06}.bin"));
            let scan = nfslam_kitti::read_velodyne(&p).map_err(|e| format!("{e}"))?;
            if self.cache.len() >= CACHED_SCANS
                && let Some(&oldest) = self.cache.keys().next()
            {
                self.cache.remove(&oldest);
            }
            self.cache.insert(frame, scan);
        }
        Ok(&self.cache[&frame])
    }

    /// The lidar points of a job: for each view, its frame's scan inside the job's box (at
    /// most [`MAX_POINTS_PER_VIEW`] each), in the world. A missing or unreadable scan is an
    /// error naming the file.
    pub fn job_points(&mut self, job: &ShapeJob) -> Result<Vec<[f64; 3]>, String> {
        let mut out = Vec::new();
        for v in &job.views {
            let t_world_velo = v.pose_wc * self.t_cam_velo;
            let scan = self.scan(v.frame_id)?;
            out.extend(points_in_box(scan, &t_world_velo, job, MAX_POINTS_PER_VIEW));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::{FitConfig, ShapeView};
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use nfslam_geometry::{Sim3, StereoCamera};

    fn job() -> ShapeJob {
        ShapeJob {
            object_id: 1,
            revision: 0,
            worker: 0,
            config: FitConfig::Dsp,
            class_id: 1,
            // A car 10 m ahead, turned 90 degrees (its x along the camera's x).
            init_pose: Sim3::from_parts(
                Translation3::new(0.0, 0.9, 10.0),
                UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.0),
                2.5,
            ),
            dimensions: Vector3::new(4.0, 1.5, 1.8),
            init_code: Vec::new(),
            points: Vec::new(),
            views: vec![ShapeView {
                frame_id: 3,
                pose_wc: Se3::identity(),
                camera: StereoCamera::kitti_00(),
                bbox: [0.0; 4],
                mask: None,
                occluders: None,
                depths: Vec::new(),
            }],
            max_iterations: 10,
            seed: 0,
        }
    }

    /// KITTI's velodyne axes: x forward, y left, z up; the camera's: x right, y down, z forward.
    fn t_cam_velo() -> Se3 {
        let r = nalgebra::Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0);
        Se3::from_parts(
            Translation3::new(0.0, -0.08, -0.27),
            UnitQuaternion::from_matrix(&r),
        )
    }

    #[test]
    fn points_inside_the_grown_box_are_kept_and_road_returns_cut() {
        let j = job();
        let t = t_cam_velo();
        let to_velo = |c: [f64; 3]| {
            let v = t.inverse() * Point3::new(c[0], c[1], c[2]);
            [v.x as f32, v.y as f32, v.z as f32, 0.5]
        };
        // Camera-frame points (= world: the view is at the origin); the box spans x in
        // [-2, 2], y in [0.15, 1.65], z in [9.1, 10.9].
        let cases = [
            ([0.0, 0.9, 10.0], true),  // centre
            ([2.2, 0.9, 10.0], true),  // inside the margin in length
            ([2.4, 0.9, 10.0], false), // beyond it
            ([0.0, -0.1, 10.0], true), // above the roof, within the margin
            ([0.0, 1.6, 10.0], false), // 5 cm above the road: cut
            ([0.0, 1.5, 10.0], true),  // 15 cm above the road: kept
            ([0.0, 0.9, 11.3], false), // behind the car beyond the margin
            ([-1.0, 1.0, 9.0], true),  // front face, within the margin
        ];
        let scan: Vec<[f32; 4]> = cases.iter().map(|(c, _)| to_velo(*c)).collect();
        let got = points_in_box(&scan, &t, &j, 0);
        let want: Vec<[f64; 3]> = cases.iter().filter(|c| c.1).map(|c| c.0).collect();
        assert_eq!(got.len(), want.len(), "{got:?}");
        for (g, w) in got.iter().zip(&want) {
            for k in 0..3 {
                assert!((g[k] - w[k]).abs() < 1e-5, "{g:?} vs {w:?}");
            }
        }
        // The cap strides evenly and deterministically.
        let many: Vec<[f32; 4]> = (0..1000)
            .map(|i| to_velo([-1.9 + 3.8 * i as f64 / 1000.0, 0.9, 10.0]))
            .collect();
        let a = points_in_box(&many, &t, &j, 250);
        assert_eq!(a.len(), 250);
        assert_eq!(a, points_in_box(&many, &t, &j, 250));
        assert!((a[0][0] + 1.9).abs() < 1e-5 && (a[249][0] - 1.8848).abs() < 1e-3);
    }

    #[test]
    fn scans_are_read_by_frame_and_a_missing_scan_names_its_file() {
        let dir = std::env::temp_dir().join(format!("nfslam-objects-lidar-{}", std::process::id()));
        let velo = dir.join("velodyne");
        std::fs::create_dir_all(&velo).unwrap();
        let t = t_cam_velo();
        let v = t.inverse() * Point3::new(0.5, 0.8, 10.2);
        let mut bytes = Vec::new();
        for x in [v.x as f32, v.y as f32, v.z as f32, 0.3, 40.0, 0.0, 0.0, 0.1] {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        std::fs::write(velo.join("000003.bin"), &bytes).unwrap();
        let mut scans = LidarScans::new(&velo, t);
        let pts = scans.job_points(&job()).unwrap();
        assert_eq!(pts.len(), 1, "the far point is outside the box: {pts:?}");
        assert!((pts[0][0] - 0.5).abs() < 1e-5 && (pts[0][2] - 10.2).abs() < 1e-5);
        let mut later = job();
        later.views[0].frame_id = 4;
        let e = scans.job_points(&later).unwrap_err();
        assert!(e.contains("000004.bin"), "{e}");
        let e = LidarScans::open(&velo).unwrap_err();
        assert!(e.contains("calib.txt"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
