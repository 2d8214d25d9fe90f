//! Times G_phi (w -> z with dz/dw) and Gauss-Newton fits of the shipped models per decoder
//! backend: `cargo run --release -p nfslam-shape --example flow_timing [simd|native|faer]`.
//! Prints the minimum and the median wall time per call.
use nfslam_shape::gemm::Backend;
use nfslam_shape::{FitOptions, Fitter, ShapeModel, Similarity};

/// Minimum and median wall milliseconds of `reps` calls of `f` (the minimum is the figure
/// least disturbed by other processes on a shared machine).
fn time(reps: usize, mut f: impl FnMut()) -> (f64, f64) {
    let mut wall = Vec::new();
    for _ in 0..reps {
        let t0 = std::time::Instant::now();
        f();
        wall.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    wall.sort_by(f64::total_cmp);
    (wall[0], wall[reps / 2])
}

fn main() -> anyhow::Result<()> {
    let backend = match std::env::args().nth(1).as_deref() {
        Some("native") => Backend::Native,
        Some("faer") => Backend::Faer,
        _ => Backend::Simd,
    };
    let mut nf = ShapeModel::load(&ShapeModel::default_nf_path())?;
    let mut ds = ShapeModel::load(&ShapeModel::default_deepsdf_path())?;
    nf.decoder.backend = backend;
    ds.decoder.backend = backend;
    println!("backend {backend:?} (per call: min / median ms)");
    let f = nf.flow.clone().expect("flow");
    {
        let pts: Vec<[f64; 3]> = (0..1000)
            .map(|i| {
                let t = i as f64 * 0.37;
                [0.8 * t.sin(), 0.3 * (1.3 * t).cos(), 0.4 * (0.7 * t).sin()]
            })
            .collect();
        let d = &nf.decoder;
        let mut ws = d.workspace(1000);
        let ones = vec![1.0; 1000];
        let mut jx = vec![[0.0; 3]; 1000];
        let mut jz = vec![[0.0; 16]; 1000];
        let (a, b) = time(50, || {
            d.forward(&pts, &nf.codes[0], &mut ws);
            d.backward(
                &mut ws,
                &ones,
                Some(&mut jx),
                Some(jz.as_flattened_mut()),
                None,
            );
        });
        println!("decoder forward + Jacobians, 1000 points: {a:.3} / {b:.3} ms");
        // The same followed by G_phi: the difference is G_phi's cost after a decoder pass
        // (inflated if the matrix kernels left the AVX upper state dirty).
        let w1 = f.inverse(nf.codes[0].as_slice().try_into().unwrap());
        let (c, d) = time(50, || {
            d.forward(&pts, &nf.codes[0], &mut ws);
            d.backward(
                &mut ws,
                &ones,
                Some(&mut jx),
                Some(jz.as_flattened_mut()),
                None,
            );
            std::hint::black_box(f.forward_with_jacobian(&w1));
        });
        println!("  ... followed by G_phi with dz/dw: {c:.3} / {d:.3} ms");
    }
    let mesh = nfslam_shape::mesh::decoder_mesh(&nf, &nf.codes[3], 32);
    for n in [50, 1000] {
        let pts = mesh.sample_surface(n, 1);
        for (name, m) in [("NF", &nf), ("DeepSDF", &ds)] {
            let mut fit = Fitter::new(m, 1000);
            let opts = FitOptions::default();
            let id = Similarity::identity();
            let mut it = 0;
            let (c, w) = time(15, || {
                it = fit.fit_gn(m, &pts, &[0.0; 16], &id, &opts).iterations
            });
            println!("{name}-GN {n} pts: {c:.2} / {w:.2} ms per fit, {it} evaluations");
            let mut ad = opts;
            ad.adam_iterations = 100;
            let (c, w) = time(5, || {
                std::hint::black_box(fit.fit_adam(m, &pts, &[0.0; 16], &id, &ad));
            });
            println!("{name}-Adam {n} pts: {c:.2} / {w:.2} ms per fit (100 steps)");
            if m.flow.is_some() {
                let r = fit.fit_gn(m, &pts, &[0.0; 16], &id, &opts);
                let (c, w) = time(50, || {
                    std::hint::black_box(f.forward_with_jacobian(&r.latent));
                });
                let (_, st) = f.forward_counted(&r.latent);
                println!(
                    "  G_phi with dz/dw at the fitted latent (|w| = {:.2}): {:.3} / {:.3} ms, {st:?}",
                    r.latent.iter().map(|v| v * v).sum::<f64>().sqrt(),
                    c,
                    w
                );
            }
        }
    }
    Ok(())
}
