//! Differentiable rendering of one ray (paper IV-B, "Foreground mask constraint" and "Depth
//! constraint"): from the SDF values `s_1..s_N` of the ray's samples, front to back, the
//! escape probability and the rendered depth, with their derivatives with respect to every
//! `s_i`.
//!
//! * Empty probability `e_i = 0` for `s_i < -sigma`, `1/2 + s_i / (2 sigma)` for
//!   `|s_i| <= sigma`, `1` for `s_i > sigma` ([`empty_probability`]).
//! * Termination `p(t_r = i) = (1 - e_i) prod_{j<i} e_j` for `i <= N`, and the escape event
//!   `p(t_r = N + 1) = prod_{j<=N} e_j`.
//! * Mask cost `sum_i p(t_r = i) psi_r(i)` with `psi_r(i) = m_r` for `i <= N` and `1 - m_r`
//!   for `N + 1`: the escape probability for a ray inside the mask (`m_r = 0`), one minus it
//!   for a ray outside the mask inside the box (`m_r = 1`).
//! * Rendered depth `sum_{i<=N+1} p(t_r = i) d_i` with `d_{N+1}` the escape depth.
//!
//! With `T_k = prod_{j<k} e_j` (transmittance before sample k), `U_k = prod_{j>=k} e_j` and
//! the expected depth of a ray that reached sample k, `A_k = (1 - e_k) d_k + e_k A_{k+1}`
//! (`A_{N+1} = d_{N+1}`): `d escape / d e_k = T_k U_{k+1}` and `d depth / d e_k =
//! T_k (A_{k+1} - d_k)`, both exact without divisions (so a sample with `e = 0` is handled).
//! Behind the first sample with `e = 0` everything has zero derivative: only samples in the
//! band `|s| < sigma` in front of it matter.

/// `(e, de/ds)` of a sample with SDF value `s` (see the module docs).
#[inline]
pub fn empty_probability(s: f64, sigma: f64) -> (f64, f64) {
    if s < -sigma {
        (0.0, 0.0)
    } else if s > sigma {
        (1.0, 0.0)
    } else {
        (0.5 + s / (2.0 * sigma), 1.0 / (2.0 * sigma))
    }
}

/// Renders one ray from its samples' empty probabilities `e` (front to back), the samples'
/// depths `d` and the escape depth `d_far`. Returns `(escape probability, rendered depth)`
/// and writes `d escape / d e_k` into `d_escape` and `d depth / d e_k` into `d_depth`
/// (slices of `e.len()`).
pub fn render_ray(
    e: &[f64],
    d: &[f64],
    d_far: f64,
    d_escape: &mut [f64],
    d_depth: &mut [f64],
) -> (f64, f64) {
    let n = e.len();
    // Backward: U_{k+1} into d_escape[k], A_{k+1} into d_depth[k].
    let mut u = 1.0;
    let mut a = d_far;
    for k in (0..n).rev() {
        d_escape[k] = u;
        d_depth[k] = a;
        u *= e[k];
        a = (1.0 - e[k]) * d[k] + e[k] * a;
    }
    // Forward: multiply by T_k.
    let mut t = 1.0;
    for k in 0..n {
        d_escape[k] *= t;
        d_depth[k] = t * (d_depth[k] - d[k]);
        t *= e[k];
        if t == 0.0 {
            for j in k + 1..n {
                d_escape[j] = 0.0;
                d_depth[j] = 0.0;
            }
            break;
        }
    }
    (u, a)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct evaluation of the paper's sums.
    fn direct(e: &[f64], d: &[f64], d_far: f64) -> (f64, f64) {
        let n = e.len();
        let mut depth = 0.0;
        for i in 0..n {
            let p = (1.0 - e[i]) * e[..i].iter().product::<f64>();
            depth += p * d[i];
        }
        let escape: f64 = e.iter().product();
        (escape, depth + escape * d_far)
    }

    #[test]
    fn matches_the_sums_and_their_derivatives() {
        let e = [1.0, 0.9, 0.6, 0.35, 1.0, 0.0, 0.5, 0.2];
        let d: Vec<f64> = (0..8).map(|i| 10.0 + 0.2 * i as f64).collect();
        let (mut de, mut dd) = ([0.0; 8], [0.0; 8]);
        let (esc, depth) = render_ray(&e, &d, 13.0, &mut de, &mut dd);
        let (esc0, depth0) = direct(&e, &d, 13.0);
        assert!((esc - esc0).abs() < 1e-15 && (depth - depth0).abs() < 1e-12);
        // The sums are multilinear in e: central differences are exact up to round-off.
        let h = 1e-4;
        for k in 0..8 {
            let (mut ep, mut em) = (e, e);
            ep[k] += h;
            em[k] -= h;
            let (p, m) = (direct(&ep, &d, 13.0), direct(&em, &d, 13.0));
            assert!(((p.0 - m.0) / (2.0 * h) - de[k]).abs() < 1e-9, "escape {k}");
            assert!(((p.1 - m.1) / (2.0 * h) - dd[k]).abs() < 1e-8, "depth {k}");
        }
        // Behind the occluding sample (e = 0 at index 5) nothing matters.
        assert!(de[6] == 0.0 && dd[7] == 0.0);
        // An empty ray escapes at the escape depth.
        let (esc, depth) = render_ray(&[1.0; 4], &d[..4], 13.0, &mut de, &mut dd);
        assert!(esc == 1.0 && depth == 13.0);
    }

    #[test]
    fn empty_probability_is_the_paper_piecewise_linear_map() {
        assert_eq!(empty_probability(-0.2, 0.1), (0.0, 0.0));
        assert_eq!(empty_probability(0.2, 0.1), (1.0, 0.0));
        let (e, de) = empty_probability(0.05, 0.1);
        assert!((e - 0.75).abs() < 1e-15 && (de - 5.0).abs() < 1e-15);
    }
}
