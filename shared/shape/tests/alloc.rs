//! The fitting loops allocate nothing: a counting global allocator observes whole Gauss-Newton
//! and Adam fits (NF and DeepSDF, with and without pose, fixed and MAP prior weight) on a
//! pre-sized [`Fitter`] after one warm-up fit, and the object fits' minimisation (every
//! configuration). One test only in this binary, so no other test allocates concurrently.

use nfslam_shape::{FitOptions, Fitter, ShapeModel, Similarity};
use stats_alloc::{INSTRUMENTED_SYSTEM, Region, StatsAlloc};
use std::alloc::System;

#[global_allocator]
static GLOBAL: &StatsAlloc<System> = &INSTRUMENTED_SYSTEM;

#[test]
fn fits_do_not_allocate() {
    point_fits_do_not_allocate();
    object_fits_do_not_allocate();
}

fn point_fits_do_not_allocate() {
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

/// The object fits' minimisation (`ObjectFitter::run`: every term, rays, coarse pass, LM,
/// DSP-SLAM's damped GN and Adam) allocates nothing after `prepare`.
fn object_fits_do_not_allocate() {
    use nfslam_shape::object::{Box2, Camera, Config, Mask, ObjectFitOptions, View};
    use nfslam_shape::solve::Solver;
    use nfslam_shape::{ObjectFitter, ObjectProblem};
    let nf = ShapeModel::load(&ShapeModel::default_nf_path()).expect("shipped NF weights");
    let ds = ShapeModel::load(&ShapeModel::default_deepsdf_path()).expect("shipped DeepSDF");
    // An object 12 m in front of the camera; its points from the decoder mesh.
    let t_wo = Similarity::identity()
        .retract(&[0.0, 0.0, 0.0, 0.0, 0.7, 0.0, 2.6f64.ln()])
        .retract(&[1.0, 0.8, 12.0, 0.0, 0.0, 0.0, 0.0]);
    let mesh = nfslam_shape::mesh::decoder_mesh(&nf, &nf.codes[5], 24);
    let pts: Vec<[f64; 3]> = mesh
        .sample_surface(300, 3)
        .iter()
        .map(|q| t_wo.apply(*q))
        .collect();
    let cam = Camera {
        fx: 718.856,
        fy: 718.856,
        cx: 607.19,
        cy: 185.22,
        width: 1241,
        height: 376,
    };
    let (x0, y0, w, h) = (560u32, 150u32, 140u32, 80u32);
    let mask = Mask::from_fn(x0, y0, w, h, |x, y| {
        let (dx, dy) = (x as f64 - 630.0, y as f64 - 190.0);
        dx * dx / 3600.0 + dy * dy / 900.0 < 1.0
    });
    let depths = (0..40)
        .map(|k| nfslam_shape::object::DepthSample {
            u: 600.0 + k as f64,
            v: 190.0,
            depth: 11.5,
        })
        .collect();
    let view = View {
        frame_id: 1,
        t_world_camera: Similarity::identity(),
        camera: cam,
        bbox: Box2 {
            x_min: x0 as f64,
            y_min: y0 as f64,
            x_max: (x0 + w - 1) as f64,
            y_max: (y0 + h - 1) as f64,
        },
        mask: Some(mask),
        occluded: None,
        depths,
    };
    let problem = ObjectProblem {
        points: pts.clone(),
        lidar_points: pts,
        views: vec![view.clone(), view],
        t_world_object: t_wo,
        ..Default::default()
    };
    let adam = |c: Config| {
        let mut o = ObjectFitOptions::for_config(c);
        o.solver = Solver::Adam {
            steps: 5,
            learning_rate: 0.01,
        };
        o
    };
    let cases = [
        (&nf, ObjectFitOptions::for_config(Config::Nf)),
        (&nf, ObjectFitOptions::for_config(Config::NfMask)),
        (&nf, adam(Config::Nf)),
        (&ds, ObjectFitOptions::for_config(Config::Dsp)),
        (&ds, ObjectFitOptions::for_config(Config::DspStereo)),
    ];
    for (model, opts) in cases {
        let mut fitter = ObjectFitter::new(model, 0);
        fitter.prepare(model, &problem, &opts).expect("valid");
        let warm = fitter.run(model);
        fitter.prepare(model, &problem, &opts).expect("valid");
        let region = Region::new(GLOBAL);
        let solved = fitter.run(model);
        let change = region.change();
        assert_eq!(
            (change.allocations, change.reallocations),
            (0, 0),
            "{}: {change:?}",
            opts.config
        );
        let fit = fitter.result(&solved);
        assert!(fit.rays > 0 && solved.iterations >= 2, "{fit:?}");
        assert!(fit.costs.mask + fit.costs.depth > 0.0, "{fit:?}");
        assert_eq!(warm, solved);
    }
}
