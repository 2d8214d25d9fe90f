//! Renders one frame of a procedural street to target/sim-frame.png (development aid).

fn main() {
    let seed: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let frame: usize = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    let t0 = std::time::Instant::now();
    let traj = nfslam_sim::trajectory::procedural(
        seed,
        frame + 1,
        nfslam_sim::trajectory::DriveKind::Street,
    );
    let world = nfslam_sim::world::build(
        &traj.path,
        &nfslam_sim::world::WorldConfig {
            seed,
            ..Default::default()
        },
    );
    eprintln!(
        "world: {} objects, {} cars, {:?}",
        world.objects.len(),
        world.cars.len(),
        t0.elapsed()
    );
    let cam = nfslam_geometry::StereoCamera::kitti_00();
    let cfg = nfslam_sim::render::RenderConfig::default();
    let t1 = std::time::Instant::now();
    let (l, r) =
        nfslam_sim::render::render_stereo(&world, &cam, &traj.poses[frame], &cfg, frame as u64);
    eprintln!("stereo render {:?}", t1.elapsed());
    let view = nfslam_sim::render::view_of(&cam, &traj.poses[frame], 120.0);
    let cpu = || {
        let st = std::fs::read_to_string("/proc/thread-self/stat").unwrap();
        let f: Vec<&str> = st.rsplit(')').next().unwrap().split_whitespace().collect();
        f[11].parse::<f64>().unwrap() / 100.0
    };
    let c0 = cpu();
    for _ in 0..5 {
        let _ = nfslam_sim::raster::rasterise(&world.objects, &view);
    }
    let c1 = cpu();
    for _ in 0..5 {
        let _ = nfslam_sim::render::render_camera(&world, &cam, &traj.poses[frame], &cfg, 0);
    }
    eprintln!(
        "cpu per raster {:.3}s per camera {:.3}s",
        (c1 - c0) / 5.0,
        (cpu() - c1) / 5.0
    );
    for _ in 0..3 {
        let t2 = std::time::Instant::now();
        let g = nfslam_sim::raster::rasterise(&world.objects, &view);
        let t3 = std::time::Instant::now();
        let _ = nfslam_sim::render::render_camera(&world, &cam, &traj.poses[frame], &cfg, 0);
        eprintln!(
            "raster {:?} full camera {:?} ({} px hit)",
            t3 - t2,
            t3.elapsed(),
            g.object.iter().filter(|&&o| o != u32::MAX).count()
        );
    }
    let out = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target");
    nfslam_kitti::write_grey_png(&out.join("sim-frame.png"), &l.image).unwrap();
    nfslam_kitti::write_grey_png(&out.join("sim-frame-right.png"), &r.image).unwrap();
}
