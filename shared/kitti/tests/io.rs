//! Round trips and error paths of the KITTI readers and writers.

use std::path::{Path, PathBuf};

use nfslam_geometry::{GreyImage, Se3, StereoCamera};
use nfslam_kitti::*;

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/realdata");

/// A fresh temporary directory under the target dir, unique per test name.
fn tmp(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("kitti-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn test_image(w: u32, h: u32, seed: u32) -> GreyImage {
    let data = (0..w * h)
        .map(|i| ((i.wrapping_mul(2654435761).wrapping_add(seed)) >> 13) as u8)
        .collect();
    GreyImage::from_vec(w, h, data).unwrap()
}

/// Writes a small valid sequence of `n` frames.
fn write_sequence(dir: &Path, n: usize, w: u32, h: u32) {
    std::fs::create_dir_all(dir.join("image_0")).unwrap();
    std::fs::create_dir_all(dir.join("image_1")).unwrap();
    let cam = StereoCamera {
        width: w,
        height: h,
        ..StereoCamera::kitti_00()
    };
    Calib::from_camera(&cam, None)
        .write(&dir.join("calib.txt"))
        .unwrap();
    let times: Vec<f64> = (0..n).map(|i| i as f64 / 10.0).collect();
    write_times(&dir.join("times.txt"), &times).unwrap();
    for i in 0..n {
        write_grey_png(
            &dir.join(format!("image_0/{i:06}.png")),
            &test_image(w, h, i as u32),
        )
        .unwrap();
        write_grey_png(
            &dir.join(format!("image_1/{i:06}.png")),
            &test_image(w, h, 100 + i as u32),
        )
        .unwrap();
    }
}

fn assert_names(err: &KittiError, file: &Path) {
    let msg = err.to_string();
    assert!(
        msg.contains(&file.display().to_string()),
        "error {msg:?} does not name {}",
        file.display()
    );
    assert_eq!(err.path(), file);
}

#[test]
fn calib_round_trip_and_camera() {
    let dir = tmp("calib");
    let cam = StereoCamera::kitti_00();
    let tr = [
        0.1, -1.0, 0.0, 0.2, 0.0, 0.0, -1.0, -0.08, 1.0, 0.0, 0.0, -0.27,
    ];
    let calib = Calib::from_camera(&cam, Some(tr));
    let path = dir.join("calib.txt");
    calib.write(&path).unwrap();
    let back = Calib::read(&path).unwrap();
    assert_eq!(back, calib);
    let cam2 = back.stereo_camera(1241, 376).unwrap();
    assert_eq!(cam2.fx, cam.fx);
    assert_eq!(cam2.cx, cam.cx);
    assert_eq!(cam2.cy, cam.cy);
    assert!((cam2.baseline - cam.baseline).abs() < 1e-12);
    assert!((cam2.bf() - 386.1448).abs() < 1e-9);
}

#[test]
fn reads_real_kitti_calib_text() {
    // The text of KITTI odometry 00's calib.txt (P0, P1 of sequences 00-02, Tr).
    let dir = tmp("realcalib");
    let path = dir.join("calib.txt");
    std::fs::write(&path, "P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00\nP1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00\nP2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03\nP3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03\nTr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01\n").unwrap();
    let c = Calib::read(&path).unwrap();
    let cam = c.stereo_camera(1241, 376).unwrap();
    assert_eq!(cam, StereoCamera::kitti_00());
    assert!(c.tr.is_some());
}

#[test]
fn calib_errors_name_the_file() {
    let dir = tmp("calib-err");
    let path = dir.join("calib.txt");
    std::fs::write(&path, "P0: 1 2 3\n").unwrap();
    let e = Calib::read(&path).unwrap_err();
    assert_names(&e, &path);
    assert!(e.to_string().contains("12 numbers"), "{e}");
    std::fs::write(&path, "P0: 1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
    let e = Calib::read(&path).unwrap_err();
    assert_names(&e, &path);
    assert!(e.to_string().contains("P1"), "{e}");
    std::fs::write(&path, "P0: 1 0 0 0 0 NaN 0 0 0 0 1 0\n").unwrap();
    let e = Calib::read(&path).unwrap_err();
    assert_names(&e, &path);
}

#[test]
fn times_and_poses_round_trip() {
    let dir = tmp("poses");
    let t: Vec<f64> = (0..50).map(|i| i as f64 / 10.0 + 1e-7).collect();
    write_times(&dir.join("times.txt"), &t).unwrap();
    assert_eq!(read_times(&dir.join("times.txt")).unwrap(), t);

    let poses: Vec<Se3> = (0..20)
        .map(|i| {
            let a = i as f64 * 0.1;
            Se3::new(
                nalgebra::Vector3::new(a, -2.0 * a, 10.0 * a),
                nalgebra::Vector3::new(0.1 * a, a, -0.3 * a),
            )
        })
        .collect();
    let path = dir.join("poses.txt");
    write_poses(&path, &poses).unwrap();
    let back = read_poses(&path).unwrap();
    assert_eq!(back.len(), poses.len());
    for (a, b) in poses.iter().zip(&back) {
        let d = a.inverse() * b;
        assert!(d.translation.vector.norm() < 1e-12);
        assert!(d.rotation.angle() < 1e-12);
    }
    // Writing what was read gives the same bytes.
    let path2 = dir.join("poses2.txt");
    write_poses(&path2, &back).unwrap();
    let a = std::fs::read(&path).unwrap();
    let b = std::fs::read(&path2).unwrap();
    let la: Vec<f64> = String::from_utf8(a)
        .unwrap()
        .split_whitespace()
        .map(|s| s.parse().unwrap())
        .collect();
    let lb: Vec<f64> = String::from_utf8(b)
        .unwrap()
        .split_whitespace()
        .map(|s| s.parse().unwrap())
        .collect();
    for (x, y) in la.iter().zip(&lb) {
        assert!((x - y).abs() < 1e-12);
    }
}

#[test]
fn reads_real_kitti_poses() {
    let path = PathBuf::from(REAL).join("kitti-poses/07.txt");
    let poses = read_poses(&path).unwrap();
    assert_eq!(poses.len(), 1101);
    assert!(poses[0].translation.vector.norm() < 1e-9);
    // KITTI 07 is a loop: the car comes back near its start.
    let last = poses.last().unwrap().translation.vector;
    assert!(last.norm() < 30.0, "end {last}");
    // Consecutive poses move at road speeds (< 2 m per 0.1 s).
    for w in poses.windows(2) {
        let d = (w[1].translation.vector - w[0].translation.vector).norm();
        assert!(d < 2.0);
    }
}

#[test]
fn pose_errors_name_the_file() {
    let dir = tmp("pose-err");
    let path = dir.join("poses.txt");
    std::fs::write(&path, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n").unwrap();
    let e = read_poses(&path).unwrap_err();
    assert_names(&e, &path);
    assert!(e.to_string().contains(":2:"), "{e}");
    std::fs::write(&path, "2 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
    let e = read_poses(&path).unwrap_err();
    assert!(e.to_string().contains("rotation"), "{e}");
    let missing = dir.join("nope.txt");
    assert_names(&read_poses(&missing).unwrap_err(), &missing);
}

#[test]
fn grey_png_round_trip_is_deterministic() {
    let dir = tmp("png");
    let img = test_image(37, 23, 5);
    let a = dir.join("a.png");
    let b = dir.join("b.png");
    write_grey_png(&a, &img).unwrap();
    write_grey_png(&b, &img).unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_eq!(read_grey_png(&a).unwrap(), img);
    assert_eq!(png_size(&a).unwrap(), (37, 23));
}

#[test]
fn grey_png_with_stride_writes_visible_pixels_only() {
    let dir = tmp("png-stride");
    let mut img = GreyImage {
        width: 3,
        height: 2,
        stride: 5,
        data: vec![1, 2, 3, 99, 99, 4, 5, 6, 99, 99],
    };
    write_grey_png(&dir.join("s.png"), &img).unwrap();
    let back = read_grey_png(&dir.join("s.png")).unwrap();
    img = GreyImage::from_vec(3, 2, vec![1, 2, 3, 4, 5, 6]).unwrap();
    assert_eq!(back, img);
}

#[test]
fn reads_real_kitti_left_image() {
    let path = PathBuf::from(REAL).join("kitti-stereo-pair/left.png");
    let img = read_grey_png(&path).unwrap();
    assert_eq!((img.width, img.height), (1241, 376));
    let mean = img.data.iter().map(|&v| v as f64).sum::<f64>() / img.data.len() as f64;
    assert!(mean > 20.0 && mean < 230.0, "mean {mean}");
}

/// A 192-byte PNG whose header claims 16 x 4 294 967 041 pixels (found by cargo-fuzz, kept in
/// `fuzz/regressions/png/`) is refused before its 64 GiB are allocated, with an error naming it.
#[test]
fn a_png_claiming_huge_dimensions_is_refused_before_allocating() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fuzz/regressions/png/huge-dimensions-oom");
    let e = read_grey_png(&path).unwrap_err();
    assert_names(&e, &path);
    let msg = e.to_string();
    assert!(
        msg.contains("too large") && msg.contains("4294967041"),
        "{msg}"
    );
    assert!(read_mots_png(&path).is_err());
}

#[test]
fn truncated_and_colour_pngs_are_errors_naming_the_file() {
    let dir = tmp("png-err");
    let good = dir.join("good.png");
    write_grey_png(&good, &test_image(64, 64, 1)).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let cut = dir.join("cut.png");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    assert_names(&read_grey_png(&cut).unwrap_err(), &cut);
    let junk = dir.join("junk.png");
    std::fs::write(&junk, b"not a png at all").unwrap();
    assert_names(&read_grey_png(&junk).unwrap_err(), &junk);
    // A 16-bit MOTS PNG is not a camera image, and the other way round.
    let mots = dir.join("mots.png");
    write_mots_png(&mots, &InstanceMap::new(4, 4)).unwrap();
    let e = read_grey_png(&mots).unwrap_err();
    assert_names(&e, &mots);
    assert!(e.to_string().contains("8-bit grey"), "{e}");
    assert_names(&read_mots_png(&good).unwrap_err(), &good);
}

#[test]
fn mots_png_round_trip() {
    let dir = tmp("mots");
    let mut map = InstanceMap::new(20, 10);
    for (i, v) in map.data.iter_mut().enumerate() {
        *v = match i % 4 {
            0 => 0,
            1 => InstanceMap::encode(1, (i % 997) as u16),
            2 => InstanceMap::encode(2, 3),
            _ => 10000,
        };
    }
    let path = dir.join("000000.png");
    write_mots_png(&path, &map).unwrap();
    let back = read_mots_png(&path).unwrap();
    assert_eq!(back, map);
    assert_eq!(InstanceMap::decode(1042), (1, 42));
    assert_eq!(back.get(1, 0), InstanceMap::encode(1, 1));
}

#[test]
fn tracking_labels_round_trip() {
    let dir = tmp("labels");
    let path = dir.join("0000.txt");
    // A real KITTI tracking line plus a DontCare one.
    let text = "0 0 Van 0 0 -1.793451 296.744956 161.752147 455.226042 292.372804 2.000000 1.823255 4.433886 -4.552284 1.858523 13.410495 -2.115488\n0 -1 DontCare -1 -1 -10.000000 219.310000 188.490000 245.500000 218.560000 -1000.000000 -1000.000000 -1000.000000 -10.000000 -1.000000 -1.000000 -1.000000\n";
    std::fs::write(&path, text).unwrap();
    let labels = read_tracking_labels(&path).unwrap();
    assert_eq!(labels.len(), 2);
    assert_eq!(labels[0].kind, "Van");
    assert_eq!(labels[0].dimensions, [2.0, 1.823255, 4.433886]);
    assert_eq!(labels[0].location, [-4.552284, 1.858523, 13.410495]);
    assert_eq!(labels[1].track_id, -1);
    let out = dir.join("out.txt");
    write_tracking_labels(&out, &labels).unwrap();
    assert_eq!(read_tracking_labels(&out).unwrap(), labels);
    std::fs::write(&path, "0 0 Car 0 0 0.1 1 2 3\n").unwrap();
    let e = read_tracking_labels(&path).unwrap_err();
    assert_names(&e, &path);
    assert!(e.to_string().contains(":1:"), "{e}");
}

#[test]
fn velodyne_round_trip_and_errors() {
    let dir = tmp("velo");
    let pts: Vec<[f32; 4]> = (0..100)
        .map(|i| [i as f32 * 0.5, -(i as f32), 1.5, 0.25])
        .collect();
    let path = dir.join("000000.bin");
    write_velodyne(&path, &pts).unwrap();
    assert_eq!(std::fs::metadata(&path).unwrap().len(), 1600);
    assert_eq!(read_velodyne(&path).unwrap(), pts);
    std::fs::write(&path, [0u8; 17]).unwrap();
    let e = read_velodyne(&path).unwrap_err();
    assert_names(&e, &path);
    assert!(e.to_string().contains("multiple of 16"), "{e}");
}

#[test]
fn sequence_opens_and_loads() {
    let dir = tmp("seq");
    write_sequence(&dir, 3, 40, 30);
    let seq = OdometrySequence::open(&dir).unwrap();
    assert_eq!(seq.len, 3);
    assert_eq!((seq.camera.width, seq.camera.height), (40, 30));
    assert_eq!(seq.times, vec![0.0, 0.1, 0.2]);
    let (l, r) = seq.load_stereo(2).unwrap();
    assert_eq!(l, test_image(40, 30, 2));
    assert_eq!(r, test_image(40, 30, 102));
    assert_eq!(seq.left_path(2), dir.join("image_0/000002.png"));
    assert_eq!(seq.right_path(0), dir.join("image_1/000000.png"));
    assert!(seq.load_stereo(3).is_err());
}

#[test]
fn sequence_missing_calib_names_it() {
    let dir = tmp("seq-nocalib");
    write_sequence(&dir, 2, 16, 8);
    std::fs::remove_file(dir.join("calib.txt")).unwrap();
    let e = OdometrySequence::open(&dir).unwrap_err();
    assert_names(&e, &dir.join("calib.txt"));
}

#[test]
fn sequence_times_count_mismatch_names_times() {
    let dir = tmp("seq-times");
    write_sequence(&dir, 3, 16, 8);
    write_times(&dir.join("times.txt"), &[0.0, 0.1]).unwrap();
    let e = OdometrySequence::open(&dir).unwrap_err();
    assert_names(&e, &dir.join("times.txt"));
    assert!(e.to_string().contains("2 timestamps for 3 frames"), "{e}");
}

#[test]
fn sequence_missing_right_frame_names_it() {
    let dir = tmp("seq-right");
    write_sequence(&dir, 3, 16, 8);
    std::fs::remove_file(dir.join("image_1/000001.png")).unwrap();
    let e = OdometrySequence::open(&dir).unwrap_err();
    assert_names(&e, &dir.join("image_1/000001.png"));
}

#[test]
fn sequence_wrong_size_and_truncated_frames_name_the_file() {
    let dir = tmp("seq-size");
    write_sequence(&dir, 3, 16, 8);
    let bad = dir.join("image_1/000001.png");
    write_grey_png(&bad, &test_image(17, 8, 0)).unwrap();
    let seq = OdometrySequence::open(&dir).unwrap();
    let e = seq.load_stereo(1).unwrap_err();
    assert_names(&e, &bad);
    assert!(e.to_string().contains("17x8"), "{e}");
    let cut = dir.join("image_0/000002.png");
    let bytes = std::fs::read(&cut).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() - 20]).unwrap();
    assert_names(&seq.load_stereo(2).unwrap_err(), &cut);
}

/// P0/P1 of KITTI odometry 04-12 (as `../shared/realdata/kitti-06-stereo/calib.txt`).
const GREY_ONLY: &str = "P0: 7.070912000000e+02 0.000000000000e+00 6.018873000000e+02 0.000000000000e+00 0.000000000000e+00 7.070912000000e+02 1.831104000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00\nP1: 7.070912000000e+02 0.000000000000e+00 6.018873000000e+02 -3.798145000000e+02 0.000000000000e+00 7.070912000000e+02 1.831104000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00\n";

#[test]
fn grey_only_calib_with_and_without_tr() {
    let dir = tmp("calib-grey");
    let path = dir.join("calib.txt");
    std::fs::write(&path, GREY_ONLY).unwrap();
    let c = Calib::read(&path).unwrap();
    assert!(c.p_colour.is_none() && c.tr.is_none());
    let cam = c.stereo_camera(1226, 370).unwrap();
    assert_eq!((cam.fx, cam.cx, cam.cy), (707.0912, 601.8873, 183.1104));
    assert!((cam.bf() - 379.8145).abs() < 1e-9);
    // With Tr and round trip through the writer: nothing invented, nothing lost.
    let tr = "Tr: 1 0 0 0.1 0 1 0 0.2 0 0 1 0.3\n";
    std::fs::write(&path, format!("{GREY_ONLY}{tr}")).unwrap();
    let c = Calib::read(&path).unwrap();
    assert_eq!(c.tr.unwrap()[3], 0.1);
    let back = dir.join("back.txt");
    c.write(&back).unwrap();
    assert_eq!(Calib::read(&back).unwrap(), c);
    assert!(!std::fs::read_to_string(&back).unwrap().contains("P2"));
    // P2 without P3 is an error naming what is missing.
    let p2 = GREY_ONLY.lines().next().unwrap().replace("P0", "P2");
    std::fs::write(&path, format!("{GREY_ONLY}{p2}\n")).unwrap();
    let e = Calib::read(&path).unwrap_err();
    assert_names(&e, &path);
    assert!(e.to_string().contains("P3"), "{e}");
}

#[test]
fn real_grey_only_sequence_opens() {
    let dir = Path::new(REAL).join("kitti-06-stereo");
    let seq = OdometrySequence::open(&dir).unwrap();
    assert_eq!(seq.len, 51);
    assert_eq!((seq.camera.width, seq.camera.height), (1226, 370));
    assert!((seq.camera.bf() - 379.8145).abs() < 1e-9);
    assert_eq!(seq.timestamps, Timestamps::File(dir.join("times.txt")));
    assert_eq!(seq.layout, Layout::Odometry);
}

#[test]
fn missing_times_use_the_nominal_rate() {
    let dir = tmp("seq-notimes");
    write_sequence(&dir, 3, 16, 8);
    std::fs::remove_file(dir.join("times.txt")).unwrap();
    let seq = OdometrySequence::open_with(
        &dir,
        &OpenOptions {
            nominal_rate_hz: 4.0,
        },
    )
    .unwrap();
    assert_eq!(seq.times, vec![0.0, 0.25, 0.5]);
    assert_eq!(seq.timestamps, Timestamps::Nominal { rate_hz: 4.0 });
    assert_eq!(OdometrySequence::open(&dir).unwrap().times[1], 0.1);
    let e = OdometrySequence::open_with(
        &dir,
        &OpenOptions {
            nominal_rate_hz: 0.0,
        },
    )
    .unwrap_err();
    assert_names(&e, &dir.join("times.txt"));
}

/// `calib_cam_to_cam.txt` of KITTI raw 2011_09_26 (the lines this reader uses and a few it
/// must skip, among them the non-numeric `calib_time`).
const CAM_TO_CAM: &str = "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\nS_00: 1.392000e+03 5.120000e+02\nK_00: 9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 2.331966e+02 0.000000e+00 0.000000e+00 1.000000e+00\nS_rect_00: 1.242000e+03 3.750000e+02\nR_rect_00: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01\nP_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00\nS_rect_01: 1.242000e+03 3.750000e+02\nP_rect_01: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00\n";

#[test]
fn raw_drive_opens_with_cam_to_cam_in_the_date_directory() {
    let date = tmp("raw");
    let drive = date.join("2011_09_26_drive_0001_sync");
    for d in ["image_00/data", "image_01/data"] {
        std::fs::create_dir_all(drive.join(d)).unwrap();
    }
    std::fs::write(date.join("calib_cam_to_cam.txt"), CAM_TO_CAM).unwrap();
    std::fs::write(
        date.join("calib_velo_to_cam.txt"),
        "calib_time: 15-Mar-2012 11:37:16\nR: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02\nT: -4.069766e-03 -7.631618e-02 -2.717806e-01\n",
    )
    .unwrap();
    std::fs::write(
        drive.join("image_00/timestamps.txt"),
        "2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.068173006\n2011-09-26 23:59:59.990000000\n",
    )
    .unwrap();
    for i in 0..3u32 {
        for (d, s) in [("image_00", 0), ("image_01", 50)] {
            let p = drive.join(format!("{d}/data/{i:010}.png"));
            write_grey_png(&p, &test_image(1242, 375, i + s)).unwrap();
        }
    }
    let seq = OdometrySequence::open(&drive).unwrap();
    assert_eq!(seq.layout, Layout::Raw);
    assert_eq!(seq.calib_path, date.join("calib_cam_to_cam.txt"));
    assert_eq!(seq.len, 3);
    assert!((seq.camera.fx - 721.5377).abs() < 1e-12);
    assert!((seq.camera.bf() - 387.5744).abs() < 1e-9);
    assert!((seq.times[1] - 0.103783561).abs() < 1e-9, "{:?}", seq.times);
    assert!((seq.times[2] - (10.0 * 3600.0 + 57.0 * 60.0 + 34.025610555)).abs() < 1e-6);
    // Tr = R_rect_00 [R|T]: its first row times the velodyne origin is row 0 of R_rect T.
    let tr = seq.calib.tr.unwrap();
    let t0 =
        9.999239e-01 * -4.069766e-03 + 9.837760e-03 * -7.631618e-02 + -7.445048e-03 * -2.717806e-01;
    assert!((tr[3] - t0).abs() < 1e-12);
    let (l, _) = seq.load_stereo(2).unwrap();
    assert_eq!(l, test_image(1242, 375, 2));
    assert_eq!(
        seq.right_path(1),
        drive.join("image_01/data/0000000001.png")
    );
    // Wrong image size against S_rect_00, and a bad stamp, name their files.
    std::fs::write(
        date.join("calib_cam_to_cam.txt"),
        CAM_TO_CAM.replace("S_rect_00: 1.242000e+03", "S_rect_00: 1.241000e+03"),
    )
    .unwrap();
    let e = OdometrySequence::open(&drive).unwrap_err();
    assert!(e.to_string().contains("1241x375"), "{e}");
    std::fs::write(date.join("calib_cam_to_cam.txt"), CAM_TO_CAM).unwrap();
    std::fs::write(drive.join("image_00/timestamps.txt"), "2011-09-26 13:02\n").unwrap();
    let e = OdometrySequence::open(&drive).unwrap_err();
    assert_names(&e, &drive.join("image_00/timestamps.txt"));
    std::fs::remove_file(date.join("calib_cam_to_cam.txt")).unwrap();
    let e = OdometrySequence::open(&drive).unwrap_err();
    assert!(e.to_string().contains("calib_cam_to_cam.txt"), "{e}");
}
