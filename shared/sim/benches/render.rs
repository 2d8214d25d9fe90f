//! Criterion benchmark of one 1241x376 stereo frame of the `small` street
//! (`cargo bench -p nfslam-sim`; criterion reports the median).

use criterion::{Criterion, criterion_group, criterion_main};
use nfslam_sim::render::{RenderConfig, render_stereo};
use nfslam_sim::trajectory::{DriveKind, procedural};
use nfslam_sim::world::{WorldConfig, build};

fn bench(c: &mut Criterion) {
    let traj = procedural(1, 20, DriveKind::Street);
    let world = build(
        &traj.path,
        &WorldConfig {
            seed: 1,
            car_resolution: 56,
            ..Default::default()
        },
    );
    let cam = nfslam_geometry::StereoCamera::kitti_00();
    let cfg = RenderConfig::default();
    let mut g = c.benchmark_group("sim");
    g.sample_size(20);
    g.bench_function("render_stereo_1241x376", |b| {
        let mut i = 0usize;
        b.iter(|| {
            i = (i + 1) % traj.poses.len();
            render_stereo(&world, &cam, &traj.poses[i], &cfg, i as u64)
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
