//! Cost of the multi-view `nf` fit of `bench shapes --views` at one Q (default 5):
//! `cargo run --release -p nfslam-shape --example views_profile -- [SHAPES] [MODE] [REPS] [Q]`
//! with MODE `coarse` (the default sampling), `band` or `all` (`WARMUP=k` sets the warm-up's
//! ray stride, 0 = off). Builds the bench's scenes of
//! the first SHAPES Test vehicles, then fits each REPS times (for `perf record`) and prints
//! per shape: thread CPU ms of the first fit, evaluations, decoder rows, Jacobian rows, rays
//! and points, final cost and a checksum of the result's bits (latent, pose), and the medians.
use nfslam_shape::ShapeModel;
use nfslam_shape::bench_views::{ViewsBenchConfig, scene, thread_cpu_ms};
use nfslam_shape::object::{Config, ObjectFitOptions};
use nfslam_shape::objective::Sampling;
use nfslam_shape::{ObjectFitter, ObjectProblem};
use nfslam_sim::vehicle::{Split, split_seeds};

fn med(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[s.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let shapes: usize = args.first().map(|s| s.parse()).transpose()?.unwrap_or(6);
    let mode = args.get(1).map(String::as_str).unwrap_or("coarse");
    let reps: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let q: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(5);
    let nf = ShapeModel::load(&ShapeModel::default_nf_path())?;
    let cfg = ViewsBenchConfig::default();
    let mut o = ObjectFitOptions::for_config(Config::Nf);
    match mode {
        "coarse" => {}
        "band" => o.objective.sampling = Sampling::Band,
        "all" => o.objective.sampling = Sampling::All,
        m => anyhow::bail!("unknown mode {m}"),
    }
    if let Ok(k) = std::env::var("WARMUP") {
        o.warmup_ray_stride = k.parse()?;
    }
    let seeds = split_seeds(Split::Test, shapes);
    let mut fitter = ObjectFitter::new(&nf, 1000);
    let (mut ms, mut ev, mut fw, mut jr) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut total_sum = 0u64;
    for &seed in &seeds {
        let sc = scene(seed, q, &cfg);
        let problem = ObjectProblem {
            points: sc.points[..q].iter().flatten().copied().collect(),
            lidar_points: Vec::new(),
            views: sc.views[..q].to_vec(),
            t_world_object: sc.init,
            init_latent: None,
            seed,
        };
        let mut first = None;
        for _ in 0..reps.max(1) {
            let c0 = thread_cpu_ms().unwrap_or(0.0);
            let fit = fitter.fit(&nf, &problem, &o).map_err(anyhow::Error::msg)?;
            let c1 = thread_cpu_ms().unwrap_or(0.0);
            if first.is_none() {
                first = Some((c1 - c0, fit, fitter.work()));
            }
        }
        let (t, fit, work) = first.expect("one fit");
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let t_wo = fit.t_world_object;
        let scale = [t_wo.scale];
        let bits = fit
            .latent
            .iter()
            .chain(&scale)
            .chain(t_wo.translation.iter())
            .chain(t_wo.rotation.iter().flatten())
            .map(|v| v.to_bits());
        for b in bits {
            h = (h ^ b).wrapping_mul(0x0100_0000_01b3);
        }
        total_sum ^= h;
        println!(
            "seed {seed:>6}: {t:8.1} ms CPU  {:2} evaluations  {:7} decoder rows  {:6} Jacobian rows  {:4} rays  {:4} points  cost {:.6e}  {h:016x}",
            fit.iterations,
            work.0,
            work.1,
            fit.rays,
            problem.points.len(),
            fit.final_cost
        );
        ms.push(t);
        ev.push(fit.iterations as f64);
        fw.push(work.0 as f64);
        jr.push(work.1 as f64);
    }
    println!(
        "median: {:.1} ms CPU  {} evaluations  {} decoder rows  {} Jacobian rows  checksum {total_sum:016x}",
        med(&ms),
        med(&ev),
        med(&fw),
        med(&jr)
    );
    Ok(())
}
