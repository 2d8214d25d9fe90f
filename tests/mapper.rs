//! The mapper as a real process: `nfslam run` on a short synthetic street (player -> frontend
//! -> mapper -> recorder in lockstep on camera_pose), the trajectory against the simulator's
//! ground truth, replay of the mapper alone, a second run with identical bytes, and the
//! mapper's handling of bad input on the bus.

use nfslam_msgs::markers::{CameraPoseTopic, FrameFeaturesTopic};
use nfslam_msgs::{FrameFeatures, FrameFeaturesArgs, TopicId};
use nfslam_record::{RecordedMessage, Recording, foxglove_channels as fx};
use nfslam_tests::*;
use std::time::Duration;

/// Frames of the synthetic run (the default config's small street, shortened for the dev
/// profile).
const FRAMES: usize = 16;

const MAPPER_TOPICS: [TopicId; 5] = [
    TopicId::CameraPose,
    TopicId::KeyframeUpdate,
    TopicId::MapUpdate,
    TopicId::ShapeJob,
    TopicId::ObjectUpdate,
];

fn run(args: &[&str]) -> serde_json::Value {
    let out = nfslam(args);
    let all = text(&out);
    assert!(out.status.success(), "nfslam {args:?} failed:\n{all}");
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("bad JSON ({e}):\n{all}"))
}

fn of_topic(msgs: &[RecordedMessage], topic: TopicId) -> Vec<&RecordedMessage> {
    msgs.iter().filter(|m| m.topic.id == topic).collect()
}

/// Position error of every estimated pose against the ground truth (both relative to their
/// first frame): RMSE and maximum, metres; and the ground-truth path length.
fn trajectory_errors(est: &[nfslam_geometry::Se3], gt: &[nfslam_geometry::Se3]) -> (f64, f64, f64) {
    let (e0, g0) = (est[0].inverse(), gt[0].inverse());
    let mut sq = 0.0;
    let mut max: f64 = 0.0;
    for (e, g) in est.iter().zip(gt) {
        let d = ((e0 * e).translation.vector - (g0 * g).translation.vector).norm();
        sq += d * d;
        max = max.max(d);
    }
    let length: f64 = gt
        .windows(2)
        .map(|w| (w[1].translation.vector - w[0].translation.vector).norm())
        .sum();
    ((sq / est.len() as f64).sqrt(), max, length)
}

/// A sim run records one camera pose per frame, never lost, close to the ground truth;
/// `nfslam replay --service mapper` reproduces every mapper output byte for byte; a second
/// run on the same frames gives identical mapper bytes.
#[test]
fn sim_run_tracks_every_frame_replays_and_repeats_identically() {
    let dir = temp_dir("mapper-sim");
    let config = repo().join("deploy/default.toml");
    let frames = FRAMES.to_string();
    let (out_a, out_b) = (dir.join("a"), dir.join("b"));
    let json = run(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--frames",
        &frames,
        "--out-dir",
        out_a.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(json["ok"], true, "{json}");
    assert_eq!(json["services"]["mapper"], "ok", "{json}");
    let mcap = out_a.join("default/run.mcap");
    let msgs = Recording::open(&mcap).unwrap().messages().unwrap();

    // One CameraPose per frame, computed from that frame's features, never lost.
    let features = of_topic(&msgs, TopicId::FrameFeatures);
    let poses = of_topic(&msgs, TopicId::CameraPose);
    assert_eq!(features.len(), FRAMES);
    assert_eq!(poses.len(), FRAMES, "one camera pose per frame");
    let mut est = Vec::new();
    for (i, m) in poses.iter().enumerate() {
        assert_eq!(m.header.frame_id, i as u64);
        assert_eq!(m.header.producer, "mapper");
        assert_eq!(m.header.stamp_ns, features[i].header.stamp_ns);
        assert_eq!(
            m.header.inputs,
            vec![(TopicId::FrameFeatures, features[i].header.seq)],
            "frame {i}: the pose names its features"
        );
        let root = nfslam_msgs::root_as_camera_pose(&m.bytes).unwrap();
        assert_eq!(
            root.state(),
            nfslam_msgs::TrackingState::Ok,
            "frame {i}: tracking state"
        );
        est.push(nfslam_msgs::se3_from_pose(
            root.pose().expect("tracked pose"),
        ));
    }
    assert!(
        nfslam_msgs::root_as_camera_pose(&poses[0].bytes)
            .unwrap()
            .is_keyframe(),
        "the first frame initialises the map"
    );

    // The simulator's ground truth (KITTI poses of the left camera).
    let gt = nfslam_kitti::read_poses(&out_a.join("default/sim-small-1/poses.txt")).unwrap();
    assert!(gt.len() >= FRAMES);
    let (rmse, max, length) = trajectory_errors(&est, &gt[..FRAMES]);
    eprintln!("trajectory error RMSE {rmse:.4} m, max {max:.4} m over {length:.2} m");
    assert!(length > 5.0, "the sim drives {length} m in {FRAMES} frames");
    assert!(
        rmse < 0.005 * length && max < 0.01 * length,
        "trajectory error RMSE {rmse:.3} m, max {max:.3} m over {length:.1} m"
    );

    // Keyframes and map updates; the Foxglove channels show the map.
    let kfs = of_topic(&msgs, TopicId::KeyframeUpdate);
    let maps = of_topic(&msgs, TopicId::MapUpdate);
    assert!(!kfs.is_empty() && !maps.is_empty());
    let first = nfslam_msgs::root_as_map_update(&maps[0].bytes).unwrap();
    assert!(
        first.points().map_or(0, |p| p.len()) > 100,
        "initial map points"
    );
    let summary = Recording::open(&mcap).unwrap().summary().unwrap();
    let fox = |c: &str| {
        summary
            .foxglove
            .iter()
            .find(|x| x.channel == c)
            .map_or(0, |x| x.messages)
    };
    assert_eq!(fox(fx::MAP_POINTS), maps.len() as u64);
    assert!(fox(fx::KEYFRAMES) >= 1);
    assert_eq!(fox(fx::TRAJECTORY), FRAMES as u64);

    // Replay of the mapper alone: every output identical.
    let mapper_outputs = MAPPER_TOPICS
        .iter()
        .map(|t| of_topic(&msgs, *t).len())
        .sum::<usize>();
    let r = run(&[
        "replay",
        mcap.to_str().unwrap(),
        "--service",
        "mapper",
        "--json",
    ]);
    assert_eq!(r["identical"], true, "{r}");
    assert_eq!(r["outputs_compared"], mapper_outputs, "{r}");
    assert_eq!(r["inputs_published"], FRAMES, "{r}");

    // A second run on the same frames (the generated sequence as a KITTI source).
    let json = run(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--source",
        "kitti",
        "--source-path",
        out_a.join("default/sim-small-1").to_str().unwrap(),
        "--frames",
        &frames,
        "--out-dir",
        out_b.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(json["ok"], true, "{json}");
    let again = Recording::open(&out_b.join("default/run.mcap"))
        .unwrap()
        .messages()
        .unwrap();
    for topic in [TopicId::FrameFeatures].into_iter().chain(MAPPER_TOPICS) {
        let a: Vec<&Vec<u8>> = of_topic(&msgs, topic).iter().map(|m| &m.bytes).collect();
        let b: Vec<&Vec<u8>> = of_topic(&again, topic).iter().map(|m| &m.bytes).collect();
        assert_eq!(a.len(), b.len(), "{topic:?}: message count");
        assert!(a == b, "{topic:?}: the second run differs");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Publishes one FrameFeatures with `n` keypoints (one of them NaN when `nan`).
fn publish_features(
    publisher: &mut nfslam_bus::Publisher<FrameFeaturesTopic>,
    frame_id: u64,
    calibration: Option<&nfslam_msgs::StereoCalibration>,
    nan: bool,
) {
    let kps: Vec<nfslam_msgs::Keypoint> = (0..20)
        .map(|i| {
            let x = if nan && i == 7 {
                f32::NAN
            } else {
                10.0 + i as f32
            };
            nfslam_msgs::Keypoint::new(x, 50.0, 0.0, 1.0, 31.0, x - 5.0, 20.0, 0, 0)
        })
        .collect();
    let desc = vec![0u8; 32 * kps.len()];
    let meta = nfslam_bus::MessageMeta {
        frame_id,
        stamp_ns: frame_id * 100_000_000,
        inputs: &[],
    };
    publisher
        .publish(&meta, |fbb, header| {
            let k = fbb.create_vector(&kps);
            let d = fbb.create_vector(&desc);
            FrameFeatures::create(
                fbb,
                &FrameFeaturesArgs {
                    header: Some(header),
                    calibration,
                    keypoints: Some(k),
                    descriptors: Some(d),
                    instances: None,
                },
            )
        })
        .unwrap();
}

/// A frame with a NaN keypoint is reported as not tracked and the mapper goes on; a frame
/// without calibration ends the mapper with exit status 1 and a message naming the frame.
#[test]
fn bad_features_are_reported_and_a_missing_calibration_is_fatal() {
    let prefix = format!("nfslam-it-mapper-bad-{}", std::process::id());
    let bus = nfslam_bus::Bus::new(&prefix, "test").unwrap();
    let mut publisher =
        nfslam_bus::Publisher::<FrameFeaturesTopic>::with_defaults(&bus, "frontend").unwrap();
    let poses = nfslam_bus::Subscriber::<CameraPoseTopic>::with_defaults(&bus).unwrap();
    let mapper = bin("nfslam-mapper");
    assert!(
        mapper.is_file(),
        "{} missing: build the binaries first (cargo build --workspace --bins)",
        mapper.display()
    );
    let mut child = std::process::Command::new(&mapper)
        .args(["--prefix", &prefix])
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    assert!(
        publisher.wait_for_subscribers(1, Duration::from_secs(30)),
        "the mapper did not subscribe"
    );
    let calib = nfslam_msgs::calibration_from_camera(&nfslam_geometry::StereoCamera::kitti_00());
    publish_features(&mut publisher, 0, Some(&calib), true);
    let (msg, header) = poses
        .recv_timeout(Duration::from_secs(30))
        .unwrap()
        .expect("a camera pose for the bad frame");
    assert_eq!(header.frame_id, 0);
    assert_eq!(header.inputs, vec![(TopicId::FrameFeatures, 0)]);
    let root = msg.root();
    assert!(root.pose().is_none(), "a rejected frame has no pose");
    assert_ne!(root.state(), nfslam_msgs::TrackingState::Ok);
    drop(msg);
    publish_features(&mut publisher, 1, None, false);
    let t = std::time::Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the mapper did not exit on a frame without calibration"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut log = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut log).unwrap();
    assert_eq!(status.code(), Some(1), "{log}");
    assert!(
        log.contains("frame 0") && log.contains("non-finite x"),
        "the NaN frame is logged with its id:\n{log}"
    );
    assert!(
        log.contains("frame 1: FrameFeatures without calibration"),
        "the fatal error names the frame:\n{log}"
    );
}

/// The longer check (ignored: several minutes in the dev profile; run it with
/// `cargo test -p nfslam-tests --test mapper -- --ignored` after building the binaries):
/// the 300-frame `kitti-like` street, every frame tracked, ATE below 0.5 % of the path.
#[test]
#[ignore]
fn kitti_like_sim_run_is_never_lost_and_accurate() {
    let dir = temp_dir("mapper-kitti-like");
    let text = std::fs::read_to_string(repo().join("deploy/default.toml")).unwrap();
    assert!(text.contains("preset = \"small\""));
    let config = dir.join("kitti-like.toml");
    std::fs::write(
        &config,
        text.replace("preset = \"small\"", "preset = \"kitti-like\""),
    )
    .unwrap();
    let json = run(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--out-dir",
        dir.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(json["ok"], true, "{json}");
    let msgs = Recording::open(&dir.join("default/run.mcap"))
        .unwrap()
        .messages()
        .unwrap();
    let poses = of_topic(&msgs, TopicId::CameraPose);
    let gt = nfslam_kitti::read_poses(&dir.join("default/sim-kitti-like-1/poses.txt")).unwrap();
    assert_eq!(poses.len(), gt.len(), "one camera pose per frame");
    let est: Vec<nfslam_geometry::Se3> = poses
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let root = nfslam_msgs::root_as_camera_pose(&m.bytes).unwrap();
            assert_eq!(root.state(), nfslam_msgs::TrackingState::Ok, "frame {i}");
            nfslam_msgs::se3_from_pose(root.pose().expect("tracked pose"))
        })
        .collect();
    let (rmse, max, length) = trajectory_errors(&est, &gt);
    eprintln!(
        "{} frames: trajectory error RMSE {rmse:.3} m, max {max:.3} m over {length:.1} m",
        est.len()
    );
    assert!(rmse < 0.005 * length, "RMSE {rmse:.3} m over {length:.1} m");
    let _ = std::fs::remove_dir_all(&dir);
}
