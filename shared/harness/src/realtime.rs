//! The realtime half of the whole-graph benchmark (`nfslam bench graph --objects`, issue 11):
//! from one run's recording and its services' profiles, whether every frame the player
//! published came through, whether tracking ever waited for the shape workers, and the
//! latency of a shape job from its issue to its result being applied by the mapper.
//!
//! - Frames: the player's count (its run summary) against the recorded StereoFrames and
//!   CameraPoses (one per frame the mapper decided); `dropped` is the difference, gaps are the
//!   recorder's sequence gaps.
//! - Waiting: the mapper's `hold` spans (a frame held for its due shape results: lockstep
//!   only), its heartbeats that report it blocked in a publish (e.g. on a shape worker's full
//!   `shape_job` buffer), its `apply`, `publish` spans, and the time a frame's features waited
//!   in the mapper before tracking began (end of `decode` to start of `track`: frames queued
//!   behind a slow one).
//! - Shape-job latency in logical time (frames and keyframes,
//!   [`nfslam_record::shape_latency`]) and in wall time on the mapper's own clock: from the
//!   start of the `publish` span of the frame whose outputs carried the job (it begins with
//!   that frame's keyframe and map updates, so this is early by their publishing, well under
//!   a millisecond) to the end of the `apply` span before the frame that applied the result;
//!   with the part up to the worker's publish of the result (the worker's k-th `publish` span
//!   is its k-th result: one per job, in order). Wall time is measured here only; no service
//!   decides anything by it.
//! - The player's lateness: the end of each frame's `publish` against the schedule of the
//!   capture stamps (first frame as the origin), a frame delivered late because the graph
//!   held the player back.

use anyhow::{Context, Result};
use nfslam_msgs::{INCARNATION_SHIFT, LANE_SHIFT, TopicId};
use nfslam_profile::Profile;
use nfslam_record::Recording;
use nfslam_record::shape_latency::{ShapeLatencies, shape_latencies};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

/// Median, 90th percentile and largest of a set of values.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Quantiles {
    /// Values.
    pub count: usize,
    /// Median (nearest rank).
    pub p50: f64,
    /// 90th percentile (nearest rank).
    pub p90: f64,
    /// Largest.
    pub max: f64,
}

impl Quantiles {
    /// Of `v` (any order); `None` when empty.
    pub fn of(mut v: Vec<f64>) -> Option<Self> {
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let q = nfslam_profile::summary::quantile;
        Some(Self {
            count: v.len(),
            p50: q(&v, 0.5),
            p90: q(&v, 0.9),
            max: *v.last().expect("non-empty"),
        })
    }
}

/// What one run shows.
#[derive(Clone, Debug, Serialize)]
pub struct RealtimeReport {
    /// Frames the player published (its run summary).
    pub frames_published: u64,
    /// StereoFrames recorded.
    pub stereo_frames_recorded: u64,
    /// CameraPoses recorded (one per frame the mapper decided).
    pub camera_poses_recorded: u64,
    /// Of those, poses whose tracking state is not `Ok`.
    pub poses_not_ok: u64,
    /// `frames_published - camera_poses_recorded` (0 when nothing was dropped).
    pub dropped: u64,
    /// Sequence gaps the recording shows (messages missing).
    pub gap_messages: u64,
    /// The player's lateness against the capture schedule, ms.
    pub player_late_ms: Option<Quantiles>,
    /// Frames the mapper held for shape results (`hold` spans) and their total, ms.
    pub mapper_holds: (usize, f64),
    /// Mapper heartbeats recorded, and those reporting it blocked in a publish, by topic.
    pub mapper_beats: u64,
    /// Blocked mapper heartbeats per topic.
    pub mapper_blocked: BTreeMap<String, u64>,
    /// Features received to tracking begun, per frame, ms.
    pub mapper_queue_ms: Option<Quantiles>,
    /// Applying the results taken before a frame (frames with results), ms.
    pub mapper_apply_ms: Option<Quantiles>,
    /// The mapper's `track` per frame, ms.
    pub mapper_track_ms: Option<Quantiles>,
    /// The mapper's `publish` per frame (jobs included), ms.
    pub mapper_publish_ms: Option<Quantiles>,
    /// ShapeJob messages, answered, applied; results whose payload contradicts their header.
    pub jobs: usize,
    /// Jobs with a recorded result.
    pub answered: usize,
    /// Jobs whose result the mapper applied.
    pub applied: usize,
    /// Results naming a job of another object or revision (should be 0).
    pub mismatched: usize,
    /// Issue to applied, wall, ms (mapper clock).
    pub latency_ms: Option<Quantiles>,
    /// Issue to the worker's publish of the result, wall, ms.
    pub answer_ms: Option<Quantiles>,
    /// Issue to applied, frames.
    pub latency_frames: Option<Quantiles>,
    /// Issue to applied, keyframes made in between.
    pub latency_keyframes: Option<Quantiles>,
    /// The workers' fits, ms.
    pub fit_ms: Option<Quantiles>,
}

/// Spans `(service, name)` by frame: the first of each frame.
fn spans_by_frame<'a>(
    profiles: &'a [Profile],
    service: &str,
    name: &str,
) -> BTreeMap<u64, &'a nfslam_profile::SpanRecord> {
    let mut out = BTreeMap::new();
    for p in profiles.iter().filter(|p| p.service == service) {
        for s in p.spans.iter().filter(|s| s.name == name) {
            out.entry(s.frame).or_insert(s);
        }
    }
    out
}

fn durations_ms(profiles: &[Profile], service: &str, name: &str) -> Vec<f64> {
    profiles
        .iter()
        .filter(|p| p.service == service)
        .flat_map(|p| p.spans.iter().filter(|s| s.name == name))
        .map(|s| s.dur_us as f64 / 1000.0)
        .collect()
}

fn end_us(s: &nfslam_profile::SpanRecord) -> u64 {
    s.start_us + s.dur_us
}

/// What the recording holds beyond the shape jobs: counts, stamps, tracking states, the
/// mapper's heartbeats.
struct Tally {
    stamps: BTreeMap<u64, u64>,
    poses: u64,
    poses_not_ok: u64,
    beats: u64,
    blocked: BTreeMap<String, u64>,
}

fn tally(rec: &Recording) -> Result<Tally> {
    let mut t = Tally {
        stamps: BTreeMap::new(),
        poses: 0,
        poses_not_ok: 0,
        beats: 0,
        blocked: BTreeMap::new(),
    };
    rec.for_each_message(|m| {
        match m.topic.id {
            TopicId::StereoFrame => {
                t.stamps.insert(m.header.frame_id, m.header.stamp_ns);
            }
            TopicId::CameraPose => {
                t.poses += 1;
                if let Ok(p) = nfslam_msgs::root_as_camera_pose(&m.bytes)
                    && p.state() != nfslam_msgs::TrackingState::Ok
                {
                    t.poses_not_ok += 1;
                }
            }
            TopicId::Health => {
                if let Ok(h) = nfslam_msgs::root_as_health(&m.bytes)
                    && h.service() == Some("mapper")
                {
                    t.beats += 1;
                    if h.activity() == nfslam_msgs::Activity::Blocked {
                        *t.blocked
                            .entry(h.blocked_on().unwrap_or("?").to_string())
                            .or_default() += 1;
                    }
                }
            }
            _ => {}
        }
        Ok(())
    })?;
    Ok(t)
}

/// Wall-time latencies of the applied jobs on the services' clocks: (issue -> applied,
/// issue -> the worker's publish of the result), ms.
pub fn wall_latencies(latencies: &ShapeLatencies, profiles: &[Profile]) -> (Vec<f64>, Vec<f64>) {
    let publish = spans_by_frame(profiles, "mapper", "publish");
    let apply = spans_by_frame(profiles, "mapper", "apply");
    // Each worker's result publishes in order (first incarnation).
    let worker_publish: BTreeMap<u32, Vec<u64>> = (0..64u32)
        .filter_map(|w| {
            let name = format!("shape-worker-{w}");
            let v: Vec<u64> = profiles
                .iter()
                .filter(|p| p.service == name && p.incarnation == 0)
                .flat_map(|p| p.spans.iter().filter(|s| s.name == "publish"))
                .map(end_us)
                .collect();
            (!v.is_empty()).then_some((w, v))
        })
        .collect();
    let (mut applied, mut answered) = (Vec::new(), Vec::new());
    for j in latencies.applied() {
        let Some(issue) = publish.get(&j.issued_frame).map(|s| s.start_us) else {
            continue;
        };
        if let Some(a) = j.applied_frame.and_then(|f| apply.get(&f)) {
            applied.push(end_us(a).saturating_sub(issue) as f64 / 1000.0);
        }
        if let Some(r) = j.result_seq
            && r >> INCARNATION_SHIFT == 0
            && let Some(&end) = worker_publish
                .get(&j.worker)
                .and_then(|v| v.get((r & ((1u64 << LANE_SHIFT) - 1)) as usize))
        {
            answered.push(end.saturating_sub(issue) as f64 / 1000.0);
        }
    }
    (applied, answered)
}

/// The player's lateness per frame (ms): end of its `publish` against the capture schedule
/// `stamps` (frame id -> stamp ns), the first published frame as the origin.
pub fn player_lateness(profiles: &[Profile], stamps: &BTreeMap<u64, u64>) -> Vec<f64> {
    let publish = spans_by_frame(profiles, "player", "publish");
    let Some((&f0, s0)) = publish.iter().next() else {
        return Vec::new();
    };
    let Some(&stamp0) = stamps.get(&f0) else {
        return Vec::new();
    };
    publish
        .iter()
        .filter_map(|(f, s)| {
            let stamp = *stamps.get(f)?;
            let actual = end_us(s) as f64 - end_us(s0) as f64;
            let due = (stamp as f64 - stamp0 as f64) / 1000.0;
            Some((actual - due) / 1000.0)
        })
        .collect()
}

/// The time each frame's features waited in the mapper before tracking began, ms.
pub fn mapper_queue(profiles: &[Profile]) -> Vec<f64> {
    let decode = spans_by_frame(profiles, "mapper", "decode");
    let track = spans_by_frame(profiles, "mapper", "track");
    decode
        .iter()
        .filter_map(|(f, d)| {
            let t = track.get(f)?;
            Some(t.start_us.saturating_sub(end_us(d)) as f64 / 1000.0)
        })
        .collect()
}

/// Analyses one run: its recording, its profiles, and the player's frame count.
pub fn analyse(
    recording: &Path,
    profiles: &[Profile],
    frames_published: u64,
) -> Result<RealtimeReport> {
    let rec =
        Recording::open(recording).with_context(|| format!("opening {}", recording.display()))?;
    let summary = rec.summary()?;
    let count = |name: &str| {
        summary
            .topics
            .iter()
            .find(|t| t.topic == name)
            .map_or(0, |t| t.messages)
    };
    let t = tally(&rec)?;
    let lat = shape_latencies(&rec)?;
    let (wall, answer) = wall_latencies(&lat, profiles);
    let holds = durations_ms(profiles, "mapper", "hold");
    let q = |v: Vec<f64>| Quantiles::of(v);
    Ok(RealtimeReport {
        frames_published,
        stereo_frames_recorded: count("stereo_frame"),
        camera_poses_recorded: t.poses,
        poses_not_ok: t.poses_not_ok,
        dropped: frames_published.saturating_sub(t.poses),
        gap_messages: summary.gaps.iter().map(|g| g.missing()).sum(),
        player_late_ms: q(player_lateness(profiles, &t.stamps)),
        mapper_holds: (holds.len(), holds.iter().fold(0.0, |a, b| a + b)),
        mapper_beats: t.beats,
        mapper_blocked: t.blocked,
        mapper_queue_ms: q(mapper_queue(profiles)),
        mapper_apply_ms: q(durations_ms(profiles, "mapper", "apply")),
        mapper_track_ms: q(durations_ms(profiles, "mapper", "track")),
        mapper_publish_ms: q(durations_ms(profiles, "mapper", "publish")),
        jobs: lat.jobs.len(),
        answered: lat.answered(),
        applied: lat.applied().count(),
        mismatched: lat.mismatched.len(),
        latency_ms: q(wall),
        answer_ms: q(answer),
        latency_frames: q(lat
            .applied()
            .filter_map(|j| j.frames)
            .map(|x| x as f64)
            .collect()),
        latency_keyframes: q(lat
            .applied()
            .filter_map(|j| j.keyframes)
            .map(|x| x as f64)
            .collect()),
        fit_ms: q(profiles
            .iter()
            .filter(|p| p.service.starts_with("shape-worker-"))
            .flat_map(|p| p.spans.iter().filter(|s| s.name == "fit"))
            .map(|s| s.dur_us as f64 / 1000.0)
            .collect()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nfslam_profile::SpanRecord;
    use nfslam_record::shape_latency::JobLatency;

    fn span(name: &str, frame: u64, start_us: u64, dur_us: u64) -> SpanRecord {
        SpanRecord {
            name: name.into(),
            frame,
            start_us,
            dur_us,
        }
    }

    fn profile(service: &str, spans: Vec<SpanRecord>) -> Profile {
        Profile {
            service: service.into(),
            pid: 1,
            incarnation: 0,
            cpu_user_s: 0.0,
            cpu_system_s: 0.0,
            wall_s: 0.0,
            start_us: 0,
            frames: 0,
            spans,
        }
    }

    #[test]
    fn wall_latency_runs_from_the_issuing_publish_to_the_applying_span() {
        // Job of frame 3 (mapper publish from 10_000 us), applied before frame 5 (apply
        // span 40_000..41_000 us); worker 1's second result published at 30_000 us (its first
        // at 20_000). A job applied at a frame without an apply span is left out.
        let profiles = vec![
            profile(
                "mapper",
                vec![
                    span("publish", 3, 10_000, 500),
                    span("apply", 5, 40_000, 1_000),
                    span("publish", 4, 12_000, 500),
                ],
            ),
            profile(
                "shape-worker-1",
                vec![
                    span("publish", 2, 19_000, 1_000),
                    span("publish", 3, 29_500, 500),
                ],
            ),
        ];
        let job = |seq, issued, applied, result_k: u64| JobLatency {
            object_id: 1,
            revision: seq as u32,
            worker: 1,
            job_seq: seq,
            issued_frame: issued,
            result_seq: Some((2u64 << LANE_SHIFT) + result_k),
            applied_frame: Some(applied),
            frames: Some(applied - issued),
            keyframes: Some(0),
        };
        let lat = ShapeLatencies {
            jobs: vec![job(0, 3, 5, 1), job(1, 4, 6, 0)],
            ..Default::default()
        };
        let (applied, answered) = wall_latencies(&lat, &profiles);
        assert_eq!(applied, vec![31.0]);
        assert_eq!(answered, vec![20.0, 8.0]);
    }

    #[test]
    fn lateness_and_queueing_from_spans() {
        let profiles = vec![
            profile(
                "player",
                vec![
                    span("publish", 0, 1_000_000, 1_000),
                    span("publish", 1, 1_100_000, 1_000),
                    span("publish", 2, 1_250_000, 1_000),
                ],
            ),
            profile(
                "mapper",
                vec![
                    span("decode", 0, 1_010_000, 1_000),
                    span("track", 0, 1_011_000, 5_000),
                    span("decode", 1, 1_110_000, 1_000),
                    span("track", 1, 1_120_000, 5_000),
                ],
            ),
        ];
        let stamps: BTreeMap<u64, u64> =
            [(0, 5_000_000_000), (1, 5_100_000_000), (2, 5_200_000_000)]
                .into_iter()
                .collect();
        assert_eq!(player_lateness(&profiles, &stamps), vec![0.0, 0.0, 50.0]);
        assert_eq!(mapper_queue(&profiles), vec![0.0, 9.0]);
        let q = Quantiles::of(vec![3.0, 1.0, 2.0, 10.0, 4.0]).unwrap();
        assert_eq!((q.count, q.p50, q.p90, q.max), (5, 3.0, 10.0, 10.0));
    }
}
