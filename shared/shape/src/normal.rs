//! Standard normal distribution helpers, in log space where tails matter.

use std::f64::consts::{LN_2, PI, SQRT_2};

/// `0.5 * ln(2 pi)`.
pub const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// log of the standard normal density.
pub fn log_pdf(x: f64) -> f64 {
    -0.5 * x * x - HALF_LN_2PI
}

/// log Phi(x), accurate in the far lower tail (asymptotic series below -30).
pub fn log_cdf(x: f64) -> f64 {
    if x > -30.0 {
        if x > 5.0 {
            // Phi = 1 - tail, log1p for accuracy.
            (-0.5 * libm::erfc(x / SQRT_2)).ln_1p()
        } else {
            (0.5 * libm::erfc(-x / SQRT_2)).ln()
        }
    } else {
        // Mills ratio: Phi(x) = phi(x)/(-x) * (1 - 1/x^2 + 3/x^4 - 15/x^6 + ...).
        let x2 = x * x;
        let series = 1.0 - 1.0 / x2 + 3.0 / (x2 * x2) - 15.0 / (x2 * x2 * x2);
        log_pdf(x) - (-x).ln() + series.ln()
    }
}

/// d/dx log Phi(x) = phi(x)/Phi(x).
pub fn dlog_cdf(x: f64) -> f64 {
    (log_pdf(x) - log_cdf(x)).exp()
}

/// Phi^{-1}(p) given `log_p = ln p` with `p <= 0.5` (lower half), valid for any finite
/// `log_p <= ln 0.5`, even where p itself underflows. Acklam's rational approximation as the
/// start, then Newton steps on `log Phi(x) = log_p`.
pub fn inv_cdf_lower_log(log_p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    let log_p = log_p.min(-LN_2);
    let mut x = if log_p < (0.02425f64).ln() {
        let q = (-2.0 * log_p).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else {
        let q = log_p.exp() - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    };
    for _ in 0..3 {
        let f = log_cdf(x) - log_p;
        let d = dlog_cdf(x);
        if !(d.is_finite() && d > 0.0) {
            break;
        }
        let step = f / d;
        x -= step;
        if step.abs() < 1e-15 * (1.0 + x.abs()) {
            break;
        }
    }
    x
}

/// Phi^{-1} from both tails in log space: `log_lower = ln p`, `log_upper = ln(1 - p)`.
/// Uses whichever tail is smaller for accuracy.
pub fn inv_cdf_log(log_lower: f64, log_upper: f64) -> f64 {
    if log_lower <= log_upper {
        inv_cdf_lower_log(log_lower)
    } else {
        -inv_cdf_lower_log(log_upper)
    }
}

/// Standard normal CDF.
pub fn cdf(x: f64) -> f64 {
    0.5 * libm::erfc(-x / SQRT_2)
}

/// `ln(2 pi)`.
pub fn ln_2pi() -> f64 {
    (2.0 * PI).ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_round_trips_including_far_tails() {
        for &x in &[
            -40.0, -30.5, -29.0, -12.0, -5.0, -2.0, -0.3, 0.0, 0.7, 3.0, 8.0, 20.0,
        ] {
            let lo = log_cdf(x);
            let up = log_cdf(-x);
            let back = inv_cdf_log(lo, up);
            assert!((back - x).abs() < 1e-9 * (1.0 + x.abs()), "{x} -> {back}");
        }
        // Continuity of log_cdf at the switch to the asymptotic series.
        let a = log_cdf(-30.0 + 1e-9);
        let b = log_cdf(-30.0 - 1e-9);
        assert!((a - b).abs() < 1e-6 * a.abs());
        assert!((cdf(1.0) - 0.841_344_746_068_542_9).abs() < 1e-15);
    }
}
