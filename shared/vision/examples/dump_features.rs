//! Writes the front-end output on a stereo pair as JSON (for `scripts/check_frontend.py`).
//!
//! `cargo run --release -p nfslam-vision --example dump_features -- PAIR_DIR [--no-densify]`
//! (a pair directory: `left.png`, `right.png`, `cars.json`, KITTI 00-02 calibration), or
//! `... -- SEQUENCE_DIR --frame N` (a KITTI-layout sequence, its calibration, no boxes).
use nfslam_geometry::StereoCamera;
use nfslam_vision::{Frontend, FrontendConfig, io, read_box_json};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(
        args.get(1)
            .map(String::as_str)
            .unwrap_or("../shared/realdata/kitti-stereo-pair"),
    );
    let densify = !args.iter().any(|a| a == "--no-densify");
    let frame = args
        .iter()
        .position(|a| a == "--frame")
        .and_then(|i| args.get(i + 1))
        .map(|s| s.parse::<usize>())
        .transpose()?;
    let (left, right, dets, camera) = match frame {
        Some(i) => {
            let seq = nfslam_kitti::OdometrySequence::open(&dir)?;
            let (l, r) = seq.load_stereo(i)?;
            (l, r, Vec::new(), seq.camera)
        }
        None => (
            io::read_grey_png(&dir.join("left.png"))?,
            io::read_grey_png(&dir.join("right.png"))?,
            read_box_json(&dir.join("cars.json"))?,
            StereoCamera::kitti_00(),
        ),
    };
    let config = FrontendConfig {
        densify,
        ..FrontendConfig::default()
    };
    let mut fe = Frontend::new(config, camera)?;
    let out = fe.process(0, &left, &right, &dets)?;
    let feats: Vec<serde_json::Value> = out
        .features
        .iter()
        .map(|f| {
            serde_json::json!({
                "x": f.x, "y": f.y, "octave": f.octave, "angle": f.angle, "response": f.response,
                "size": f.size, "u_right": f.u_right, "depth": f.depth, "instance": f.instance,
                "descriptor": f.descriptor.iter().map(|b| format!("{b:02x}")).collect::<String>(),
            })
        })
        .collect();
    println!(
        "{}",
        serde_json::json!({"stats": out.stats, "features": feats})
    );
    Ok(())
}
