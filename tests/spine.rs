//! The spine, end to end with real processes: `nfslam run` (launcher, player, recorder,
//! frontend over iceoryx2), the MCAP it writes, replay, inspect, failure handling.

use nfslam_msgs::TopicId;
use nfslam_record::Recording;
use nfslam_tests::*;
use std::process::{Command, Stdio};
use std::time::Duration;

fn run_json(
    config: &std::path::Path,
    source: &std::path::Path,
    extra: &[&str],
) -> (serde_json::Value, String) {
    let mut args = vec![
        "run",
        "--config",
        config.to_str().unwrap(),
        "--source",
        "kitti",
        "--source-path",
        source.to_str().unwrap(),
        "--json",
    ];
    args.extend_from_slice(extra);
    let out = nfslam(&args);
    let all = text(&out);
    assert!(out.status.success(), "nfslam run failed:\n{all}");
    let json: serde_json::Value =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("bad JSON ({e}):\n{all}"));
    (json, all)
}

/// Every frame arrives exactly once with intact bytes; the recording reads back with the mcap
/// crate and with the Python reader; replay of the recorder and of the frontend is identical.
#[test]
fn kitti_sequence_is_recorded_exactly_once_and_replays_identically() {
    let dir = temp_dir("seq");
    let frames = make_kitti_dir(&dir.join("seq"), 6);
    let config = write_config(&dir, "seq", "lockstep", true);
    let (json, all) = run_json(&config, &dir.join("seq"), &[]);
    assert_eq!(json["ok"], true, "{all}");
    let mcap = dir.join("seq/run.mcap");
    let rec = Recording::open(&mcap).unwrap();
    let msgs = rec.messages().unwrap();
    let stereo: Vec<_> = msgs
        .iter()
        .filter(|m| m.topic.id == TopicId::StereoFrame)
        .collect();
    assert_eq!(stereo.len(), 6, "every frame exactly once");
    for (i, m) in stereo.iter().enumerate() {
        assert_eq!(m.header.frame_id, i as u64);
        assert_eq!(m.header.seq, i as u64);
        assert_eq!(m.header.stamp_ns, i as u64 * 100_000_000);
        let root = nfslam_msgs::root_as_stereo_frame(&m.bytes).unwrap();
        let left = nfslam_msgs::build::grey_image(&root.left()).unwrap();
        let right = nfslam_msgs::build::grey_image(&root.right()).unwrap();
        assert!(
            left == frames[i].0 && right == frames[i].1,
            "frame {i}: image bytes differ from the PNGs"
        );
    }
    let features: Vec<_> = msgs
        .iter()
        .filter(|m| m.topic.id == TopicId::FrameFeatures)
        .collect();
    assert_eq!(features.len(), 6, "one FrameFeatures per frame");
    for (i, m) in features.iter().enumerate() {
        assert_eq!(m.header.frame_id, i as u64);
        assert!(
            m.header.inputs.contains(&(TopicId::StereoFrame, i as u64)),
            "features name their input"
        );
        let root = nfslam_msgs::root_as_frame_features(&m.bytes).unwrap();
        let n = root.keypoints().map_or(0, |k| k.len());
        assert!(
            n > 500,
            "frame {i}: only {n} keypoints on a real KITTI image"
        );
        assert_eq!(root.descriptors().map_or(0, |d| d.len()), 32 * n);
    }
    let summary = rec.summary().unwrap();
    assert!(summary.gaps.is_empty(), "gaps: {:?}", summary.gaps);

    // nfslam inspect --json agrees.
    let out = nfslam(&["inspect", mcap.to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", text(&out));
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let topics = j["topics"].as_array().expect("topics array");
    let count = |name: &str| {
        topics
            .iter()
            .find(|t| t["topic"] == name)
            .map(|t| t["messages"].as_u64().unwrap())
    };
    assert_eq!(count("stereo_frame"), Some(6), "{j}");

    // The independent Python reader (PyPI mcap) agrees.
    if let Some(py) = python_with_mcap() {
        let out = Command::new(py)
            .arg(repo().join("scripts/check_mcap.py"))
            .arg(&mcap)
            .args(["--expect", "stereo_frame=6", "--expect", "frame_features=6"])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "check_mcap.py failed:\n{}",
            text(&out)
        );
    } else if std::env::var_os("CI").is_some() {
        panic!(
            "CI must install the Python mcap reader (pip install -r scripts/requirements-record.txt)"
        );
    }

    for service in ["recorder", "frontend"] {
        let out = nfslam(&[
            "replay",
            mcap.to_str().unwrap(),
            "--service",
            service,
            "--json",
        ]);
        assert!(out.status.success(), "replay {service}:\n{}", text(&out));
        let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(r["identical"], true, "{r}");
        assert!(r["outputs_compared"].as_u64().unwrap() >= 6, "{r}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The real KITTI pair as a one-frame sequence, in every rate: a player that exits right
/// after its only frame must not take the frame with it (it waits for the last frame's
/// acknowledgement at end of data).
#[test]
fn real_kitti_pair_as_a_one_frame_sequence() {
    let dir = temp_dir("pair");
    let seq = dir.join("pair-seq");
    let frames = make_kitti_dir(&seq, 1);
    for rate in ["lockstep", "max", "realtime", "max"] {
        let config = write_config(&dir, "pair", rate, false);
        let (json, all) = run_json(&config, &seq, &[]);
        assert_eq!(json["ok"], true, "{rate}: {all}");
        assert_eq!(json["frames_published"], 1, "{rate}: {all}");
        let msgs = Recording::open(&dir.join("pair/run.mcap"))
            .unwrap()
            .messages()
            .unwrap();
        let stereo: Vec<_> = msgs
            .iter()
            .filter(|m| m.topic.id == TopicId::StereoFrame)
            .collect();
        assert_eq!(stereo.len(), 1, "{rate}: the one frame is recorded");
        let root = nfslam_msgs::root_as_stereo_frame(&stereo[0].bytes).unwrap();
        assert_eq!(
            nfslam_msgs::build::grey_image(&root.left()).unwrap(),
            frames[0].0
        );
        let cam = nfslam_msgs::camera_from_calibration(root.calibration().unwrap());
        assert!(
            (cam.bf() - 386.1448).abs() < 1e-6,
            "calibration travels with the frame"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Bad inputs give clear errors that name the file.
#[test]
fn bad_inputs_name_the_file() {
    let dir = temp_dir("bad");
    let config = write_config(&dir, "bad", "max", false);

    let missing = dir.join("no-calib");
    make_kitti_dir(&missing, 2);
    std::fs::remove_file(missing.join("calib.txt")).unwrap();
    let out = nfslam(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--source",
        "kitti",
        "--source-path",
        missing.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(text(&out).contains("calib.txt"), "{}", text(&out));

    let wrong = dir.join("wrong-size");
    make_kitti_dir(&wrong, 3);
    let small = nfslam_geometry::GreyImage::new(640, 200);
    nfslam_kitti::write_grey_png(&wrong.join("image_0/000002.png"), &small).unwrap();
    let out = nfslam(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--source",
        "kitti",
        "--source-path",
        wrong.to_str().unwrap(),
    ]);
    assert!(!out.status.success(), "a wrong-size PNG must fail the run");
    let log = std::fs::read_to_string(dir.join("bad/logs/player.log")).unwrap_or_default();
    assert!(
        text(&out).contains("000002.png") || log.contains("000002.png"),
        "the error names the PNG:\n{}\n{log}",
        text(&out)
    );

    // A truncated recording.
    let good = dir.join("good");
    make_kitti_dir(&good, 2);
    let (_json, _) = run_json(&config, &good, &[]);
    let mcap = dir.join("bad/run.mcap");
    let bytes = std::fs::read(&mcap).unwrap();
    let cut = dir.join("truncated.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    // Read up to its last complete chunk, with a warning naming the file.
    for args in [
        vec!["inspect", cut.to_str().unwrap()],
        vec!["replay", cut.to_str().unwrap(), "--service", "recorder"],
    ] {
        let out = nfslam(&args);
        assert!(out.status.success(), "{args:?}: {}", text(&out));
        let all = text(&out);
        assert!(
            all.contains("warning")
                && all.contains("truncated.mcap")
                && all.contains("did not finish"),
            "{args:?}: {all}"
        );
    }
    // Not a recording at all: an error naming the file.
    let not = dir.join("not.mcap");
    std::fs::write(&not, b"this is not an MCAP file").unwrap();
    let out = nfslam(&["inspect", not.to_str().unwrap()]);
    assert!(!out.status.success(), "accepted a file that is not MCAP");
    assert!(text(&out).contains("not.mcap"), "{}", text(&out));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A reader killed mid-run is survived (the run completes, every frame is recorded) and
/// reported (undelivered messages in the run summary and the player's log). The player runs
/// in real time at 2 Hz (20 s: a lockstep run of these frames ends within a second, before the
/// player's first heartbeat, and the extra reader then joined a finished run); the extra reader
/// joins while the player is stopped (SIGSTOP), so it is there before the run can end however
/// slow the machine, and its full buffer holds the player until it has processed a frame;
/// once dead, its full buffer makes the player notice it.
#[test]
fn a_killed_subscriber_is_survived_and_reported() {
    use nix::sys::signal::{Signal, kill};
    use nix::unistd::Pid;
    let dir = temp_dir("kill");
    let seq = dir.join("seq");
    make_kitti_dir(&seq, 40);
    let times: Vec<f64> = (0..40).map(|i| i as f64 * 0.5).collect();
    nfslam_kitti::write_times(&seq.join("times.txt"), &times).unwrap();
    let config = write_config(&dir, "kill", "realtime", false);
    let prefix = format!("nfslam-it-kill-{}", std::process::id());
    let run = Command::new(bin("nfslam"))
        .args([
            "run",
            "--config",
            config.to_str().unwrap(),
            "--source",
            "kitti",
            "--source-path",
        ])
        .arg(&seq)
        .args(["--prefix", &prefix, "--json"])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Once the player publishes (every reader of the graph is ready).
    let player = wait_for_health(
        &prefix,
        "player",
        |h| h.published() >= 1,
        Duration::from_secs(60),
    );
    let player = Pid::from_raw(player as i32);
    kill(player, Signal::SIGSTOP).unwrap();
    // An extra reader of stereo_frame (a front-end process), killed with SIGKILL once it has
    // processed a frame: the player then has delivered to it, so it counted it as a reader
    // (killing it as soon as it beats raced with its subscription and with the removal of
    // its dead node by another publisher, and the player sometimes never saw it).
    let mut extra = Command::new(bin("nfslam-frontend"))
        .args(["--prefix", &prefix])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let extra_pid = extra.id();
    wait_for_heartbeat_of(
        &prefix,
        "frontend",
        Some(extra_pid),
        Duration::from_secs(60),
    );
    kill(player, Signal::SIGCONT).unwrap();
    wait_for_health(
        &prefix,
        "frontend",
        |h| h.pid() == extra_pid && h.processed() >= 1,
        Duration::from_secs(120),
    );
    extra.kill().unwrap();
    extra.wait().unwrap();
    let out = run.wait_with_output().unwrap();
    let all = text(&out);
    assert!(
        out.status.success(),
        "the run must survive a dead reader:\n{all}"
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let msgs = Recording::open(&dir.join("kill/run.mcap"))
        .unwrap()
        .messages()
        .unwrap();
    let n = msgs
        .iter()
        .filter(|m| m.topic.id == TopicId::StereoFrame)
        .count();
    assert_eq!(n, 40, "the surviving recorder has every frame");
    assert!(
        json["undelivered"].as_u64().unwrap() >= 1,
        "the dead reader is reported: {json}"
    );
    let log = std::fs::read_to_string(dir.join("kill/logs/player.log")).unwrap();
    assert!(log.contains("not delivered"), "{log}");
    let _ = nfslam_bus::cleanup_dead_nodes_of(&prefix);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Shared memory left by a run whose processes were all `kill -9`ed is removed by the next
/// start, whichever run starts next (this test's or a concurrent one's): the assertion is on
/// the killed run's nodes, never on counts that other tests change.
#[test]
fn stale_shared_memory_of_a_killed_run_is_cleaned_at_start() {
    let dir = temp_dir("stale");
    let prefix = format!("nfslam-it-stale-{}", std::process::id());
    let mut victim = Command::new(bin("nfslam-recorder"))
        .args(["--prefix", &prefix, "--out"])
        .arg(dir.join("victim.mcap"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Wait until it has joined the bus (it beats once subscribed).
    wait_for_heartbeat(&prefix, "recorder", Duration::from_secs(30));
    victim.kill().unwrap(); // SIGKILL: no cleanup
    victim.wait().unwrap();
    let of_victim = || {
        nfslam_bus::nodes()
            .into_iter()
            .filter(|n| n.name.starts_with(&format!("{prefix}/")))
            .collect::<Vec<_>>()
    };
    let left = of_victim();
    assert!(
        left.iter().any(|n| !n.alive),
        "a SIGKILLed process leaves a dead node: {left:?}"
    );
    assert!(left.iter().all(|n| !n.alive), "{left:?}");

    let seq = dir.join("seq");
    make_kitti_dir(&seq, 1);
    let config = write_config(&dir, "stale", "max", false);
    let (json, all) = run_json(&config, &seq, &[]);
    assert!(json["stale_nodes_removed"].as_u64().is_some(), "{all}");
    let left = of_victim();
    assert!(
        left.is_empty(),
        "stale resources of the killed run remain: {left:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
