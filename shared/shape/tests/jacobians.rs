//! Finite-difference checks of every analytic derivative of the decoder and the flow.

#![allow(clippy::needless_range_loop)]

use nfslam_shape::decoder::{CODE_DIM, Decoder, DecoderGrads, N_LAYERS, SKIP_LAYER};
use nfslam_shape::flow::{Flow, FlowGrads};
use nfslam_shape::gemm::Backend;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn rand_vec<const N: usize>(rng: &mut ChaCha8Rng, scale: f64) -> [f64; N] {
    let mut v = [0.0; N];
    for x in v.iter_mut() {
        *x = (rng.random::<f64>() * 2.0 - 1.0) * scale;
    }
    v
}

/// An independent per-point reference implementation of F_theta.
fn reference_sdf(d: &Decoder, x: [f64; 3], z: &[f64]) -> f64 {
    let mut input: Vec<f64> = x.to_vec();
    input.extend_from_slice(z);
    let mut h = input.clone();
    for (l, lay) in d.layers.iter().enumerate() {
        let inp: Vec<f64> = if l == SKIP_LAYER {
            h.iter().chain(input.iter()).cloned().collect()
        } else {
            h.clone()
        };
        let mut out = vec![0.0; lay.n_out];
        for j in 0..lay.n_out {
            out[j] = lay.b[j]
                + (0..lay.n_in)
                    .map(|i| lay.w[j * lay.n_in + i] * inp[i])
                    .sum::<f64>();
            if l < N_LAYERS - 1 {
                out[j] = out[j].max(0.0);
            }
        }
        h = out;
    }
    h[0].tanh()
}

fn rel_close(a: &[f64], b: &[f64], tol: f64) -> bool {
    let diff: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt();
    let nb: f64 = b.iter().map(|x| x * x).sum::<f64>().sqrt();
    diff <= tol * nb.max(1e-8)
}

#[test]
fn decoder_forward_matches_reference_and_backends_agree() {
    let mut d = Decoder::new(24, CODE_DIM, 3);
    d.backend = Backend::Native;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for l in &mut d.layers {
        for b in &mut l.b {
            *b = rng.random::<f64>() * 0.2 - 0.1;
        }
    }
    d.refresh();
    let z: [f64; CODE_DIM] = rand_vec(&mut rng, 0.5);
    let pts: Vec<[f64; 3]> = (0..37).map(|_| rand_vec(&mut rng, 1.0)).collect();
    let s = d.sdf(&pts, &z);
    for (p, v) in pts.iter().zip(&s) {
        assert!((reference_sdf(&d, *p, &z) - v).abs() < 1e-13);
    }
    for be in [Backend::Faer, Backend::Simd] {
        let mut f = d.clone();
        f.backend = be;
        let sf = f.sdf(&pts, &z);
        for (a, b) in s.iter().zip(&sf) {
            assert!((a - b).abs() < 1e-12, "{be:?}");
        }
    }
    let f = d.clone();
    assert_eq!(d.n_params(), f.n_params());
}

#[test]
fn decoder_jacobians_match_finite_differences() {
    let mut d = Decoder::new(32, CODE_DIM, 11);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for l in &mut d.layers {
        for b in &mut l.b {
            *b = rng.random::<f64>() * 0.2 - 0.1;
        }
    }
    d.refresh();
    let z: [f64; CODE_DIM] = rand_vec(&mut rng, 0.5);
    let pts: Vec<[f64; 3]> = (0..64).map(|_| rand_vec(&mut rng, 1.0)).collect();
    let mut ws = d.workspace(64);
    d.forward(&pts, &z, &mut ws);
    let ones = vec![1.0; 64];
    let mut jx = vec![[0.0; 3]; 64];
    let mut jz = vec![[0.0; CODE_DIM]; 64];
    d.backward(
        &mut ws,
        &ones,
        Some(&mut jx),
        Some(jz.as_flattened_mut()),
        None,
    );
    let h = 1e-6;
    let mut checked = 0;
    for (i, p) in pts.iter().enumerate() {
        let fd = |dir: &dyn Fn(f64) -> ([f64; 3], [f64; CODE_DIM]), h: f64| {
            let (pp, zp) = dir(h);
            let (pm, zm) = dir(-h);
            (d.sdf(&[pp], &zp)[0] - d.sdf(&[pm], &zm)[0]) / (2.0 * h)
        };
        let mut fdx = [0.0; 3];
        let mut fdx2 = [0.0; 3];
        for k in 0..3 {
            let dir = |e: f64| {
                let mut q = *p;
                q[k] += e;
                (q, z)
            };
            fdx[k] = fd(&dir, h);
            fdx2[k] = fd(&dir, h * 0.5);
        }
        let mut fdz = [0.0; CODE_DIM];
        let mut fdz2 = [0.0; CODE_DIM];
        for k in 0..CODE_DIM {
            let dir = |e: f64| {
                let mut zz = z;
                zz[k] += e;
                (*p, zz)
            };
            fdz[k] = fd(&dir, h);
            fdz2[k] = fd(&dir, h * 0.5);
        }
        // Skip the rare point whose stencil crosses a ReLU kink (the two step sizes disagree).
        if !rel_close(&fdx, &fdx2, 1e-6) || !rel_close(&fdz, &fdz2, 1e-6) {
            continue;
        }
        checked += 1;
        assert!(rel_close(&jx[i], &fdx, 1e-4), "dx {:?} vs {:?}", jx[i], fdx);
        assert!(rel_close(&jz[i], &fdz, 1e-4), "dz {:?} vs {:?}", jz[i], fdz);
    }
    assert!(checked >= 60, "only {checked} points checked");
}

#[test]
fn decoder_parameter_gradients_match_finite_differences() {
    let mut d = Decoder::new(16, CODE_DIM, 5);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for l in &mut d.layers {
        for b in &mut l.b {
            *b = rng.random::<f64>() * 0.2 - 0.1;
        }
    }
    d.refresh();
    let z: [f64; CODE_DIM] = rand_vec(&mut rng, 0.5);
    let pts: Vec<[f64; 3]> = (0..20).map(|_| rand_vec(&mut rng, 1.0)).collect();
    let seed: Vec<f64> = (0..20).map(|_| rng.random::<f64>() - 0.5).collect();
    let loss = |d: &Decoder| -> f64 { d.sdf(&pts, &z).iter().zip(&seed).map(|(s, c)| s * c).sum() };
    let mut ws = d.workspace(20);
    d.forward(&pts, &z, &mut ws);
    let mut g = DecoderGrads::zeros(16, CODE_DIM);
    d.backward(&mut ws, &seed, None, None, Some(&mut g));
    let h = 1e-6;
    let mut checked = 0;
    for l in 0..N_LAYERS {
        let nw = d.layers[l].w.len();
        let nb = d.layers[l].b.len();
        for t in 0..12 {
            let (is_w, idx) = if t < 8 {
                (true, rng.random_range(0..nw))
            } else {
                (false, rng.random_range(0..nb))
            };
            let eval = |e: f64| {
                let mut dd = d.clone();
                if is_w {
                    dd.layers[l].w[idx] += e;
                } else {
                    dd.layers[l].b[idx] += e;
                }
                dd.refresh();
                loss(&dd)
            };
            let fd = (eval(h) - eval(-h)) / (2.0 * h);
            let fd2 = (eval(h / 2.0) - eval(-h / 2.0)) / h;
            if (fd - fd2).abs() > 1e-7 * (1.0 + fd.abs()) {
                continue;
            }
            let an = if is_w {
                g.layers[l].0[idx]
            } else {
                g.layers[l].1[idx]
            };
            assert!(
                (an - fd).abs() <= 1e-4 * fd.abs().max(1e-3),
                "layer {l} {} {idx}: {an} vs {fd}",
                if is_w { "w" } else { "b" }
            );
            checked += 1;
        }
    }
    assert!(checked > 80, "{checked}");
}

fn test_flow() -> Flow {
    // Non-Gaussian, correlated "codes" for the data-dependent init.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let codes: Vec<[f64; CODE_DIM]> = (0..200)
        .map(|_| {
            let mut c: [f64; CODE_DIM] = rand_vec(&mut rng, 1.0);
            c[1] += c[0] * c[0];
            c[3] = c[2].powi(3) * 0.3 + 0.1 * c[3];
            c
        })
        .collect();
    let mut f = Flow::init(&codes, 3, 16, 6, 4);
    // Perturb so the parameters are not at their init symmetry.
    let mut p = f.params();
    for (i, v) in p.iter_mut().enumerate() {
        *v += 0.05 * ((i * 7919 % 13) as f64 / 13.0 - 0.5);
    }
    f.set_params(&p);
    f
}

#[test]
fn flow_round_trips_in_both_directions_including_tails() {
    let f = test_flow();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for scale in [0.5, 2.0, 6.0] {
        for _ in 0..20 {
            let w: [f64; CODE_DIM] = rand_vec(&mut rng, scale);
            let z = f.forward(&w);
            let w2 = f.inverse(&z);
            for k in 0..CODE_DIM {
                assert!(
                    (w[k] - w2[k]).abs() < 1e-8 * (1.0 + w[k].abs()),
                    "{w:?} {w2:?}"
                );
            }
            assert!(z.iter().all(|v| v.is_finite()));
        }
    }
    // Extreme tail: still finite and invertible.
    let mut w = [0.0; CODE_DIM];
    w[0] = 12.0;
    w[5] = -12.0;
    let z = f.forward(&w);
    let w2 = f.inverse(&z);
    assert!(
        (w2[0] - 12.0).abs() < 1e-6 && (w2[5] + 12.0).abs() < 1e-6,
        "{w2:?}"
    );
}

#[test]
fn flow_jacobian_and_log_density_match_finite_differences() {
    let f = test_flow();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    for _ in 0..5 {
        let w: [f64; CODE_DIM] = rand_vec(&mut rng, 1.5);
        let (z, jac) = f.forward_with_jacobian(&w);
        let h = 1e-6;
        for j in 0..CODE_DIM {
            let mut wp = w;
            wp[j] += h;
            let mut wm = w;
            wm[j] -= h;
            let (zp, zm) = (f.forward(&wp), f.forward(&wm));
            let fd: Vec<f64> = (0..CODE_DIM).map(|i| (zp[i] - zm[i]) / (2.0 * h)).collect();
            let an: Vec<f64> = (0..CODE_DIM).map(|i| jac[i][j]).collect();
            assert!(rel_close(&an, &fd, 1e-4), "column {j}: {an:?} vs {fd:?}");
        }
        // log p(z) = log N(w) - log|det dz/dw|.
        let det = determinant(jac);
        let lp_w: f64 = w
            .iter()
            .map(|v| -0.5 * v * v - 0.918_938_533_204_672_8)
            .sum();
        let lp = f.log_density(&z);
        assert!(
            (lp - (lp_w - det.abs().ln())).abs() < 1e-6 * lp.abs().max(1.0),
            "{lp}"
        );
    }
}

fn determinant(mut a: [[f64; CODE_DIM]; CODE_DIM]) -> f64 {
    let n = CODE_DIM;
    let mut det = 1.0;
    for c in 0..n {
        let p = (c..n)
            .max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))
            .unwrap();
        if p != c {
            a.swap(p, c);
            det = -det;
        }
        det *= a[c][c];
        for r in c + 1..n {
            let f = a[r][c] / a[c][c];
            for k in c..n {
                a[r][k] -= f * a[c][k];
            }
        }
    }
    det
}

#[test]
fn flow_nll_gradient_matches_finite_differences() {
    let f = test_flow();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let z: [f64; CODE_DIM] = rand_vec(&mut rng, 1.0);
    let mut g = FlowGrads::zeros(&f);
    let nll = f.nll_and_grad(&z, &mut g);
    assert!((nll + f.log_density(&z)).abs() < 1e-9);
    let flat = g.flat();
    let p0 = f.params();
    let h = 1e-6;
    let mut checked = 0;
    for idx in (0..p0.len()).step_by(7) {
        let eval = |e: f64| {
            let mut ff = f.clone();
            let mut p = p0.clone();
            p[idx] += e;
            ff.set_params(&p);
            -ff.log_density(&z)
        };
        let fd = (eval(h) - eval(-h)) / (2.0 * h);
        assert!(
            (flat[idx] - fd).abs() <= 1e-4 * fd.abs().max(1e-2),
            "param {idx}: {} vs {fd}",
            flat[idx]
        );
        checked += 1;
    }
    assert!(checked > 100);
}

#[test]
fn flow_inversion_round_trips_to_1e10_in_few_newton_steps() {
    // The shipped model (narrow trained bandwidths) and the synthetic test flow.
    let nf = nfslam_shape::ShapeModel::load(&nfslam_shape::ShapeModel::default_nf_path())
        .expect("shipped NF weights");
    let shipped = nf.flow.clone().expect("flow");
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for f in [test_flow(), shipped] {
        let mut total = nfslam_shape::flow::InversionStats::default();
        for scale in [0.3, 1.0, 2.0, 4.0] {
            for _ in 0..25 {
                let w: [f64; CODE_DIM] = rand_vec(&mut rng, scale);
                let (z, st) = f.forward_counted(&w);
                let w2 = f.inverse(&z);
                for k in 0..CODE_DIM {
                    assert!(
                        (w[k] - w2[k]).abs() < 1e-10 * (1.0 + w[k].abs()),
                        "w {w:?} -> {w2:?}"
                    );
                }
                // And z -> w -> z.
                let z2 = f.forward(&w2);
                for k in 0..CODE_DIM {
                    assert!((z[k] - z2[k]).abs() < 1e-10 * (1.0 + z[k].abs()));
                }
                total.inversions += st.inversions;
                total.evaluations += st.evaluations;
                total.max_evaluations = total.max_evaluations.max(st.max_evaluations);
                total.bisections += st.bisections;
            }
        }
        let mean = total.evaluations as f64 / total.inversions as f64;
        // Newton converges quadratically from the mean kernel quantile: a handful of CDF
        // evaluations per dimension on average, never the iteration cap.
        assert!(mean < 8.0, "{total:?}: {mean} evaluations per inversion");
        assert!(total.max_evaluations < 40, "{total:?}");
    }
}

/// The f32 forward pass of the shipped NF decoder (the coarse ray sampling's) agrees with the
/// f64 pass to 1e-5 at points in the unit ball, near and away from the surface.
#[test]
fn f32_forward_agrees_with_f64() {
    let model = nfslam_shape::ShapeModel::load(&nfslam_shape::ShapeModel::default_nf_path())
        .expect("shipped NF weights");
    let d = &model.decoder;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let pts: Vec<[f64; 3]> = (0..777).map(|_| rand_vec::<3>(&mut rng, 0.57)).collect();
    let z = &model.codes[2];
    let mut ws = d.workspace(pts.len());
    d.forward(&pts, z, &mut ws);
    let mut ws32 = d.workspace_f32(pts.len());
    d.forward_f32(&pts, z, &mut ws32);
    let worst = ws
        .sdf()
        .iter()
        .zip(ws32.sdf())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-5, "f32 differs by {worst}");
    assert!(ws.sdf().iter().any(|&s| s < 0.0) && ws.sdf().iter().any(|&s| s > 0.0));
}
