//! Criterion benchmarks on the real KITTI pair: extraction, stereo matching, whole front-end.

use criterion::{Criterion, criterion_group, criterion_main};
use nfslam_geometry::StereoCamera;
use nfslam_vision::{Frontend, FrontendConfig, OrbConfig, OrbExtractor, compute_stereo_matches};

const PAIR: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../../shared/realdata/kitti-stereo-pair"
);

fn bench(c: &mut Criterion) {
    let dir = std::path::Path::new(PAIR);
    let left = nfslam_vision::io::read_grey_png(&dir.join("left.png")).unwrap();
    let right = nfslam_vision::io::read_grey_png(&dir.join("right.png")).unwrap();
    let dets = nfslam_vision::read_box_json(&dir.join("cars.json")).unwrap();
    let camera = StereoCamera::kitti_00();
    let ex = OrbExtractor::new(OrbConfig::kitti()).unwrap();
    c.bench_function("orb_extract_left", |b| b.iter(|| ex.extract(&left)));
    let pl = ex.pyramid(&left);
    let pr = ex.pyramid(&right);
    let fl = ex.describe(&pl, ex.detect(&pl));
    let fr = ex.describe(&pr, ex.detect(&pr));
    c.bench_function("stereo_matching", |b| {
        b.iter(|| {
            compute_stereo_matches(
                &fl,
                &pl,
                &fr,
                &pr,
                ex.scales(),
                camera.bf() as f32,
                camera.baseline as f32,
            )
        })
    });
    let mut fe = Frontend::new(FrontendConfig::default(), camera).unwrap();
    c.bench_function("frontend_stereo_frame", |b| {
        b.iter(|| fe.process(0, &left, &right, &dets).unwrap())
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench
}
criterion_main!(benches);
