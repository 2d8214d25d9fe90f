//! Times G_phi (w -> z with dz/dw) of the shipped NF model: `cargo run --release -p
//! nfslam-shape --example flow_timing`.
fn main() -> anyhow::Result<()> {
    let nf = nfslam_shape::ShapeModel::load(&nfslam_shape::ShapeModel::default_nf_path())?;
    let f = nf.flow.as_ref().expect("flow");
    let mut w = [0.0; 16];
    let t0 = std::time::Instant::now();
    let n = 200;
    let mut acc = 0.0;
    for i in 0..n {
        w[i % 16] = 0.01 * i as f64;
        let (z, j) = f.forward_with_jacobian(&w);
        acc += z[0] + j[0][0];
    }
    println!(
        "forward_with_jacobian: {:.3} ms per call ({acc:.3})",
        t0.elapsed().as_secs_f64() * 1e3 / n as f64
    );
    let ds = nfslam_shape::ShapeModel::load(&nfslam_shape::ShapeModel::default_deepsdf_path())?;
    let mesh = nfslam_shape::mesh::decoder_mesh(&nf, &nf.codes[3], 32);
    for n in [50, 1000] {
        let pts = mesh.sample_surface(n, 1);
        for (name, m) in [("NF", &nf), ("DeepSDF", &ds)] {
            let mut fit = nfslam_shape::Fitter::new(m, 1000);
            let opts = nfslam_shape::FitOptions::default();
            let t0 = std::time::Instant::now();
            let mut it = 0;
            for _ in 0..20 {
                it = fit
                    .fit_gn(
                        m,
                        &pts,
                        &[0.0; 16],
                        &nfslam_shape::Similarity::identity(),
                        &opts,
                    )
                    .iterations;
            }
            let r = fit.fit_gn(
                m,
                &pts,
                &[0.0; 16],
                &nfslam_shape::Similarity::identity(),
                &opts,
            );
            if let Some(f) = &m.flow {
                let t1 = std::time::Instant::now();
                for _ in 0..20 {
                    std::hint::black_box(f.forward_with_jacobian(&r.latent));
                }
                println!(
                    "  flow at the fitted latent: {:.3} ms per call, |w| = {:.2}",
                    t1.elapsed().as_secs_f64() * 1e3 / 20.0,
                    r.latent.iter().map(|v| v * v).sum::<f64>().sqrt()
                );
            }
            println!(
                "{name}-GN {n} pts: {:.2} ms per fit, {it} iterations",
                t0.elapsed().as_secs_f64() * 1e3 / 20.0
            );
        }
    }
    Ok(())
}

#[allow(dead_code)]
fn unused() {}
