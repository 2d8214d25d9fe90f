//! `fit_object`: a vehicle's surface points in a world frame with a perturbed initial pose
//! are fitted back (pose and shape against the procedural ground truth), the pose information
//! equals the Gauss-Newton Hessian built from finite-difference Jacobians in the documented
//! world-left tangent, and bad input is skipped with reasons or rejected, never a panic.

#![allow(clippy::needless_range_loop)]

use nfslam_shape::object::{Box2, Camera, Config, FitStatus, Mask, ObjectFitOptions, View};
use nfslam_shape::objective::Kernel;
use nfslam_shape::solve::Solver;
use nfslam_shape::{ObjectProblem, ShapeModel, Similarity, fit_object};
use nfslam_sim::vehicle::{Split, Vehicle, VehicleParams, split_seeds};

fn nf() -> ShapeModel {
    ShapeModel::load(&ShapeModel::default_nf_path()).expect("shipped NF weights")
}

/// A held-out vehicle placed in the world: its T_world_object (normalised frame) and 800
/// surface points in the world.
fn world_vehicle(i: usize) -> (Vehicle, Similarity, Vec<[f64; 3]>) {
    let v = Vehicle::new(VehicleParams::sample(split_seeds(Split::Test, i + 1)[i]));
    let norm = v.normalization();
    let yaw = 0.4 + i as f64;
    let t_wo = Similarity::identity()
        .retract(&[0.0, 0.0, 0.0, 0.0, yaw, 0.0, norm.scale.ln()])
        .retract(&[3.0, 1.2, 15.0, 0.0, 0.0, 0.0, 0.0]);
    let pts = v
        .surface_points(800, 5)
        .iter()
        .map(|p| t_wo.apply(norm.to_normalized(*p)))
        .collect();
    (v, t_wo, pts)
}

/// `t` moved by `dt` (metres), turned by `yaw` about the vertical through its centre and
/// scaled by `e^ds`.
fn perturbed(t: &Similarity, dt: [f64; 3], yaw: f64, ds: f64) -> Similarity {
    let turn = Similarity::identity().retract(&[0.0, 0.0, 0.0, 0.0, yaw, 0.0, ds]);
    Similarity {
        scale: t.scale * ds.exp(),
        rotation: turn.compose(t).rotation,
        translation: [
            t.translation[0] + dt[0],
            t.translation[1] + dt[1],
            t.translation[2] + dt[2],
        ],
    }
}

fn camera() -> Camera {
    Camera {
        fx: 718.856,
        fy: 718.856,
        cx: 607.19,
        cy: 185.22,
        width: 1241,
        height: 376,
    }
}

fn view(frame_id: u64, bbox: Box2, mask: Option<Mask>) -> View {
    View {
        frame_id,
        t_world_camera: Similarity::identity(),
        camera: camera(),
        bbox,
        mask,
        occluded: None,
        depths: Vec::new(),
    }
}

#[test]
fn surface_fit_recovers_the_pose_and_reports_consistent_costs() {
    let model = nf();
    let (_, t_wo, pts) = world_vehicle(1);
    // Initial pose off by 0.33 m, 6 degrees of yaw about the object's centre and 8 % of
    // scale.
    let init = perturbed(&t_wo, [0.25, -0.1, 0.2], 0.1, 0.08);
    let problem = ObjectProblem {
        points: pts.clone(),
        t_world_object: init,
        ..Default::default()
    };
    let opts = ObjectFitOptions::for_config(Config::Surface);
    let fit = fit_object(&model, &problem, &opts).expect("valid input");
    assert!(
        matches!(fit.status, FitStatus::Converged | FitStatus::MaxIterations),
        "{fit:?}"
    );
    assert!(fit.final_cost < 0.2 * fit.initial_cost, "{fit:?}");
    let c = &fit.costs;
    assert!((c.surface + c.mask + c.depth + c.prior - fit.final_cost).abs() < 1e-12);
    let err = |a: &Similarity, b: &Similarity| {
        let d: f64 = (0..3)
            .map(|k| (a.translation[k] - b.translation[k]).powi(2))
            .sum();
        (d.sqrt(), (a.scale / b.scale).ln().abs())
    };
    let (dt0, ds0) = err(&init, &t_wo);
    let (dt, ds) = err(&fit.t_world_object, &t_wo);
    assert!(dt < 0.3 * dt0 && ds < 0.5 * ds0, "{dt0} {ds0} -> {dt} {ds}");
    assert_eq!(fit.latent.len(), 16);
    assert_eq!(fit.code, model.latent_to_code(&fit.latent));
    // Deterministic.
    assert_eq!(fit, fit_object(&model, &problem, &opts).unwrap());
    // The iteration budget overrides the solver's count: 3 evaluations stop early, short of
    // the full fit's cost.
    assert!(fit.iterations > 3, "{fit:?}");
    let short_opts = ObjectFitOptions {
        max_iterations: 3,
        ..opts
    };
    let short = fit_object(&model, &problem, &short_opts).unwrap();
    assert_eq!(short.iterations, 3, "{short:?}");
    assert_eq!(short.status, FitStatus::MaxIterations);
    assert!(short.final_cost > fit.final_cost, "{short:?}");
}

#[test]
fn information_is_the_gauss_newton_hessian_in_the_world_left_tangent() {
    // Least squares (no Huber), fixed prior weight: E = 1/N sum F(T^-1 x_k, z(w))^2 + l |w|^2.
    let model = nf();
    let (_, t_wo, pts) = world_vehicle(2);
    let pts: Vec<[f64; 3]> = pts.into_iter().take(120).collect();
    let init = perturbed(&t_wo, [0.05, 0.02, -0.03], 0.03, 0.02);
    let mut opts = ObjectFitOptions::for_config(Config::Surface);
    opts.objective.surface.kernel = Kernel::Squared;
    opts.solver = Solver::LevenbergMarquardt {
        max_evaluations: 3,
        tolerance: 1e-12,
        initial_damping: 1e-3,
    };
    let problem = ObjectProblem {
        points: pts.clone(),
        t_world_object: init,
        ..Default::default()
    };
    let fit = fit_object(&model, &problem, &opts).unwrap();
    let w: [f64; 16] = fit.latent.as_slice().try_into().unwrap();
    let t = fit.t_world_object;
    let flow = model.flow.as_ref().unwrap();
    // Residuals at (w + dw, Exp(delta) T).
    let residuals = |dl: &[f64; 23]| -> Vec<f64> {
        let mut ww = w;
        for k in 0..16 {
            ww[k] += dl[k];
        }
        let tt = Similarity::identity().retract(&dl[16..]).compose(&t);
        let inv = tt.inverse();
        let q: Vec<[f64; 3]> = pts.iter().map(|p| inv.apply(*p)).collect();
        model.decoder.sdf(&q, &flow.forward(&ww))
    };
    let n = pts.len();
    let h = 1e-6;
    let mut jac = vec![[0.0; 23]; n];
    for a in 0..23 {
        let mut e = [0.0; 23];
        e[a] = h;
        let rp = residuals(&e);
        e[a] = -h;
        let rm = residuals(&e);
        for k in 0..n {
            jac[k][a] = (rp[k] - rm[k]) / (2.0 * h);
        }
    }
    // Full GN Hessian of E: 2/N J^T J + 2 lambda on the latent block.
    let mut hm = [[0.0; 23]; 23];
    for a in 0..23 {
        for b in 0..23 {
            hm[a][b] = 2.0 / n as f64 * (0..n).map(|k| jac[k][a] * jac[k][b]).sum::<f64>();
        }
    }
    for a in 0..16 {
        hm[a][a] += 2.0 * opts.objective.prior;
    }
    // Schur complement onto the pose (Gauss-Jordan on the 16x16 block).
    let mut m = [[0.0; 23]; 16];
    for i in 0..16 {
        for j in 0..16 {
            m[i][j] = hm[i][j];
        }
        for j in 0..7 {
            m[i][16 + j] = hm[i][16 + j];
        }
    }
    for c in 0..16 {
        let p = m[c][c];
        for j in 0..23 {
            m[c][j] /= p;
        }
        for r in 0..16 {
            if r != c {
                let f = m[r][c];
                for j in 0..23 {
                    m[r][j] -= f * m[c][j];
                }
            }
        }
    }
    let mut worst = 0.0f64;
    let scale = (0..7)
        .map(|a| fit.information[a][a].abs())
        .fold(0.0, f64::max);
    for a in 0..7 {
        for b in 0..7 {
            let s: f64 = (0..16).map(|i| hm[16 + a][i] * m[i][16 + b]).sum();
            let want = hm[16 + a][16 + b] - s;
            worst = worst.max((fit.information[a][b] - want).abs() / scale);
        }
    }
    assert!(
        worst < 1e-4,
        "relative error {worst}\n{:?}",
        fit.information
    );
}

#[test]
fn bad_input_is_skipped_with_reasons_or_rejected_without_panic() {
    let model = nf();
    let (_, t_wo, pts) = world_vehicle(0);
    let good_box = Box2 {
        x_min: 500.0,
        y_min: 120.0,
        x_max: 700.0,
        y_max: 250.0,
    };
    let empty_mask = Mask::from_fn(500, 120, 201, 131, |_, _| false);
    let full_mask = Mask::from_fn(500, 120, 201, 131, |_, _| true);
    let outside = Box2 {
        x_min: 2000.0,
        y_min: 10.0,
        x_max: 2100.0,
        y_max: 50.0,
    };
    let mut behind = view(3, good_box, Some(full_mask.clone()));
    // A camera looking away from the object: 180 degrees about y.
    behind.t_world_camera =
        Similarity::identity().retract(&[0.0, 0.0, 0.0, 0.0, std::f64::consts::PI, 0.0, 0.0]);
    let mut torn = full_mask.clone();
    torn.data.truncate(10);
    let mut nan_cam = view(6, good_box, None);
    nan_cam.camera.fx = f64::NAN;
    let views = vec![
        view(1, good_box, Some(empty_mask)),
        view(2, outside, Some(full_mask.clone())),
        behind,
        view(4, good_box, Some(full_mask.clone())),
        view(5, good_box, Some(torn)),
        nan_cam,
    ];
    let mut pts_some_nan = pts.clone();
    pts_some_nan[3] = [f64::NAN, 0.0, 1.0];
    pts_some_nan[7][2] = f64::INFINITY;
    let problem = ObjectProblem {
        points: pts_some_nan,
        views,
        t_world_object: t_wo,
        ..Default::default()
    };
    for config in Config::ALL {
        let opts = ObjectFitOptions::for_config(config);
        let r = fit_object(&model, &problem, &opts);
        if config == Config::Dsp {
            // No lidar points given.
            assert!(r.unwrap_err().what.contains("lidar"));
            continue;
        }
        let fit = r.expect("usable points");
        assert_eq!(fit.dropped_points, 2);
        let reasons: Vec<(u64, &str)> = fit
            .skipped_views
            .iter()
            .map(|s| (s.frame_id, s.reason.as_str()))
            .collect();
        assert_eq!(reasons.len(), 5, "{reasons:?}");
        assert!(reasons[0] == (1, "empty mask"), "{reasons:?}");
        assert!(reasons[1].0 == 2 && reasons[1].1.contains("outside the"));
        assert!(reasons[2].0 == 3 && reasons[2].1.contains("behind the camera"));
        assert!(reasons[3].0 == 5 && reasons[3].1.contains("mask has 10 pixels"));
        assert!(reasons[4].0 == 6 && reasons[4].1.contains("calibration"));
        assert!(fit.final_cost.is_finite());
    }
    // All-NaN input is an error result.
    let all_nan = ObjectProblem {
        points: vec![[f64::NAN; 3]; 50],
        lidar_points: vec![[f64::NAN; 3]; 5],
        t_world_object: t_wo,
        ..Default::default()
    };
    for config in Config::ALL {
        let e = fit_object(&model, &all_nan, &ObjectFitOptions::for_config(config));
        assert!(e.is_err(), "{config}: {e:?}");
    }
    let mut nan_pose = all_nan.clone();
    nan_pose.points = pts.clone();
    nan_pose.t_world_object.translation[1] = f64::NAN;
    let e = fit_object(&model, &nan_pose, &ObjectFitOptions::default()).unwrap_err();
    assert!(e.what.contains("T_world_object"), "{e}");
    let mut short_code = nan_pose.clone();
    short_code.t_world_object = t_wo;
    short_code.init_latent = Some(vec![0.0; 3]);
    let e = fit_object(&model, &short_code, &ObjectFitOptions::default()).unwrap_err();
    assert!(e.what.contains("3 values"), "{e}");
    // Names round-trip.
    for c in Config::ALL {
        assert_eq!(c.name().parse::<Config>(), Ok(c));
    }
    assert!(
        "dsp_stereo"
            .parse::<Config>()
            .unwrap_err()
            .contains("dsp-stereo")
    );
}

/// The coarse-to-fine warm-up of `nf` (a fit on every 4th ray first, then on every ray):
/// on a rendered Q = 3 scene of the views bench it ends at the cost of the fit on every ray
/// from the start (within 5 %), with fewer decoder rows, deterministically and within
/// the job's evaluation budget.
#[test]
fn ray_warmup_reaches_the_same_cost_with_less_decoder_work() {
    use nfslam_shape::ObjectFitter;
    use nfslam_shape::bench_views::{ViewsBenchConfig, scene};
    let model = nf();
    let seed = split_seeds(Split::Val, 2)[1];
    let sc = scene(seed, 3, &ViewsBenchConfig::default());
    let problem = ObjectProblem {
        points: sc.points.iter().flatten().copied().collect(),
        views: sc.views.clone(),
        t_world_object: sc.init,
        seed,
        ..Default::default()
    };
    let on = ObjectFitOptions::for_config(Config::Nf);
    assert!(on.warmup_ray_stride >= 2);
    let off = ObjectFitOptions {
        warmup_ray_stride: 0,
        ..on
    };
    let mut fitter = ObjectFitter::new(&model, 600);
    let warm = fitter.fit(&model, &problem, &on).expect("valid");
    let warm_work = fitter.work();
    let cold = fitter.fit(&model, &problem, &off).expect("valid");
    let cold_work = fitter.work();
    assert!(warm.rays >= 400, "{} rays", warm.rays);
    assert_eq!(warm.status, FitStatus::Converged, "{warm:?}");
    assert!(warm.iterations <= 20, "{warm:?}");
    assert!(
        warm.final_cost <= 1.05 * cold.final_cost,
        "{} vs {}",
        warm.final_cost,
        cold.final_cost
    );
    let rows = |w: (usize, usize)| (w.0 + w.1) as f64;
    assert!(
        rows(warm_work) < 0.9 * rows(cold_work),
        "{warm_work:?} vs {cold_work:?}"
    );
    assert_eq!(warm, fitter.fit(&model, &problem, &on).expect("valid"));
    // The budget covers both stages.
    let short = ObjectFitOptions {
        max_iterations: 6,
        ..on
    };
    let s = fitter.fit(&model, &problem, &short).expect("valid");
    assert!(s.iterations <= 6, "{s:?}");
}
