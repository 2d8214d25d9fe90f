//! Prints digests of the front-end output on the real pair (default, plain ORB-SLAM2, right
//! factor 1) and of the pyramid, to check that an optimisation leaves the output byte-identical:
//! `cargo run --release -p nfslam-vision --example digest` from the repository root.
use nfslam_geometry::StereoCamera;
use nfslam_vision::{Frontend, FrontendConfig, OrbConfig, OrbExtractor, io, read_box_json};

fn fnv(h: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *h ^= b as u64;
        *h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
}

fn main() -> anyhow::Result<()> {
    let dir = std::path::PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or("../shared/realdata/kitti-stereo-pair".into()),
    );
    let left = io::read_grey_png(&dir.join("left.png"))?;
    let right = io::read_grey_png(&dir.join("right.png"))?;
    let dets = read_box_json(&dir.join("cars.json"))?;
    let cam = StereoCamera::kitti_00();
    let ex = OrbExtractor::new(OrbConfig::kitti())?;
    let pyr = ex.pyramid(&left);
    let (mut hl, mut hb) = (0xcbf2_9ce4_8422_2325u64, 0xcbf2_9ce4_8422_2325u64);
    for (l, b) in pyr.levels.iter().zip(&pyr.blurred) {
        fnv(&mut hl, &l.data);
        fnv(&mut hb, &b.data);
    }
    println!("pyramid levels {hl:016x} blurred {hb:016x}");
    for (name, c) in [
        ("default", FrontendConfig::default()),
        (
            "plain",
            FrontendConfig {
                densify: false,
                right_features_factor: 1.0,
                ..FrontendConfig::default()
            },
        ),
    ] {
        let out = Frontend::new(c, cam)?.process(0, &left, &right, &dets)?;
        println!(
            "{name}: {:016x} left {} stereo {} roi {}",
            out.digest(),
            out.stats.n_left,
            out.stats.n_stereo,
            out.stats.n_left_roi
        );
    }
    Ok(())
}
