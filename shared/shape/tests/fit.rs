//! Fitting: finite-difference check of the whole chain (w through G_phi and F_theta, and the
//! 7-DoF pose), convergence of Gauss-Newton, and the stage-1 training gradients.

#![allow(clippy::needless_range_loop)]

use nfslam_shape::decoder::{CODE_DIM, Decoder};
use nfslam_shape::fit::{FitOptions, Fitter, N_PARAMS, Similarity};
use nfslam_shape::flow::Flow;
use nfslam_shape::model::{CONVENTIONS, ModelConfig, ModelKind, ShapeModel};
use nfslam_shape::train::{
    Batch, DecoderTrainConfig, DecoderTrainer, ShapeSamples, batch_loss_and_grad, decoder_params,
    set_decoder_params,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn rv<const N: usize>(rng: &mut ChaCha8Rng, s: f64) -> [f64; N] {
    let mut v = [0.0; N];
    for x in v.iter_mut() {
        *x = (rng.random::<f64>() * 2.0 - 1.0) * s;
    }
    v
}

/// An untrained but non-degenerate model: random decoder whose output is shifted to look like
/// a blob (sdf ~ |x| - 0.5 plus the network), and a flow initialised on random codes.
fn toy_model(kind: ModelKind) -> ShapeModel {
    let mut d = Decoder::new(24, CODE_DIM, 7);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    for l in &mut d.layers {
        for b in &mut l.b {
            *b = rng.random::<f64>() * 0.2 - 0.05;
        }
    }
    d.refresh();
    let codes: Vec<[f64; CODE_DIM]> = (0..100).map(|_| rv(&mut rng, 0.3)).collect();
    let flow = Flow::init(&codes, 3, 16, 6, 3);
    let codes: Vec<Vec<f64>> = codes.iter().map(|c| c.to_vec()).collect();
    ShapeModel {
        config: ModelConfig {
            format: "nfslam-shape/1".into(),
            kind,
            width: 24,
            code_dim: CODE_DIM,
            n_layers: 8,
            skip_layer: 4,
            clamp: 0.1,
            flow_layers: 3,
            flow_reflections: 16,
            flow_kernels: 6,
            code_sigma: 0.3,
            conventions: CONVENTIONS.into(),
            training: serde_json::Value::Null,
        },
        decoder: d,
        flow: if kind == ModelKind::Nf {
            Some(flow)
        } else {
            None
        },
        codes,
    }
}

fn pose0() -> Similarity {
    Similarity::identity().retract(&[0.05, -0.02, 0.03, 0.1, -0.2, 0.05, 0.1])
}

#[test]
fn whole_chain_gradient_and_hessian_match_finite_differences() {
    for kind in [ModelKind::Nf, ModelKind::Deepsdf] {
        let model = toy_model(kind);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let pts: Vec<[f64; 3]> = (0..30).map(|_| rv(&mut rng, 0.7)).collect();
        let w: [f64; CODE_DIM] = rv(&mut rng, 0.6);
        let opts = FitOptions {
            optimise_pose: true,
            huber: None,
            prior_weight: 1e-3,
            ..Default::default()
        };
        let mut f = Fitter::new(&model, 64);
        let lin = f.linearise(&model, &pts, &w, &pose0(), &opts, true);
        let h = 1e-6;
        let mut cost = |dl: &[f64; N_PARAMS]| {
            let mut ww = w;
            for k in 0..CODE_DIM {
                ww[k] += dl[k];
            }
            let p = pose0().retract(&dl[CODE_DIM..]);
            f.linearise(&model, &pts, &ww, &p, &opts, false).cost
        };
        for i in 0..N_PARAMS {
            let mut e = [0.0; N_PARAMS];
            e[i] = h;
            let cp = cost(&e);
            e[i] = -h;
            let cm = cost(&e);
            let fd = (cp - cm) / (2.0 * h) / 2.0;
            assert!(
                (fd - lin.grad[i]).abs() <= 1e-4 * fd.abs().max(1e-4),
                "{kind:?} param {i}: {} vs {fd}",
                lin.grad[i]
            );
        }
        // One point: H = J J^T + lambda P, grad = J r + lambda P w, so the Hessian must equal
        // the outer product of the (FD-verified) gradient's data part.
        let one = &pts[..1];
        let lin1 = f.linearise(&model, one, &w, &pose0(), &opts, true);
        let lin0 = f.linearise(
            &model,
            one,
            &w,
            &pose0(),
            &FitOptions {
                prior_weight: 0.0,
                ..opts
            },
            true,
        );
        let r = lin0.cost.sqrt();
        let j: Vec<f64> = lin0.grad.iter().map(|g| g / r).collect();
        for a in 0..N_PARAMS {
            for b in 0..N_PARAMS {
                let want = j[a] * j[b];
                assert!((lin0.hess[a][b] - want).abs() <= 1e-9 * (1.0 + want.abs()));
            }
        }
        assert!(lin1.hess[0][0] > lin0.hess[0][0]);
    }
}

#[test]
fn gauss_newton_converges_to_a_stationary_point_faster_than_adam() {
    let model = toy_model(ModelKind::Nf);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let pts: Vec<[f64; 3]> = (0..200).map(|_| rv(&mut rng, 0.6)).collect();
    // A prior strong enough for this random toy model to have a well-defined optimum within
    // 30 iterations (the default is tuned for the trained models).
    let opts = FitOptions {
        max_iterations: 30,
        tolerance: 1e-10,
        prior_weight: 1e-4,
        ..Default::default()
    };
    let mut f = Fitter::new(&model, 256);
    let w0 = [0.0; CODE_DIM];
    let gn = f.fit_gn(&model, &pts, &w0, &Similarity::identity(), &opts);
    assert!(gn.cost < 0.5 * gn.initial_cost, "{gn:?}");
    let g0 = f.linearise(&model, &pts, &w0, &Similarity::identity(), &opts, false);
    let g1 = f.linearise(
        &model,
        &pts,
        &gn.latent,
        &Similarity::identity(),
        &opts,
        false,
    );
    let n0: f64 = g0.grad.iter().map(|v| v * v).sum::<f64>().sqrt();
    let n1: f64 = g1.grad.iter().map(|v| v * v).sum::<f64>().sqrt();
    // A ReLU network is piecewise linear, so GN+LM stalls short of an exact zero gradient.
    assert!(n1 < 0.05 * n0, "gradient {n0} -> {n1}");
    // The code is consistent with the latent.
    let z = model.latent_to_code(&gn.latent);
    for k in 0..CODE_DIM {
        assert!((z[k] - gn.code[k]).abs() < 1e-12);
    }
    // Warm start at the optimum stays there.
    let again = f.fit_gn(
        &model,
        &pts,
        &gn.latent,
        &Similarity::identity(),
        &FitOptions {
            tolerance: 1e-4,
            ..opts
        },
    );
    assert!(
        again.cost <= gn.cost * (1.0 + 1e-9) && again.iterations <= 8,
        "{again:?}"
    );
    let adam = f.fit_adam(
        &model,
        &pts,
        &w0,
        &Similarity::identity(),
        &FitOptions {
            adam_iterations: 30,
            ..opts
        },
    );
    assert!(adam.cost > gn.cost, "adam {} gn {}", adam.cost, gn.cost);
    // Determinism.
    let gn2 = f.fit_gn(&model, &pts, &w0, &Similarity::identity(), &opts);
    assert_eq!(gn, gn2);
}

#[test]
fn pose_is_recovered_by_gauss_newton() {
    // Points on a level set of the toy model, moved by a known similarity: GN over the pose
    // (shape fixed by a huge prior weight at the true latent) brings them back.
    let model = toy_model(ModelKind::Deepsdf);
    let z = [0.0; CODE_DIM];
    let mesh = nfslam_shape::mesh::decoder_mesh(&model, &z, 40);
    assert!(mesh.vertices.len() > 100, "toy model has no surface");
    let pts = mesh.sample_surface(400, 3);
    let truth = Similarity::identity().retract(&[0.03, -0.02, 0.01, 0.05, -0.04, 0.03, 0.04]);
    // Input points p_in such that truth.apply(p_in) = p: invert by fixed-point-free closed form.
    let inv = |p: [f64; 3]| {
        let q = [
            p[0] - truth.translation[0],
            p[1] - truth.translation[1],
            p[2] - truth.translation[2],
        ];
        let r = &truth.rotation;
        let s = truth.scale;
        [
            (r[0][0] * q[0] + r[1][0] * q[1] + r[2][0] * q[2]) / s,
            (r[0][1] * q[0] + r[1][1] * q[1] + r[2][1] * q[2]) / s,
            (r[0][2] * q[0] + r[1][2] * q[1] + r[2][2] * q[2]) / s,
        ]
    };
    let input: Vec<[f64; 3]> = pts.iter().map(|p| inv(*p)).collect();
    let opts = FitOptions {
        optimise_pose: true,
        prior_weight: 1e3,
        huber: None,
        max_iterations: 30,
        tolerance: 1e-12,
        ..Default::default()
    };
    let mut f = Fitter::new(&model, 512);
    let fit = f.fit_gn(&model, &input, &z, &Similarity::identity(), &opts);
    for (a, b) in input.iter().zip(&pts) {
        let x = fit.pose.apply(*a);
        let d = ((x[0] - b[0]).powi(2) + (x[1] - b[1]).powi(2) + (x[2] - b[2]).powi(2)).sqrt();
        assert!(d < 0.01, "point off by {d}: {fit:?}");
    }
}

#[test]
fn training_gradients_match_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let data: Vec<ShapeSamples> = (0..3)
        .map(|_| {
            let points: Vec<[f64; 3]> = (0..40).map(|_| rv(&mut rng, 0.8)).collect();
            let sdf = points
                .iter()
                .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - 0.5)
                .collect();
            ShapeSamples { points, sdf }
        })
        .collect();
    let mut d = Decoder::new(16, CODE_DIM, 3);
    for l in &mut d.layers {
        for b in &mut l.b {
            *b = rng.random::<f64>() * 0.1;
        }
    }
    d.refresh();
    let codes: Vec<Vec<f64>> = (0..3)
        .map(|_| rv::<CODE_DIM>(&mut rng, 0.3).to_vec())
        .collect();
    let batch: Batch = vec![(0, (0..40).collect()), (2, (0..40).step_by(2).collect())];
    // A large clamp keeps every prediction in the linear part; FD of an L1 loss is fine away
    // from its kinks, which random data avoids.
    let (clamp, reg) = (1.0, 0.01);
    let (_, g, gc) = batch_loss_and_grad(&d, &codes, &data, &batch, clamp, reg);
    let p0 = decoder_params(&d);
    let flat: Vec<f64> = g
        .layers
        .iter()
        .flat_map(|(w, b)| w.iter().chain(b.iter()).cloned())
        .collect();
    let h = 1e-6;
    for idx in (0..p0.len()).step_by(37) {
        let eval = |e: f64| {
            let mut dd = d.clone();
            let mut p = p0.clone();
            p[idx] += e;
            set_decoder_params(&mut dd, &p);
            batch_loss_and_grad(&dd, &codes, &data, &batch, clamp, reg).0
        };
        let fd = (eval(h) - eval(-h)) / (2.0 * h);
        assert!(
            (flat[idx] - fd).abs() <= 1e-4 * fd.abs().max(1e-3),
            "param {idx}: {} vs {fd}",
            flat[idx]
        );
    }
    for (bi, (s, _)) in batch.iter().enumerate() {
        for k in 0..CODE_DIM {
            let eval = |e: f64| {
                let mut c = codes.clone();
                c[*s][k] += e;
                batch_loss_and_grad(&d, &c, &data, &batch, clamp, reg).0
            };
            let fd = (eval(h) - eval(-h)) / (2.0 * h);
            assert!(
                (gc[bi][k] - fd).abs() <= 1e-4 * fd.abs().max(1e-3),
                "code {s}/{k}: {} vs {fd}",
                gc[bi][k]
            );
        }
    }
}

#[test]
fn tiny_training_learns_resumes_bit_exactly_and_round_trips_to_disk() {
    // Spheres of different radii: the auto-decoder must separate them through the codes.
    let data: Vec<ShapeSamples> = (0..4)
        .map(|i| {
            let r = 0.3 + 0.1 * i as f64;
            let mut rng = ChaCha8Rng::seed_from_u64(i);
            let points: Vec<[f64; 3]> = (0..512).map(|_| rv(&mut rng, 0.9)).collect();
            let sdf = points
                .iter()
                .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - r)
                .collect();
            ShapeSamples { points, sdf }
        })
        .collect();
    let cfg = DecoderTrainConfig {
        width: 16,
        steps: 300,
        shapes_per_batch: 2,
        samples_per_shape: 128,
        lr_codes: 1e-2,
        ..Default::default()
    };
    let mut a = DecoderTrainer::new(cfg.clone(), data.len());
    let before = a.mean_l1(&data);
    for _ in 0..150 {
        a.train_step(&data);
    }
    let dir = std::env::temp_dir().join(format!("nfslam-shape-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    a.save_checkpoint(&dir.join("ck")).unwrap();
    let mut b = DecoderTrainer::load_checkpoint(&dir.join("ck")).unwrap();
    assert_eq!(a, b);
    for _ in 0..150 {
        a.train_step(&data);
        b.train_step(&data);
    }
    assert_eq!(a, b, "resumed run differs");
    let after = a.mean_l1(&data);
    assert!(after < 0.5 * before, "L1 {before} -> {after}");
    // Save/load a model made from it.
    let mut m = toy_model(ModelKind::Nf);
    m.decoder = a.decoder.clone();
    m.config.width = 16;
    m.codes = a.codes.clone();
    m.save(&dir.join("m")).unwrap();
    let l = ShapeModel::load(&dir.join("m")).unwrap();
    assert_eq!(l, m);
    let bytes1 = std::fs::read(dir.join("m.safetensors")).unwrap();
    m.save(&dir.join("m")).unwrap();
    assert_eq!(bytes1, std::fs::read(dir.join("m.safetensors")).unwrap());
    // Corrupt file: error names the file.
    std::fs::write(dir.join("m.safetensors"), &bytes1[..100]).unwrap();
    let e = ShapeModel::load(&dir.join("m")).unwrap_err().to_string();
    assert!(e.contains("m.safetensors"), "{e}");
}

#[test]
fn shipped_model_fits_converge_before_the_cap_and_the_trace_is_consistent() {
    // 50 and 1000 points on the surface of a training shape (marching cubes of its code),
    // fitted from w = 0 with the default options: the fit stops by its convergence test, not
    // at the evaluation cap; running on to a 1e-7 tolerance and 60 evaluations lowers the
    // objective by less than 1 % (the early stop is a converged fit, not a truncated one).
    let nf = ShapeModel::load(&ShapeModel::default_nf_path()).expect("shipped NF weights");
    let mesh = nfslam_shape::mesh::decoder_mesh(&nf, &nf.codes[7], 24);
    let opts = FitOptions::default();
    let mut f = Fitter::new(&nf, 1000);
    for n in [50, 1000] {
        let pts = mesh.sample_surface(n, 11);
        let mut steps = Vec::new();
        let r = f.fit_gn_traced(
            &nf,
            &pts,
            &[0.0; CODE_DIM],
            &Similarity::identity(),
            &opts,
            &mut |s| steps.push(*s),
        );
        assert!(r.iterations < opts.max_iterations, "{n} points: {r:?}");
        assert!(r.cost < 0.8 * r.initial_cost, "{n} points: {r:?}");
        // One trace entry per evaluation; accepted costs strictly decrease and end at the
        // result's cost; rejected candidates cost more than the point they started from.
        assert_eq!(steps.len(), r.iterations);
        let mut best = f64::INFINITY;
        for s in &steps {
            if s.accepted {
                assert!(s.cost < best);
                best = s.cost;
            } else {
                assert!(s.cost >= best);
            }
        }
        assert_eq!(best, r.cost);
        let long = f.fit_gn(
            &nf,
            &pts,
            &[0.0; CODE_DIM],
            &Similarity::identity(),
            &FitOptions {
                tolerance: 1e-7,
                max_iterations: 60,
                ..opts
            },
        );
        eprintln!(
            "{n} points: {} evaluations, cost {:.4e} -> {:.4e}; long run {} evaluations, {:.4e}",
            r.iterations, r.initial_cost, r.cost, long.iterations, long.cost
        );
        assert!(
            long.cost > 0.99 * r.cost,
            "{n} points: {} vs {}",
            long.cost,
            r.cost
        );
        // The MAP prior weight also converges before the cap.
        let map = FitOptions {
            map_prior: true,
            ..opts
        };
        let m = f.fit_gn(&nf, &pts, &[0.0; CODE_DIM], &Similarity::identity(), &map);
        assert!(m.iterations < opts.max_iterations, "{n} points, MAP: {m:?}");
    }
}

#[test]
fn map_prior_fit_moves_towards_the_stationary_point_of_the_map_objective() {
    // 50 noisy surface points: the MAP weight (data term over N) is well above the fixed
    // default, and the `map_prior` fit is much nearer a stationary point of the objective
    // with that weight than the fixed-weight fit (the ReLU decoder is piecewise linear, so
    // Gauss-Newton stalls short of an exact zero gradient), with a smaller latent.
    let nf = ShapeModel::load(&ShapeModel::default_nf_path()).expect("shipped NF weights");
    let mesh = nfslam_shape::mesh::decoder_mesh(&nf, &nf.codes[4], 24);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let pts: Vec<[f64; 3]> = mesh
        .sample_surface(50, 2)
        .into_iter()
        .map(|p| {
            let e: [f64; 3] = rv(&mut rng, 0.03);
            [p[0] + e[0], p[1] + e[1], p[2] + e[2]]
        })
        .collect();
    let id = Similarity::identity();
    let opts = FitOptions {
        map_prior: true,
        tolerance: 1e-6,
        max_iterations: 60,
        huber: None,
        ..FitOptions::default()
    };
    let mut f = Fitter::new(&nf, 64);
    let r = f.fit_gn(&nf, &pts, &[0.0; CODE_DIM], &id, &opts);
    let fixed = f.fit_gn(
        &nf,
        &pts,
        &[0.0; CODE_DIM],
        &id,
        &FitOptions {
            map_prior: false,
            ..opts
        },
    );
    let data = |w: &[f64; CODE_DIM], f: &mut Fitter| {
        let o = FitOptions {
            prior_weight: 0.0,
            ..opts
        };
        f.linearise(&nf, &pts, w, &id, &o, false).cost
    };
    let lam = data(&r.latent, &mut f) / pts.len() as f64;
    assert!(
        lam > 3.0 * opts.prior_weight,
        "MAP weight {lam} vs the default {}",
        opts.prior_weight
    );
    let o = FitOptions {
        prior_weight: lam,
        ..opts
    };
    let g = |w: &[f64; CODE_DIM], f: &mut Fitter| {
        let l = f.linearise(&nf, &pts, w, &id, &o, false);
        l.grad[..CODE_DIM].iter().map(|v| v * v).sum::<f64>().sqrt()
    };
    let (g_map, g_fixed, g0) = (
        g(&r.latent, &mut f),
        g(&fixed.latent, &mut f),
        g(&[0.0; CODE_DIM], &mut f),
    );
    eprintln!(
        "lambda {lam:.3e}; gradient norms: start {g0:.3e}, MAP fit {g_map:.3e}, fixed-weight fit {g_fixed:.3e}"
    );
    assert!(g_map < 0.5 * g0, "gradient {g0} -> {g_map}");
    assert!(
        g_map < 0.5 * g_fixed,
        "MAP {g_map} vs fixed-weight fit {g_fixed}"
    );
    assert!(
        r.latent.iter().map(|v| v * v).sum::<f64>()
            < fixed.latent.iter().map(|v| v * v).sum::<f64>()
    );
}
