//! Security of the shared memory (issue 14): the resources of a run are readable and writable
//! only by the user who runs it, another user can neither read its frames nor publish into it,
//! and two runs never see each other's topics.
//!
//! The other-user test needs to start a process as another user (`setpriv`, as root, to uid
//! 65534 "nobody"); elsewhere it checks the permissions only, and says so.

use nfslam_msgs::TopicId;
use nfslam_record::Recording;
use nfslam_tests::*;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

const ROLE: &str = "NFSLAM_SECURITY_ROLE";

/// The files of this user's domain: the private directory's tree and the shared-memory objects.
fn domain_files() -> (PathBuf, Vec<PathBuf>) {
    let uid = std::fs::metadata("/proc/self").unwrap().uid();
    let dir = nfslam_bus::domain::ipc_dir().unwrap().to_path_buf();
    let mut files = Vec::new();
    let mut stack = vec![dir.clone()];
    while let Some(d) = stack.pop() {
        // A directory may go while it is listed (a node of another test ending).
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p.clone());
            }
            files.push(p);
        }
    }
    for e in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        if e.file_name()
            .to_string_lossy()
            .starts_with(&format!("nfslam{uid}_"))
        {
            files.push(e.path());
        }
    }
    (dir, files)
}

/// A recorder of the run `prefix`, subscribed to every topic, with a frame published into it.
fn a_run(prefix: &str, dir: &Path) -> std::process::Child {
    let child = Command::new(bin("nfslam-recorder"))
        .args(["--prefix", prefix, "--out"])
        .arg(dir.join("run.mcap"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_for_heartbeat(prefix, "recorder", Duration::from_secs(60));
    child
}

/// Every shared-memory object, socket and file of a run is closed to group and others, and
/// the domain directory that holds them is private to the user.
#[test]
fn the_resources_of_a_run_are_private_to_its_user() {
    let dir = temp_dir("security-perms");
    let prefix = format!("nfslam-it-perms-{}", std::process::id());
    let mut recorder = a_run(&prefix, &dir);
    let (root, files) = domain_files();
    let meta = std::fs::metadata(&root).unwrap();
    assert_eq!(
        meta.mode() & 0o777,
        0o700,
        "{} is not private",
        root.display()
    );
    assert!(
        files.iter().any(|f| f.starts_with("/dev/shm")),
        "the run has shared memory"
    );
    let mut open = Vec::new();
    for f in &files {
        let Ok(m) = std::fs::symlink_metadata(f) else {
            continue; // removed meanwhile by another run of this user
        };
        // Directories inside the private one may be group-listable (iceoryx2's layout); no
        // file or shared-memory object may be readable or writable by anyone else.
        let bad = if m.is_dir() {
            m.mode() & 0o002 != 0 || f.starts_with("/dev/shm")
        } else {
            m.mode() & 0o066 != 0
        };
        if bad {
            open.push(format!("{} {:o}", f.display(), m.mode() & 0o777));
        }
    }
    assert!(open.is_empty(), "open to others: {open:#?}");
    recorder.kill().unwrap();
    recorder.wait().unwrap();
    let _ = nfslam_bus::cleanup_dead_nodes_of(&prefix);
    let _ = std::fs::remove_dir_all(&dir);
}

/// As another user: the run's shared memory cannot be opened (no frame can be read, nothing
/// written), its directory cannot be entered (no service can be opened to publish, no event
/// socket reached), and the bus refuses to join through another user's directory.
#[test]
fn another_user_can_neither_read_frames_nor_publish() {
    if let Ok(role) = std::env::var(ROLE) {
        // The other user: try everything, report what worked.
        let mut worked = Vec::new();
        let dir = PathBuf::from(std::env::var("NFSLAM_VICTIM_DIR").unwrap());
        let shm: Vec<PathBuf> = std::env::var("NFSLAM_VICTIM_SHM")
            .unwrap()
            .split(':')
            .map(PathBuf::from)
            .collect();
        for f in &shm {
            if std::fs::File::open(f).is_ok() {
                worked.push(format!("read {}", f.display()));
            }
            if std::fs::OpenOptions::new().write(true).open(f).is_ok() {
                worked.push(format!("write {}", f.display()));
            }
        }
        if std::fs::read_dir(&dir).is_ok() {
            worked.push(format!("list {}", dir.display()));
        }
        if std::fs::read_dir(dir.join("iceoryx2")).is_ok() {
            worked.push("list the iceoryx2 directory".into());
        }
        // Join the victim's run through its directory, as the bus would.
        // SAFETY of the test: only this child process's environment changes.
        let joined = Command::new(std::env::var("NFSLAM_RECORDER_BIN").unwrap())
            .args(["--prefix", &role, "--out", "/dev/null"])
            .env("NFSLAM_IPC_DIR", &dir)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        if joined.status.success() {
            worked.push("joined the run".into());
        }
        if worked.is_empty() {
            println!("NOTHING-WORKED");
        } else {
            println!("WORKED: {worked:?}");
        }
        return;
    }
    let dir = temp_dir("security-user");
    let prefix = format!("nfslam-it-user-{}", std::process::id());
    let mut recorder = a_run(&prefix, &dir);
    let (root, files) = domain_files();
    let shm: Vec<String> = files
        .iter()
        .filter(|f| f.starts_with("/dev/shm"))
        .map(|f| f.display().to_string())
        .collect();
    let is_root = std::fs::metadata("/proc/self").unwrap().uid() == 0;
    let setpriv = Path::new("/usr/bin/setpriv").is_file();
    if !(is_root && setpriv) {
        eprintln!(
            "not root (or no setpriv): cannot start a process as another user; the permissions are checked by the_resources_of_a_run_are_private_to_its_user"
        );
        recorder.kill().unwrap();
        let _ = recorder.wait();
        return;
    }
    // The test binary must be reachable by the other user: copy it out of root's tree.
    let exe = std::env::current_exe().unwrap();
    let rec_bin = bin("nfslam-recorder");
    let public = std::env::temp_dir().join(format!("nfslam-security-{}", std::process::id()));
    std::fs::create_dir_all(&public).unwrap();
    std::fs::set_permissions(&public, std::fs::Permissions::from_mode(0o755)).unwrap();
    let (t, r) = (public.join("security-test"), public.join("nfslam-recorder"));
    std::fs::copy(&exe, &t).unwrap();
    std::fs::copy(&rec_bin, &r).unwrap();
    for f in [&t, &r] {
        std::fs::set_permissions(f, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    let out = Command::new("/usr/bin/setpriv")
        .args([
            "--reuid",
            "65534",
            "--regid",
            "65534",
            "--clear-groups",
            "--",
        ])
        .arg(&t)
        .args([
            "another_user_can_neither_read_frames_nor_publish",
            "--exact",
            "--nocapture",
        ])
        .env(ROLE, &prefix)
        .env("NFSLAM_VICTIM_DIR", &root)
        .env("NFSLAM_VICTIM_SHM", shm.join(":"))
        .env("NFSLAM_RECORDER_BIN", &r)
        .env("HOME", &public)
        .env("TMPDIR", &public)
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    recorder.kill().unwrap();
    let _ = recorder.wait();
    let _ = nfslam_bus::cleanup_dead_nodes_of(&prefix);
    let _ = std::fs::remove_dir_all(&public);
    assert!(
        stdout.contains("NOTHING-WORKED"),
        "another user got in:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Two runs at the same time, each on its own sequence: each recording holds only its own
/// frames; and a third run asking for a prefix that a living run uses is refused.
#[test]
fn two_concurrent_runs_never_see_each_others_topics() {
    let dir = temp_dir("security-iso");
    let (a, b) = (dir.join("seq-a"), dir.join("seq-b"));
    let frames_a = make_kitti_dir(&a, 6);
    let frames_b: Vec<_> = make_kitti_dir(&b, 6)
        .into_iter()
        .map(|(l, r)| (shifted(&l, 100), shifted(&r, 100)))
        .collect();
    for (i, (l, r)) in frames_b.iter().enumerate() {
        nfslam_kitti::write_grey_png(&b.join(format!("image_0/{i:06}.png")), l).unwrap();
        nfslam_kitti::write_grey_png(&b.join(format!("image_1/{i:06}.png")), r).unwrap();
    }
    let config = write_config(&dir, "iso", "max", false);
    let pa = format!("nfslam-it-iso-a-{}", std::process::id());
    let pb = format!("nfslam-it-iso-b-{}", std::process::id());
    let run_a = start_run(&config, &a, &dir.join("a"), &pa, &[]);
    let run_b = start_run(&config, &b, &dir.join("b"), &pb, &[]);
    // A run on a prefix a living process uses is refused.
    let pc = format!("nfslam-it-iso-c-{}", std::process::id());
    let mut holder = a_run(&pc, &dir);
    let third = nfslam(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--source",
        "kitti",
        "--source-path",
        a.to_str().unwrap(),
        "--out-dir",
        dir.join("c").to_str().unwrap(),
        "--prefix",
        &pc,
    ]);
    holder.kill().unwrap();
    let _ = holder.wait();
    let _ = nfslam_bus::cleanup_dead_nodes_of(&pc);
    let (oa, _) = finish_run(run_a);
    let (ob, _) = finish_run(run_b);
    assert!(oa.status.success(), "{}", text(&oa));
    assert!(ob.status.success(), "{}", text(&ob));
    assert!(
        !third.status.success(),
        "a second run with prefix {pc} started"
    );
    assert!(text(&third).contains("in use"), "{}", text(&third));
    for (name, frames) in [("a", &frames_a), ("b", &frames_b)] {
        let msgs = Recording::open(&dir.join(format!("{name}/iso/run.mcap")))
            .unwrap()
            .messages()
            .unwrap();
        let stereo: Vec<_> = msgs
            .iter()
            .filter(|m| m.topic.id == TopicId::StereoFrame)
            .collect();
        assert_eq!(
            stereo.len(),
            frames.len(),
            "run {name}: only its own frames"
        );
        for (i, m) in stereo.iter().enumerate() {
            let root = nfslam_msgs::root_as_stereo_frame(&m.bytes).unwrap();
            let left = nfslam_msgs::build::grey_image(&root.left()).unwrap();
            assert!(left == frames[i].0, "run {name} frame {i} is another run's");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
