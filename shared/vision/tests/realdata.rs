//! Front-end properties on the real KITTI stereo pair (`../shared/realdata/kitti-stereo-pair`).

use nfslam_geometry::{GreyImage, StereoCamera};
use nfslam_vision::{Frontend, FrontendConfig, bench, io, read_box_json};

const PAIR: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../../shared/realdata/kitti-stereo-pair"
);

fn load() -> (GreyImage, GreyImage, Vec<nfslam_vision::Detection>) {
    let dir = std::path::Path::new(PAIR);
    (
        io::read_grey_png(&dir.join("left.png")).unwrap(),
        io::read_grey_png(&dir.join("right.png")).unwrap(),
        read_box_json(&dir.join("cars.json")).unwrap(),
    )
}

/// Independent dense reference: ZNCC block matching at full resolution (9x9 window, integer
/// disparities 0..=160, parabolic sub-pixel), confident only with a clear, unique peak.
fn reference_disparity(l: &GreyImage, r: &GreyImage, x: i64, y: i64) -> Option<f64> {
    const H: i64 = 4;
    let (w, h) = (l.width as i64, l.height as i64);
    if y < H || y + H >= h || x < H || x + H >= w {
        return None;
    }
    let patch = |img: &GreyImage, cx: i64| -> Option<Vec<f64>> {
        if cx - H < 0 || cx + H >= w {
            return None;
        }
        let mut v = Vec::with_capacity(81);
        for dy in -H..=H {
            for dx in -H..=H {
                v.push(img.get((cx + dx) as u32, (y + dy) as u32) as f64);
            }
        }
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let s = v.iter().map(|a| (a - m) * (a - m)).sum::<f64>().sqrt();
        if s < 1e-6 {
            return None;
        }
        Some(v.iter().map(|a| (a - m) / s).collect())
    };
    let pl = patch(l, x)?;
    let mut scores = Vec::new();
    for d in 0..=160 {
        let s = patch(r, x - d).map(|pr| pl.iter().zip(&pr).map(|(a, b)| a * b).sum::<f64>());
        scores.push(s.unwrap_or(-1.0));
    }
    let (best, &bs) = scores
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .unwrap();
    if bs < 0.9 || best == 0 || best + 1 >= scores.len() {
        return None;
    }
    // Uniqueness: no other peak (2+ px away) within 0.05 of the best.
    if scores
        .iter()
        .enumerate()
        .any(|(d, &s)| (d as i64 - best as i64).abs() > 2 && s > bs - 0.05)
    {
        return None;
    }
    let (a, b, c) = (scores[best - 1], scores[best], scores[best + 1]);
    let denom = a - 2.0 * b + c;
    let off = if denom.abs() > 1e-12 {
        0.5 * (a - c) / denom
    } else {
        0.0
    };
    Some(best as f64 + off.clamp(-1.0, 1.0))
}

#[test]
fn stereo_matches_and_disparities_agree_with_block_matching() {
    let (l, r, dets) = load();
    let cam = StereoCamera::kitti_00();
    let mut fe = Frontend::new(FrontendConfig::default(), cam).unwrap();
    let out = fe.process(7, &l, &r, &dets).unwrap();
    assert_eq!(out.frame_id, 7);
    let matched: Vec<_> = out.features.iter().filter(|f| f.depth > 0.0).collect();
    assert_eq!(matched.len(), out.stats.n_stereo);
    assert!(
        matched.len() >= 1500,
        "only {} stereo matches: {:?}",
        matched.len(),
        out.stats
    );
    let bf = cam.bf() as f32;
    let mut diffs = Vec::new();
    for f in &matched {
        let d = f.x - f.u_right;
        assert!(
            d > 0.0 && (f.depth - bf / d).abs() < 1e-3 * f.depth,
            "depth {} d {}",
            f.depth,
            d
        );
        if let Some(dref) = reference_disparity(&l, &r, f.x.round() as i64, f.y.round() as i64) {
            diffs.push((d as f64 - dref).abs());
        }
    }
    diffs.sort_by(|a, b| a.total_cmp(b));
    let n = diffs.len();
    let median = diffs[n / 2];
    let within1 = diffs.iter().filter(|&&e| e < 1.0).count() as f64 / n as f64;
    let within3 = diffs.iter().filter(|&&e| e < 3.0).count() as f64 / n as f64;
    eprintln!(
        "{n} confident reference disparities: median error {median:.3} px, within 1 px {within1:.3}, within 3 px {within3:.3}"
    );
    assert!(n > 500, "too few confident reference points: {n}");
    assert!(median < 0.5, "median disparity error {median}");
    // ORB-SLAM2 refines at the keypoint's octave: 0.4 px there is 1 px at level 0 for octave 5.
    assert!(within1 > 0.8, "only {within1} within 1 px");
    assert!(
        within3 > 0.93,
        "only {within3} within 3 px (gross mismatches)"
    );
}

#[test]
fn densification_at_least_doubles_keypoints_on_cars() {
    let (l, r, dets) = load();
    let g = bench::densification_gain(
        &FrontendConfig::default(),
        StereoCamera::kitti_00(),
        &l,
        &r,
        &dets,
    )
    .unwrap();
    eprintln!("{g:?}");
    assert!(g.without.keypoints_in_boxes > 50, "{g:?}");
    assert!(
        g.with.keypoints_in_boxes >= 2 * g.without.keypoints_in_boxes,
        "{g:?}"
    );
    assert!(
        g.with.stereo_in_boxes >= 2 * g.without.stereo_in_boxes,
        "{g:?}"
    );
    assert!(g.with.close_in_boxes > g.without.close_in_boxes, "{g:?}");
    // Outside the boxes the extraction is the same ORB-SLAM2 extraction.
    assert_eq!(
        g.with.keypoints - g.with.keypoints_in_boxes,
        g.without.keypoints - g.without.keypoints_in_boxes
    );
}

#[test]
fn byte_identical_across_runs_and_thread_counts() {
    let (l, r, dets) = load();
    let cam = StereoCamera::kitti_00();
    let mut two = Frontend::new(FrontendConfig::default(), cam).unwrap();
    let a = two.process(1, &l, &r, &dets).unwrap();
    let b = two.process(1, &l, &r, &dets).unwrap();
    let mut one = Frontend::new(
        FrontendConfig {
            threads: 1,
            ..FrontendConfig::default()
        },
        cam,
    )
    .unwrap();
    let c = one.process(1, &l, &r, &dets).unwrap();
    assert_eq!(a.digest(), b.digest());
    assert_eq!(a.digest(), c.digest());
    assert_eq!(a, c);
    assert_eq!(two.counters().frames, 2);
    // Stereo matching split over 1, 2 and 3 threads (uneven ranges) gives the same matches.
    let ex = two.extractor();
    let (pl, pr) = (ex.pyramid(&l), ex.pyramid(&r));
    let (fl, fr) = (ex.extract(&l), ex.extract(&r));
    let m: Vec<_> = [1, 2, 3]
        .iter()
        .map(|&t| {
            nfslam_vision::compute_stereo_matches_threads(
                &fl,
                &pl,
                &fr,
                &pr,
                ex.scales(),
                cam.bf() as f32,
                cam.baseline as f32,
                t,
            )
        })
        .collect();
    assert!(m[0].n_matched() > 500);
    assert_eq!(m[0], m[1]);
    assert_eq!(m[0], m[2]);
}

#[test]
fn keypoints_are_tagged_with_their_box() {
    let (l, r, dets) = load();
    let mut fe = Frontend::new(FrontendConfig::default(), StereoCamera::kitti_00()).unwrap();
    let out = fe.process(0, &l, &r, &dets).unwrap();
    let mut tagged = 0;
    for f in &out.features {
        // Independent truth: the smallest box among the detections covering the keypoint.
        let inside: Vec<(usize, f32)> = dets
            .iter()
            .enumerate()
            .filter(|(_, d)| d.covers(f.x, f.y))
            .map(|(i, d)| (i, (d.bbox[2] - d.bbox[0]) * (d.bbox[3] - d.bbox[1])))
            .collect();
        if inside.is_empty() {
            assert_eq!(f.instance, 0);
        } else {
            tagged += 1;
            let smallest = inside.iter().map(|x| x.1).fold(f32::INFINITY, f32::min);
            let i = f.instance as usize - 1;
            assert!(
                i < dets.len(),
                "instance {} of {} detections",
                f.instance,
                dets.len()
            );
            assert!(dets[i].covers(f.x, f.y));
            let area = (dets[i].bbox[2] - dets[i].bbox[0]) * (dets[i].bbox[3] - dets[i].bbox[1]);
            assert_eq!(area, smallest);
        }
    }
    assert_eq!(tagged, out.stats.n_tagged);
    let missing = fe.process_without_detections(1, &l, &r).unwrap();
    assert!(missing.stats.detections_missing);
    assert_eq!(missing.stats.n_tagged, 0);
    assert_eq!(missing.stats.n_left_roi, 0);
    assert_eq!(fe.counters().frames_without_detections, 1);
    // Wrong image size is an error naming the image, not a panic.
    let small = GreyImage::new(100, 50);
    let err = fe.process(2, &small, &r, &dets).unwrap_err().to_string();
    assert!(err.contains("left") && err.contains("100x50"), "{err}");
}
