//! The bodies of the fuzz targets, shared by the cargo-fuzz binaries (`fuzz_targets/`, nightly,
//! libFuzzer) and the stable harness of the workspace (`tests/fuzz.rs`, run in CI on the
//! corpus, the regressions and seeded mutations). Each takes arbitrary bytes; an error is
//! fine, a panic (or a hang, or an allocation beyond the limits) is a bug.

#![allow(dead_code)]

use nfslam_msgs::{TOPICS, TopicId};
use std::path::PathBuf;

#[path = "../../services/mapper/src/convert.rs"]
#[allow(dead_code, missing_docs, clippy::all)]
mod mapper_convert;

#[path = "../../services/nfslam/src/graph.rs"]
#[allow(dead_code, missing_docs, clippy::all)]
mod graph;

#[path = "../../services/nfslam/src/config.rs"]
#[allow(dead_code, missing_docs, clippy::all)]
mod config;

/// Writes `data` to this process's (and thread's) scratch file `name` and returns its path:
/// the parsers under test read files.
fn scratch(name: &str, data: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "nfslam-fuzz-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    std::fs::create_dir_all(&dir).expect("scratch directory");
    let path = dir.join(name);
    std::fs::write(&path, data).expect("scratch file");
    path
}

/// Every target, by name.
pub const TARGETS: &[(&str, fn(&[u8]))] = &[
    ("mcap_reader", mcap_reader),
    ("topics", topics),
    ("kitti_text", kitti_text),
    ("velodyne", velodyne),
    ("png", png),
    ("mots_txt", mots_txt),
    ("box_json", box_json),
    ("launch_config", launch_config),
    ("mesh", mesh),
];

/// The MCAP reader on arbitrary bytes: open (finished, unfinished or summary-less), every
/// message, the inspect summary, and `recover`. Errors are fine; a panic, a hang or an
/// allocation beyond the limits is a bug.
pub fn mcap_reader(data: &[u8]) {
    let path = scratch("in.mcap", data);
    if let Ok(rec) = nfslam_record::Recording::open_file(&path) {
        let _ = rec.warnings();
        let _ = rec.messages();
        let _ = rec.summary();
    }
    let out = scratch("out.mcap", b"");
    if nfslam_record::recover::recover(&path, &out).is_ok() {
        let rec =
            nfslam_record::Recording::open_file(&out).expect("recover writes a readable file");
        rec.messages().expect("recovered messages read back");
    }
}

/// FlatBuffers verification of every topic, and everything a service does with a verified
/// message: the recorder's writer (header check and the derived Foxglove channels), the
/// front-end's image and detection decoding, the mapper's feature decoding. The first byte
/// picks the topic. A crafted recording replayed by the player reaches exactly these.
pub fn topics(data: &[u8]) {
    let Some((&pick, bytes)) = data.split_first() else {
        return;
    };
    let info = TOPICS[pick as usize % TOPICS.len()];
    let Ok(header) = (info.header_of)(bytes) else {
        return;
    };
    // The recorder: verbatim write plus derived Foxglove messages.
    let path = scratch("topic.mcap", b"");
    if let Ok(mut w) = nfslam_record::RecordingWriter::create(&path, &Default::default()) {
        let _ = w.write(info, bytes);
        let _ = w.finish();
    }
    match info.id {
        TopicId::StereoFrame => {
            let root = nfslam_msgs::root_as_stereo_frame(bytes).expect("verified");
            let _ = nfslam_msgs::build::grey_image(&root.left());
            let _ = nfslam_msgs::build::grey_image(&root.right());
            if let Some(c) = root.calibration() {
                let _ = nfslam_msgs::camera_from_calibration(c);
                let _ = mapper_convert::camera(c, header.frame_id);
            }
        }
        TopicId::Detections => {
            let root = nfslam_msgs::root_as_detections(bytes).expect("verified");
            for inst in root.instances().iter().flat_map(|v| v.iter()) {
                if let Some(runs) = inst.mask_rle() {
                    let _ = nfslam_vision::RleMask::from_runs(
                        root.width(),
                        root.height(),
                        runs.iter().collect(),
                    );
                }
            }
        }
        TopicId::FrameFeatures => {
            let root = nfslam_msgs::root_as_frame_features(bytes).expect("verified");
            let _ = mapper_convert::decode(&root, &header);
        }
        TopicId::CameraPose => {
            let root = nfslam_msgs::root_as_camera_pose(bytes).expect("verified");
            if let Some(p) = root.pose() {
                let _ = nfslam_msgs::se3_from_pose(p);
            }
        }
        _ => {}
    }
}

/// KITTI text files: calib.txt, poses, times.txt, tracking labels (the first byte picks).
pub fn kitti_text(data: &[u8]) {
    let Some((&pick, text)) = data.split_first() else {
        return;
    };
    let path = scratch("in.txt", text);
    match pick % 4 {
        0 => {
            if let Ok(c) = nfslam_kitti::Calib::read(&path) {
                let _ = c.stereo_camera(1241, 376);
            }
        }
        1 => {
            let _ = nfslam_kitti::read_poses(&path);
        }
        2 => {
            let _ = nfslam_kitti::read_times(&path);
        }
        _ => {
            let _ = nfslam_kitti::read_tracking_labels(&path);
        }
    }
}

/// KITTI velodyne scans (.bin, little-endian float quadruples).
pub fn velodyne(data: &[u8]) {
    let path = scratch("scan.bin", data);
    let _ = nfslam_kitti::read_velodyne(&path);
}

/// PNG images: grey camera images and 16-bit instance masks (KITTI-MOTS layout), through the
/// KITTI reader and the detector's mask reader.
pub fn png(data: &[u8]) {
    let path = scratch("in.png", data);
    let _ = nfslam_kitti::png_size(&path);
    let _ = nfslam_kitti::read_grey_png(&path);
    let _ = nfslam_kitti::read_mots_png(&path);
    let _ = nfslam_vision::detection::read_mots_png(&path);
}

/// KITTI-MOTS txt (frame track class height width RLE lines).
pub fn mots_txt(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = nfslam_vision::detection::parse_mots_txt(text);
    }
}

/// Per-frame JSON boxes (`{"cars": [{"box": [x0, y0, x1, y1]}]}`).
pub fn box_json(data: &[u8]) {
    let path = scratch("boxes.json", data);
    let _ = nfslam_vision::detection::read_box_json(&path);
}

/// TOML launch configs (`deploy/*.toml`), parsed and checked as `nfslam run` does.
pub fn launch_config(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = config::parse_config(text, "fuzz");
    }
}

/// Triangle meshes: PLY (ASCII and binary) and OBJ (the first byte picks).
pub fn mesh(data: &[u8]) {
    let Some((&pick, bytes)) = data.split_first() else {
        return;
    };
    if pick % 2 == 0 {
        let _ = nfslam_mesh::io::read_ply_from(bytes);
        let path = scratch("in.ply", bytes);
        let _ = nfslam_mesh::Mesh::read_ply(&path);
    } else {
        let path = scratch("in.obj", bytes);
        let _ = nfslam_mesh::Mesh::read_obj(&path);
    }
}
