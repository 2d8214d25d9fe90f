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

/// A fresh temporary directory for one test.
pub fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nfslam-it-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("create temp dir");
    d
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

/// Waits until `service` of the run `prefix` sends a heartbeat (it has joined the bus).
pub fn wait_for_heartbeat(prefix: &str, service: &str, timeout: std::time::Duration) {
    let bus = nfslam_bus::Bus::new(prefix, "probe").expect("join the bus");
    let health = nfslam_bus::Subscriber::<nfslam_msgs::markers::HealthTopic>::with_defaults(&bus)
        .expect("subscribe to health");
    let t = std::time::Instant::now();
    loop {
        if let Some((msg, _)) = health
            .recv_timeout(std::time::Duration::from_millis(200))
            .expect("receive health")
            && msg.root().service() == Some(service)
        {
            return;
        }
        assert!(t.elapsed() < timeout, "{service} never sent a heartbeat");
    }
}
