//! Gauss-Newton fits on the bench's inputs without meshing (fast, for tuning the solver):
//! `cargo run --release -p nfslam-shape --example gn_sweep -- [shapes] [trace-case]`
//! (environment: `TOL`, `MAXIT`, `MAP=1` for the MAP prior weight).
//! Per case and model: median evaluations, median and max fit time, fits that stopped at the
//! evaluation cap, mean final cost; with a case index, the trace of every fit of that case.
use nfslam_shape::bench::{CASES, shape_inputs};
use nfslam_shape::{FitOptions, Fitter, GnStep, ShapeModel, Similarity};
use nfslam_sim::vehicle::{Split, split_seeds};

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let shapes: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(10);
    let trace_case: Option<usize> = args.next().map(|s| s.parse()).transpose()?;
    let nf = ShapeModel::load(&ShapeModel::default_nf_path())?;
    let ds = ShapeModel::load(&ShapeModel::default_deepsdf_path())?;
    let opts = FitOptions {
        tolerance: std::env::var("TOL")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(FitOptions::default().tolerance),
        max_iterations: std::env::var("MAXIT")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(20),
        map_prior: std::env::var("MAP").is_ok_and(|v| v == "1"),
        ..FitOptions::default()
    };
    let inputs: Vec<_> = split_seeds(Split::Test, shapes)
        .into_iter()
        .map(|s| shape_inputs(s, 100))
        .collect();
    for (name, model) in [("NF-GN", &nf), ("DeepSDF-GN", &ds)] {
        let mut fitter = Fitter::new(model, 1000);
        for (ci, (case, _, _)) in CASES.iter().enumerate() {
            let (mut evals, mut times, mut costs) = (Vec::new(), Vec::new(), Vec::new());
            let mut capped = 0;
            for inp in &inputs {
                for pts in &inp.cases[ci] {
                    let mut steps: Vec<GnStep> = Vec::with_capacity(64);
                    let t0 = std::time::Instant::now();
                    let r = fitter.fit_gn_traced(
                        model,
                        pts,
                        &[0.0; 16],
                        &Similarity::identity(),
                        &opts,
                        &mut |s| steps.push(*s),
                    );
                    times.push(t0.elapsed().as_secs_f64() * 1e3);
                    evals.push(r.iterations as f64);
                    costs.push(r.cost);
                    capped += usize::from(r.iterations >= opts.max_iterations);
                    if trace_case == Some(ci) {
                        println!("{name} {case}: {} points", pts.len());
                        for s in &steps {
                            println!(
                                "  cost {:.4e} {} mu {:.1e} pred {:.2e} dec {:.2e}",
                                s.cost,
                                if s.accepted { "acc" } else { "rej" },
                                s.damping,
                                s.predicted,
                                s.newton_decrement
                            );
                        }
                    }
                }
            }
            let mean_cost = costs.iter().sum::<f64>() / costs.len() as f64;
            let max_t = times.iter().cloned().fold(0.0, f64::max);
            println!(
                "{name:<11} {case:<22} evals {:>4.0}  fit {:>6.2} ms (max {:>6.2})  capped {capped:>3}/{}  mean cost {mean_cost:.5e}",
                median(&mut evals),
                median(&mut times),
                max_t,
                costs.len()
            );
        }
    }
    Ok(())
}
