//! Per-stage cost of one Gauss-Newton evaluation of the shipped NF model (1000 points):
//! `cargo run --release -p nfslam-shape --example gn_profile [reps]`. Prints min / median wall
//! ms per call of each stage, then runs `reps` whole fits (for `perf record`).
use nfslam_shape::{FitOptions, Fitter, ShapeModel, Similarity};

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
    let reps: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(0);
    let nf = ShapeModel::load(&ShapeModel::default_nf_path())?;
    let flow = nf.flow.clone().expect("flow");
    let mesh = nfslam_shape::mesh::decoder_mesh(&nf, &nf.codes[3], 32);
    let pts = mesh.sample_surface(1000, 1);
    let z: [f64; 16] = nf.codes[3].as_slice().try_into().unwrap();
    let w = flow.inverse(&z);
    let d = &nf.decoder;
    let mut ws = d.workspace(1000);
    let ones = vec![1.0; 1000];
    let mut jx = vec![[0.0; 3]; 1000];
    let mut jz = vec![[0.0; 16]; 1000];
    let r = 200;
    let p = |name: &str, (a, b): (f64, f64)| println!("{name:<40} {a:.3} / {b:.3} ms");
    p("decoder forward", time(r, || d.forward(&pts, &z, &mut ws)));
    p(
        "decoder backward (ds/dx, ds/dz)",
        time(r, || {
            d.backward(
                &mut ws,
                &ones,
                Some(&mut jx),
                Some(jz.as_flattened_mut()),
                None,
            )
        }),
    );
    p(
        "flow w -> z",
        time(r, || {
            std::hint::black_box(flow.forward(&w));
        }),
    );
    p(
        "flow w -> z with dz/dw",
        time(r, || {
            std::hint::black_box(flow.forward_with_jacobian(&w));
        }),
    );
    let mut fit = Fitter::new(&nf, 1000);
    let opts = FitOptions::default();
    let id = Similarity::identity();
    p(
        "linearise (cost only)",
        time(r, || {
            std::hint::black_box(fit.linearise(&nf, &pts, &w, &id, &opts, false));
        }),
    );
    p(
        "linearise (gradient + Hessian)",
        time(r, || {
            std::hint::black_box(fit.linearise(&nf, &pts, &w, &id, &opts, true));
        }),
    );
    let mut it = 0;
    p(
        "whole GN fit from w = 0",
        time(30, || {
            it = fit.fit_gn(&nf, &pts, &[0.0; 16], &id, &opts).iterations
        }),
    );
    println!("  ({it} evaluations)");
    // Checksum of the outputs (FNV-1a over the bits): optimisations must not change it.
    let mut h: u64 = 0xcbf29ce484222325;
    let mut mix = |v: f64| {
        for b in v.to_bits().to_le_bytes() {
            h = (h ^ b as u64).wrapping_mul(0x100000001b3);
        }
    };
    d.forward(&pts, &z, &mut ws);
    d.backward(
        &mut ws,
        &ones,
        Some(&mut jx),
        Some(jz.as_flattened_mut()),
        None,
    );
    ws.sdf().iter().for_each(|&v| mix(v));
    jx.iter().flatten().for_each(|&v| mix(v));
    jz.iter().flatten().for_each(|&v| mix(v));
    let pose_opts = FitOptions {
        optimise_pose: true,
        ..opts
    };
    for o in [opts, pose_opts] {
        let r = fit.fit_gn(&nf, &pts, &[0.0; 16], &id, &o);
        r.latent.iter().for_each(|&v| mix(v));
        mix(r.cost);
        mix(r.iterations as f64);
    }
    println!("checksum {h:016x}");
    for _ in 0..reps {
        std::hint::black_box(fit.fit_gn(&nf, &pts, &[0.0; 16], &id, &opts));
    }
    Ok(())
}
