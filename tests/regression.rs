//! Regression against recorded outputs: the golden fixture in `recordings/` is a 3-frame
//! lockstep run of the full default graph (player -> detector -> frontend -> mapper ->
//! recorder) on `nfslam sim --preset small --seed 7`. Every service replayed alone from it,
//! and the whole graph replayed with `nfslam run --source mcap`, must reproduce every recorded
//! output byte for byte.
//!
//! A change that alters any service's output bytes (an algorithm, a message schema) fails
//! here. When the change is intended, regenerate the fixture with `scripts/regen-fixture.sh`
//! and say so in the commit.

use nfslam_msgs::TopicId;
use nfslam_record::{RecordedMessage, Recording};
use nfslam_tests::*;

const FIXTURE: &str = "recordings/sim-small-seed7-3frames.mcap";
/// The sim's instance masks of the fixture's frames (the detector's source).
const MASKS: &str = "recordings/sim-small-seed7-3frames/instance_0";
const FRAMES: usize = 3;

/// Every NF-SLAM topic a run of the default graph produces, in registry order (health is
/// diagnostics: process ids and timing).
const OUTPUT_TOPICS: [TopicId; 6] = [
    TopicId::StereoFrame,
    TopicId::Detections,
    TopicId::FrameFeatures,
    TopicId::CameraPose,
    TopicId::KeyframeUpdate,
    TopicId::MapUpdate,
];

fn fixture_messages() -> Vec<RecordedMessage> {
    Recording::open(&repo().join(FIXTURE))
        .unwrap()
        .messages()
        .unwrap()
}

fn of(msgs: &[RecordedMessage], topic: TopicId) -> Vec<&RecordedMessage> {
    msgs.iter().filter(|m| m.topic.id == topic).collect()
}

fn replay(service: &str, extra: &[&str]) -> serde_json::Value {
    let fixture = repo().join(FIXTURE);
    let mut args = vec![
        "replay",
        fixture.to_str().unwrap(),
        "--service",
        service,
        "--json",
    ];
    args.extend_from_slice(extra);
    let out = nfslam(&args);
    assert!(
        out.status.success(),
        "replay of {service} from {FIXTURE}:\n{}",
        text(&out)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn the_fixture_is_a_complete_run_of_the_default_graph() {
    let out = nfslam(&["inspect", repo().join(FIXTURE).to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", text(&out));
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["gaps"].as_array().map(Vec::len), Some(0), "{j}");
    assert_eq!(j["warnings"].as_array().map(Vec::len), Some(0), "{j}");
    let msgs = fixture_messages();
    for t in [
        TopicId::StereoFrame,
        TopicId::Detections,
        TopicId::FrameFeatures,
        TopicId::CameraPose,
    ] {
        assert_eq!(of(&msgs, t).len(), FRAMES, "{t:?}: one per frame");
    }
    assert!(!of(&msgs, TopicId::KeyframeUpdate).is_empty());
    assert!(!of(&msgs, TopicId::MapUpdate).is_empty());
    // Every frame used its detections.
    for m in of(&msgs, TopicId::FrameFeatures) {
        assert!(
            m.header
                .inputs
                .iter()
                .any(|(t, _)| *t == TopicId::Detections),
            "frame {} went without detections",
            m.header.frame_id
        );
    }
}

/// Each service alone, from its recorded inputs: every recorded output identical.
#[test]
fn every_service_replays_byte_for_byte() {
    let msgs = fixture_messages();
    let masks = repo().join(MASKS);
    let count = |producer: &str| {
        msgs.iter()
            .filter(|m| m.header.producer == producer && m.topic.id != TopicId::Health)
            .count()
    };
    for (service, extra, outputs) in [
        (
            "detector",
            vec!["--", "--masks", masks.to_str().unwrap()],
            count("detector"),
        ),
        ("frontend", vec![], count("frontend")),
        ("mapper", vec![], count("mapper")),
        (
            "recorder",
            vec![],
            msgs.iter()
                .filter(|m| m.topic.id != TopicId::Health)
                .count(),
        ),
    ] {
        assert!(outputs >= FRAMES, "{service}: {outputs} recorded outputs");
        let r = replay(service, &extra);
        assert_eq!(r["identical"], true, "{service}: {r}");
        assert_eq!(r["outputs_compared"], outputs, "{service}: {r}");
    }
}

/// Replaying the test drive through the whole graph (`nfslam run --source mcap`) reproduces
/// every recorded topic byte for byte: the republished inputs and every service's outputs.
#[test]
fn the_whole_graph_replayed_from_the_fixture_reproduces_every_output() {
    let dir = temp_dir("regress-graph");
    let fixture = repo().join(FIXTURE);
    let config = repo().join("deploy/default.toml");
    let out = nfslam(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--source",
        "mcap",
        "--source-path",
        fixture.to_str().unwrap(),
        "--out-dir",
        dir.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "{}", text(&out));
    let old = fixture_messages();
    let new = Recording::open(&dir.join("default/run.mcap"))
        .unwrap()
        .messages()
        .unwrap();
    for topic in OUTPUT_TOPICS {
        let a: Vec<_> = of(&old, topic).iter().map(|m| &m.bytes).collect();
        let b: Vec<_> = of(&new, topic).iter().map(|m| &m.bytes).collect();
        assert!(!a.is_empty(), "{topic:?}");
        assert_eq!(a.len(), b.len(), "{topic:?}: message count");
        assert!(a == b, "{topic:?} differs from the recording");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
