//! The camera trajectory of a recording, and the trajectory file formats.
//!
//! The mapper publishes one CameraPose per frame: the pose as tracked then. Local BA and loop
//! closing move keyframes afterwards (KeyframeUpdate / MapUpdate), so, as ORB-SLAM2 saves its
//! trajectory, the *final* trajectory stores every frame relative to the newest keyframe that
//! existed when it was tracked and composes it with that keyframe's last recorded pose. A
//! keyframe culled later hands its frames to its nearest surviving predecessor (the relative
//! pose at the time of culling is kept), as ORB-SLAM2 does through the spanning tree.
//!
//! Mapper messages are ordered by frame id and, within a frame, in the mapper's publishing
//! order (KeyframeUpdate, MapUpdate, CameraPose), not by their interleaving in the file, which
//! depends on the recorder's scheduling. A mapper restarted by the launcher starts a new map in
//! its own frame: its keyframes are kept apart (`restarts` counts them).
//!
//! Formats ([`TrajFormat`]): KITTI (12 values of the row-major 3x4 `T_world_camera` per line,
//! one line per frame from the first recorded frame, the line index being the frame index:
//! frames without a pose repeat the previous one), KITTI with a frame-index column (13 values:
//! `frame r11 ... tz`, tracked frames only, as kitti-odom-eval reads it) and TUM (`stamp tx ty
//! tz qx qy qz qw`, tracked frames only). Numbers are written in the shortest form that reads
//! back to the same `f64`.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use nfslam_geometry::Se3;
use nfslam_msgs::{self as msgs, TopicId};

use crate::error::RecordError;
use crate::reader::Recording;

/// One frame of a recorded trajectory.
#[derive(Clone, Debug, PartialEq)]
pub struct FramePose {
    /// Frame id (the player's frame index).
    pub frame_id: u64,
    /// Capture stamp, nanoseconds.
    pub stamp_ns: u64,
    /// `T_world_camera`, when the frame was tracked.
    pub pose_wc: Option<Se3>,
}

/// One tracked frame: (frame, stamp, online pose, anchor keyframe and T_keyframe_camera).
type FrameRow = (u64, u64, Option<Se3>, Option<(KfKey, Se3)>);

/// Which poses to take from a recording.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PoseSource {
    /// Frames re-anchored on their keyframes' last poses (after local BA and loop closing).
    #[default]
    Final,
    /// The poses as published while tracking.
    Online,
}

/// The trajectory of a recording.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RecordedTrajectory {
    /// One entry per CameraPose, ascending frame id.
    pub frames: Vec<FramePose>,
    /// Keyframes seen (all incarnations).
    pub keyframes: usize,
    /// Mapper restarts inside the recording (each starts a new map).
    pub restarts: usize,
}

impl RecordedTrajectory {
    /// Frames with a pose.
    pub fn tracked(&self) -> usize {
        self.frames.iter().filter(|f| f.pose_wc.is_some()).count()
    }
}

/// A keyframe's pose history as the export sees it.
#[derive(Clone, Copy, Debug)]
enum Anchor {
    /// Alive: its last recorded `T_world_keyframe`.
    Alive(Se3),
    /// Culled: relative to another keyframe, `T_parent_keyframe` at the time of culling.
    Child(KfKey, Se3),
    /// Culled with no keyframe left to attach to: its last pose.
    Fixed(Se3),
}

/// (mapper incarnation, keyframe id).
type KfKey = (u64, u64);

/// Within-frame publishing order of the mapper.
fn rank(topic: TopicId) -> u8 {
    match topic {
        TopicId::KeyframeUpdate => 0,
        TopicId::MapUpdate => 1,
        _ => 2,
    }
}

fn bad(rec: &Recording, topic: TopicId, frame: u64, e: impl std::fmt::Display) -> RecordError {
    let info = msgs::topic_by_id(topic);
    RecordError::InvalidMessage {
        path: rec.path().to_path_buf(),
        topic: info.map_or("?", |i| i.name).into(),
        schema: info.map_or("?", |i| i.schema_name).into(),
        what: format!("message of frame {frame}"),
        detail: e.to_string(),
    }
}

struct Keyframes {
    anchors: BTreeMap<KfKey, Anchor>,
}

impl Keyframes {
    fn pose(&self, k: KfKey) -> Option<Se3> {
        let mut k = k;
        let mut rel = Se3::identity();
        // Chains are short (culled keyframes attach to a predecessor); guard against cycles.
        for _ in 0..self.anchors.len() + 1 {
            match *self.anchors.get(&k)? {
                Anchor::Alive(p) | Anchor::Fixed(p) => return Some(p * rel),
                Anchor::Child(parent, t_pk) => {
                    rel = t_pk * rel;
                    k = parent;
                }
            }
        }
        None
    }

    fn set(&mut self, k: KfKey, pose: Se3) {
        self.anchors.insert(k, Anchor::Alive(pose));
    }

    fn remove(&mut self, k: KfKey) {
        let Some(pose) = self.pose(k) else { return };
        let alive = |a: &Anchor| matches!(a, Anchor::Alive(_));
        let parent = self
            .anchors
            .range((k.0, 0)..k)
            .rev()
            .find(|(_, a)| alive(a))
            .or_else(|| {
                self.anchors
                    .range((k.0, k.1 + 1)..(k.0 + 1, 0))
                    .find(|(_, a)| alive(a))
            })
            .map(|(p, _)| *p);
        let anchor = match parent.and_then(|p| Some((p, self.pose(p)?))) {
            Some((p, t_wp)) => Anchor::Child(p, t_wp.inverse() * pose),
            None => Anchor::Fixed(pose),
        };
        self.anchors.insert(k, anchor);
    }
}

/// The camera trajectory of a recording (CameraPose, KeyframeUpdate and MapUpdate of the
/// mapper). A message that does not decode is an error naming the file, topic and frame.
pub fn recorded_trajectory(
    rec: &Recording,
    source: PoseSource,
) -> Result<RecordedTrajectory, RecordError> {
    // (frame, rank, seq) -> (topic, bytes).
    let mut msgs_by_order: BTreeMap<(u64, u8, u64), (TopicId, Vec<u8>)> = BTreeMap::new();
    rec.for_each_message(|m| {
        let id = m.topic.id;
        if matches!(
            id,
            TopicId::CameraPose | TopicId::KeyframeUpdate | TopicId::MapUpdate
        ) {
            msgs_by_order.insert((m.header.frame_id, rank(id), m.header.seq), (id, m.bytes));
        }
        Ok(())
    })?;
    let mut kfs = Keyframes {
        anchors: BTreeMap::new(),
    };
    let mut incarnations = std::collections::BTreeSet::new();
    // The newest keyframe of each incarnation so far.
    let mut newest: BTreeMap<u64, KfKey> = BTreeMap::new();
    // Frames: (frame, stamp, online pose, anchor and T_keyframe_camera).
    let mut frames: Vec<FrameRow> = Vec::new();
    for ((frame, _, seq), (topic, bytes)) in &msgs_by_order {
        let inc = seq >> 40;
        incarnations.insert(inc);
        match *topic {
            TopicId::KeyframeUpdate => {
                let m = msgs::flatbuffers::root::<msgs::KeyframeUpdate>(bytes)
                    .map_err(|e| bad(rec, *topic, *frame, e))?;
                let key = (inc, m.keyframe_id());
                if let Some(p) = m.pose() {
                    kfs.set(key, msgs::se3_from_pose(p));
                    let e = newest.entry(inc).or_insert(key);
                    *e = (*e).max(key);
                }
            }
            TopicId::MapUpdate => {
                let m = msgs::flatbuffers::root::<msgs::MapUpdate>(bytes)
                    .map_err(|e| bad(rec, *topic, *frame, e))?;
                for k in m.keyframes().into_iter().flatten() {
                    let key = (inc, k.id());
                    kfs.set(key, msgs::se3_from_pose(k.pose()));
                    let e = newest.entry(inc).or_insert(key);
                    *e = (*e).max(key);
                }
                for id in m.removed_keyframes().into_iter().flatten() {
                    kfs.remove((inc, id));
                }
            }
            _ => {
                let m = msgs::flatbuffers::root::<msgs::CameraPose>(bytes)
                    .map_err(|e| bad(rec, *topic, *frame, e))?;
                let stamp = m.header().stamp_ns();
                let pose = m.pose().map(msgs::se3_from_pose);
                let anchor = pose.and_then(|t_wc| {
                    let k = *newest.get(&inc)?;
                    let t_wk = kfs.pose(k)?;
                    Some((k, t_wk.inverse() * t_wc))
                });
                frames.push((*frame, stamp, pose, anchor));
            }
        }
    }
    let out = frames
        .into_iter()
        .map(|(frame_id, stamp_ns, online, anchor)| {
            let pose_wc = match source {
                PoseSource::Online => online,
                PoseSource::Final => match anchor {
                    Some((k, t_kc)) => kfs.pose(k).map(|t_wk| t_wk * t_kc).or(online),
                    None => online,
                },
            };
            FramePose {
                frame_id,
                stamp_ns,
                pose_wc: pose_wc.map(|p| nfslam_geometry::lie::renormalize(&p)),
            }
        })
        .collect();
    Ok(RecordedTrajectory {
        frames: out,
        keyframes: kfs.anchors.len(),
        restarts: incarnations.len().saturating_sub(1),
    })
}

/// A trajectory file format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
pub enum TrajFormat {
    /// KITTI odometry: 12 values per line, line index = frame index.
    Kitti,
    /// KITTI with the frame index first: 13 values per line, tracked frames only.
    KittiIndexed,
    /// TUM RGB-D: `stamp tx ty tz qx qy qz qw`, tracked frames only.
    Tum,
}

/// One pose to write: frame index, stamp (seconds) and `T_world_camera`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrajRow {
    /// Frame index.
    pub frame: u64,
    /// Stamp in seconds.
    pub stamp_s: f64,
    /// `T_world_camera`.
    pub pose: Se3,
}

fn row_major(p: &Se3) -> [f64; 12] {
    let r = p.rotation.to_rotation_matrix();
    let m = r.matrix();
    let t = p.translation.vector;
    [
        m[(0, 0)],
        m[(0, 1)],
        m[(0, 2)],
        t.x,
        m[(1, 0)],
        m[(1, 1)],
        m[(1, 2)],
        t.y,
        m[(2, 0)],
        m[(2, 1)],
        m[(2, 2)],
        t.z,
    ]
}

fn push_values(s: &mut String, v: &[f64]) {
    for (i, x) in v.iter().enumerate() {
        if i > 0 {
            s.push(' ');
        }
        let _ = write!(s, "{x:e}");
    }
    s.push('\n');
}

/// Formats rows (ascending frames) in `format`. KITTI writes the rows as given, one line each:
/// callers that need one line per frame pass [`RecordedTrajectory::kitti_rows`].
pub fn format_rows(rows: &[TrajRow], format: TrajFormat) -> String {
    let mut s = String::new();
    for r in rows {
        match format {
            TrajFormat::Kitti => push_values(&mut s, &row_major(&r.pose)),
            TrajFormat::KittiIndexed => {
                let _ = write!(s, "{} ", r.frame);
                push_values(&mut s, &row_major(&r.pose));
            }
            TrajFormat::Tum => {
                let t = r.pose.translation.vector;
                let q = r.pose.rotation.quaternion();
                push_values(&mut s, &[r.stamp_s, t.x, t.y, t.z, q.i, q.j, q.k, q.w]);
            }
        }
    }
    s
}

impl RecordedTrajectory {
    /// Rows of the tracked frames.
    pub fn tracked_rows(&self) -> Vec<TrajRow> {
        self.frames
            .iter()
            .filter_map(|f| {
                Some(TrajRow {
                    frame: f.frame_id,
                    stamp_s: f.stamp_ns as f64 / 1e9,
                    pose: f.pose_wc?,
                })
            })
            .collect()
    }

    /// One row per frame from the first recorded frame to the last (KITTI associates by line
    /// index): a frame without a pose, or missing from the recording, repeats the previous
    /// pose (the identity before the first tracked frame). Returns the rows and how many were
    /// filled in.
    pub fn kitti_rows(&self) -> (Vec<TrajRow>, usize) {
        let (Some(first), Some(last)) = (self.frames.first(), self.frames.last()) else {
            return (Vec::new(), 0);
        };
        let by_frame: BTreeMap<u64, &FramePose> =
            self.frames.iter().map(|f| (f.frame_id, f)).collect();
        let mut rows = Vec::new();
        let mut filled = 0;
        let mut prev = Se3::identity();
        let mut stamp = first.stamp_ns as f64 / 1e9;
        for frame in first.frame_id..=last.frame_id {
            let f = by_frame.get(&frame);
            if let Some(f) = f {
                stamp = f.stamp_ns as f64 / 1e9;
            }
            match f.and_then(|f| f.pose_wc) {
                Some(p) => prev = p,
                None => filled += 1,
            }
            rows.push(TrajRow {
                frame,
                stamp_s: stamp,
                pose: prev,
            });
        }
        (rows, filled)
    }

    /// The trajectory in `format` (see [`format_rows`]); also the number of frames filled in
    /// (KITTI only) and the number of rows.
    pub fn to_text(&self, format: TrajFormat) -> (String, usize, usize) {
        let (rows, filled) = match format {
            TrajFormat::Kitti => self.kitti_rows(),
            _ => (self.tracked_rows(), 0),
        };
        (format_rows(&rows, format), filled, rows.len())
    }
}

/// A one-line description of a written trajectory.
pub fn describe(format: TrajFormat, rows: usize, filled: usize) -> String {
    match format {
        TrajFormat::Kitti if filled > 0 => format!(
            "trajectory, KITTI, {rows} frames ({filled} without a pose repeat the previous one)"
        ),
        TrajFormat::Kitti => format!("trajectory, KITTI, {rows} frames"),
        TrajFormat::KittiIndexed => format!("trajectory, KITTI with frame index, {rows} poses"),
        TrajFormat::Tum => format!("trajectory, TUM, {rows} poses"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn pose(x: f64, yaw: f64) -> Se3 {
        Se3::from_parts(
            Translation3::new(x, 0.0, 2.0 * x),
            UnitQuaternion::from_euler_angles(0.0, yaw, 0.0),
        )
    }

    #[test]
    fn keyframe_anchors_follow_moves_and_culling() {
        let mut k = Keyframes {
            anchors: BTreeMap::new(),
        };
        k.set((0, 0), pose(0.0, 0.0));
        k.set((0, 1), pose(1.0, 0.1));
        k.set((0, 2), pose(2.0, 0.2));
        // A frame anchored on keyframe 2.
        let t_wc = pose(2.5, 0.25);
        let t_kc = k.pose((0, 2)).unwrap().inverse() * t_wc;
        // Culling 2 attaches it to 1; moving 1 then moves the frame rigidly.
        k.remove((0, 2));
        let moved = pose(1.2, 0.15);
        k.set((0, 1), moved);
        let shift = moved * pose(1.0, 0.1).inverse();
        let got = k.pose((0, 2)).unwrap() * t_kc;
        let want = shift * t_wc;
        assert!((got.translation.vector - want.translation.vector).norm() < 1e-12);
        assert!(got.rotation.angle_to(&want.rotation) < 1e-12);
        // Culling everything leaves the last pose fixed.
        k.remove((0, 0));
        k.remove((0, 1));
        assert!(k.pose((0, 2)).is_some());
    }

    #[test]
    fn formats_and_kitti_fill() {
        let t = RecordedTrajectory {
            frames: vec![
                FramePose {
                    frame_id: 3,
                    stamp_ns: 300_000_000,
                    pose_wc: None,
                },
                FramePose {
                    frame_id: 4,
                    stamp_ns: 400_000_000,
                    pose_wc: Some(pose(1.0, 0.1)),
                },
                FramePose {
                    frame_id: 6,
                    stamp_ns: 600_000_000,
                    pose_wc: Some(pose(3.0, 0.3)),
                },
            ],
            keyframes: 1,
            restarts: 0,
        };
        let (kitti, filled, n) = t.to_text(TrajFormat::Kitti);
        assert_eq!((filled, n), (2, 4));
        let lines: Vec<&str> = kitti.lines().collect();
        assert_eq!(
            lines[0],
            format_rows(
                &[TrajRow {
                    frame: 3,
                    stamp_s: 0.3,
                    pose: Se3::identity()
                }],
                TrajFormat::Kitti
            )
            .trim_end()
        );
        assert_eq!(lines[2], lines[1], "frame 5 repeats frame 4");
        let (idx, _, n) = t.to_text(TrajFormat::KittiIndexed);
        assert_eq!(n, 2);
        assert!(idx.starts_with("4 ") && idx.lines().nth(1).unwrap().starts_with("6 "));
        assert_eq!(idx.lines().next().unwrap().split_whitespace().count(), 13);
        let (tum, _, _) = t.to_text(TrajFormat::Tum);
        let v: Vec<f64> = tum
            .lines()
            .nth(1)
            .unwrap()
            .split_whitespace()
            .map(|x| x.parse().unwrap())
            .collect();
        assert_eq!(v[0], 0.6);
        assert_eq!((v[1], v[3]), (3.0, 6.0));
        let q = pose(3.0, 0.3).rotation;
        assert_eq!((v[4], v[5], v[6], v[7]), (q.i, q.j, q.k, q.w));
    }
}
