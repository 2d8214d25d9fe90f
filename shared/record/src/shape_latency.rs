//! Shape-job latency in logical time, from a recording: every ShapeJob the mapper issued,
//! the ShapeResult that answers it (a result's header names its job: `(shape_job, seq)`),
//! and the mapper frame that applied the result (the mapper names each result it consumed,
//! before the frame's FrameFeatures, in the `inputs` of that frame's outputs). The delay is
//! counted in frames and in keyframes (KeyframeUpdates of the frames in between).
//!
//! The pairing follows the header references only, never the order of the file (the
//! recorder's interleaving of topics is not deterministic), and the payloads are checked
//! against it: a result whose `(object_id, revision)` is not its job's is reported in
//! [`ShapeLatencies::mismatched`]. Wall time is not in a recording (MCAP `log_time` is the
//! capture stamp, see the crate docs): the issue and application frames found here are the
//! keys into the mapper's profile for that.

use crate::{RecordError, Recording};
use nfslam_msgs::TopicId;
use serde::Serialize;
use std::collections::BTreeMap;

/// One ShapeJob message of the recording and what became of it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct JobLatency {
    /// The job's object.
    pub object_id: u64,
    /// The job's per-object revision.
    pub revision: u32,
    /// The worker it went to.
    pub worker: u32,
    /// The job's sequence number (mapper).
    pub job_seq: u64,
    /// Frame id of the job's header: the frame whose outputs carried it (a job re-sent to a
    /// restarted worker carries the last frame processed before).
    pub issued_frame: u64,
    /// The ShapeResult naming this job, if one was recorded (the first, by sequence number).
    pub result_seq: Option<u64>,
    /// Frame id of the first mapper output naming that result: the frame before whose
    /// tracking the result was applied.
    pub applied_frame: Option<u64>,
    /// `applied_frame - issued_frame`: 1 when the result was applied right before the frame
    /// after the one that issued the job.
    pub frames: Option<u64>,
    /// Keyframes the mapper made after issuing the job and before applying its result
    /// (KeyframeUpdates with `issued_frame < frame_id < applied_frame`).
    pub keyframes: Option<u64>,
}

/// The shape jobs of a recording with their logical latency.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct ShapeLatencies {
    /// Every ShapeJob message, by sequence number.
    pub jobs: Vec<JobLatency>,
    /// ShapeResults recorded.
    pub results: u64,
    /// Results naming no recorded job (or no job at all).
    pub orphan_results: u64,
    /// Results whose payload `(object_id, revision)` differs from the job their header
    /// names, as text (should be empty).
    pub mismatched: Vec<String>,
}

impl ShapeLatencies {
    /// Jobs that got a recorded result.
    pub fn answered(&self) -> usize {
        self.jobs.iter().filter(|j| j.result_seq.is_some()).count()
    }

    /// Jobs whose result the mapper applied (named in its outputs).
    pub fn applied(&self) -> impl Iterator<Item = &JobLatency> {
        self.jobs.iter().filter(|j| j.applied_frame.is_some())
    }
}

struct ResultInfo {
    seq: u64,
    job_seq: Option<u64>,
    object_id: u64,
    revision: u32,
}

fn invalid(rec: &Recording, topic: &str, detail: String) -> RecordError {
    RecordError::InvalidMessage {
        path: rec.path().to_path_buf(),
        topic: topic.into(),
        schema: String::new(),
        what: "a message read for the shape-job latency".into(),
        detail,
    }
}

/// Pairs every ShapeJob with its ShapeResult and the mapper frame that applied it.
pub fn shape_latencies(rec: &Recording) -> Result<ShapeLatencies, RecordError> {
    // seq -> (object, revision, worker, frame)
    let mut jobs: BTreeMap<u64, (u64, u32, u32, u64)> = BTreeMap::new();
    let mut results: Vec<ResultInfo> = Vec::new();
    // result seq -> first frame of a mapper output naming it
    let mut consumed: BTreeMap<u64, u64> = BTreeMap::new();
    let mut keyframe_frames: Vec<u64> = Vec::new();
    rec.for_each_message(|m| {
        match m.topic.id {
            TopicId::ShapeJob => {
                let j = nfslam_msgs::root_as_shape_job(&m.bytes)
                    .map_err(|e| invalid(rec, m.topic.name, e.to_string()))?;
                jobs.insert(
                    m.header.seq,
                    (j.object_id(), j.revision(), j.worker(), m.header.frame_id),
                );
            }
            TopicId::ShapeResult => {
                let r = nfslam_msgs::root_as_shape_result(&m.bytes)
                    .map_err(|e| invalid(rec, m.topic.name, e.to_string()))?;
                let job_seq = m
                    .header
                    .inputs
                    .iter()
                    .find(|(t, _)| *t == TopicId::ShapeJob)
                    .map(|&(_, s)| s);
                results.push(ResultInfo {
                    seq: m.header.seq,
                    job_seq,
                    object_id: r.object_id(),
                    revision: r.revision(),
                });
            }
            TopicId::KeyframeUpdate if m.header.producer == "mapper" => {
                keyframe_frames.push(m.header.frame_id);
            }
            _ => {}
        }
        if m.header.producer == "mapper" {
            for &(t, s) in &m.header.inputs {
                if t == TopicId::ShapeResult {
                    let f = consumed.entry(s).or_insert(m.header.frame_id);
                    *f = (*f).min(m.header.frame_id);
                }
            }
        }
        Ok(())
    })?;
    keyframe_frames.sort_unstable();
    keyframe_frames.dedup();
    let mut out = ShapeLatencies {
        results: results.len() as u64,
        ..ShapeLatencies::default()
    };
    // job seq -> result seq (the first answering it)
    let mut answer: BTreeMap<u64, u64> = BTreeMap::new();
    for r in &results {
        let Some(job) = r.job_seq.and_then(|s| jobs.get(&s).map(|j| (s, j))) else {
            out.orphan_results += 1;
            continue;
        };
        let (job_seq, &(object_id, revision, _, _)) = job;
        if (object_id, revision) != (r.object_id, r.revision) {
            out.mismatched.push(format!(
                "shape_result seq {} (object {} revision {}) names shape_job seq {job_seq} (object {object_id} revision {revision})",
                r.seq, r.object_id, r.revision
            ));
            continue;
        }
        let a = answer.entry(job_seq).or_insert(r.seq);
        *a = (*a).min(r.seq);
    }
    for (&job_seq, &(object_id, revision, worker, issued_frame)) in &jobs {
        let result_seq = answer.get(&job_seq).copied();
        let applied_frame = result_seq.and_then(|s| consumed.get(&s).copied());
        let (frames, keyframes) = match applied_frame {
            Some(a) => {
                let lo = keyframe_frames.partition_point(|&f| f <= issued_frame);
                let hi = keyframe_frames.partition_point(|&f| f < a);
                (
                    Some(a.saturating_sub(issued_frame)),
                    Some(hi.saturating_sub(lo) as u64),
                )
            }
            None => (None, None),
        };
        out.jobs.push(JobLatency {
            object_id,
            revision,
            worker,
            job_seq,
            issued_frame,
            result_seq,
            applied_frame,
            frames,
            keyframes,
        });
    }
    Ok(out)
}
