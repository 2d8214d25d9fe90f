//! Starts the real `nfslam-recorder` process, publishes through the bus, stops it with
//! SIGTERM and reads the MCAP back.

use nfslam_bus::{AckSubscriber, Bus, MessageMeta, Publisher, RawPublisher, TopicOptions};
use nfslam_geometry::{GreyImage, StereoCamera};
use nfslam_msgs::markers::StereoFrameTopic;
use nfslam_msgs::{Topic, build, flatbuffers};
use nfslam_record::Recording;
use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

fn out(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nfslam-recorder-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn image(seed: u8) -> GreyImage {
    let data = (0..64u32 * 24)
        .map(|i| (i as u8).wrapping_mul(13).wrapping_add(seed))
        .collect();
    GreyImage::from_vec(64, 24, data).unwrap()
}

fn cam() -> StereoCamera {
    StereoCamera {
        width: 64,
        height: 24,
        ..StereoCamera::kitti_00()
    }
}

fn start(prefix: &str, path: &PathBuf, lockstep: bool) -> Child {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_nfslam-recorder"));
    cmd.args(["--prefix", prefix, "--out"])
        .arg(path)
        .args(["--source-desc", "test"]);
    if lockstep {
        cmd.args(["--lockstep-topic", "stereo_frame"]);
    }
    cmd.spawn().expect("start recorder")
}

/// Waits until the recorder has subscribed to the stereo topic.
fn wait_for_recorder(bus: &Bus, publ: &Publisher<StereoFrameTopic>) {
    let _ = bus;
    assert!(
        publ.wait_for_subscribers(1, Duration::from_secs(20)),
        "recorder never subscribed"
    );
}

fn stop(mut child: Child) -> i32 {
    let pid = child.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status.code().expect("exited, not killed");
        }
        assert!(
            Instant::now() < deadline,
            "recorder did not stop on SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn records_every_frame_acknowledges_lockstep_and_exits_cleanly() {
    let prefix = format!("nfslam-rec-test-ok-{}", std::process::id());
    let path = out("ok.mcap");
    let bus = Bus::new(&prefix, "test").unwrap();
    let mut publ = Publisher::<StereoFrameTopic>::with_defaults(&bus, "player").unwrap();
    let mut acks = AckSubscriber::new(&bus, "recorded").unwrap();
    let child = start(&prefix, &path, true);
    wait_for_recorder(&bus, &publ);
    let c = cam();
    let n = 12u64;
    for k in 0..n {
        let (l, r) = (image(k as u8), image(100 + k as u8));
        let meta = MessageMeta {
            frame_id: k,
            stamp_ns: k * 100_000_000,
            inputs: &[],
        };
        publ.publish(&meta, |fbb, h| build::stereo_frame(fbb, h, &c, &l, &r))
            .unwrap();
        assert!(
            acks.wait_for(k, Duration::from_secs(10)).unwrap(),
            "frame {k} not acknowledged"
        );
    }
    assert_eq!(stop(child), 0);
    let rec = Recording::open(&path).unwrap();
    let frames: Vec<_> = rec
        .messages()
        .unwrap()
        .into_iter()
        .filter(|m| m.topic.name == "stereo_frame")
        .collect();
    assert_eq!(frames.len() as u64, n);
    for (k, m) in frames.iter().enumerate() {
        assert_eq!((m.header.seq, m.header.frame_id), (k as u64, k as u64));
        let root = StereoFrameTopic::root(&m.bytes).unwrap();
        assert_eq!(build::grey_image(&root.left()).unwrap(), image(k as u8));
    }
    let s = rec.summary().unwrap();
    assert!(s.gaps.is_empty(), "{:?}", s.gaps);
    let health = s.topics.iter().find(|t| t.topic == "health").unwrap();
    assert!(health.messages >= 1 && health.producers == vec!["recorder".to_string()]);
    assert_eq!(rec.run_info().unwrap().source, "test");
}

#[test]
fn sequence_gaps_give_a_non_zero_exit() {
    let prefix = format!("nfslam-rec-test-gap-{}", std::process::id());
    let path = out("gap.mcap");
    let bus = Bus::new(&prefix, "test").unwrap();
    let info = StereoFrameTopic::INFO;
    let mut raw = RawPublisher::new(&bus, info, &TopicOptions::for_topic(info)).unwrap();
    let child = start(&prefix, &path, false);
    assert!(raw.wait_for_subscribers(1, Duration::from_secs(20)));
    let c = cam();
    for seq in [0u64, 1, 3] {
        let mut fbb = flatbuffers::FlatBufferBuilder::new();
        let meta = MessageMeta {
            frame_id: seq,
            stamp_ns: seq,
            inputs: &[],
        };
        let h = nfslam_bus::build_header(&mut fbb, "player", seq, &meta);
        let (l, r) = (image(1), image(2));
        let root = build::stereo_frame(&mut fbb, h, &c, &l, &r);
        fbb.finish(root, None);
        raw.publish(fbb.finished_data()).unwrap();
    }
    // Let the recorder drain before the signal (it also drains on the signal).
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(stop(child), 2, "gaps must fail the recorder");
    let s = Recording::open(&path).unwrap().summary().unwrap();
    assert_eq!(s.gaps.len(), 1);
    assert_eq!((s.gaps[0].expected_seq, s.gaps[0].got_seq), (2, 3));
}
