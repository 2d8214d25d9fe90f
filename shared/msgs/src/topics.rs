//! The registry of topics: names, schema versions and binary schemas.
//!
//! A topic's `VERSION` changes whenever its schema does; `FINGERPRINT` (FNV-1a 64 of the
//! binary schema) lets a test catch a schema edit that forgot to bump the version.

use crate::generated::nfslam::msgs as g;
use flatbuffers::{Follow, InvalidFlatbuffer, Verifiable};

/// A topic of the system, tied to the root table of its schema.
pub trait Topic: 'static + Send + Sync + std::fmt::Debug {
    /// The generated root table type.
    type Root<'a>: Follow<'a, Inner = Self::Root<'a>> + Verifiable;
    /// Static description of the topic.
    const INFO: &'static TopicInfo;
    /// The header of a message.
    fn header<'a>(root: &Self::Root<'a>) -> g::Header<'a>;
    /// Verifies `bytes` and returns the root table read in place.
    fn root(bytes: &[u8]) -> Result<Self::Root<'_>, InvalidFlatbuffer> {
        flatbuffers::root::<Self::Root<'_>>(bytes)
    }
}

/// Static description of one topic.
#[derive(Debug)]
pub struct TopicInfo {
    /// Topic id used in input references.
    pub id: g::TopicId,
    /// Short name, used in service names and MCAP channel topics (`/<name>`).
    pub name: &'static str,
    /// Fully qualified root table name, the MCAP schema name.
    pub schema_name: &'static str,
    /// Schema version, checked on connect and on replay.
    pub version: u32,
    /// FNV-1a 64 of `bfbs`, recorded when `version` was last bumped.
    pub fingerprint: u64,
    /// Binary schema (`flatc -b --schema`).
    pub bfbs: &'static [u8],
    /// Verifies a buffer of this topic and returns its header fields.
    pub header_of: fn(&[u8]) -> Result<HeaderView, InvalidFlatbuffer>,
}

/// Environment variable the launcher sets for a restarted service: its incarnation (1 for
/// the first restart, ...). Unset means 0.
pub const INCARNATION_ENV: &str = "NFSLAM_INCARNATION";

/// A producer's sequence numbers carry its incarnation in the bits from here up: incarnation
/// `k` numbers its messages of every topic from `k << INCARNATION_SHIFT`, so a restarted
/// service neither repeats the sequence numbers of its previous life (inputs stay
/// unambiguous) nor looks like lost messages to the recorder.
pub const INCARNATION_SHIFT: u32 = 40;

/// The incarnation a sequence number belongs to.
pub fn incarnation_of(seq: u64) -> u64 {
    seq >> INCARNATION_SHIFT
}

/// Below the incarnation, a producer's lane (bits `LANE_SHIFT..INCARNATION_SHIFT`): processes
/// of one kind that publish on the same topic (shape worker `k` uses lane `k + 1`, every other
/// process lane 0) number their messages from `lane << LANE_SHIFT`, so that `(topic, seq)`
/// input references stay unambiguous across them.
pub const LANE_SHIFT: u32 = 32;

/// Number of lanes (`2^(INCARNATION_SHIFT - LANE_SHIFT)`).
pub const LANES: u64 = 1 << (INCARNATION_SHIFT - LANE_SHIFT);

/// The lane a sequence number belongs to.
pub fn lane_of(seq: u64) -> u64 {
    (seq >> LANE_SHIFT) & (LANES - 1)
}

/// The first sequence number of a producer in `lane` and `incarnation`.
pub fn first_seq(incarnation: u64, lane: u64) -> u64 {
    (incarnation << INCARNATION_SHIFT) | (lane << LANE_SHIFT)
}

/// Owned copy of a message header.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HeaderView {
    /// Logical clock.
    pub frame_id: u64,
    /// Capture stamp in nanoseconds.
    pub stamp_ns: u64,
    /// Producer sequence number.
    pub seq: u64,
    /// Producer name.
    pub producer: String,
    /// Inputs consumed since the previous output: (topic, producer sequence number).
    pub inputs: Vec<(g::TopicId, u64)>,
}

impl HeaderView {
    /// Copies a generated header.
    pub fn from_header(h: &g::Header<'_>) -> Self {
        Self {
            frame_id: h.frame_id(),
            stamp_ns: h.stamp_ns(),
            seq: h.seq(),
            producer: h.producer().unwrap_or_default().to_string(),
            inputs: h
                .inputs()
                .map(|v| v.iter().map(|r| (r.topic(), r.seq())).collect())
                .unwrap_or_default(),
        }
    }
}

/// FNV-1a 64-bit hash.
pub fn fingerprint(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

macro_rules! topics {
    ($( $marker:ident => $root:ident, $id:ident, $name:literal, $file:literal, v $version:literal, $fp:literal; )*) => {
        $(
            #[doc = concat!("Marker for the `", $name, "` topic (root table `", stringify!($root), "`).")]
            #[derive(Debug, Clone, Copy, Default)]
            pub struct $marker;

            impl Topic for $marker {
                type Root<'a> = g::$root<'a>;
                const INFO: &'static TopicInfo = &TopicInfo {
                    id: g::TopicId::$id,
                    name: $name,
                    schema_name: concat!("nfslam.msgs.", stringify!($root)),
                    version: $version,
                    fingerprint: $fp,
                    bfbs: include_bytes!(concat!("../bfbs/", $file, ".bfbs")),
                    header_of: |bytes| {
                        let root = flatbuffers::root::<g::$root<'_>>(bytes)?;
                        Ok(HeaderView::from_header(&root.header()))
                    },
                };
                fn header<'a>(root: &Self::Root<'a>) -> g::Header<'a> {
                    root.header()
                }
            }
        )*

        /// Every topic, in `TopicId` order.
        pub static TOPICS: &[&TopicInfo] = &[$( <$marker as Topic>::INFO ),*];
    };
}

/// Topic markers, one per root table.
pub mod markers {
    use super::*;
    topics! {
        StereoFrameTopic => StereoFrame, StereoFrame, "stereo_frame", "stereo_frame", v 1, 0x6e1712ed979ef2dd;
        DetectionsTopic => Detections, Detections, "detections", "detections", v 1, 0x30e08399259bc11b;
        FrameFeaturesTopic => FrameFeatures, FrameFeatures, "frame_features", "frame_features", v 2, 0xcecc1cff58e7df23;
        CameraPoseTopic => CameraPose, CameraPose, "camera_pose", "camera_pose", v 1, 0xb6d0e8ea8df83678;
        KeyframeUpdateTopic => KeyframeUpdate, KeyframeUpdate, "keyframe_update", "keyframe_update", v 1, 0x3806c8b47bfa42dd;
        MapUpdateTopic => MapUpdate, MapUpdate, "map_update", "map_update", v 2, 0xe0ebf54b325d58b8;
        ShapeJobTopic => ShapeJob, ShapeJob, "shape_job", "shape_job", v 3, 0x5bbb24667dfbf08c;
        ShapeResultTopic => ShapeResult, ShapeResult, "shape_result", "shape_result", v 3, 0x2691627b3994e3a8;
        ObjectUpdateTopic => ObjectUpdate, ObjectUpdate, "object_update", "object_update", v 2, 0xa931ebba369b9ffc;
        HealthTopic => Health, Health, "health", "health", v 2, 0x476772aa9dff5681;
    }
}

pub use markers::TOPICS;

/// The topic with this id.
pub fn topic_by_id(id: g::TopicId) -> Option<&'static TopicInfo> {
    TOPICS.iter().copied().find(|t| t.id == id)
}

/// The topic with this short name (`stereo_frame`, ...).
pub fn topic_by_name(name: &str) -> Option<&'static TopicInfo> {
    TOPICS.iter().copied().find(|t| t.name == name)
}

/// Verifies a buffer of topic `id` and returns its header.
pub fn header_of(id: g::TopicId, bytes: &[u8]) -> Result<HeaderView, InvalidFlatbuffer> {
    match topic_by_id(id) {
        Some(t) => (t.header_of)(bytes),
        None => Err(InvalidFlatbuffer::Unaligned {
            position: 0,
            unaligned_type: "unknown topic id".into(),
            error_trace: Default::default(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topic_ids_match_registry_order() {
        for (i, t) in TOPICS.iter().enumerate() {
            assert_eq!(t.id.0 as usize, i, "{} is out of TopicId order", t.name);
            assert_eq!(topic_by_name(t.name).unwrap().id, t.id);
        }
        assert_eq!(TOPICS.len(), g::TopicId::ENUM_VALUES.len());
    }

    #[test]
    fn schema_fingerprints_match_versions() {
        let mut stale = Vec::new();
        for t in TOPICS {
            let fp = fingerprint(t.bfbs);
            if fp != t.fingerprint {
                stale.push(format!(
                    "{} (v{}): fingerprint is {fp:#x}",
                    t.name, t.version
                ));
            }
        }
        assert!(
            stale.is_empty(),
            "schemas changed without a version bump; bump each version and record the new \
             fingerprint in shared/msgs/src/topics.rs: {stale:#?}"
        );
    }
}
