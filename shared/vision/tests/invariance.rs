//! ORB invariances on real image content: rotation (steered rBRIEF) and scale (octaves).

use nfslam_geometry::GreyImage;
use nfslam_vision::orb::compute_descriptor;
use nfslam_vision::pyramid::resize_linear;
use nfslam_vision::{KeyPoint, OrbConfig, OrbExtractor, hamming, io};

const LEFT: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../../shared/realdata/kitti-stereo-pair/left.png"
);

/// A 300x300 crop of the left image rotated by `deg` about its centre (bilinear).
fn rotated_crop(img: &GreyImage, deg: f64) -> (GreyImage, GreyImage) {
    let (x0, y0, n) = (470i64, 38i64, 300u32);
    let mut crop = GreyImage::new(n, n);
    for y in 0..n {
        for x in 0..n {
            crop.set(
                x,
                y,
                img.get((x0 + x as i64) as u32, (y0 + y as i64) as u32),
            );
        }
    }
    let (s, c) = deg.to_radians().sin_cos();
    let m = (n as f64 - 1.0) / 2.0;
    let mut rot = GreyImage::new(n, n);
    for y in 0..n {
        for x in 0..n {
            // Inverse map: source = R^-1 (dst - centre) + centre.
            let (dx, dy) = (x as f64 - m, y as f64 - m);
            let sx = c * dx + s * dy + m;
            let sy = -s * dx + c * dy + m;
            if sx < 0.0 || sy < 0.0 || sx >= n as f64 - 1.0 || sy >= n as f64 - 1.0 {
                continue;
            }
            let (ix, iy) = (sx.floor() as u32, sy.floor() as u32);
            let (fx, fy) = (sx - ix as f64, sy - iy as f64);
            let p = |xx: u32, yy: u32| crop.get(xx, yy) as f64;
            let v = (1.0 - fx) * (1.0 - fy) * p(ix, iy)
                + fx * (1.0 - fy) * p(ix + 1, iy)
                + (1.0 - fx) * fy * p(ix, iy + 1)
                + fx * fy * p(ix + 1, iy + 1);
            rot.set(x, y, v.round() as u8);
        }
    }
    (crop, rot)
}

#[test]
fn descriptors_of_rotated_patches_match() {
    let img = io::read_grey_png(std::path::Path::new(LEFT)).unwrap();
    let ex = OrbExtractor::new(OrbConfig {
        n_features: 1500,
        ..OrbConfig::kitti()
    })
    .unwrap();
    for deg in [30.0f64, 90.0, 135.0] {
        let (crop, rot) = rotated_crop(&img, deg);
        let (pa, pb) = (ex.pyramid(&crop), ex.pyramid(&rot));
        let fa = ex.describe(&pa, ex.detect(&pa));
        let fb = ex.describe(&pb, ex.detect(&pb));
        let (s, c) = deg.to_radians().sin_cos();
        let m = 149.5;
        let (mut steered, mut unsteered, mut angle_err) = (Vec::new(), Vec::new(), Vec::new());
        for (i, ka) in fa.keypoints.iter().enumerate() {
            let (dx, dy) = (ka.x as f64 - m, ka.y as f64 - m);
            if ka.octave != 0 || dx * dx + dy * dy > 100.0 * 100.0 {
                continue;
            }
            let (px, py) = (c * dx - s * dy + m, s * dx + c * dy + m);
            let Some((j, kb)) = fb.keypoints.iter().enumerate().find(|(_, kb)| {
                kb.octave == 0 && (kb.x as f64 - px).abs() <= 1.0 && (kb.y as f64 - py).abs() <= 1.0
            }) else {
                continue;
            };
            steered.push(hamming(&fa.descriptors[i], &fb.descriptors[j]));
            let flat = |k: &KeyPoint| KeyPoint { angle: 0.0, ..*k };
            unsteered.push(hamming(
                &compute_descriptor(&pa.blurred[0], &flat(ka)),
                &compute_descriptor(&pb.blurred[0], &flat(kb)),
            ));
            // Image rotation by +deg (y down) turns keypoint angles by +deg.
            let e = ((kb.angle - ka.angle) as f64 - deg).rem_euclid(360.0);
            angle_err.push(e.min(360.0 - e));
        }
        let med = |v: &mut Vec<f64>| {
            v.sort_by(|a, b| a.total_cmp(b));
            v[v.len() / 2]
        };
        let n = steered.len();
        let mut st: Vec<f64> = steered.iter().map(|&v| v as f64).collect();
        let mut un: Vec<f64> = unsteered.iter().map(|&v| v as f64).collect();
        let (ms, mu, ma) = (med(&mut st), med(&mut un), med(&mut angle_err));
        eprintln!(
            "{deg} deg: {n} pairs, median Hamming steered {ms} unsteered {mu}, median angle error {ma:.2} deg"
        );
        assert!(n >= 30, "{deg}: only {n} corresponding keypoints");
        assert!(ms <= 40.0, "{deg}: steered median {ms}");
        assert!(
            mu >= ms + 25.0,
            "{deg}: steering does not help: {ms} vs {mu}"
        );
        assert!(ma < 5.0, "{deg}: angle error {ma}");
    }
}

#[test]
fn octaves_follow_the_scale_pyramid() {
    let img = io::read_grey_png(std::path::Path::new(LEFT)).unwrap();
    let ex = OrbExtractor::new(OrbConfig::kitti()).unwrap();
    let f = ex.extract(&img);
    let scales = ex.scales();
    let mut per_level = [0usize; 8];
    for kp in &f.keypoints {
        let s = scales[kp.octave as usize];
        per_level[kp.octave as usize] += 1;
        assert_eq!(kp.x, kp.level_x as f32 * s);
        assert_eq!(kp.y, kp.level_y as f32 * s);
        assert_eq!(kp.size, (31.0 * s).floor());
        assert!((0.0..360.0).contains(&kp.angle));
    }
    // ORB-SLAM2's quadtree stops at >= N leaves: a level may exceed its budget by up to 3.
    for (l, (&n, &budget)) in per_level.iter().zip(ex.features_per_level()).enumerate() {
        assert!(
            n >= budget && n <= budget + 3,
            "level {l}: {n} for budget {budget}"
        );
    }

    // The same scene shrunk by 1.2^2: its octave o matches the original's octave o + 2.
    let (w, h) = (img.width as f32 / 1.44, img.height as f32 / 1.44);
    let small = resize_linear(&img, w.round() as u32, h.round() as u32);
    let g = ex.extract(&small);
    let (mut found, mut total) = (0, 0);
    let mut dists = Vec::new();
    for (i, ka) in f.keypoints.iter().enumerate() {
        if !(2..=5).contains(&ka.octave) {
            continue;
        }
        total += 1;
        let (px, py) = (ka.x / 1.44, ka.y / 1.44);
        let tol = 1.5 * scales[ka.octave as usize - 2];
        let best = g
            .keypoints
            .iter()
            .enumerate()
            .filter(|(_, kb)| {
                kb.octave + 2 == ka.octave && (kb.x - px).abs() <= tol && (kb.y - py).abs() <= tol
            })
            .map(|(j, _)| hamming(&f.descriptors[i], &g.descriptors[j]))
            .min();
        if let Some(d) = best {
            found += 1;
            dists.push(d);
        }
    }
    dists.sort();
    let frac = found as f64 / total as f64;
    let med = dists[dists.len() / 2];
    eprintln!("octave shift: {found}/{total} found ({frac:.2}), median Hamming {med}");
    assert!(
        frac > 0.5,
        "only {frac} of the keypoints reappear two octaves down"
    );
    assert!(med <= 40, "median Hamming {med}");
}
