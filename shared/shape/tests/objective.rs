//! The multi-frame objective: finite-difference checks of the mask and depth Jacobians with
//! respect to w (NF, through G_phi), z (the 16-d and the 64-d DeepSDF) and the 7-DoF pose,
//! the Gauss-Newton Hessian of single residuals, and the sampling modes against each other.

#![allow(clippy::needless_range_loop)]

use nfslam_shape::objective::{Kernel, Linearisation, Objective, ObjectiveOptions, Sampling, Term};
use nfslam_shape::rays::{Ray, ViewSampling};
use nfslam_shape::{ShapeModel, Similarity};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn models() -> Vec<ShapeModel> {
    vec![
        ShapeModel::load(&ShapeModel::default_nf_path()).expect("shipped NF weights"),
        ShapeModel::load(&ShapeModel::default_deepsdf_path()).expect("shipped DeepSDF"),
        ShapeModel::load(&ShapeModel::default_deepsdf64_path()).expect("shipped 64-d DeepSDF"),
    ]
}

/// `T_object_world` of an object 12 m in front of a camera at the origin (scale 2.6 m).
fn pose() -> Similarity {
    Similarity::identity()
        .retract(&[0.0, 0.0, 0.0, 0.05, 0.6, -0.03, 2.6f64.ln()])
        .retract(&[1.0, 0.9, 12.0, 0.0, 0.0, 0.0, 0.0])
        .inverse()
}

/// Rays through a grid of pixels covering the object (camera at the origin, KITTI intrinsics),
/// labelled at random, and depth rays with a target near the object; surface points from the
/// object's mesh.
fn setup(model: &ShapeModel, latent: &[f64]) -> (Vec<Ray>, ViewSampling, Vec<[f64; 3]>) {
    let (fx, cx, cy) = (718.856, 607.19, 185.22);
    let t_wo = pose().inverse();
    let c = t_wo.translation;
    let (u0, v0) = (fx * c[0] / c[2] + cx, fx * c[1] / c[2] + cy);
    let rad = fx * 2.6 / c[2];
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut rays = Vec::new();
    for j in 0..14 {
        for i in 0..20 {
            let u = u0 - 0.8 * rad + 1.6 * rad * i as f64 / 19.0 + rng.random::<f64>();
            let v = v0 - 0.5 * rad + 1.0 * rad * j as f64 / 13.0 + rng.random::<f64>();
            let dir = [(u - cx) / fx, (v - cy) / fx, 1.0];
            let depth_ray = (i + j) % 3 == 0;
            rays.push(Ray {
                view: 0,
                origin: [0.0; 3],
                dir,
                pixel: [u, v],
                outside_mask: if depth_ray {
                    None
                } else {
                    Some(rng.random::<f64>() < 0.4)
                },
                depth: depth_ray.then(|| c[2] - 1.0 + 2.0 * rng.random::<f64>()),
            });
        }
    }
    let vs = ViewSampling {
        d_min: c[2] - 2.6,
        d_step: 5.2 / 49.0,
        d_far: 1.1 * (c[2] + 2.6),
    };
    let z = model.latent_to_code(latent);
    let mesh = nfslam_shape::mesh::decoder_mesh(model, &z, 24);
    let pts = mesh
        .sample_surface(60, 2)
        .iter()
        .map(|q| t_wo.apply(*q))
        .collect();
    (rays, vs, pts)
}

fn opts(mask: f64, depth: f64, surface: f64, sampling: Sampling) -> ObjectiveOptions {
    ObjectiveOptions {
        surface: Term {
            weight: surface,
            kernel: Kernel::Squared,
        },
        mask: Term {
            weight: mask,
            kernel: Kernel::Squared,
        },
        depth: Term {
            weight: depth,
            kernel: Kernel::Squared,
        },
        prior: 1e-3,
        prior_raw: false,
        rotation: 0.0,
        // A wide band: many samples of every ray carry gradient.
        sigma: 0.08,
        sampling,
        lipschitz: 1.0,
        optimise_pose: true,
    }
}

/// Robust kernels (Cauchy on the surface as `nf`, Huber on the depths) with scales the
/// test's residuals exceed.
fn robust(mut o: ObjectiveOptions) -> ObjectiveOptions {
    o.surface.kernel = Kernel::Cauchy(0.005);
    o.depth.kernel = Kernel::Huber(0.05);
    o
}

/// A latent near a training shape (w for NF, z for DeepSDF).
fn latent(model: &ShapeModel) -> Vec<f64> {
    let c = &model.codes[3];
    match &model.flow {
        Some(f) => f.inverse(c.as_slice().try_into().unwrap()).to_vec(),
        None => c.clone(),
    }
}

fn cost_at(m: &ShapeModel, obj: &mut Objective, l0: &[f64], p0: &Similarity, dl: &[f64]) -> f64 {
    let d = l0.len();
    let l: Vec<f64> = (0..d).map(|k| l0[k] + dl[k]).collect();
    obj.evaluate(m, &l, &p0.retract(&dl[d..]))
}

#[test]
fn mask_and_depth_gradients_match_finite_differences_for_code_and_pose() {
    for model in models() {
        let l0 = latent(&model);
        let d = l0.len();
        let (rays, vs, pts) = setup(&model, &l0);
        // Every third point 0.1 m off the surface: outliers for the robust kernels.
        let off: Vec<[f64; 3]> = pts
            .iter()
            .enumerate()
            .map(|(k, p)| {
                if k % 3 == 0 {
                    [p[0], p[1] - 0.1, p[2] + 0.05]
                } else {
                    *p
                }
            })
            .collect();
        let p0 = pose();
        for (name, o, pts) in [
            ("mask", opts(1.0, 0.0, 0.0, Sampling::All), &pts),
            ("depth", opts(0.0, 1.0, 0.0, Sampling::All), &pts),
            ("all terms", opts(0.5, 0.3, 1.0, Sampling::All), &pts),
            (
                "all terms, robust kernels, outliers",
                robust(opts(0.5, 0.3, 1.0, Sampling::All)),
                &off,
            ),
        ] {
            let mut obj = Objective::new(&model, o);
            obj.set_data(pts, &rays, &[vs], 50, [0.0, 1.0, 0.0]);
            let np = obj.n_params();
            assert_eq!(np, d + 7);
            obj.evaluate(&model, &l0, &p0);
            let c = obj.costs();
            assert!(c.mask + c.depth > 0.0, "{name}: no ray residual {c:?}");
            let mut lin = Linearisation::zeros(np);
            obj.linearise(&model, &mut lin, true);
            // Scale of the steps: latent units differ (w ~ 1, z ~ 0.02).
            let hl = if model.flow.is_some() { 1e-6 } else { 2e-8 };
            let mut fd = vec![0.0; np];
            for a in 0..np {
                let h = if a < d { hl } else { 1e-7 };
                let mut e = vec![0.0; np];
                e[a] = h;
                let cp = cost_at(&model, &mut obj, &l0, &p0, &e);
                e[a] = -h;
                let cm = cost_at(&model, &mut obj, &l0, &p0, &e);
                fd[a] = (cp - cm) / (2.0 * h) / 2.0;
            }
            let kind = if model.flow.is_some() { "w" } else { "z" };
            for (block, range) in [(kind, 0..d), ("pose", d..np)] {
                let diff: f64 = range
                    .clone()
                    .map(|a| (lin.grad[a] - fd[a]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                let norm: f64 = range.clone().map(|a| fd[a] * fd[a]).sum::<f64>().sqrt();
                assert!(norm > 0.0, "{name} {block}: zero gradient");
                assert!(
                    diff <= 1e-4 * norm,
                    "{name} {block}: relative error {} (analytic {:?} fd {:?})",
                    diff / norm,
                    &lin.grad[range.clone()],
                    &fd[range]
                );
            }
        }
    }
}

#[test]
fn single_ray_hessian_is_the_outer_product_of_its_jacobian() {
    // One residual r with weight w: g = w r J, H = w J J^T, so H = g g^T / E.
    for model in models() {
        let l0 = latent(&model);
        let (rays, vs, _) = setup(&model, &l0);
        let p0 = pose();
        let mut checked = 0;
        for ray in rays.iter() {
            for (m, dw) in [(1.0, 0.0), (0.0, 1.0)] {
                if (dw > 0.0) != (ray.depth.is_some() || ray.outside_mask == Some(true)) {
                    continue;
                }
                if m > 0.0 && ray.outside_mask.is_none() {
                    continue;
                }
                let mut o = opts(m, dw, 0.0, Sampling::Band);
                o.prior = 0.0;
                let mut obj = Objective::new(&model, o);
                obj.set_data(&[], std::slice::from_ref(ray), &[vs], 50, [0.0, 1.0, 0.0]);
                let e = obj.evaluate(&model, &l0, &p0);
                let np = obj.n_params();
                let mut lin = Linearisation::zeros(np);
                obj.linearise(&model, &mut lin, true);
                let gmax = lin.grad.iter().fold(0.0f64, |a, v| a.max(v.abs()));
                if e < 1e-10 || gmax == 0.0 {
                    continue;
                }
                checked += 1;
                for a in 0..np {
                    for b in 0..np {
                        let want = lin.grad[a] * lin.grad[b] / e;
                        let got = lin.hess[a * np + b];
                        assert!(
                            (got - want).abs() <= 1e-9 * (want.abs() + gmax * gmax / e),
                            "H[{a}][{b}] {got} vs {want}"
                        );
                    }
                }
            }
        }
        assert!(checked > 20, "only {checked} residuals had a gradient");
    }
}

#[test]
fn band_and_coarse_sampling_agree_with_every_sample() {
    for model in models() {
        let l0 = latent(&model);
        let (rays, vs, pts) = setup(&model, &l0);
        let p0 = pose();
        let run = |s: Sampling| {
            let mut o = opts(0.5, 0.3, 1.0, s);
            o.sigma = 0.03;
            let mut obj = Objective::new(&model, o);
            obj.set_data(&pts, &rays, &[vs], 50, [0.0, 1.0, 0.0]);
            let e = obj.evaluate(&model, &l0, &p0);
            let mut lin = Linearisation::zeros(obj.n_params());
            obj.linearise(&model, &mut lin, true);
            let (rows, jac) = obj.work();
            (e, lin, rows, jac)
        };
        let (e_all, l_all, rows_all, jac_all) = run(Sampling::All);
        let (e_band, l_band, rows_band, jac_band) = run(Sampling::Band);
        let (e_c, l_c, rows_c, jac_c) = run(Sampling::Coarse { stride: 2 });
        // Band: the same objective and derivatives, fewer Jacobian rows.
        assert_eq!(e_all, e_band);
        assert_eq!(rows_all, rows_band);
        assert!(jac_band < jac_all, "{jac_band} vs {jac_all}");
        for a in 0..l_all.np {
            assert!((l_all.grad[a] - l_band.grad[a]).abs() <= 1e-12 * (1.0 + l_all.grad[a].abs()));
        }
        // Coarse: fewer decoder rows; the objective and gradient agree closely.
        assert!(rows_c < rows_all, "{rows_c} vs {rows_all}");
        assert!(jac_c <= jac_band);
        assert!((e_c - e_all).abs() <= 1e-3 * e_all, "{e_c} vs {e_all}");
        let gn: f64 = l_all.grad.iter().map(|v| v * v).sum::<f64>().sqrt();
        let gd: f64 = l_all
            .grad
            .iter()
            .zip(&l_c.grad)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(gd <= 1e-2 * gn, "gradient differs by {}", gd / gn);
    }
}
