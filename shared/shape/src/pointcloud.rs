//! Point-cloud input of `nfslam fit shape`: PLY (the vertices), XYZ text and KITTI velodyne
//! `.bin`, and the 3D boxes that place a vehicle in the cloud's frame.

use crate::pose::Similarity;
use std::path::Path;

/// Reads the points of a PLY (its vertices, with or without faces), an XYZ text file (`x y
/// z` per line, further columns and `#` comments ignored, commas allowed as separators) or a
/// KITTI velodyne `.bin` (little-endian `f32` quadruples `x y z reflectance`). Errors name
/// the file and, for text, the line.
pub fn read_points(path: &Path) -> Result<Vec<[f64; 3]>, String> {
    let name = path.display();
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "bin" => {
            let b = std::fs::read(path).map_err(|e| format!("{name}: {e}"))?;
            if b.len() % 16 != 0 {
                return Err(format!(
                    "{name}: {} bytes is not a whole number of velodyne points (16 bytes each)",
                    b.len()
                ));
            }
            Ok(b.chunks_exact(16)
                .map(|c| {
                    let f = |k: usize| {
                        f32::from_le_bytes(c[4 * k..4 * k + 4].try_into().expect("4 bytes")) as f64
                    };
                    [f(0), f(1), f(2)]
                })
                .collect())
        }
        "ply" => nfslam_mesh::Mesh::read(path)
            .map(|m| m.vertices)
            .map_err(|e| e.to_string()),
        _ => {
            let text = std::fs::read_to_string(path).map_err(|e| format!("{name}: {e}"))?;
            let mut out = Vec::new();
            for (i, line) in text.lines().enumerate() {
                let line = line.split('#').next().unwrap_or("").trim();
                if line.is_empty() {
                    continue;
                }
                let v: Vec<&str> = line
                    .split(|c: char| c.is_whitespace() || c == ',')
                    .filter(|s| !s.is_empty())
                    .collect();
                if v.len() < 3 {
                    return Err(format!("{name}:{}: expected x y z, got {line:?}", i + 1));
                }
                let mut p = [0.0; 3];
                for k in 0..3 {
                    p[k] = v[k]
                        .parse()
                        .map_err(|_| format!("{name}:{}: {:?} is not a number", i + 1, v[k]))?;
                }
                out.push(p);
            }
            Ok(out)
        }
    }
}

/// The frame of a point cloud and of its box.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CloudFrame {
    /// KITTI velodyne: x forward, y left, z up; box `x y z l w h yaw` (centre, yaw about z,
    /// as lidar detectors give it).
    Velodyne,
    /// KITTI camera: x right, y down, z forward; box as a `label_02` line: `x y z h w l ry`
    /// (bottom centre, rotation about y).
    Camera,
    /// Already the object frame (x forward, y down, z left, metres): the box is the points'
    /// bounds.
    Object,
}

/// `T_world_object` (normalised-frame convention: scale `1.05 |half extents|`) and the half
/// extents of a box given in `frame` (see [`CloudFrame`]); None for a degenerate box.
pub fn box_pose(frame: CloudFrame, b: &[f64; 7]) -> Option<(Similarity, [f64; 3])> {
    if b.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let (centre, rotation, half) = match frame {
        CloudFrame::Velodyne => {
            let [x, y, z, l, w, h, yaw] = *b;
            let (s, c) = yaw.sin_cos();
            // Columns: object x (heading), y (down), z (left).
            let r = [[c, 0.0, -s], [s, 0.0, c], [0.0, -1.0, 0.0]];
            ([x, y, z], r, [l / 2.0, h / 2.0, w / 2.0])
        }
        CloudFrame::Camera => {
            let [x, y, z, h, w, l, ry] = *b;
            let (s, c) = ry.sin_cos();
            let r = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]];
            ([x, y - h / 2.0, z], r, [l / 2.0, h / 2.0, w / 2.0])
        }
        CloudFrame::Object => {
            let [x, y, z, l, h, w, _] = *b;
            let id = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
            ([x, y, z], id, [l / 2.0, h / 2.0, w / 2.0])
        }
    };
    let r2 = half[0] * half[0] + half[1] * half[1] + half[2] * half[2];
    if half.iter().any(|&v| v <= 0.0) || r2 <= 0.0 {
        return None;
    }
    Some((
        Similarity {
            scale: 1.05 * r2.sqrt(),
            rotation,
            translation: centre,
        },
        half,
    ))
}

/// The points inside the box of `t_world_object` (half extents `half`) widened by `margin`
/// (a factor) plus `pad` metres on every side.
pub fn crop_to_box(
    points: &[[f64; 3]],
    t_world_object: &Similarity,
    half: [f64; 3],
    margin: f64,
    pad: f64,
) -> Vec<[f64; 3]> {
    let inv = t_world_object.inverse();
    let s = t_world_object.scale;
    points
        .iter()
        .filter(|p| {
            let q = inv.apply(**p);
            (0..3).all(|k| (q[k] * s).abs() <= half[k] * margin + pad)
        })
        .copied()
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boxes_of_both_kitti_frames_agree_and_crop() {
        // The same car in velodyne and camera coordinates (velodyne x = camera z, y = -x,
        // z = -y, ignoring KITTI's mounting offset).
        let (pv, hv) =
            box_pose(CloudFrame::Velodyne, &[10.0, 2.0, -0.8, 4.0, 1.8, 1.5, 0.3]).expect("box");
        let (pc, hc) = box_pose(
            CloudFrame::Camera,
            &[
                -2.0,
                1.55,
                10.0,
                1.5,
                1.8,
                4.0,
                -std::f64::consts::FRAC_PI_2 - 0.3,
            ],
        )
        .expect("box");
        assert_eq!(hv, hc);
        // Object x axis: velodyne (cos .3, sin .3, 0) is camera (-sin .3, 0, cos .3), which
        // is KITTI's (cos ry, 0, -sin ry) for ry = -pi/2 - 0.3.
        let xv = [pv.rotation[0][0], pv.rotation[1][0], pv.rotation[2][0]];
        let xc = [pc.rotation[0][0], pc.rotation[1][0], pc.rotation[2][0]];
        let v2c = |v: [f64; 3]| [-v[1], -v[2], v[0]];
        let m = v2c(xv);
        for k in 0..3 {
            assert!((m[k] - xc[k]).abs() < 1e-12, "{m:?} {xc:?}");
        }
        let c = v2c(pv.translation);
        for k in 0..3 {
            assert!((c[k] - pc.translation[k]).abs() < 1e-12);
        }
        let pts = vec![pv.translation, [10.0, 4.0, -0.8], [12.1, 2.0, -0.8]];
        let inside = crop_to_box(&pts, &pv, hv, 1.0, 0.0);
        assert_eq!(inside.len(), 1);
        assert!(box_pose(CloudFrame::Camera, &[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0]).is_none());
    }

    #[test]
    fn readers_name_the_file_and_line() {
        let dir = std::env::temp_dir().join(format!("nfslam-pc-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let xyz = dir.join("a.xyz");
        std::fs::write(&xyz, "# points\n1 2 3 0.5\n4,5,6\n").unwrap();
        assert_eq!(
            read_points(&xyz).unwrap(),
            vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
        );
        std::fs::write(&xyz, "1 2 3\n1 x 3\n").unwrap();
        let e = read_points(&xyz).unwrap_err();
        assert!(e.contains("a.xyz:2") && e.contains("\"x\""), "{e}");
        let bin = dir.join("b.bin");
        let mut b = Vec::new();
        for v in [1.0f32, -2.0, 0.5, 0.3] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        std::fs::write(&bin, &b).unwrap();
        assert_eq!(read_points(&bin).unwrap(), vec![[1.0, -2.0, 0.5]]);
        std::fs::write(&bin, &b[..10]).unwrap();
        assert!(read_points(&bin).unwrap_err().contains("b.bin"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
