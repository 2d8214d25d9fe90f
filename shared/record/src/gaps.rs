//! Sequence-gap detection per (topic, producer).

use std::collections::BTreeMap;

/// A break in a producer's sequence numbers on one topic.
///
/// `got_seq > expected_seq`: messages `expected_seq..got_seq` are missing.
/// `got_seq < expected_seq`: the producer went back (restarted or repeated a message).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Gap {
    /// Topic name (`stereo_frame`, ...).
    pub topic: String,
    /// Producer name from the message header.
    pub producer: String,
    /// The sequence number that should have come next (0 for a producer's first message).
    pub expected_seq: u64,
    /// The sequence number that came.
    pub got_seq: u64,
}

impl Gap {
    /// Number of messages missing (0 when the producer went back).
    pub fn missing(&self) -> u64 {
        self.got_seq.saturating_sub(self.expected_seq)
    }
}

impl std::fmt::Display for Gap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.got_seq > self.expected_seq {
            let last = self.got_seq - 1;
            if last == self.expected_seq {
                write!(
                    f,
                    "topic {} producer {}: seq {} missing",
                    self.topic, self.producer, self.expected_seq
                )
            } else {
                write!(
                    f,
                    "topic {} producer {}: seqs {}..={} missing ({} messages)",
                    self.topic,
                    self.producer,
                    self.expected_seq,
                    last,
                    self.missing()
                )
            }
        } else {
            write!(
                f,
                "topic {} producer {}: seq went back to {} where {} was expected (restart or repeat)",
                self.topic, self.producer, self.got_seq, self.expected_seq
            )
        }
    }
}

/// A producer that came back in a later incarnation (restarted by the launcher): it numbers
/// its messages from `incarnation << INCARNATION_SHIFT`, so this is not a loss.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Restart {
    /// Topic name.
    pub topic: String,
    /// Producer name.
    pub producer: String,
    /// The new incarnation (1 for the first restart).
    pub incarnation: u64,
    /// The sequence number the previous incarnation would have used next (its messages
    /// before it died were all recorded).
    pub previous_next_seq: u64,
}

impl std::fmt::Display for Restart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "topic {} producer {}: restarted (incarnation {}) after seq {}",
            self.topic,
            self.producer,
            self.incarnation,
            self.previous_next_seq.wrapping_sub(1)
        )
    }
}

/// Tracks the next expected sequence number of every (topic, producer) and records gaps.
/// Every producer is expected to start at the first number of its lane (0 for most, see
/// `nfslam_msgs::LANE_SHIFT`), or at the start of a later incarnation of that lane
/// (`nfslam_msgs::first_seq(k, lane)`, a restart: recorded apart, not a gap).
#[derive(Clone, Debug, Default)]
pub struct GapTracker {
    next: BTreeMap<(String, String), u64>,
    gaps: Vec<Gap>,
    restarts: Vec<Restart>,
}

impl GapTracker {
    /// An empty tracker.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records one message; returns true when it broke the sequence.
    pub fn observe(&mut self, topic: &str, producer: &str, seq: u64) -> bool {
        let key = (topic.to_string(), producer.to_string());
        // A producer starts at the first number of its lane (shape workers: lane k + 1).
        let lane_start = nfslam_msgs::first_seq(0, nfslam_msgs::lane_of(seq));
        let expected = self.next.get(&key).copied().unwrap_or(lane_start);
        self.next.insert(key, seq.wrapping_add(1));
        let new_life = nfslam_msgs::incarnation_of(seq) > nfslam_msgs::incarnation_of(expected)
            && seq
                == nfslam_msgs::first_seq(
                    nfslam_msgs::incarnation_of(seq),
                    nfslam_msgs::lane_of(expected),
                );
        if new_life {
            self.restarts.push(Restart {
                topic: topic.to_string(),
                producer: producer.to_string(),
                incarnation: nfslam_msgs::incarnation_of(seq),
                previous_next_seq: expected,
            });
            false
        } else if seq != expected {
            self.gaps.push(Gap {
                topic: topic.to_string(),
                producer: producer.to_string(),
                expected_seq: expected,
                got_seq: seq,
            });
            true
        } else {
            false
        }
    }

    /// The gaps seen so far, in the order they were seen.
    pub fn gaps(&self) -> &[Gap] {
        &self.gaps
    }

    /// The producer restarts seen so far, in the order they were seen.
    pub fn restarts(&self) -> &[Restart] {
        &self.restarts
    }

    /// The (topic, producer) pairs seen, with the number of the next expected message.
    pub fn producers(&self) -> impl Iterator<Item = (&str, &str, u64)> {
        self.next
            .iter()
            .map(|((t, p), n)| (t.as_str(), p.as_str(), *n))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_new_incarnation_is_a_restart_not_a_gap() {
        let k1 = 1u64 << nfslam_msgs::INCARNATION_SHIFT;
        let mut t = GapTracker::new();
        for s in [0, 1, 2] {
            assert!(!t.observe("a", "p", s));
        }
        assert!(!t.observe("a", "p", k1), "incarnation 1 starts at 1 << 40");
        assert!(!t.observe("a", "p", k1 + 1));
        assert!(
            t.observe("a", "p", k1 + 3),
            "a loss inside an incarnation is a gap"
        );
        assert!(
            t.observe("a", "p", 5),
            "going back to an older incarnation is a gap"
        );
        assert!(
            t.observe("b", "p", k1 + 4),
            "a new life must start at its base"
        );
        assert_eq!(t.gaps().len(), 3);
        assert_eq!(t.restarts().len(), 1);
        assert_eq!(t.restarts()[0].incarnation, 1);
        assert_eq!(t.restarts()[0].previous_next_seq, 3);
    }

    #[test]
    fn a_producer_starts_in_its_lane() {
        let lane2 = nfslam_msgs::first_seq(0, 2);
        let mut t = GapTracker::new();
        assert!(!t.observe("r", "w1", lane2), "lane 2 starts at 2 << 32");
        assert!(!t.observe("r", "w1", lane2 + 1));
        assert!(!t.observe("r", "w1", nfslam_msgs::first_seq(1, 2)));
        assert!(
            t.observe("r", "w2", lane2 + 3),
            "a late start in a lane is a gap"
        );
        assert!(
            t.observe("r", "w1", nfslam_msgs::first_seq(2, 3)),
            "a restart keeps its lane"
        );
        assert_eq!(t.restarts().len(), 1);
        assert_eq!(t.gaps().len(), 2);
    }

    #[test]
    fn detects_missing_and_repeated_sequence_numbers() {
        let mut t = GapTracker::new();
        for s in [0, 1, 2] {
            assert!(!t.observe("a", "p", s));
        }
        assert!(!t.observe("a", "q", 0), "producers are tracked apart");
        assert!(t.observe("a", "p", 5));
        assert!(!t.observe("a", "p", 6));
        assert!(t.observe("a", "p", 6), "a repeat is reported");
        assert!(t.observe("b", "p", 3), "a late start is a gap from 0");
        let g = t.gaps();
        assert_eq!(g.len(), 3);
        assert_eq!((g[0].expected_seq, g[0].got_seq, g[0].missing()), (3, 5, 2));
        assert_eq!(
            g[0].to_string(),
            "topic a producer p: seqs 3..=4 missing (2 messages)"
        );
        assert_eq!((g[1].expected_seq, g[1].got_seq, g[1].missing()), (7, 6, 0));
        assert_eq!((g[2].topic.as_str(), g[2].expected_seq), ("b", 0));
    }
}
