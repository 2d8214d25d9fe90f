//! What `nfslam replay` feeds a replayed service: the recorded inputs its outputs name, life by
//! life (one process per recorded incarnation).
//!
//! Each output names the inputs (topic, producer sequence number) its service consumed since its
//! previous output. Within one life an input is consumed once, so it is fed once: before the
//! first output naming it. A later life is a new process on a fresh bus: it consumes again
//! what its predecessor took but never finished (the publishers keep their last messages for a
//! reader that joins late: a restarted detector re-sends the detections of the frame it was
//! killed on, naming that frame again), so each life is fed every input its own outputs name,
//! whatever an earlier life was fed. Which of those inputs a life skips as already answered is
//! decided by its resume point (`Health.resumed_outputs`, see [`crate::resume`]), never by
//! what the recorder happened to hold when it restarted.

use crate::reader::RecordedMessage;
use nfslam_msgs::TopicId;
use std::collections::{BTreeMap, BTreeSet};

/// An input reference that several producers' messages answer (recordings made before lanes:
/// shape workers' heartbeats sharing numbers).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AmbiguousInput {
    /// Topic of the reference.
    pub topic: TopicId,
    /// Sequence number of the reference.
    pub seq: u64,
    /// The producers that published that number.
    pub producers: Vec<String>,
}

impl std::fmt::Display for AmbiguousInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = nfslam_msgs::topic_by_id(self.topic).map_or("?", |t| t.name);
        write!(
            f,
            "{name} seq {} was published by {} producers ({}): the input reference is ambiguous",
            self.seq,
            self.producers.len(),
            self.producers.join(", ")
        )
    }
}

impl std::error::Error for AmbiguousInput {}

/// The recorded messages of a service's input topics, by (topic, sequence number).
#[derive(Debug)]
pub struct InputIndex<'a> {
    by_ref: BTreeMap<(TopicId, u64), Vec<&'a RecordedMessage>>,
}

impl<'a> InputIndex<'a> {
    /// Indexes the messages of `topics` among `messages`. Several producers of a topic may share
    /// numbers; only a reference to such a number is ambiguous.
    pub fn new(messages: &'a [RecordedMessage], topics: &[TopicId]) -> Self {
        let mut by_ref: BTreeMap<(TopicId, u64), Vec<&'a RecordedMessage>> = BTreeMap::new();
        for m in messages.iter().filter(|m| topics.contains(&m.topic.id)) {
            by_ref
                .entry((m.topic.id, m.header.seq))
                .or_default()
                .push(m);
        }
        Self { by_ref }
    }

    /// The feed of one life of the replayed service: nothing fed yet.
    pub fn life(&self) -> LifeFeed<'_, 'a> {
        LifeFeed {
            index: self,
            fed: BTreeSet::new(),
        }
    }
}

/// What one life (incarnation) of a replayed service has been fed.
#[derive(Debug)]
pub struct LifeFeed<'i, 'a> {
    index: &'i InputIndex<'a>,
    fed: BTreeSet<(TopicId, u64)>,
}

impl<'a> LifeFeed<'_, 'a> {
    /// The recorded inputs to publish before `output`, in the order it consumed them: those it
    /// names that this life was not fed yet and that the recording holds (an input the
    /// recording lost is not fed; the service then decides as it did without it).
    pub fn inputs_of(
        &mut self,
        output: &RecordedMessage,
    ) -> Result<Vec<&'a RecordedMessage>, AmbiguousInput> {
        let mut out = Vec::new();
        for &(topic, seq) in &output.header.inputs {
            let Some(found) = self.index.by_ref.get(&(topic, seq)) else {
                continue;
            };
            if !self.fed.insert((topic, seq)) {
                continue; // named again in this life: it was consumed once
            }
            match found[..] {
                [input] => out.push(input),
                _ => {
                    return Err(AmbiguousInput {
                        topic,
                        seq,
                        producers: found.iter().map(|m| m.header.producer.clone()).collect(),
                    });
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nfslam_msgs::HeaderView;

    fn msg(
        topic: TopicId,
        producer: &str,
        frame: u64,
        seq: u64,
        inputs: &[(TopicId, u64)],
    ) -> RecordedMessage {
        RecordedMessage {
            topic: nfslam_msgs::topic_by_id(topic).expect("registered"),
            header: HeaderView {
                frame_id: frame,
                stamp_ns: frame,
                seq,
                producer: producer.into(),
                inputs: inputs.to_vec(),
            },
            bytes: vec![frame as u8, seq as u8],
        }
    }

    const LIFE1: u64 = 1 << 40;

    /// The detector killed at frame 2 after it had published frame 2's detections: the
    /// restarted detector (its resume point covers frames 0 and 1) re-sends frame 2's
    /// detections from the frame it takes again. Its replayed life must be fed frame 2 again.
    #[test]
    fn a_later_life_is_fed_what_it_consumed_again() {
        let sf = TopicId::StereoFrame;
        let det = TopicId::Detections;
        let recorded = vec![
            msg(sf, "player", 0, 0, &[]),
            msg(det, "detector", 0, 0, &[(sf, 0)]),
            msg(sf, "player", 1, 1, &[]),
            msg(det, "detector", 1, 1, &[(sf, 1)]),
            msg(sf, "player", 2, 2, &[]),
            msg(det, "detector", 2, 2, &[(sf, 2)]),
            msg(det, "detector", 2, LIFE1, &[(sf, 2)]),
            msg(sf, "player", 3, 3, &[]),
            msg(det, "detector", 3, LIFE1 + 1, &[(sf, 3)]),
        ];
        let index = InputIndex::new(&recorded, &[sf]);
        let outputs: Vec<&RecordedMessage> =
            recorded.iter().filter(|m| m.topic.id == det).collect();
        let fed = |life: &mut LifeFeed<'_, '_>, o: &RecordedMessage| -> Vec<u64> {
            life.inputs_of(o)
                .unwrap()
                .iter()
                .map(|m| m.header.seq)
                .collect()
        };
        let mut life0 = index.life();
        for (i, o) in outputs[..3].iter().enumerate() {
            assert_eq!(fed(&mut life0, o), vec![i as u64]);
        }
        let mut life1 = index.life();
        assert_eq!(fed(&mut life1, outputs[3]), vec![2], "frame 2 fed again");
        assert_eq!(fed(&mut life1, outputs[4]), vec![3]);
    }

    /// Within one life an input named by two outputs (consumed once) is fed once; an input the
    /// recording does not hold is not fed.
    #[test]
    fn within_a_life_an_input_is_fed_once() {
        let sr = TopicId::ShapeResult;
        let ff = TopicId::FrameFeatures;
        let recorded = vec![
            msg(ff, "frontend", 0, 0, &[]),
            msg(sr, "shape-worker-0", 0, 7, &[]),
            msg(TopicId::ObjectUpdate, "mapper", 0, 0, &[(sr, 7), (ff, 0)]),
            msg(
                TopicId::CameraPose,
                "mapper",
                0,
                0,
                &[(sr, 7), (ff, 0), (ff, 9)],
            ),
        ];
        let index = InputIndex::new(&recorded, &[ff, sr]);
        let mut life = index.life();
        let first: Vec<u64> = life
            .inputs_of(&recorded[2])
            .unwrap()
            .iter()
            .map(|m| m.header.seq)
            .collect();
        assert_eq!(first, vec![7, 0]);
        assert!(life.inputs_of(&recorded[3]).unwrap().is_empty());
    }

    #[test]
    fn a_number_two_producers_share_is_ambiguous() {
        let h = TopicId::Health;
        let recorded = vec![
            msg(h, "shape-worker-0", 0, 3, &[]),
            msg(h, "shape-worker-1", 0, 3, &[]),
            msg(TopicId::CameraPose, "mapper", 0, 0, &[(h, 3)]),
        ];
        let index = InputIndex::new(&recorded, &[h]);
        let e = index.life().inputs_of(&recorded[2]).unwrap_err();
        assert_eq!(e.producers, vec!["shape-worker-0", "shape-worker-1"]);
    }
}
