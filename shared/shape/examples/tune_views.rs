//! Tuning the NF weights of the multi-view fits on the Val split (the scenes and the scoring
//! of `nfslam bench shapes --views`):
//! `cargo run --release -p nfslam-shape --example tune_views -- SHAPES CONFIG SETTING...`
//! where CONFIG is `nf` or `nf-mask` and each SETTING is a comma-separated list of
//! `mask=W`, `depth=W`, `surface=W`, `prior=W`, `sigma=S`, `maxit=N`, `stride=N` (coarse
//! pass), `rays=N` (box rays per view), `samples=N` (per ray), `warmup=N` (the warm-up's ray stride, 0 = off) overriding the
//! configuration's defaults (an empty SETTING `-` is the defaults). One line per setting and
//! Q: median / mean IoU, median / mean chamfer x 1000, median fit CPU time and evaluations.
use nfslam_shape::ObjectFitter;
use nfslam_shape::ShapeModel;
use nfslam_shape::bench_views::{ViewsBenchConfig, fit_and_score, scene};
use nfslam_shape::object::{Config, ObjectFitOptions};
use nfslam_sim::vehicle::{Split, split_seeds};

fn med(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[s.len() / 2]
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(
        args.len() >= 3,
        "usage: tune_views SHAPES CONFIG SETTING..."
    );
    let shapes: usize = args[0].parse()?;
    let config: Config = args[1].parse().map_err(anyhow::Error::msg)?;
    let nf = ShapeModel::load(&ShapeModel::default_nf_path())?;
    let cfg = ViewsBenchConfig::default();
    let seeds = split_seeds(Split::Val, shapes);
    let scenes: Vec<_> = seeds.iter().map(|&s| (s, scene(s, 5, &cfg))).collect();
    let mut fitter = ObjectFitter::new(&nf, 1000);
    for setting in &args[2..] {
        let mut o = ObjectFitOptions::for_config(config);
        for kv in setting.split(',').filter(|s| !s.is_empty() && *s != "-") {
            let (k, v) = kv
                .split_once('=')
                .ok_or_else(|| anyhow::anyhow!("{kv}: expected key=value"))?;
            let x: f64 = v.parse()?;
            match k {
                "mask" => o.objective.mask.weight = x,
                "depth" => o.objective.depth.weight = x,
                "surface" => o.objective.surface.weight = x,
                "prior" => o.objective.prior = x,
                "sigma" => o.objective.sigma = x,
                "maxit" => o.max_iterations = x as usize,
                "stride" => {
                    o.objective.sampling =
                        nfslam_shape::objective::Sampling::Coarse { stride: x as usize }
                }
                "rays" => o.rays.rays_per_view = x as usize,
                "samples" => o.rays.samples_per_ray = x as usize,
                "warmup" => o.warmup_ray_stride = x as usize,
                _ => anyhow::bail!("unknown setting {k}"),
            }
        }
        for q in [1, 3, 5] {
            let (mut iou, mut ch, mut ms, mut evals) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for (seed, sc) in &scenes {
                let s = fit_and_score(&nf, &mut fitter, sc, q, &o, &cfg, *seed);
                iou.push(s.iou);
                ch.push(s.chamfer);
                ms.push(s.ms);
                evals.push(s.iterations as f64);
            }
            println!(
                "{config} {setting:40} Q={q} IoU {:.3} / {:.3}  chamfer {:.2} / {:.2}  {:.1} ms CPU  {:.0} evaluations",
                med(&iou),
                mean(&iou),
                med(&ch),
                mean(&ch),
                med(&ms),
                med(&evals)
            );
        }
    }
    Ok(())
}
