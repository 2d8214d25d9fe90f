//! Criterion benchmarks: decoder forward+Jacobian per width and backend, and one fit of
//! 50 / 1000 points by NF-GN and DeepSDF-Adam in the same run.
//!
//! `cargo bench -p nfslam-shape --bench shape`. Uses the shipped weights for the fits.

use criterion::{Criterion, criterion_group, criterion_main};
use nfslam_shape::decoder::{CODE_DIM, Decoder};
use nfslam_shape::fit::{FitOptions, Fitter, Similarity};
use nfslam_shape::gemm::Backend;
use nfslam_shape::model::ShapeModel;
use std::hint::black_box;

fn points(n: usize) -> Vec<[f64; 3]> {
    (0..n)
        .map(|i| {
            let t = i as f64 * 0.37;
            [0.8 * t.sin(), 0.3 * (1.3 * t).cos(), 0.4 * (0.7 * t).sin()]
        })
        .collect()
}

fn decoder_widths(c: &mut Criterion) {
    let pts = points(1000);
    let z = [0.01; CODE_DIM];
    let ones = vec![1.0; 1000];
    let mut jx = vec![[0.0; 3]; 1000];
    let mut jz = vec![[0.0; CODE_DIM]; 1000];
    for width in [32, 64, 128] {
        for backend in [Backend::Native, Backend::Faer, Backend::Simd] {
            let mut d = Decoder::new(width, CODE_DIM, 1);
            d.backend = backend;
            let mut ws = d.workspace(1000);
            c.bench_function(
                &format!("decoder fwd+jac 1000 pts width {width} {backend:?}"),
                |b| {
                    b.iter(|| {
                        d.forward(black_box(&pts), &z, &mut ws);
                        d.backward(
                            &mut ws,
                            &ones,
                            Some(&mut jx),
                            Some(jz.as_flattened_mut()),
                            None,
                        );
                    })
                },
            );
        }
    }
}

fn fits(c: &mut Criterion) {
    let (Ok(nf), Ok(ds)) = (
        ShapeModel::load(&ShapeModel::default_nf_path()),
        ShapeModel::load(&ShapeModel::default_deepsdf_path()),
    ) else {
        eprintln!("shipped weights missing: skipping fit benchmarks");
        return;
    };
    let opts = FitOptions::default();
    for n in [50, 1000] {
        // Points near the surface of the first training shape's code.
        let mesh = nfslam_shape::mesh::decoder_mesh(&nf, &nf.codes[0], 32);
        let pts = mesh.sample_surface(n, 1);
        let mut f_nf = Fitter::new(&nf, 1000);
        let mut f_ds = Fitter::new(&ds, 1000);
        c.bench_function(&format!("fit NF-GN {n} pts"), |b| {
            b.iter(|| {
                f_nf.fit_gn(
                    &nf,
                    black_box(&pts),
                    &[0.0; CODE_DIM],
                    &Similarity::identity(),
                    &opts,
                )
            })
        });
        c.bench_function(&format!("fit DeepSDF-Adam {n} pts"), |b| {
            b.iter(|| {
                f_ds.fit_adam(
                    &ds,
                    black_box(&pts),
                    &[0.0; CODE_DIM],
                    &Similarity::identity(),
                    &opts,
                )
            })
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).measurement_time(std::time::Duration::from_secs(3));
    targets = decoder_widths, fits
}
criterion_main!(benches);
