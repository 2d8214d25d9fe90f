//! Runs that complete and replay (issue 14): each test is one of the symptoms users found, run
//! against the real processes of the default graph (player -> detector -> frontend -> mapper
//! -> recorder) on a synthetic street.
//!
//! 1. Services that wait for a frozen reader are alive: only the frozen one is killed.
//! 2. A mapper killed mid-run resumes: the run completes with the poses of an uninterrupted run.
//! 3. A recorder killed mid-run continues in a new segment; nothing is lost, the cut segment
//!    reads up to its last chunk with a warning, `nfslam recover` finishes it.
//! 4. A recording replayed through the whole graph (`run --source mcap`) reproduces every output.
//! 6. Max-rate and realtime runs of 300 frames replay exactly, service by service.
//!
//! The chaos test (every service killed in turn) is in `tests/chaos.rs`.

use nfslam_msgs::TopicId;
use nfslam_record::{RecordedMessage, Recording};
use nfslam_tests::*;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Rendered frames the sequences are made of (driven forward and back).
const BASE: usize = 20;
/// Frames of the default run (the README's main command runs 40).
const FRAMES: usize = 40;

fn of(msgs: &[RecordedMessage], topic: TopicId) -> Vec<&RecordedMessage> {
    msgs.iter().filter(|m| m.topic.id == topic).collect()
}

fn messages(mcap: &Path) -> Vec<RecordedMessage> {
    Recording::open(mcap).unwrap().messages().unwrap()
}

/// The 40-frame sequence and an uninterrupted lockstep run of the default graph on it, made
/// once per test process.
fn reference() -> (PathBuf, PathBuf) {
    use std::sync::{Mutex, OnceLock};
    static REF: OnceLock<Mutex<Option<(PathBuf, PathBuf)>>> = OnceLock::new();
    let cell = REF.get_or_init(Default::default);
    let mut g = cell.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(r) = g.as_ref() {
        return r.clone();
    }
    let dir = temp_dir("resilience-ref");
    let seq = ping_pong_sequence(&dir.join("seq"), BASE, FRAMES);
    let config = repo().join("deploy/default.toml");
    let prefix = format!("nfslam-it-ref-{}", std::process::id());
    let (out, json) = finish_run(start_run(&config, &seq, &dir.join("runs"), &prefix, &[]));
    assert!(out.status.success(), "reference run: {}", text(&out));
    assert_eq!(json["frames_published"], FRAMES, "{json}");
    let r = (seq, dir.join("runs/default/run.mcap"));
    *g = Some(r.clone());
    r
}

fn assert_every_frame(msgs: &[RecordedMessage], frames: usize, what: &str) {
    for topic in [
        TopicId::StereoFrame,
        TopicId::Detections,
        TopicId::FrameFeatures,
        TopicId::CameraPose,
    ] {
        let have: std::collections::BTreeSet<u64> =
            of(msgs, topic).iter().map(|m| m.header.frame_id).collect();
        let want: std::collections::BTreeSet<u64> = (0..frames as u64).collect();
        assert_eq!(have, want, "{what}: {topic:?} of every frame");
    }
}

fn replay_ok(mcap: &Path, service: &str, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "replay",
        mcap.to_str().unwrap(),
        "--service",
        service,
        "--json",
    ];
    args.extend_from_slice(extra);
    let out = nfslam(&args);
    assert!(out.status.success(), "replay {service}: {}", text(&out));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["identical"], true, "replay {service}: {r}");
    r
}

/// Symptom 1: a reader that freezes (SIGSTOP) holds its writers up; they keep beating while
/// they wait (blocked on its buffer, or waiting for input) and are not killed; the frozen one
/// is (no heartbeat), is restarted, resumes, and the run completes at max rate with every frame
/// and its detections, and the poses of an uninterrupted run up to the first applied shape fit
/// (after it, max-rate poses depend on when fits arrive), and the mapper replays exactly.
/// Every heartbeat of the run is held up too (the frozen mapper reads health for its workers'
/// restarts); the beats keep their once-per-second cadence all the same.
#[test]
fn services_waiting_for_a_frozen_reader_are_not_killed() {
    let (seq, reference) = reference();
    let dir = temp_dir("symptom1");
    let config = default_config_with(
        &dir,
        "max",
        &[
            ("rate = \"lockstep\"", "rate = \"max\""),
            ("heartbeat_timeout_s = 30", "heartbeat_timeout_s = 3"),
        ],
    );
    let prefix = format!("nfslam-it-frozen-{}", std::process::id());
    let run = start_run(&config, &seq, &dir.join("runs"), &prefix, &[]);
    let probe = Probe::new(&prefix);
    let s = probe.wait_until("frame 5 tracked", Duration::from_secs(300), |s| {
        s.pose_frame.is_some_and(|f| f >= 5) && s.pids.contains_key("mapper")
    });
    let mapper = s.pids["mapper"];
    signal(mapper, "-STOP");
    let frozen_at = probe.seen().pose_frame.unwrap_or(0);
    // Long enough for the watchdog (3 s without heartbeat) and for every writer upstream to
    // block on the frozen mapper's buffer.
    std::thread::sleep(Duration::from_secs(8));
    let _ = std::process::Command::new("kill")
        .args(["-CONT", &mapper.to_string()])
        .status();
    // The probe reads stereo frames until the run ends: a reader that leaves mid-run misses
    // the later frames, which the player rightly counts as undelivered.
    let (out, json) = finish_run(run);
    drop(probe);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(
        json["restarts"]["mapper"], 1,
        "the frozen mapper is killed: {json}"
    );
    for s in ["player", "detector", "frontend", "recorder"] {
        assert_eq!(json["restarts"][s], 0, "{s} waited and was killed: {json}");
    }
    assert_eq!(json["undelivered"], 0, "{json}");
    let msgs = messages(&dir.join("runs/default/run.mcap"));
    assert_every_frame(&msgs, FRAMES, "max rate, frozen mapper");
    for m in of(&msgs, TopicId::FrameFeatures) {
        assert!(
            m.header
                .inputs
                .iter()
                .any(|(t, _)| *t == TopicId::Detections),
            "frame {} went without its detections",
            m.header.frame_id
        );
    }
    // At max rate the mapper applies shape results as they arrive (ARCHITECTURE.md, objects:
    // determinism), so from the first applied fit on the poses depend on timing, in any run;
    // before it they are a function of the sensor inputs alone. The frozen mapper was killed
    // and its successor rebuilt the map from the recording well before that frame, so those
    // poses say whether it resumed exactly; replay of the mapper across its restart says the
    // rest was computed from what it consumed.
    let reference = messages(&reference);
    let until = first_fit_frame(&msgs).min(first_fit_frame(&reference));
    assert!(
        until > frozen_at + 2,
        "no fit-free frames after the restart to compare (first fit before frame {until}, frozen at {frozen_at})"
    );
    let before = |p: std::collections::BTreeMap<u64, String>| -> Vec<(u64, String)> {
        p.into_iter().filter(|(f, _)| *f < until).collect()
    };
    assert_eq!(
        before(final_poses(&msgs)),
        before(final_poses(&reference)),
        "camera poses before the first fit (frame {until}) differ from an uninterrupted run"
    );
    replay_ok(&dir.join("runs/default/run.mcap"), "mapper", &[]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The first frame whose mapper outputs applied a shape result (named in its inputs); after
/// the last frame when none did.
fn first_fit_frame(msgs: &[RecordedMessage]) -> u64 {
    of(msgs, TopicId::CameraPose)
        .iter()
        .filter(|m| {
            m.header
                .inputs
                .iter()
                .any(|(t, _)| *t == TopicId::ShapeResult)
        })
        .map(|m| m.header.frame_id)
        .min()
        .unwrap_or(u64::MAX)
}

/// Kills `service` (kill -9) once frame `frame` has been sent, in a lockstep run of the
/// default graph on the reference sequence; returns the run's directory and JSON summary.
fn run_killing(tag: &str, service: &str, frame: u64) -> (PathBuf, serde_json::Value) {
    let (seq, _) = reference();
    let dir = temp_dir(tag);
    let config = repo().join("deploy/default.toml");
    let prefix = format!("nfslam-it-{tag}-{}", std::process::id());
    let run = start_run(&config, &seq, &dir.join("runs"), &prefix, &[]);
    let probe = Probe::new(&prefix);
    let s = probe.wait_until(&format!("frame {frame}"), Duration::from_secs(300), |s| {
        s.stereo_frame.is_some_and(|f| f >= frame) && s.pids.contains_key(service)
    });
    kill9(s.pids[service]);
    drop(probe);
    let (out, json) = finish_run(run);
    assert!(
        out.status.success(),
        "the run must survive the {service}'s death: {}",
        text(&out)
    );
    assert_eq!(json["restarts"][service], 1, "{json}");
    (dir, json)
}

/// Symptom 2: the mapper killed at frame 8 of the default 40-frame lockstep run is restarted,
/// rebuilds its map from the recording, takes the frame in flight over, and every camera pose
/// equals the uninterrupted run's; the mapper replays exactly, across its restart.
#[test]
fn a_mapper_killed_mid_run_gives_the_poses_of_an_uninterrupted_run() {
    let (_, reference) = reference();
    let (dir, _) = run_killing("symptom2", "mapper", 8);
    let mcap = dir.join("runs/default/run.mcap");
    let msgs = messages(&mcap);
    assert_every_frame(&msgs, FRAMES, "mapper killed");
    assert_eq!(final_poses(&msgs), final_poses(&messages(&reference)));
    let summary = Recording::open(&mcap).unwrap().summary().unwrap();
    assert!(summary.gaps.is_empty(), "{:?}", summary.gaps);
    assert!(
        summary.restarts.iter().any(|r| r.producer == "mapper"),
        "{:?}",
        summary.restarts
    );
    replay_ok(&mcap, "mapper", &[]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Symptom 3: the recorder killed at frame 10 of a lockstep run is restarted and continues in
/// a new segment (run.1.mcap) with what its predecessor had not yet put on disk; no other
/// service fails; every frame of every topic is recorded; the cut first segment reads up to
/// its last chunk with a warning; `nfslam recover` writes a finished copy of it; `inspect`
/// and `replay` read the run's segments.
#[test]
fn a_recorder_killed_mid_run_continues_in_a_new_segment() {
    let (_, reference) = reference();
    let (dir, json) = run_killing("symptom3", "recorder", 10);
    for s in ["player", "detector", "frontend", "mapper"] {
        assert_eq!(json["restarts"][s], 0, "{s}: {json}");
    }
    let first = dir.join("runs/default/run.mcap");
    let second = dir.join("runs/default/run.1.mcap");
    assert!(second.is_file(), "the restarted recorder writes segment 1");
    let rec = Recording::open(&first).unwrap();
    assert_eq!(rec.files().len(), 2);
    let msgs = rec.messages().unwrap();
    assert_every_frame(&msgs, FRAMES, "recorder killed");
    assert_eq!(final_poses(&msgs), final_poses(&messages(&reference)));
    let summary = rec.summary().unwrap();
    assert!(summary.gaps.is_empty(), "{:?}", summary.gaps);
    assert_eq!(summary.warnings.len(), 1, "{:?}", summary.warnings);
    // The cut segment alone: read up to its last complete chunk, with a warning.
    let out = nfslam(&["inspect", first.to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(text(&out).contains("did not finish"), "{}", text(&out));
    let cut = Recording::open_file(&first).unwrap();
    let in_first = cut.messages().unwrap().len();
    assert!(in_first > 0);
    let fixed = dir.join("recovered.mcap");
    let out = nfslam(&["recover", first.to_str().unwrap(), fixed.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out));
    let fixed = Recording::open_file(&fixed).unwrap();
    assert!(fixed.finished() && fixed.warnings().is_empty());
    assert_eq!(fixed.messages().unwrap().len(), in_first);
    replay_ok(&first, "recorder", &[]);
    replay_ok(&first, "mapper", &[]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Symptom 4: a recording of the default graph replayed with `nfslam run --source mcap`
/// reproduces every recorded topic byte for byte (the republished inputs, frame features with
/// their detections, camera poses, keyframe and map updates).
#[test]
fn a_recording_replayed_through_the_graph_reproduces_every_output() {
    let (_, reference) = reference();
    let dir = temp_dir("symptom4");
    let out = nfslam(&[
        "run",
        "--source",
        "mcap",
        "--source-path",
        reference.to_str().unwrap(),
        "--out-dir",
        dir.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "{}", text(&out));
    let old = messages(&reference);
    let new = messages(&dir.join("default/run.mcap"));
    for topic in [
        TopicId::StereoFrame,
        TopicId::Detections,
        TopicId::FrameFeatures,
        TopicId::CameraPose,
        TopicId::KeyframeUpdate,
        TopicId::MapUpdate,
    ] {
        let a: Vec<_> = of(&old, topic).iter().map(|m| &m.bytes).collect();
        let b: Vec<_> = of(&new, topic).iter().map(|m| &m.bytes).collect();
        assert!(!a.is_empty(), "{topic:?}");
        assert_eq!(a.len(), b.len(), "{topic:?}: count");
        assert!(a == b, "{topic:?} differs from the recording");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Frames of the symptom-6 runs (the issue asks for at least 300).
const LONG_FRAMES: usize = 300;

/// Symptom 6: runs of the default graph (detector, front-end, mapper, two shape workers,
/// recorder) at max rate and at realtime rate of 300 frames, where the timing decides what
/// waits for what (detections, shape results applied in arrival order), every service replayed
/// alone byte for byte. At half resolution (the same street, a quarter of the pixels) so that
/// it fits CI in the debug build: the two runs go side by side, then the ten replays, a few at
/// a time.
#[test]
fn max_rate_and_realtime_runs_replay_exactly() {
    let t0 = std::time::Instant::now();
    let dir = temp_dir("symptom6");
    let seq = ping_pong_sequence_half(&dir.join("seq"), BASE, LONG_FRAMES);
    let runs: Vec<_> = ["max", "realtime"]
        .into_iter()
        .map(|rate| {
            let config = default_config_with(
                &dir,
                rate,
                &[("rate = \"lockstep\"", &format!("rate = \"{rate}\""))],
            );
            let prefix = format!("nfslam-it-rate-{rate}-{}", std::process::id());
            let out_dir = dir.join(rate);
            let child = start_run(&config, &seq, &out_dir, &prefix, &[]);
            (rate, out_dir, child)
        })
        .collect();
    let mut mcaps = Vec::new();
    for (rate, out_dir, child) in runs {
        let (out, json) = finish_run(child);
        assert!(out.status.success(), "{rate}: {}", text(&out));
        assert_eq!(json["frames_published"], LONG_FRAMES, "{rate}: {json}");
        let mcap = out_dir.join("default/run.mcap");
        let msgs = messages(&mcap);
        assert_every_frame(&msgs, LONG_FRAMES, rate);
        assert!(
            !of(&msgs, TopicId::ShapeResult).is_empty(),
            "{rate}: no shape results to replay"
        );
        mcaps.push((rate, mcap));
    }
    eprintln!(
        "symptom 6: both runs done after {:.0} s",
        t0.elapsed().as_secs_f64()
    );
    let masks = seq.join("instance_0");
    let masks = masks.to_str().unwrap();
    let services: [(&str, Vec<&str>, u64); 5] = [
        ("detector", vec!["--", "--masks", masks], LONG_FRAMES as u64),
        ("frontend", vec![], LONG_FRAMES as u64),
        ("mapper", vec![], LONG_FRAMES as u64),
        ("shape-worker", vec![], 1),
        ("recorder", vec![], LONG_FRAMES as u64),
    ];
    let jobs: Vec<_> = mcaps
        .iter()
        .flat_map(|(rate, mcap)| services.iter().map(move |s| (*rate, mcap, s)))
        .collect();
    // Three replays at a time: each is one service process and the replay driver.
    for batch in jobs.chunks(3) {
        std::thread::scope(|scope| {
            for (rate, mcap, (service, extra, min)) in batch {
                scope.spawn(move || {
                    let r = replay_ok(mcap, service, extra);
                    assert!(
                        r["outputs_compared"].as_u64().unwrap() >= *min,
                        "{rate} {service}: {r}"
                    );
                });
            }
        });
    }
    eprintln!("symptom 6: done after {:.0} s", t0.elapsed().as_secs_f64());
    let _ = std::fs::remove_dir_all(&dir);
}
