//! A KITTI directory as users bring it (grey-only calib.txt, no times.txt), run through the
//! README's KITTI command (`nfslam run --config deploy/kitti.toml --source-path DIR`), then
//! the run's logs (plain text in files, JSON on request), `nfslam export` and `nfslam eval
//! traj` on the recording.

use nfslam_tests::*;
use std::path::Path;

/// The first `frames` frames of the real kitti-06 snippet, with its grey-only calib.txt and
/// poses.txt but without times.txt.
fn kitti06_without_times(dir: &Path, frames: usize) {
    let src = realdata().join("kitti-06-stereo");
    for d in ["image_0", "image_1"] {
        std::fs::create_dir_all(dir.join(d)).unwrap();
        for i in 0..frames {
            let name = format!("{i:06}.png");
            std::fs::copy(src.join(d).join(&name), dir.join(d).join(&name)).unwrap();
        }
    }
    std::fs::copy(src.join("calib.txt"), dir.join("calib.txt")).unwrap();
    let poses = std::fs::read_to_string(src.join("poses.txt")).unwrap();
    let first: Vec<&str> = poses.lines().take(frames).collect();
    std::fs::write(dir.join("poses.txt"), first.join("\n") + "\n").unwrap();
}

fn run(seq: &Path, out: &Path, extra: &[&str]) -> String {
    let config = repo().join("deploy/kitti.toml");
    let mut args = vec![
        "run",
        "--config",
        config.to_str().unwrap(),
        "--source-path",
        seq.to_str().unwrap(),
        "--out-dir",
        out.to_str().unwrap(),
        "--rate",
        "lockstep",
    ];
    args.extend_from_slice(extra);
    let o = nfslam(&args);
    let all = text(&o);
    assert!(o.status.success(), "nfslam run failed:\n{all}");
    all
}

fn logs(out: &Path) -> Vec<(String, String)> {
    let dir = out.join("kitti/logs");
    let mut v: Vec<(String, String)> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| {
            let p = e.unwrap().path();
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read_to_string(&p).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn grey_only_sequence_runs_exports_and_evaluates() {
    let dir = temp_dir("kitti06");
    let seq = dir.join("seq");
    kitti06_without_times(&seq, 6);
    let out = dir.join("runs");
    run(&seq, &out, &[]);
    // Plain logs: no ANSI escapes in files; the player says it used the nominal rate.
    let l = logs(&out);
    assert!(l.len() >= 3, "{l:?}");
    for (name, text) in &l {
        assert!(
            !text.contains('\u{1b}'),
            "{name} holds ANSI escapes:\n{text}"
        );
    }
    let player = &l.iter().find(|(n, _)| n == "player.log").unwrap().1;
    assert!(player.contains("nominal 10 Hz"), "{player}");

    let mcap = out.join("kitti/run.mcap");
    let m = mcap.to_str().unwrap();
    let indexed = dir.join("est13.txt");
    let o = nfslam(&[
        "export",
        m,
        "traj",
        "--format",
        "kitti-indexed",
        "--out",
        indexed.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let rows: Vec<Vec<f64>> = std::fs::read_to_string(&indexed)
        .unwrap()
        .lines()
        .map(|l| l.split_whitespace().map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 6, "every frame tracked");
    for (i, r) in rows.iter().enumerate() {
        assert_eq!((r.len(), r[0]), (13, i as f64));
    }
    let all = dir.join("export");
    let o = nfslam(&["export", m, "--out", all.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let kitti = std::fs::read_to_string(all.join("trajectory_kitti.txt")).unwrap();
    assert_eq!(kitti.lines().count(), 6);
    let tum = std::fs::read_to_string(all.join("trajectory_tum.txt")).unwrap();
    let stamps: Vec<f64> = tum
        .lines()
        .map(|l| l.split_whitespace().next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(
        stamps,
        vec![0.0, 0.1, 0.2, 0.3, 0.4, 0.5],
        "nominal 10 Hz stamps"
    );

    // eval traj on the recording: ground truth found from the recorded source.
    let o = nfslam(&["eval", "traj", m, "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(r["pairs"], 6);
    assert_eq!(r["association"], "frame-index");
    // About 6 m of driving: the tracker is within a few centimetres.
    assert!(r["ate_se3"]["rmse"].as_f64().unwrap() < 0.1, "{r}");

    // Into a pipe whose reader has gone (`| head`): quiet, successful exits.
    for args in [vec!["export", m, "traj"], vec!["eval", "traj", m]] {
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let o = std::process::Command::new(bin("nfslam"))
            .args(&args)
            .env("RUST_LOG", "warn")
            .stdout(writer)
            .stderr(std::process::Stdio::piped())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{args:?} into a closed pipe: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }

    // JSON logs on request, in every service's file.
    let out2 = dir.join("runs-json");
    run(&seq, &out2, &["--frames", "2", "--log-format", "json"]);
    let l = logs(&out2);
    assert!(
        l.iter()
            .any(|(n, t)| n == "player.log" && t.contains("nominal 10 Hz"))
    );
    for (name, text) in l {
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            let v: serde_json::Value = serde_json::from_str(line)
                .unwrap_or_else(|e| panic!("{name}: not JSON ({e}): {line}"));
            assert!(v["level"].is_string() && v["fields"].is_object(), "{line}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
