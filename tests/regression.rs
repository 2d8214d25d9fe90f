//! Regression against recorded outputs: services replayed from `recordings/` must reproduce
//! the recorded bytes. To regenerate the fixture after an intended change, run the default
//! graph on `nfslam sim --preset small --seed 7` for 3 frames in lockstep with the recorder's
//! `--no-foxglove-images` and copy `run.mcap` over the fixture.

use nfslam_tests::*;

const FIXTURE: &str = "recordings/sim-small-seed7-3frames.mcap";

#[test]
fn recorded_services_replay_byte_for_byte() {
    let fixture = repo().join(FIXTURE);
    // The frontend produced 3 outputs; the recorder re-records 3 frames + 3 feature messages.
    for (service, outputs) in [("frontend", 3), ("recorder", 6)] {
        let out = nfslam(&[
            "replay",
            fixture.to_str().unwrap(),
            "--service",
            service,
            "--json",
        ]);
        assert!(
            out.status.success(),
            "replay of {service} from {FIXTURE}:\n{}",
            text(&out)
        );
        let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(r["identical"], true, "{r}");
        assert_eq!(r["outputs_compared"], outputs, "{r}");
    }
}

#[test]
fn the_fixture_is_a_complete_recording() {
    let out = nfslam(&["inspect", repo().join(FIXTURE).to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", text(&out));
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["gaps"].as_array().map(Vec::len), Some(0), "{j}");
    let count = |t: &str| {
        j["topics"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["topic"] == t)
            .map(|x| x["messages"].as_u64().unwrap())
    };
    assert_eq!(count("stereo_frame"), Some(3));
    assert_eq!(count("frame_features"), Some(3));
}

/// Replaying a test drive through the whole graph (`nfslam run --source mcap`) reproduces the
/// recorded inputs and the front-end's recorded outputs byte for byte.
#[test]
fn a_recording_replayed_through_the_graph_reproduces_its_outputs() {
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
    let old = nfslam_record::Recording::open(&fixture)
        .unwrap()
        .messages()
        .unwrap();
    let new = nfslam_record::Recording::open(&dir.join("default/run.mcap"))
        .unwrap()
        .messages()
        .unwrap();
    for topic in [
        nfslam_msgs::TopicId::StereoFrame,
        nfslam_msgs::TopicId::FrameFeatures,
    ] {
        let a: Vec<_> = old
            .iter()
            .filter(|m| m.topic.id == topic)
            .map(|m| &m.bytes)
            .collect();
        let b: Vec<_> = new
            .iter()
            .filter(|m| m.topic.id == topic)
            .map(|m| &m.bytes)
            .collect();
        assert_eq!(a.len(), 3);
        assert!(a == b, "{topic:?} differs from the recording");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
