//! Restart that resumes: what a restarted service takes over from its predecessors, read from
//! the run's recording (deterministic replay as crash recovery).
//!
//! A service's *final output* is the last message it publishes for an input (the mapper's
//! camera_pose, the front-end's frame_features, a shape worker's shape_result). Every input
//! named by a recorded final output of an earlier incarnation was completely handled. A
//! restarted service
//! 1. re-runs, without publishing, the inputs of its predecessors' first `outputs` recorded
//!    final outputs, in the order they were consumed: a stateful service (the mapper) is then
//!    exactly where its predecessor was after them ([`ResumePlan::rebuild`]);
//! 2. skips those inputs when they arrive again, and handles every later input normally. The
//!    inputs its predecessor held but never finished come again from the publishers, which
//!    keep their last messages for readers that join late (the bus's history); outputs of them
//!    the predecessor had already sent are sent again (a later incarnation's copy of the same
//!    frame; readers keep one per frame).
//!
//! Live, `outputs` is every final output the recording holds when the service restarts (the
//! recorder syncs a chunk before it acknowledges a frame, so in lockstep that is every frame
//! before the one in flight); the service reports the number in its heartbeats
//! (`Health.resumed_outputs`, recorded), and `nfslam replay` restarts the replayed service with
//! the same number, so replay of a restarted service is exact.

use crate::error::RecordError;
use crate::reader::{RecordedMessage, Recording};
use nfslam_msgs::TopicId;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// What a restarted service takes over.
#[derive(Clone, Debug, Default)]
pub struct ResumePlan {
    /// The inputs of the predecessors' first `outputs` final outputs, in consumption order,
    /// each once: re-run them without publishing.
    pub rebuild: Vec<RecordedMessage>,
    /// Predecessor final outputs covered.
    pub outputs: u64,
    /// The largest frame id among them (inputs of this frame or earlier are done).
    pub last_frame: Option<u64>,
    /// (topic, seq) of every input covered (skip them when they come again).
    pub answered: BTreeSet<(TopicId, u64)>,
}

impl ResumePlan {
    /// Whether an input was handled by a predecessor.
    pub fn answered(&self, topic: TopicId, seq: u64) -> bool {
        self.answered.contains(&(topic, seq))
    }
}

/// The plan of incarnation `incarnation` of `producer`, whose final output topic is
/// `final_output`, from the recording starting at `recording` (all its segments, the last one
/// possibly still being written). `outputs`: use exactly that many predecessor final outputs
/// (replay), else all the recording holds.
pub fn plan(
    recording: &Path,
    producer: &str,
    final_output: TopicId,
    incarnation: u64,
    outputs: Option<u64>,
) -> Result<ResumePlan, RecordError> {
    let rec = Recording::open(recording)?;
    let mut finals: Vec<Vec<(TopicId, u64)>> = Vec::new();
    let mut frames: Vec<u64> = Vec::new();
    let limit = outputs.unwrap_or(u64::MAX);
    let mut wanted: BTreeSet<(TopicId, u64)> = BTreeSet::new();
    rec.for_each_message(|m| {
        if m.topic.id == final_output
            && m.header.producer == producer
            && nfslam_msgs::incarnation_of(m.header.seq) < incarnation
            && (finals.len() as u64) < limit
        {
            wanted.extend(m.header.inputs.iter().copied());
            finals.push(m.header.inputs.clone());
            frames.push(m.header.frame_id);
        }
        Ok(())
    })?;
    // A second pass for the inputs: one may be recorded after the output naming it (the
    // recorder drains topic by topic).
    let mut inputs: BTreeMap<(TopicId, u64), RecordedMessage> = BTreeMap::new();
    if !wanted.is_empty() {
        rec.for_each_message(|m| {
            let key = (m.topic.id, m.header.seq);
            if m.header.producer != producer && wanted.contains(&key) {
                inputs.entry(key).or_insert(m);
            }
            Ok(())
        })?;
    }
    let mut plan = ResumePlan {
        outputs: finals.len() as u64,
        last_frame: frames.iter().copied().max(),
        ..ResumePlan::default()
    };
    for refs in &finals {
        for key in refs {
            if plan.answered.insert(*key)
                && let Some(m) = inputs.remove(key)
            {
                plan.rebuild.push(m);
            }
        }
    }
    Ok(plan)
}
