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
