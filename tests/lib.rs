//! Helpers shared by the integration tests: locating the built binaries, making KITTI-layout
//! sequences, running `nfslam`.

use nfslam_geometry::{GreyImage, StereoCamera};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Directory holding the workspace binaries (`target/<profile>`), next to the test's `deps/`.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/..")
        .to_path_buf();
    for b in [
        "nfslam",
        "nfslam-player",
        "nfslam-recorder",
        "nfslam-frontend",
    ] {
        assert!(
            dir.join(b).is_file(),
            "{} missing in {}: build the binaries first (cargo build --workspace --bins)",
            b,
            dir.display()
        );
    }
    dir
}

/// Path of a workspace binary.
pub fn bin(name: &str) -> PathBuf {
    bin_dir().join(name)
}

/// `../shared/realdata` of the repository.
pub fn realdata() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/realdata")
}

/// The repository root.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A fresh temporary directory for one test, under `target/tmp` (next to the binaries): the
/// runs' recordings take tens of MB each, and `/tmp` may be a small tmpfs while the build's
/// disk is known to hold the build.
pub fn temp_dir(tag: &str) -> PathBuf {
    let base = bin_dir().with_file_name("tmp");
    remove_dead_runs_dirs(&base);
    let d = base.join(format!("nfslam-it-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("create temp dir");
    d
}

/// Removes the `nfslam-it-*-<pid>` directories of test processes that have ended (the cached
/// references and the dirs of failed tests), so repeated test runs do not fill the disk.
fn remove_dead_runs_dirs(base: &Path) {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let Ok(entries) = std::fs::read_dir(base) else {
            return;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(pid) = name
                .strip_prefix("nfslam-it-")
                .and_then(|n| n.rsplit('-').next())
                .and_then(|p| p.parse::<u32>().ok())
            else {
                continue;
            };
            if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    });
}

/// The real KITTI stereo pair.
pub fn real_pair() -> (GreyImage, GreyImage) {
    let d = realdata().join("kitti-stereo-pair");
    (
        nfslam_kitti::read_grey_png(&d.join("left.png")).expect("left.png"),
        nfslam_kitti::read_grey_png(&d.join("right.png")).expect("right.png"),
    )
}

/// Shifts an image `dx` pixels to the right (wrapping), so that frames differ.
pub fn shifted(img: &GreyImage, dx: u32) -> GreyImage {
    let mut out = img.clone();
    for y in 0..img.height {
        for x in 0..img.width {
            out.set((x + dx) % img.width, y, img.get(x, y));
        }
    }
    out
}

/// Writes a KITTI odometry layout of `frames` frames made from the real pair; returns the
/// images written (left, right) per frame.
pub fn make_kitti_dir(dir: &Path, frames: usize) -> Vec<(GreyImage, GreyImage)> {
    let (l, r) = real_pair();
    std::fs::create_dir_all(dir.join("image_0")).unwrap();
    std::fs::create_dir_all(dir.join("image_1")).unwrap();
    let mut out = Vec::new();
    for i in 0..frames {
        let (li, ri) = (shifted(&l, 3 * i as u32), shifted(&r, 3 * i as u32));
        nfslam_kitti::write_grey_png(&dir.join(format!("image_0/{i:06}.png")), &li).unwrap();
        nfslam_kitti::write_grey_png(&dir.join(format!("image_1/{i:06}.png")), &ri).unwrap();
        out.push((li, ri));
    }
    nfslam_kitti::Calib::from_camera(&StereoCamera::kitti_00(), None)
        .write(&dir.join("calib.txt"))
        .unwrap();
    let times: Vec<f64> = (0..frames).map(|i| i as f64 * 0.1).collect();
    nfslam_kitti::write_times(&dir.join("times.txt"), &times).unwrap();
    out
}

/// A launch config for a recorder + player (+ frontend) graph.
pub fn write_config(dir: &Path, name: &str, rate: &str, frontend: bool) -> PathBuf {
    let mut text = format!(
        "[run]\nname = \"{name}\"\nprefix = \"auto\"\nout_dir = \"{}\"\nrate = \"{rate}\"\nlockstep_topic = \"{}\"\nheartbeat_timeout_s = 30\ndelivery_timeout_s = 2\n\n[source]\nkind = \"kitti\"\n\n[restart]\nmax_restarts = 1\nwindow_s = 60\n\n[[service]]\nname = \"recorder\"\nrestart = \"never\"\n\n",
        dir.display(),
        if frontend {
            "frame_features"
        } else {
            "stereo_frame"
        }
    );
    if frontend {
        text.push_str("[[service]]\nname = \"frontend\"\nrestart = \"never\"\n\n");
    }
    text.push_str("[[service]]\nname = \"player\"\nrestart = \"never\"\n");
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// Runs `nfslam` with arguments, returning its output.
pub fn nfslam(args: &[&str]) -> Output {
    Command::new(bin("nfslam"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run nfslam")
}

/// Text of stdout and stderr together.
pub fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Python with the conformance-check packages, if available (`python3 -c "import mcap"`).
pub fn python_with_mcap() -> Option<String> {
    let ok = Command::new("python3")
        .args(["-c", "import mcap, flatbuffers"])
        .status()
        .is_ok_and(|s| s.success());
    ok.then(|| "python3".to_string())
}

/// Waits until `service` of the run `prefix` sends a heartbeat (it has joined the bus);
/// returns the pid of the process that sent it.
pub fn wait_for_heartbeat(prefix: &str, service: &str, timeout: std::time::Duration) -> u32 {
    wait_for_health(prefix, service, |_| true, timeout)
}

/// Waits until `service` of the run `prefix`, in process `pid` if given, sends a heartbeat;
/// returns the pid of the process that sent it.
pub fn wait_for_heartbeat_of(
    prefix: &str,
    service: &str,
    pid: Option<u32>,
    timeout: std::time::Duration,
) -> u32 {
    wait_for_health(
        prefix,
        service,
        |h| pid.is_none_or(|p| h.pid() == p),
        timeout,
    )
}

/// Waits until a living process has joined the run `prefix`. A test's probe joins a run only
/// then: a launcher refuses a prefix that a living process (the probe) already uses.
pub fn wait_for_run(prefix: &str, timeout: std::time::Duration) {
    let t = std::time::Instant::now();
    let own = format!("{prefix}/");
    while !nfslam_bus::nodes()
        .iter()
        .any(|n| n.alive && n.name.starts_with(&own))
    {
        assert!(
            t.elapsed() < timeout,
            "no process of run {prefix} joined the bus"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

/// Waits until `service` of the run `prefix` sends a heartbeat that `accept`s; returns the pid
/// of the process that sent it.
pub fn wait_for_health(
    prefix: &str,
    service: &str,
    accept: impl Fn(&nfslam_msgs::Health) -> bool,
    timeout: std::time::Duration,
) -> u32 {
    wait_for_run(prefix, timeout);
    let bus = nfslam_bus::Bus::new(prefix, "probe").expect("join the bus");
    let health = nfslam_bus::Subscriber::<nfslam_msgs::markers::HealthTopic>::with_defaults(&bus)
        .expect("subscribe to health");
    let t = std::time::Instant::now();
    loop {
        if let Some((msg, _)) = health
            .recv_timeout(std::time::Duration::from_millis(200))
            .expect("receive health")
            && msg.root().service() == Some(service)
            && accept(&msg.root())
        {
            return msg.root().pid();
        }
        assert!(t.elapsed() < timeout, "{service} never sent a heartbeat");
    }
}

/// A rendered synthetic street of `frames` frames (`nfslam sim --preset small --seed 3`),
/// rendered once per test process and shared by its tests (read only).
pub fn sim_base(frames: usize) -> PathBuf {
    use std::sync::{Mutex, OnceLock};
    static BASES: OnceLock<Mutex<std::collections::BTreeMap<usize, PathBuf>>> = OnceLock::new();
    let bases = BASES.get_or_init(Default::default);
    let mut bases = bases.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(p) = bases.get(&frames) {
        return p.clone();
    }
    let dir = temp_dir(&format!("sim-base-{frames}"));
    let out = nfslam(&[
        "sim",
        "--preset",
        "small",
        "--seed",
        "3",
        "--frames",
        &frames.to_string(),
        "--no-lidar",
        "--out",
        dir.join("seq").to_str().unwrap(),
    ]);
    assert!(out.status.success(), "nfslam sim: {}", text(&out));
    let p = dir.join("seq");
    bases.insert(frames, p.clone());
    p
}

/// Writes a KITTI-layout sequence of `frames` frames (images, instance masks, calibration,
/// times, poses) driving the `base` rendered frames forward, then back, then forward again:
/// long sequences for the cost of a short render. Returns `dir`.
pub fn ping_pong_sequence(dir: &Path, base: usize, frames: usize) -> PathBuf {
    ping_pong_from(&sim_base(base), dir, base, frames)
}

/// [`ping_pong_sequence`] from the `base` frames of the sequence `src`.
fn ping_pong_from(src: &Path, dir: &Path, base: usize, frames: usize) -> PathBuf {
    for sub in ["image_0", "image_1", "instance_0"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    let poses = nfslam_kitti::read_poses(&src.join("poses.txt")).unwrap();
    let mut out_poses = Vec::new();
    let period = 2 * (base - 1);
    for i in 0..frames {
        let k = i % period;
        let j = if k < base { k } else { period - k };
        for sub in ["image_0", "image_1", "instance_0"] {
            let from = src.join(format!("{sub}/{j:06}.png"));
            if from.is_file() {
                std::fs::copy(&from, dir.join(format!("{sub}/{i:06}.png"))).unwrap();
            }
        }
        out_poses.push(poses[j]);
    }
    std::fs::copy(src.join("calib.txt"), dir.join("calib.txt")).unwrap();
    let times: Vec<f64> = (0..frames).map(|i| i as f64 * 0.1).collect();
    nfslam_kitti::write_times(&dir.join("times.txt"), &times).unwrap();
    nfslam_kitti::write_poses(&dir.join("poses.txt"), &out_poses).unwrap();
    dir.to_path_buf()
}

/// [`ping_pong_sequence`] at half resolution (every image and instance map 2x2-downsampled,
/// the calibration scaled with it): the same street for about a quarter of the front-end's
/// work, so that long sequences fit a debug-build test. Returns `dir`.
pub fn ping_pong_sequence_half(dir: &Path, base: usize, frames: usize) -> PathBuf {
    let src = sim_base(base);
    let half = dir.join("half-base");
    for sub in ["image_0", "image_1", "instance_0"] {
        std::fs::create_dir_all(half.join(sub)).unwrap();
    }
    let mut size = None;
    for j in 0..base {
        for sub in ["image_0", "image_1"] {
            let img = nfslam_kitti::read_grey_png(&src.join(format!("{sub}/{j:06}.png"))).unwrap();
            let (w, h) = (img.width / 2, img.height / 2);
            let mut out = GreyImage::new(w, h);
            for y in 0..h {
                for x in 0..w {
                    let sum: u32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                        .iter()
                        .map(|(dx, dy)| img.get(2 * x + dx, 2 * y + dy) as u32)
                        .sum();
                    out.set(x, y, ((sum + 2) / 4) as u8);
                }
            }
            size = Some((img.width, img.height));
            nfslam_kitti::write_grey_png(&half.join(format!("{sub}/{j:06}.png")), &out).unwrap();
        }
        let mask = src.join(format!("instance_0/{j:06}.png"));
        if mask.is_file() {
            let m = nfslam_kitti::read_mots_png(&mask).unwrap();
            let mut out = nfslam_kitti::InstanceMap::new(m.width / 2, m.height / 2);
            for y in 0..out.height {
                for x in 0..out.width {
                    out.data[(y * out.width + x) as usize] = m.get(2 * x, 2 * y);
                }
            }
            nfslam_kitti::write_mots_png(&half.join(format!("instance_0/{j:06}.png")), &out)
                .unwrap();
        }
    }
    let (w, h) = size.expect("a base frame");
    let cam = nfslam_kitti::Calib::read(&src.join("calib.txt"))
        .unwrap()
        .stereo_camera(w, h)
        .unwrap();
    // Pixel centres: x_half + 0.5 = (x + 0.5) / 2.
    let scaled = StereoCamera {
        width: w / 2,
        height: h / 2,
        fx: cam.fx / 2.0,
        fy: cam.fy / 2.0,
        cx: (cam.cx + 0.5) / 2.0 - 0.5,
        cy: (cam.cy + 0.5) / 2.0 - 0.5,
        baseline: cam.baseline,
    };
    nfslam_kitti::Calib::from_camera(&scaled, None)
        .write(&half.join("calib.txt"))
        .unwrap();
    std::fs::copy(src.join("poses.txt"), half.join("poses.txt")).unwrap();
    ping_pong_from(&half, dir, base, frames)
}

/// `deploy/default.toml` with textual replacements applied (each must match), written into
/// `dir`; returns its path.
pub fn default_config_with(dir: &Path, name: &str, edits: &[(&str, &str)]) -> PathBuf {
    let mut text = std::fs::read_to_string(repo().join("deploy/default.toml")).unwrap();
    for (from, to) in edits {
        assert!(text.contains(from), "deploy/default.toml has no {from:?}");
        text = text.replacen(from, to, 1);
    }
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// Starts `nfslam run --config CONFIG --source kitti --source-path SEQ --out-dir OUT
/// --prefix PREFIX --json EXTRA...` in the background.
pub fn start_run(
    config: &Path,
    seq: &Path,
    out_dir: &Path,
    prefix: &str,
    extra: &[&str],
) -> std::process::Child {
    Command::new(bin("nfslam"))
        .args(["run", "--config", config.to_str().unwrap()])
        .args(["--source", "kitti", "--source-path", seq.to_str().unwrap()])
        .args(["--out-dir", out_dir.to_str().unwrap()])
        .args(["--prefix", prefix, "--json"])
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start nfslam run")
}

/// Waits for a run started with [`start_run`]; its output and JSON summary (Null if none).
pub fn finish_run(child: std::process::Child) -> (Output, serde_json::Value) {
    let out = child.wait_with_output().expect("wait for nfslam run");
    let json = serde_json::from_slice(&out.stdout).unwrap_or(serde_json::Value::Null);
    (out, json)
}

/// What a [`Probe`] has seen of a run.
#[derive(Clone, Debug, Default)]
pub struct Seen {
    /// The highest frame id of a camera pose.
    pub pose_frame: Option<u64>,
    /// The highest frame id of a stereo frame.
    pub stereo_frame: Option<u64>,
    /// The latest process id of each service (from its heartbeats).
    pub pids: std::collections::BTreeMap<String, u32>,
}

/// Watches a run from a thread of its own (it reads camera poses, stereo frames and
/// heartbeats as they come, so it never holds a publisher up).
pub struct Probe {
    seen: std::sync::Arc<std::sync::Mutex<Seen>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Probe {
    /// Joins the run `prefix` once a process of it is there ([`wait_for_run`]).
    pub fn new(prefix: &str) -> Self {
        wait_for_run(prefix, std::time::Duration::from_secs(300));
        use std::sync::atomic::Ordering;
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Seen::default()));
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (s, st, p) = (seen.clone(), stop.clone(), prefix.to_string());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || {
            use nfslam_msgs::markers::{CameraPoseTopic, HealthTopic, StereoFrameTopic};
            let bus = nfslam_bus::Bus::new(&p, "probe").expect("join the bus");
            let health = nfslam_bus::Subscriber::<HealthTopic>::with_defaults(&bus).unwrap();
            let poses = nfslam_bus::Subscriber::<CameraPoseTopic>::with_defaults(&bus).unwrap();
            let frames = nfslam_bus::Subscriber::<StereoFrameTopic>::with_defaults(&bus).unwrap();
            let waiter = nfslam_bus::RunWaiter::new(&bus).unwrap();
            ready_tx.send(()).unwrap();
            while !st.load(Ordering::Relaxed) {
                while let Some((msg, _)) = health.try_recv().unwrap() {
                    let r = msg.root();
                    if let Some(name) = r.service() {
                        s.lock().unwrap().pids.insert(name.to_string(), r.pid());
                    }
                }
                while let Some((_, h)) = poses.try_recv().unwrap() {
                    let mut g = s.lock().unwrap();
                    g.pose_frame = Some(g.pose_frame.map_or(h.frame_id, |f| f.max(h.frame_id)));
                }
                while let Some((_, h)) = frames.try_recv().unwrap() {
                    let mut g = s.lock().unwrap();
                    g.stereo_frame = Some(g.stereo_frame.map_or(h.frame_id, |f| f.max(h.frame_id)));
                }
                let _ = waiter.wait(std::time::Duration::from_millis(20));
            }
        });
        ready_rx.recv().expect("probe started");
        Self {
            seen,
            stop,
            thread: Some(thread),
        }
    }

    /// What it has seen so far.
    pub fn seen(&self) -> Seen {
        self.seen.lock().unwrap().clone()
    }

    /// Waits until `pred` holds (polling every 10 ms); panics after `timeout`.
    pub fn wait_until(
        &self,
        what: &str,
        timeout: std::time::Duration,
        pred: impl Fn(&Seen) -> bool,
    ) -> Seen {
        let t = std::time::Instant::now();
        loop {
            let s = self.seen();
            if pred(&s) {
                return s;
            }
            assert!(t.elapsed() < timeout, "timed out waiting for {what}: {s:?}");
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
    }
}

impl Drop for Probe {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Sends SIGKILL (`kill -9`) to a process.
pub fn kill9(pid: u32) {
    let ok = Command::new("kill")
        .args(["-KILL", &pid.to_string()])
        .status()
        .is_ok_and(|s| s.success());
    assert!(ok, "kill -9 {pid} failed");
}

/// Sends a signal (`-STOP`, `-CONT`, ...) to a process.
pub fn signal(pid: u32, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .is_ok_and(|s| s.success());
    assert!(ok, "kill {sig} {pid} failed");
}

/// The camera poses of a recording, the last one of each frame (a restarted mapper sends the
/// frame it took over again): frame id -> (state, pose as T_world_camera 12 numbers, exact).
pub fn final_poses(
    msgs: &[nfslam_record::RecordedMessage],
) -> std::collections::BTreeMap<u64, String> {
    let mut out = std::collections::BTreeMap::new();
    for m in msgs
        .iter()
        .filter(|m| m.topic.id == nfslam_msgs::TopicId::CameraPose)
    {
        let r = nfslam_msgs::root_as_camera_pose(&m.bytes).unwrap();
        let pose = r.pose().map(|p| {
            format!(
                "{:?}",
                [p.qx(), p.qy(), p.qz(), p.qw(), p.tx(), p.ty(), p.tz()]
            )
        });
        out.insert(
            m.header.frame_id,
            format!(
                "{:?} kf={} inliers={} {pose:?}",
                r.state(),
                r.is_keyframe(),
                r.tracked_points()
            ),
        );
    }
    out
}
