//! The chaos test: in one lockstep run of the default graph, every service is killed in turn
//! (`kill -9`) at seeded random frames. The run completes; every frame of every per-frame
//! topic is recorded (a restarted service may send its predecessor's unfinished frame again:
//! the only duplicates, counted below, never a loss); every service, the killed ones included,
//! replays byte for byte; and the final camera poses equal those of an uninterrupted run.
//!
//! `NFSLAM_CHAOS_SEED` picks another seed (default 1); `NFSLAM_CHAOS_FRAMES` another length
//! (default 30).

use nfslam_msgs::TopicId;
use nfslam_record::{RecordedMessage, Recording};
use nfslam_tests::*;
use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

const BASE: usize = 20;
const SERVICES: [&str; 5] = ["detector", "frontend", "mapper", "recorder", "player"];

/// A small deterministic generator (SplitMix64) for the kill schedule.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
}

fn env_or(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn of(msgs: &[RecordedMessage], topic: TopicId) -> Vec<&RecordedMessage> {
    msgs.iter().filter(|m| m.topic.id == topic).collect()
}

#[test]
fn every_service_killed_in_turn_the_run_completes_and_replays() {
    let seed = env_or("NFSLAM_CHAOS_SEED", 1);
    let frames = env_or("NFSLAM_CHAOS_FRAMES", 30) as usize;
    let dir = temp_dir("chaos");
    let seq = ping_pong_sequence(&dir.join("seq"), BASE, frames);
    let config = repo().join("deploy/default.toml");

    // The schedule: the services in a seeded order, each killed at a distinct seeded frame.
    let mut rng = SplitMix(seed);
    let mut order: Vec<&str> = SERVICES.to_vec();
    for i in (1..order.len()).rev() {
        order.swap(i, (rng.next() % (i as u64 + 1)) as usize);
    }
    let mut at: BTreeSet<u64> = BTreeSet::new();
    while at.len() < order.len() {
        at.insert(2 + rng.next() % (frames as u64 - 4));
    }
    let schedule: Vec<(u64, &str)> = at.into_iter().zip(order).collect();
    eprintln!("chaos seed {seed}: {schedule:?}");

    // The uninterrupted run.
    let prefix = format!("nfslam-it-chaos-ref-{}", std::process::id());
    let (out, _) = finish_run(start_run(&config, &seq, &dir.join("ref"), &prefix, &[]));
    assert!(out.status.success(), "{}", text(&out));
    let reference = Recording::open(&dir.join("ref/default/run.mcap"))
        .unwrap()
        .messages()
        .unwrap();

    // The chaos run.
    let prefix = format!("nfslam-it-chaos-{}", std::process::id());
    let run = start_run(&config, &seq, &dir.join("chaos"), &prefix, &[]);
    let probe = Probe::new(&prefix);
    for (frame, service) in &schedule {
        let s = probe.wait_until(
            &format!("frame {frame} before killing the {service}"),
            Duration::from_secs(600),
            |s| s.stereo_frame.is_some_and(|f| f >= *frame) && s.pids.contains_key(*service),
        );
        eprintln!(
            "frame {frame}: kill -9 {service} (pid {})",
            s.pids[*service]
        );
        kill9(s.pids[*service]);
        // The next kill only once the restarted service beats.
        let old = s.pids[*service];
        probe.wait_until(
            &format!("the restarted {service}"),
            Duration::from_secs(300),
            |s| s.pids.get(*service).is_some_and(|&p| p != old),
        );
    }
    drop(probe);
    let (out, json) = finish_run(run);
    assert!(
        out.status.success(),
        "the run must complete: {}",
        text(&out)
    );
    for (_, service) in &schedule {
        assert_eq!(json["restarts"][*service], 1, "{json}");
    }
    let mcap = dir.join("chaos/default/run.mcap");
    let rec = Recording::open(&mcap).unwrap();
    let msgs = rec.messages().unwrap();
    let summary = rec.summary().unwrap();
    assert!(summary.gaps.is_empty(), "losses: {:?}", summary.gaps);

    // Every frame of every per-frame topic, at least once; count the second copies.
    let mut duplicates = BTreeMap::new();
    for topic in [
        TopicId::StereoFrame,
        TopicId::Detections,
        TopicId::FrameFeatures,
        TopicId::CameraPose,
    ] {
        let mut per_frame: BTreeMap<u64, usize> = BTreeMap::new();
        for m in of(&msgs, topic) {
            *per_frame.entry(m.header.frame_id).or_default() += 1;
        }
        let want: BTreeSet<u64> = (0..frames as u64).collect();
        let have: BTreeSet<u64> = per_frame.keys().copied().collect();
        assert_eq!(have, want, "{topic:?}: every frame recorded");
        let extra: usize = per_frame.values().map(|n| n - 1).sum();
        duplicates.insert(format!("{topic:?}"), extra);
    }
    eprintln!("frames sent again by a restarted service: {duplicates:?}");
    // Each kill can repeat at most the frame in flight (lockstep: one frame).
    for (topic, n) in &duplicates {
        assert!(*n <= schedule.len(), "{topic}: {n} second copies");
    }
    // Every frame used its detections, as in the uninterrupted run.
    let with: BTreeMap<u64, bool> = of(&msgs, TopicId::FrameFeatures)
        .iter()
        .map(|m| {
            (
                m.header.frame_id,
                m.header
                    .inputs
                    .iter()
                    .any(|(t, _)| *t == TopicId::Detections),
            )
        })
        .collect();
    assert!(
        with.values().all(|w| *w),
        "frames without detections: {with:?}"
    );
    assert_eq!(
        final_poses(&msgs),
        final_poses(&reference),
        "final trajectory differs from the uninterrupted run"
    );

    // Every service replays exactly, across its restart.
    let masks = seq.join("instance_0");
    for (service, extra) in [
        ("detector", vec!["--", "--masks", masks.to_str().unwrap()]),
        ("frontend", vec![]),
        ("mapper", vec![]),
        ("recorder", vec![]),
    ] {
        let mut args = vec![
            "replay",
            mcap.to_str().unwrap(),
            "--service",
            service,
            "--json",
        ];
        args.extend_from_slice(&extra);
        let out = nfslam(&args);
        assert!(out.status.success(), "replay {service}: {}", text(&out));
        let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(r["identical"], true, "replay {service}: {r}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
