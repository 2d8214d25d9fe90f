//! The object pipeline in the real process graph (`deploy/default.toml`: the 40-frame sim
//! street in lockstep, two shape workers): a shape worker killed with `kill -9` while it fits
//! a job is restarted by the launcher, the mapper sends it the jobs it held (on its first
//! heartbeat of the new incarnation), and the run completes with every job answered and the
//! same objects and camera poses as without the kill; the recording lists the restart and no
//! gap, and the mapper and both lives of the worker replay byte for byte.

use nfslam_msgs::flatbuffers::WIPOffset;
use nfslam_msgs::{Topic, TopicId};
use nfslam_record::Recording;
use nfslam_tests::*;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The pid of shape worker `index` of the run `prefix`.
fn find_worker(prefix: &str, index: &str) -> Option<u32> {
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmd
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        let ours = args
            .first()
            .is_some_and(|a| a.ends_with("nfslam-shape-worker"))
            && args
                .windows(2)
                .any(|w| w[0] == "--prefix" && w[1] == prefix)
            && args.windows(2).any(|w| w[0] == "--index" && w[1] == index);
        if ours {
            return Some(pid);
        }
    }
    None
}

/// CPU time (user + system clock ticks) of a process, if it is alive.
fn cpu_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the parenthesised command name: state is field 3, utime 14, stime 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

/// (object_id, revision) of a ShapeJob or ShapeResult.
fn key_of(m: &nfslam_record::RecordedMessage) -> (u64, u32) {
    match m.topic.id {
        TopicId::ShapeJob => {
            let r = nfslam_msgs::markers::ShapeJobTopic::root(&m.bytes).unwrap();
            (r.object_id(), r.revision())
        }
        _ => {
            let r = nfslam_msgs::markers::ShapeResultTopic::root(&m.bytes).unwrap();
            (r.object_id(), r.revision())
        }
    }
}

#[test]
fn a_shape_worker_killed_mid_fit_is_restarted_and_every_job_is_answered_and_applied() {
    let dir = temp_dir("objkill");
    let config = repo().join("deploy/default.toml");
    // The reference: the same run without a kill.
    let out = nfslam(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--out-dir",
        dir.join("reference").to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "reference run:\n{}", text(&out));
    let reference_mcap = dir.join("reference/default/run.mcap");
    let prefix = format!("nfslam-it-objkill-{}", std::process::id());
    let mut child = Command::new(bin("nfslam"))
        .args(["run", "--config"])
        .arg(&config)
        .arg("--out-dir")
        .arg(dir.join("killed"))
        .args(["--prefix", &prefix, "--json"])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start nfslam run");

    // Kill shape-worker-0 once it is busy (fitting: it is idle otherwise), after its start-up.
    let start = Instant::now();
    let pid = loop {
        if let Some(pid) = find_worker(&prefix, "0") {
            break pid;
        }
        // A run that ended before its worker started (e.g. a full disk) says why.
        if child.try_wait().expect("poll nfslam run").is_some() {
            let out = child.wait_with_output().expect("wait for nfslam run");
            panic!(
                "the run ended before shape-worker-0 started:\n{}",
                text(&out)
            );
        }
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "shape-worker-0 never started"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    wait_for_heartbeat(&prefix, "shape-worker-0", Duration::from_secs(300));
    let mut last = cpu_ticks(pid).expect("the worker runs");
    let killed_at = loop {
        std::thread::sleep(Duration::from_millis(100));
        let Some(now) = cpu_ticks(pid) else {
            panic!("shape-worker-0 ended before it fitted a job");
        };
        if now >= last + 3 {
            let st = Command::new("kill")
                .args(["-9", &pid.to_string()])
                .status()
                .unwrap();
            assert!(st.success());
            break start.elapsed();
        }
        last = now;
    };
    let out = child.wait_with_output().expect("wait for nfslam run");
    let all = text(&out);
    assert!(out.status.success(), "nfslam run failed:\n{all}");
    let json: serde_json::Value =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("bad JSON ({e}):\n{all}"));
    assert_eq!(json["ok"], true, "{all}");
    assert_eq!(
        json["restarts"]["shape-worker-0"], 1,
        "killed after {killed_at:?}: {all}"
    );
    assert_eq!(json["frames_published"], 40, "{all}");

    let mcap = dir.join("killed/default/run.mcap");
    let rec = Recording::open(&mcap).unwrap();
    let summary = rec.summary().unwrap();
    assert!(summary.gaps.is_empty(), "gaps: {:?}", summary.gaps);
    assert!(
        summary
            .restarts
            .iter()
            .any(|r| r.producer == "shape-worker-0" && r.incarnation == 1),
        "the restart is recorded: {:?}",
        summary.restarts
    );
    let msgs = rec.messages().unwrap();
    let jobs: Vec<_> = msgs
        .iter()
        .filter(|m| m.topic.id == TopicId::ShapeJob)
        .collect();
    let results: Vec<_> = msgs
        .iter()
        .filter(|m| m.topic.id == TopicId::ShapeResult)
        .collect();
    // The worker was killed mid-fit: the job it held went out again, naming the restarted
    // worker's heartbeat and nothing else (the mapper also carries that heartbeat into the
    // inputs of the next frame's outputs, which may hold new jobs: those name the frame's
    // features too).
    let health_of_restart: BTreeSet<u64> = msgs
        .iter()
        .filter(|m| m.topic.id == TopicId::Health && m.header.producer == "shape-worker-0")
        .filter(|m| nfslam_msgs::incarnation_of(m.header.seq) == 1)
        .map(|m| m.header.seq)
        .collect();
    let resent: Vec<_> = jobs
        .iter()
        .filter(|j| {
            matches!(j.header.inputs.as_slice(),
                [(t, s)] if *t == TopicId::Health && health_of_restart.contains(s))
        })
        .collect();
    assert!(
        !resent.is_empty(),
        "no job was sent again after the restart"
    );
    let mut sent: BTreeMap<(u64, u32), usize> = BTreeMap::new();
    for j in &jobs {
        *sent.entry(key_of(j)).or_default() += 1;
    }
    for j in &resent {
        assert_eq!(sent[&key_of(j)], 2, "a re-sent job is one sent before");
        let r = nfslam_msgs::markers::ShapeJobTopic::root(&j.bytes).unwrap();
        assert_eq!(r.worker(), 0, "only the restarted worker's jobs");
    }
    let mut answered: BTreeMap<(u64, u32), Vec<u64>> = BTreeMap::new();
    for r in &results {
        answered.entry(key_of(r)).or_default().push(r.header.seq);
    }
    // Every job answered (the workers finish their queues before they stop).
    for key in sent.keys() {
        assert!(answered.contains_key(key), "job {key:?} never answered");
    }
    // Lockstep: the same objects and camera poses as the run without the kill.
    let reference = Recording::open(&reference_mcap).unwrap();
    // (The job and result counts differ: the re-sent jobs and a duplicate answer.)
    assert_eq!(
        reference.summary().unwrap().objects.objects,
        summary.objects.objects,
        "the objects differ from the run without the kill"
    );
    let poses = |msgs: &[nfslam_record::RecordedMessage]| -> Vec<[u64; 7]> {
        msgs.iter()
            .filter(|m| m.topic.id == TopicId::CameraPose)
            .map(|m| {
                let p = nfslam_msgs::markers::CameraPoseTopic::root(&m.bytes).unwrap();
                let t = p.pose().unwrap();
                [t.qx(), t.qy(), t.qz(), t.qw(), t.tx(), t.ty(), t.tz()].map(f64::to_bits)
            })
            .collect()
    };
    assert_eq!(
        poses(&reference.messages().unwrap()),
        poses(&msgs),
        "the camera poses differ from the run without the kill"
    );
    assert!(
        results.iter().any(|r| r.header.producer == "shape-worker-0"
            && nfslam_msgs::incarnation_of(r.header.seq) == 1),
        "the restarted worker answered"
    );

    for service in ["mapper", "shape-worker-0"] {
        let o = nfslam(&["replay", mcap.to_str().unwrap(), "--service", service]);
        assert!(o.status.success(), "replay {service}:\n{}", text(&o));
        assert!(text(&o).contains("identical"), "{}", text(&o));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// What a test job varies from a good one.
#[derive(Clone, Copy)]
enum Bad {
    NoPoints,
    NanPoint,
    FlatBox,
    ViewBehind,
}

/// A ShapeJob for `object_id`: a car-sized box 10 m in front of a KITTI camera at the origin,
/// points around it, one view; `bad` spoils it.
fn build_job(
    fbb: &mut nfslam_bus::ShmBuilder,
    header: WIPOffset<nfslam_msgs::Header<'static>>,
    object_id: u64,
    bad: Bad,
) -> WIPOffset<nfslam_msgs::ShapeJob<'static>> {
    use nfslam_msgs as m;
    let centre = [0.0, 0.8, 10.0];
    let mut points: Vec<m::Vec3> = Vec::new();
    for i in 0..40 {
        let a = i as f64 / 40.0 * std::f64::consts::TAU;
        points.push(m::Vec3::new(
            centre[0] + 2.2 * a.cos(),
            centre[1] - 0.4 * (i % 3) as f64,
            centre[2] + 0.9 * a.sin(),
        ));
    }
    match bad {
        Bad::NoPoints => points.clear(),
        Bad::NanPoint => points[7] = m::Vec3::new(f64::NAN, 0.0, 10.0),
        _ => {}
    }
    let cam = nfslam_geometry::StereoCamera::kitti_00();
    let calibration = m::calibration_from_camera(&cam);
    // The camera 30 m past the object, looking the same way: the object is behind it.
    let tz = if matches!(bad, Bad::ViewBehind) {
        40.0
    } else {
        0.0
    };
    let pose = m::Pose::new(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, tz);
    let b = m::Box2::new(450.0, 120.0, 760.0, 260.0);
    let depths = fbb.create_vector::<m::PixelDepth>(&[]);
    let view = m::ShapeView::create(
        fbb,
        &m::ShapeViewArgs {
            frame_id: object_id,
            pose: Some(&pose),
            calibration: Some(&calibration),
            box_: Some(&b),
            mask_rle: None,
            depths: Some(depths),
            occluder_rle: None,
        },
    );
    let views = fbb.create_vector(&[view]);
    let points = fbb.create_vector(&points);
    let init_code = fbb.create_vector::<f32>(&[]);
    let init_pose = m::Sim3Pose::new(0.0, 0.0, 0.0, 1.0, centre[0], centre[1], centre[2], 2.4);
    let dims = if matches!(bad, Bad::FlatBox) {
        m::Vec3::new(4.5, 0.0, 1.8)
    } else {
        m::Vec3::new(4.5, 1.5, 1.8)
    };
    m::ShapeJob::create(
        fbb,
        &m::ShapeJobArgs {
            header: Some(header),
            object_id,
            revision: 0,
            worker: 0,
            config: m::ShapeConfig::Nf,
            class_id: 1,
            init_pose: Some(&init_pose),
            dimensions: Some(&dims),
            init_code: Some(init_code),
            points: Some(points),
            views: Some(views),
            max_iterations: 5,
            seed: 1,
        },
    )
}

/// A real shape-worker process fed bad jobs over the bus (no points, a NaN point, a flat
/// box, the only view behind its camera) answers each with `InvalidInput` and a reason naming
/// the problem, counts them (`dropped` in its heartbeat), logs them, and keeps running.
#[test]
fn bad_jobs_get_invalid_input_with_the_reason_and_the_worker_keeps_running() {
    use nfslam_msgs::markers::{HealthTopic, ShapeJobTopic, ShapeResultTopic};
    let dir = temp_dir("objbad");
    let prefix = format!("nfslam-it-objbad-{}", std::process::id());
    let log = dir.join("shape-worker-0.log");
    let mut worker = Command::new(bin("nfslam-shape-worker"))
        .args(["--prefix", &prefix, "--index", "0"])
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&log).unwrap())
        .stderr(std::fs::File::create(dir.join("stderr.log")).unwrap())
        .spawn()
        .expect("start the shape worker");
    let bus = nfslam_bus::Bus::new(&prefix, "test").unwrap();
    let mut jobs = nfslam_bus::Publisher::<ShapeJobTopic>::with_defaults(&bus, "mapper").unwrap();
    let results = nfslam_bus::Subscriber::<ShapeResultTopic>::with_defaults(&bus).unwrap();
    let health = nfslam_bus::Subscriber::<HealthTopic>::with_defaults(&bus).unwrap();
    assert!(
        jobs.wait_for_subscribers(1, Duration::from_secs(120)),
        "the worker never subscribed to shape_job"
    );
    let cases = [
        (Bad::NoPoints, "point"),
        (Bad::NanPoint, "finite"),
        (Bad::FlatBox, "degenerate box"),
        (Bad::ViewBehind, "behind the camera"),
    ];
    for (k, (bad, _)) in cases.iter().enumerate() {
        let id = 10 + k as u64;
        let meta = nfslam_bus::MessageMeta {
            frame_id: id,
            stamp_ns: id,
            inputs: &[],
        };
        jobs.publish(&meta, |fbb, h| build_job(fbb, h, id, *bad))
            .unwrap();
    }
    let mut got = BTreeMap::new();
    let t = Instant::now();
    while got.len() < cases.len() {
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "only {} of {} answers",
            got.len(),
            cases.len()
        );
        if let Some((msg, header)) = results.recv_timeout(Duration::from_millis(200)).unwrap() {
            let r = msg.root();
            assert_eq!(header.producer, "shape-worker-0");
            got.insert(
                r.object_id(),
                (r.status(), r.reason().unwrap_or("").to_string()),
            );
        }
    }
    for (k, (_, says)) in cases.iter().enumerate() {
        let (status, reason) = &got[&(10 + k as u64)];
        assert_eq!(*status, nfslam_msgs::ShapeStatus::InvalidInput, "{reason}");
        assert!(
            reason.contains(&format!("object {} revision 0", 10 + k)) && reason.contains(says),
            "job {k}: {reason:?} should say {says:?}"
        );
    }
    // Counted in the heartbeat, and the worker is still alive.
    let t = Instant::now();
    loop {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "no heartbeat counting 4 dropped jobs"
        );
        if let Some((msg, _)) = health.recv_timeout(Duration::from_millis(200)).unwrap() {
            let h = msg.root();
            if h.service() == Some("shape-worker-0") && h.dropped() == 4 {
                break;
            }
        }
    }
    assert!(worker.try_wait().unwrap().is_none(), "the worker exited");
    let _ = Command::new("kill")
        .args(["-TERM", &worker.id().to_string()])
        .status();
    let status = worker.wait().unwrap();
    assert!(status.success(), "the worker ended with {status}");
    let logged = std::fs::read_to_string(dir.join("stderr.log")).unwrap()
        + &std::fs::read_to_string(&log).unwrap();
    assert_eq!(
        logged.matches("InvalidInput").count(),
        4,
        "each bad job logged once:\n{logged}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The `dsp` configuration (DSP-SLAM with lidar) in the process graph: `[objects] lidar`
/// reaches every shape worker as `--lidar`, the jobs are fitted with the scans inside their
/// boxes (not answered `InvalidInput`), the fitted cars match the sim's ground truth, and a
/// worker replays byte for byte with the same `--lidar` after `--` (without it, it does not:
/// the lidar points are an input of the fit). A lidar directory that does not exist stops the
/// run before it starts, naming it.
#[test]
fn dsp_jobs_are_fitted_with_the_lidar_scans_and_replay_with_them() {
    use nfslam_msgs::markers::ShapeResultTopic;
    let dir = temp_dir("objdsp");
    let seq = dir.join("seq");
    let out = nfslam(&[
        "sim",
        "--preset",
        "small",
        "--seed",
        "1",
        "--frames",
        "30",
        "--out",
        seq.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "nfslam sim: {}", text(&out));
    let velodyne = seq.join("velodyne");
    assert!(
        velodyne.is_dir(),
        "the sim writes velodyne scans by default"
    );
    let objects = |lidar: &Path| {
        format!(
            "[objects]\nconfig = \"dsp\"\nlidar = {:?}\n\n[restart]",
            lidar.display().to_string()
        )
    };
    // A missing directory: a clear error before anything runs.
    let bad = default_config_with(&dir, "bad", &[("[restart]", &objects(&seq.join("nope")))]);
    let prefix = format!("nfslam-it-objdsp-bad-{}", std::process::id());
    let (out, _) = finish_run(start_run(&bad, &seq, &dir.join("bad"), &prefix, &[]));
    assert!(!out.status.success(), "a missing lidar directory must fail");
    let all = text(&out);
    assert!(
        all.contains("[objects] lidar") && all.contains("nope"),
        "the error names the setting and the directory:\n{all}"
    );

    let config = default_config_with(&dir, "dsp", &[("[restart]", &objects(&velodyne))]);
    let prefix = format!("nfslam-it-objdsp-{}", std::process::id());
    let (out, json) = finish_run(start_run(&config, &seq, &dir.join("runs"), &prefix, &[]));
    assert!(out.status.success(), "dsp run: {}", text(&out));
    assert_eq!(json["frames_published"], 30, "{json}");
    let mcap = dir.join("runs/default/run.mcap");
    let rec = Recording::open_file(&mcap).unwrap();
    let mut usable = 0;
    let mut answered = 0;
    for m in rec.messages().unwrap() {
        if m.topic.id != TopicId::ShapeResult {
            continue;
        }
        let r = ShapeResultTopic::root(&m.bytes).unwrap();
        answered += 1;
        let reason = r.reason().unwrap_or("");
        // Not the library's "needs lidar points (none given)": the scans reach the fit (a box
        // beyond the scans' range answers "no scan point inside the object's box").
        assert!(
            !reason.contains("none given"),
            "object {} revision {}: {reason}",
            r.object_id(),
            r.revision()
        );
        if matches!(
            r.status(),
            nfslam_msgs::ShapeStatus::Converged | nfslam_msgs::ShapeStatus::MaxIterations
        ) {
            usable += 1;
        }
    }
    assert!(answered >= 4, "{answered} shape results");
    assert!(
        usable * 4 >= answered * 3,
        "{usable} of {answered} dsp fits usable"
    );
    // Against the sim's truth: the lidar fits are where the cars are.
    let out = nfslam(&[
        "eval",
        "objects",
        mcap.to_str().unwrap(),
        "--gt",
        seq.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "eval objects: {}", text(&out));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let all = &report["groups"]["all"];
    let matched = all["matched"].as_u64().unwrap();
    let unfitted = all["matched_unfitted"].as_u64().unwrap();
    let iou = all["iou"]["median"].as_f64().unwrap();
    assert!(
        matched >= 3 && unfitted * 2 <= matched && iou >= 0.5,
        "matched {matched}, without a mesh {unfitted}, IoU median {iou}: {all}"
    );
    // Replay: exact with the run's lidar, not without it.
    let lidar = velodyne.to_str().unwrap();
    let args = [
        "replay",
        mcap.to_str().unwrap(),
        "--service",
        "shape-worker-0",
        "--json",
    ];
    let out = nfslam(&[&args[..], &["--", "--lidar", lidar]].concat());
    assert!(out.status.success(), "replay with --lidar: {}", text(&out));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["identical"], true, "{r}");
    let out = nfslam(&args);
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
    assert!(
        !out.status.success() && r["identical"] != true,
        "a replay without the lidar cannot reproduce the lidar fits: {r}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
