//! The fitting loops allocate nothing: a counting global allocator observes whole Gauss-Newton
//! and Adam fits (NF and DeepSDF, with and without pose, fixed and MAP prior weight) on a
//! pre-sized [`Fitter`] after one warm-up fit. One test only in this binary, so no other test
//! allocates concurrently.

use nfslam_shape::{FitOptions, Fitter, ShapeModel, Similarity};
use stats_alloc::{INSTRUMENTED_SYSTEM, Region, StatsAlloc};
use std::alloc::System;

#[global_allocator]
static GLOBAL: &StatsAlloc<System> = &INSTRUMENTED_SYSTEM;

#[test]
fn gauss_newton_and_adam_fits_do_not_allocate() {
    let nf = ShapeModel::load(&ShapeModel::default_nf_path()).expect("shipped NF weights");
    let ds = ShapeModel::load(&ShapeModel::default_deepsdf_path()).expect("shipped DeepSDF");
    let mesh = nfslam_shape::mesh::decoder_mesh(&nf, &nf.codes[5], 24);
    let pts = mesh.sample_surface(300, 3);
    let pose = Similarity {
        scale: 1.05,
        translation: [0.02, -0.01, 0.03],
        ..Similarity::identity()
    };
    for model in [&nf, &ds] {
        let mut fitter = Fitter::new(model, 300);
        for (optimise_pose, map_prior) in [(false, false), (true, false), (false, true)] {
            let opts = FitOptions {
                optimise_pose,
                map_prior,
                max_iterations: 8,
                adam_iterations: 20,
                ..FitOptions::default()
            };
            // Warm-up (first use of lazily initialised process state, e.g. CPU detection).
            let warm = fitter.fit_gn(model, &pts, &[0.0; 16], &pose, &opts);
            let region = Region::new(GLOBAL);
            let gn = fitter.fit_gn(model, &pts, &[0.0; 16], &pose, &opts);
            let adam = fitter.fit_adam(model, &pts, &gn.latent, &gn.pose, &opts);
            let change = region.change();
            assert_eq!(
                (change.allocations, change.reallocations),
                (0, 0),
                "pose {optimise_pose} map prior {map_prior}: {change:?}"
            );
            // The fits did real work (several iterations, a lower cost), and repeat exactly.
            assert!(gn.iterations >= 3 && gn.cost < gn.initial_cost, "{gn:?}");
            assert!(adam.iterations == 20 && adam.cost.is_finite());
            assert_eq!(warm, gn);
        }
    }
}
