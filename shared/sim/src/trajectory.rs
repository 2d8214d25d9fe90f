//! Camera trajectories and the road centreline they follow.
//!
//! World frame = the first camera's frame (KITTI: x right, y down, z forward). The ground is
//! `CAMERA_HEIGHT` below the camera (KITTI's camera is 1.65 m above the road).

use nfslam_geometry::Se3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Height of the left camera above the road (metres).
pub const CAMERA_HEIGHT: f64 = 1.65;
/// Spacing of the centreline samples (metres).
pub const PATH_STEP: f64 = 1.0;

/// A road centreline sampled every [`PATH_STEP`] metres on the ground.
#[derive(Clone, Debug)]
pub struct Path {
    /// Ground points (x, ground y, z) in the world frame.
    pub points: Vec<[f64; 3]>,
    /// Unit tangents in the x-z plane, (tx, tz).
    pub tangents: Vec<[f64; 2]>,
}

impl Path {
    /// Right-hand unit vector (x, z) at sample `i` (camera x when driving along the path).
    pub fn right(&self, i: usize) -> [f64; 2] {
        let t = self.tangents[i];
        [t[1], -t[0]]
    }

    /// Ground point at arc position `s` (metres from the first sample) and lateral offset
    /// `lat` to the right: (x, y, z), plus the tangent there.
    pub fn at(&self, s: f64, lat: f64) -> ([f64; 3], [f64; 2]) {
        let n = self.points.len();
        let f = (s / PATH_STEP).clamp(0.0, (n - 1) as f64);
        let i = (f.floor() as usize).min(n - 2);
        let a = f - i as f64;
        let p0 = self.points[i];
        let p1 = self.points[i + 1];
        let t0 = self.tangents[i];
        let t1 = self.tangents[i + 1];
        let mut t = [t0[0] + (t1[0] - t0[0]) * a, t0[1] + (t1[1] - t0[1]) * a];
        let l = t[0].hypot(t[1]);
        t = [t[0] / l, t[1] / l];
        let r = [t[1], -t[0]];
        (
            [
                p0[0] + (p1[0] - p0[0]) * a + lat * r[0],
                p0[1] + (p1[1] - p0[1]) * a,
                p0[2] + (p1[2] - p0[2]) * a + lat * r[1],
            ],
            t,
        )
    }

    /// Length in metres.
    pub fn length(&self) -> f64 {
        (self.points.len() - 1) as f64 * PATH_STEP
    }

    /// Builds a path from polyline points (x, y, z) by resampling every [`PATH_STEP`] metres,
    /// with straight extensions of `extend` metres at both ends.
    pub fn from_polyline(pts: &[[f64; 3]], extend: f64) -> Path {
        // Drop repeated points (standing still).
        let mut p: Vec<[f64; 3]> = Vec::new();
        for q in pts {
            if p.last()
                .is_none_or(|l| (q[0] - l[0]).hypot(q[2] - l[2]) > 0.05)
            {
                p.push(*q);
            }
        }
        if p.len() < 2 {
            let q = pts.first().copied().unwrap_or([0.0; 3]);
            p = vec![q, [q[0], q[1], q[2] + 1.0]];
        }
        let dir = |a: [f64; 3], b: [f64; 3]| {
            let d = [b[0] - a[0], b[2] - a[2]];
            let l = d[0].hypot(d[1]);
            [d[0] / l, d[1] / l]
        };
        let d0 = dir(p[0], p[1]);
        let d1 = dir(p[p.len() - 2], p[p.len() - 1]);
        let first = p[0];
        let last = p[p.len() - 1];
        let mut full = vec![[
            first[0] - extend * d0[0],
            first[1],
            first[2] - extend * d0[1],
        ]];
        full.extend(p.iter().copied());
        full.push([last[0] + extend * d1[0], last[1], last[2] + extend * d1[1]]);
        // Resample by arc length.
        let mut out = vec![full[0]];
        let mut carry = 0.0;
        for w in full.windows(2) {
            let seg = (w[1][0] - w[0][0]).hypot(w[1][2] - w[0][2]);
            let mut s = PATH_STEP - carry;
            while s <= seg {
                let a = s / seg;
                out.push([
                    w[0][0] + (w[1][0] - w[0][0]) * a,
                    w[0][1] + (w[1][1] - w[0][1]) * a,
                    w[0][2] + (w[1][2] - w[0][2]) * a,
                ]);
                s += PATH_STEP;
            }
            carry = seg - (s - PATH_STEP);
        }
        // Smoothed tangents from neighbours 3 samples apart.
        let n = out.len();
        let tangents = (0..n)
            .map(|i| {
                let a = out[i.saturating_sub(3)];
                let b = out[(i + 3).min(n - 1)];
                dir(a, b)
            })
            .collect();
        Path {
            points: out,
            tangents,
        }
    }
}

/// Camera pose on a path: position `ground(s, lat) - CAMERA_HEIGHT * y`, looking along the
/// tangent, level.
pub fn pose_on_path(path: &Path, s: f64, lat: f64) -> Se3 {
    let (g, t) = path.at(s, lat);
    pose_from(g, t)
}

fn pose_from(g: [f64; 3], t: [f64; 2]) -> Se3 {
    let right = nalgebra::Vector3::new(t[1], 0.0, -t[0]);
    let down = nalgebra::Vector3::new(0.0, 1.0, 0.0);
    let fwd = nalgebra::Vector3::new(t[0], 0.0, t[1]);
    let r = nalgebra::Matrix3::from_columns(&[right, down, fwd]);
    let rot = nalgebra::UnitQuaternion::from_rotation_matrix(
        &nalgebra::Rotation3::from_matrix_unchecked(r),
    );
    Se3::from_parts(
        nalgebra::Translation3::new(g[0], g[1] - CAMERA_HEIGHT, g[2]),
        rot,
    )
}

/// A camera trajectory with the road centreline it drives on.
#[derive(Clone, Debug)]
pub struct Trajectory {
    /// `T_world_camera` per frame (left camera).
    pub poses: Vec<Se3>,
    /// Road centreline.
    pub path: Path,
    /// Arc position of each frame along the path (metres), where known.
    pub s: Vec<f64>,
}

/// Shape of a procedural drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DriveKind {
    /// Straights and gentle curves.
    Street,
    /// A closed rounded-rectangle loop, driven once and a bit further.
    Loop,
    /// A motorway: long straights and very gentle curves (radius 1.5-4 km), 25-30 m/s, in
    /// the middle lane of three ([`HIGHWAY_LANE_OFFSET`] right of the median).
    Highway,
}

/// Lateral offset of the camera from the median of a [`DriveKind::Highway`] road: the middle
/// of the three 3.75 m lanes beyond a 0.75 m median half-width and 0.5 m of hard strip.
pub const HIGHWAY_LANE_OFFSET: f64 = 0.75 + 0.5 + 1.5 * 3.75;

impl DriveKind {
    /// Lateral offset of the camera from the road centreline.
    pub fn lane_offset(self) -> f64 {
        match self {
            DriveKind::Street | DriveKind::Loop => LANE_OFFSET,
            DriveKind::Highway => HIGHWAY_LANE_OFFSET,
        }
    }
}

/// Lateral offset of the camera from the road centre (right lane).
pub const LANE_OFFSET: f64 = 1.6;
/// Straight road before the first frame and after the last (metres).
const EXTEND: f64 = 70.0;

/// A seeded procedural drive of `frames` frames at 10 Hz.
pub fn procedural(seed: u64, frames: usize, kind: DriveKind) -> Trajectory {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a3e_c701);
    // Speeds: a smooth random profile within 3-15 m/s (Street), 25-30 m/s (Highway), or
    // ~9 m/s (Loop).
    let mut speeds = Vec::with_capacity(frames);
    let mut v: f64 = match kind {
        DriveKind::Street => rng.random_range(6.0..11.0),
        DriveKind::Loop => 9.0,
        DriveKind::Highway => rng.random_range(25.0..30.0),
    };
    let mut target = v;
    for i in 0..frames {
        match kind {
            DriveKind::Street if i % 40 == 0 => target = rng.random_range(3.0..15.0),
            DriveKind::Highway if i % 60 == 0 => target = rng.random_range(25.0..30.0),
            _ => {}
        }
        // Highway: at most 0.5 m/s^2 (0.05 m/s per frame).
        let dv = if kind == DriveKind::Highway {
            0.05
        } else {
            0.15
        };
        v += (target - v).clamp(-dv, dv);
        speeds.push(v);
    }
    let total: f64 = speeds.iter().sum::<f64>() * 0.1 + 1.0;
    // Centreline as heading-integrated segments.
    let mut segs: Vec<(f64, f64)> = Vec::new(); // (length, curvature)
    match kind {
        DriveKind::Street => {
            let mut len = 0.0;
            let mut first = true;
            while len < total + EXTEND {
                let straight = if first {
                    rng.random_range(30.0..60.0)
                } else {
                    rng.random_range(20.0..80.0)
                };
                first = false;
                segs.push((straight, 0.0));
                let radius: f64 = rng.random_range(30.0..90.0);
                let angle: f64 = rng.random_range(0.3..1.6);
                let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
                segs.push((radius * angle, sign / radius));
                len += straight + radius * angle;
            }
        }
        DriveKind::Highway => {
            let mut len = 0.0;
            while len < total + EXTEND {
                let straight = rng.random_range(300.0..900.0);
                let radius: f64 = rng.random_range(1500.0..4000.0);
                let arc = rng.random_range(150.0..500.0);
                let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
                segs.push((straight, 0.0));
                segs.push((arc, sign / radius));
                len += straight + arc;
            }
        }
        DriveKind::Loop => {
            let r = 25.0;
            for _ in 0..3 {
                for l in [50.0, 30.0] {
                    segs.push((l, 0.0));
                    segs.push((r * std::f64::consts::FRAC_PI_2, 1.0 / r));
                }
            }
        }
    }
    // Integrate: start at the ground below the first camera, heading +z, with a straight
    // approach of EXTEND metres behind it.
    let mut pts = Vec::new();
    let mut pos = [0.0, 0.0, -EXTEND];
    let mut heading: f64 = 0.0; // angle from +z towards +x
    pts.push(pos);
    let step = 0.25;
    let mut segs_full = vec![(EXTEND, 0.0)];
    segs_full.extend(segs);
    if kind == DriveKind::Loop {
        segs_full.push((EXTEND, 0.0));
    }
    for (len, curv) in segs_full {
        let n = (len / step).ceil() as usize;
        let ds = len / n as f64;
        for _ in 0..n {
            heading += curv * ds / 2.0;
            pos[0] += ds * heading.sin();
            pos[2] += ds * heading.cos();
            heading += curv * ds / 2.0;
            pts.push(pos);
        }
    }
    // The ground is at y = CAMERA_HEIGHT (camera 0 at the origin, level road); shift the
    // polyline so the first camera (at s = EXTEND, offset lane_offset right) is at the origin.
    let lane = kind.lane_offset();
    for p in &mut pts {
        p[0] -= lane;
        p[1] = CAMERA_HEIGHT;
    }
    let path = Path::from_polyline(&pts, 0.0);
    let mut s = Vec::with_capacity(frames);
    let mut poses = Vec::with_capacity(frames);
    let mut si = EXTEND;
    for v in &speeds {
        s.push(si);
        poses.push(pose_on_path(&path, si, lane));
        si += v * 0.1;
    }
    // Re-anchor exactly: make frame 0 the identity (the world frame is camera 0's).
    let inv0 = poses[0].inverse();
    let poses: Vec<Se3> = poses.iter().map(|p| inv0 * p).collect();
    let path = transform_path(&path, &inv0);
    Trajectory { poses, path, s }
}

fn transform_path(path: &Path, t: &Se3) -> Path {
    let pts: Vec<[f64; 3]> = path
        .points
        .iter()
        .map(|p| {
            let q = t * nalgebra::Point3::new(p[0], p[1], p[2]);
            [q.x, q.y, q.z]
        })
        .collect();
    let tangents = path
        .tangents
        .iter()
        .map(|d| {
            let q = t.rotation * nalgebra::Vector3::new(d[0], 0.0, d[1]);
            let l = q.x.hypot(q.z);
            [q.x / l, q.z / l]
        })
        .collect();
    Path {
        points: pts,
        tangents,
    }
}

/// A trajectory from given camera poses (e.g. a KITTI poses file): the road centreline runs
/// [`LANE_OFFSET`] to the left of the camera path, [`CAMERA_HEIGHT`] below it.
pub fn from_poses(poses: Vec<Se3>) -> Trajectory {
    let pts: Vec<[f64; 3]> = poses
        .iter()
        .map(|p| {
            let left = p.rotation * nalgebra::Vector3::new(-LANE_OFFSET, CAMERA_HEIGHT, 0.0);
            let c = p.translation.vector + left;
            [c.x, c.y, c.z]
        })
        .collect();
    let path = Path::from_polyline(&pts, EXTEND);
    Trajectory {
        poses,
        path,
        s: Vec::new(),
    }
}
