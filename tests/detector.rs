//! The detector as a real process in the default graph: one Detections per frame whose boxes
//! are the simulator's ground-truth mask boxes, keypoints tagged with instance ids in the
//! front-end's output, and bad or missing mask files handled as documented.

use nfslam_msgs::TopicId;
use nfslam_record::Recording;
use nfslam_tests::*;
use std::collections::BTreeMap;
use std::path::Path;

const FRAMES: usize = 4;

/// `boxes_2d.txt` of the sim: frame -> sorted (object id, [x1, y1, x2, y2]).
fn sim_boxes(dir: &Path) -> BTreeMap<u64, Vec<(u32, [f32; 4])>> {
    let text = std::fs::read_to_string(dir.join("boxes_2d.txt")).unwrap();
    let mut out: BTreeMap<u64, Vec<(u32, [f32; 4])>> = BTreeMap::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|x| x.parse().unwrap())
            .collect();
        let b = [v[2] as f32, v[3] as f32, v[4] as f32, v[5] as f32];
        out.entry(v[0] as u64).or_default().push((v[1] as u32, b));
    }
    for v in out.values_mut() {
        v.sort_by_key(|e| e.0);
    }
    out
}

fn make_sim(dir: &Path, frames: usize) {
    let out = nfslam(&[
        "sim",
        "--preset",
        "small",
        "--frames",
        &frames.to_string(),
        "--seed",
        "3",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out));
}

/// Starts `nfslam run` with `config` on the sequence, in the background, with a known prefix.
fn spawn_run(config: &Path, seq: &Path, out_dir: &Path, prefix: &str) -> std::process::Child {
    std::process::Command::new(bin("nfslam"))
        .args(["run", "--config", config.to_str().unwrap()])
        .args(["--source", "kitti", "--source-path", seq.to_str().unwrap()])
        .args(["--out-dir", out_dir.to_str().unwrap()])
        .args(["--prefix", prefix, "--json"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

/// Sends `sig` (e.g. `-KILL`) to the detector of the run `prefix`; false if none was found.
fn signal_detector(prefix: &str, sig: &str) -> bool {
    std::process::Command::new("pkill")
        .args([sig, "-f", &format!("nfslam-detector --prefix {prefix}")])
        .status()
        .unwrap()
        .success()
}

/// Per recorded FrameFeatures: whether the front-end consumed a Detections for it.
fn used_detections(msgs: &[nfslam_record::RecordedMessage]) -> Vec<bool> {
    msgs.iter()
        .filter(|m| m.topic.id == TopicId::FrameFeatures)
        .map(|m| {
            m.header
                .inputs
                .iter()
                .any(|(t, _)| *t == TopicId::Detections)
        })
        .collect()
}

fn run_graph(seq: &Path, out_dir: &Path) -> (std::process::Output, serde_json::Value) {
    let config = repo().join("deploy/default.toml");
    let out = nfslam(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--source",
        "kitti",
        "--source-path",
        seq.to_str().unwrap(),
        "--out-dir",
        out_dir.to_str().unwrap(),
        "--json",
    ]);
    let json = serde_json::from_slice(&out.stdout).unwrap_or(serde_json::Value::Null);
    (out, json)
}

/// Every frame gets its detections, equal to the ground-truth boxes of the sim's masks, and
/// the front-end tags keypoints on cars with their instance ids.
#[test]
fn detections_follow_the_sim_masks_and_reach_the_frontend() {
    let dir = temp_dir("detector");
    let seq = dir.join("seq");
    make_sim(&seq, FRAMES);
    let (out, json) = run_graph(&seq, &dir.join("runs"));
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(json["services"]["detector"], "ok", "{json}");
    let msgs = Recording::open(&dir.join("runs/default/run.mcap"))
        .unwrap()
        .messages()
        .unwrap();
    let truth = sim_boxes(&seq);
    let dets: Vec<_> = msgs
        .iter()
        .filter(|m| m.topic.id == TopicId::Detections)
        .collect();
    assert_eq!(dets.len(), FRAMES, "one Detections per frame");
    let mut objects = 0;
    for (i, m) in dets.iter().enumerate() {
        let d = nfslam_msgs::flatbuffers::root::<nfslam_msgs::Detections>(&m.bytes).unwrap();
        assert_eq!(d.header().frame_id(), i as u64);
        assert_eq!((d.width(), d.height()), (1241, 376));
        let mut got: Vec<(u32, [f32; 4])> = d
            .instances()
            .unwrap()
            .iter()
            .map(|inst| {
                let b = inst.box_().unwrap();
                assert!(inst.mask_rle().is_some_and(|r| !r.is_empty()));
                (
                    inst.track_id() % 1000,
                    [b.x_min(), b.y_min(), b.x_max(), b.y_max()],
                )
            })
            .collect();
        got.sort_by_key(|e| e.0);
        let want = truth.get(&(i as u64)).cloned().unwrap_or_default();
        assert_eq!(got.len(), want.len(), "frame {i}: {got:?} vs {want:?}");
        for ((gid, gb), (wid, wb)) in got.iter().zip(&want) {
            assert_eq!(gid, wid, "frame {i}");
            for k in 0..4 {
                assert!(
                    (gb[k] - wb[k]).abs() <= 1.0,
                    "frame {i} object {gid}: {gb:?} vs {wb:?}"
                );
            }
        }
        objects += got.len();
    }
    assert!(objects >= FRAMES, "the street has cars in view ({objects})");
    // The front-end used them: keypoints inside masks carry an instance id.
    let tagged: usize = msgs
        .iter()
        .filter(|m| m.topic.id == TopicId::FrameFeatures)
        .map(|m| {
            let f = nfslam_msgs::flatbuffers::root::<nfslam_msgs::FrameFeatures>(&m.bytes).unwrap();
            f.keypoints()
                .unwrap()
                .iter()
                .filter(|k| k.instance() != 0)
                .count()
        })
        .sum();
    assert!(tagged > 100, "keypoints tagged with instances: {tagged}");
    // Every frame was processed with its own detections (named among the consumed inputs).
    for m in msgs.iter().filter(|m| m.topic.id == TopicId::FrameFeatures) {
        let want = (TopicId::Detections, m.header.frame_id);
        assert!(
            m.header.inputs.contains(&want),
            "frame {} went without its detections: {:?}",
            m.header.frame_id,
            m.header.inputs
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A corrupt mask PNG stops the detector with an error naming the file (it is restarted and
/// that frame goes without); a missing one gives an empty Detections for that frame, counted.
#[test]
fn corrupt_masks_fail_naming_the_file_and_missing_masks_are_empty() {
    let dir = temp_dir("detector-bad");
    let seq = dir.join("seq");
    make_sim(&seq, FRAMES);
    let bad = seq.join("instance_0/000002.png");
    let good = std::fs::read(&bad).unwrap();
    std::fs::write(&bad, &good[..good.len() / 3]).unwrap();
    let (out, json) = run_graph(&seq, &dir.join("corrupt"));
    // The detector stops on the bad file (restart policy on-failure: it comes back for the
    // next frames), the launcher reports it with the error, and that frame goes without.
    assert_eq!(
        json["restarts"]["detector"], 1,
        "a corrupt mask was accepted: {json}"
    );
    let log = std::fs::read_to_string(dir.join("corrupt/default/logs/detector.log")).unwrap();
    assert!(
        log.contains("000002.png"),
        "the error names the file:\n{log}"
    );
    assert!(
        text(&out).contains("000002.png"),
        "the launcher shows it:\n{}",
        text(&out)
    );
    let msgs = Recording::open(&dir.join("corrupt/default/run.mcap"))
        .unwrap()
        .messages()
        .unwrap();
    let used: Vec<bool> = used_detections(&msgs);
    assert_eq!(used, vec![true, true, false, true], "frame 2 went without");

    std::fs::remove_file(&bad).unwrap();
    let (out, json) = run_graph(&seq, &dir.join("missing"));
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(json["services"]["detector"], "ok", "{json}");
    let msgs = Recording::open(&dir.join("missing/default/run.mcap"))
        .unwrap()
        .messages()
        .unwrap();
    let dets: Vec<_> = msgs
        .iter()
        .filter(|m| m.topic.id == TopicId::Detections)
        .map(|m| nfslam_msgs::flatbuffers::root::<nfslam_msgs::Detections>(&m.bytes).unwrap())
        .collect();
    assert_eq!(dets.len(), FRAMES);
    assert_eq!(dets[2].instances().map_or(0, |v| v.len()), 0);
    assert!(dets[1].instances().is_some_and(|v| !v.is_empty()));
    let log = std::fs::read_to_string(dir.join("missing/default/logs/detector.log")).unwrap();
    assert!(log.contains("000002.png does not exist"), "{log}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A detector killed mid-run (SIGKILL) is restarted by its policy and the run completes with
/// every frame recorded; the restart shows in the recording as a new incarnation, not a gap.
#[test]
fn a_detector_killed_mid_run_is_restarted_and_the_run_completes() {
    use std::time::Duration;
    let dir = temp_dir("detector-kill");
    let seq = dir.join("seq");
    let frames = 10;
    make_sim(&seq, frames);
    let prefix = format!("nfslam-it-detkill-{}", std::process::id());
    let config = repo().join("deploy/default.toml");
    let run = spawn_run(&config, &seq, &dir.join("runs"), &prefix);
    wait_for_heartbeat(&prefix, "player", Duration::from_secs(60));
    std::thread::sleep(Duration::from_millis(500));
    assert!(
        signal_detector(&prefix, "-KILL"),
        "no detector process to kill"
    );
    let out = run.wait_with_output().unwrap();
    assert!(out.status.success(), "the run must survive: {}", text(&out));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["restarts"]["detector"], 1, "{json}");
    let msgs = Recording::open(&dir.join("runs/default/run.mcap"))
        .unwrap()
        .messages()
        .unwrap();
    let count = |t: TopicId| msgs.iter().filter(|m| m.topic.id == t).count();
    assert_eq!(count(TopicId::FrameFeatures), frames);
    assert_eq!(count(TopicId::CameraPose), frames);
    // A restart is not a loss: the new incarnation numbers its messages from 1 << 40.
    let out = nfslam(&[
        "inspect",
        dir.join("runs/default/run.mcap").to_str().unwrap(),
        "--json",
    ]);
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["gaps"].as_array().map(Vec::len), Some(0), "{j}");
    let restarts = j["restarts"].as_array().unwrap();
    assert!(
        restarts
            .iter()
            .any(|r| r["producer"] == "detector" && r["incarnation"] == 1),
        "{j}"
    );
    let _ = nfslam_bus::cleanup_dead_nodes_of(&prefix);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A detector that stalls (SIGSTOP) does not stall a lockstep run: the front-end processes
/// frames without detections after its bounded wait, takes them again once the detector is
/// back (SIGCONT), and every frame is recorded.
#[test]
fn a_stalled_detector_does_not_stall_the_run() {
    use std::time::Duration;
    let dir = temp_dir("detector-stall");
    let seq = dir.join("seq");
    let frames = 12;
    make_sim(&seq, frames);
    let config = std::fs::read_to_string(repo().join("deploy/default.toml"))
        .unwrap()
        .replace(
            "name = \"frontend\"\nrestart = \"on-failure\"",
            "name = \"frontend\"\nrestart = \"on-failure\"\nargs = [\"--detections-timeout-s\", \"0.5\"]",
        );
    assert!(config.contains("--detections-timeout-s"));
    let config_path = dir.join("stall.toml");
    std::fs::write(&config_path, config).unwrap();
    let prefix = format!("nfslam-it-detstall-{}", std::process::id());
    let run = spawn_run(&config_path, &seq, &dir.join("runs"), &prefix);
    wait_for_heartbeat(&prefix, "player", Duration::from_secs(60));
    assert!(
        signal_detector(&prefix, "-STOP"),
        "no detector process to stop"
    );
    std::thread::sleep(Duration::from_millis(2500));
    assert!(signal_detector(&prefix, "-CONT"));
    let out = run.wait_with_output().unwrap();
    assert!(out.status.success(), "the run must go on: {}", text(&out));
    let msgs = Recording::open(&dir.join("runs/default/run.mcap"))
        .unwrap()
        .messages()
        .unwrap();
    let with: Vec<bool> = used_detections(&msgs);
    assert_eq!(with.len(), frames);
    assert!(
        with.iter().any(|w| !w),
        "some frames went without: {with:?}"
    );
    assert!(
        with[frames - 1],
        "detections are used again after the stall: {with:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
