//! Similarity transforms `x' = s R x + t` (7-DoF poses) and their tangent conventions.
//!
//! Increments `delta = (dt, dw, ds)` act on the left: `T <- (e^ds Exp(dw), dt) * T`, to first
//! order `x' + dt + dw x x' + ds x'`. [`Similarity::adjoint`] maps a right increment to the
//! equivalent left one: `T Exp(delta) = Exp(Ad_T delta) T`.

/// A similarity transform `x = s R p + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    /// Scale s > 0.
    pub scale: f64,
    /// Rotation R (row-major).
    pub rotation: [[f64; 3]; 3],
    /// Translation t.
    pub translation: [f64; 3],
}

impl Default for Similarity {
    fn default() -> Self {
        Similarity::identity()
    }
}

/// The rotation `Exp(w)` (Rodrigues).
pub fn so3_exp(w: [f64; 3]) -> [[f64; 3]; 3] {
    let th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    let th = th2.sqrt();
    let (a, b) = if th < 1e-8 {
        (1.0 - th2 / 6.0, 0.5 - th2 / 24.0)
    } else {
        (th.sin() / th, (1.0 - th.cos()) / th2)
    };
    let k = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]];
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let kk: f64 = (0..3).map(|m| k[i][m] * k[m][j]).sum();
            r[i][j] = if i == j { 1.0 } else { 0.0 } + a * k[i][j] + b * kk;
        }
    }
    r
}

fn matmul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = (0..3).map(|m| a[i][m] * b[m][j]).sum();
        }
    }
    r
}

impl Similarity {
    /// The identity.
    pub fn identity() -> Similarity {
        Similarity {
            scale: 1.0,
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
        }
    }

    /// From a unit quaternion `(x, y, z, w)` (normalised here), a translation and a scale.
    pub fn from_quaternion(q: [f64; 4], translation: [f64; 3], scale: f64) -> Similarity {
        let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        let (x, y, z, w) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
        Similarity {
            scale,
            rotation: [
                [
                    1.0 - 2.0 * (y * y + z * z),
                    2.0 * (x * y - z * w),
                    2.0 * (x * z + y * w),
                ],
                [
                    2.0 * (x * y + z * w),
                    1.0 - 2.0 * (x * x + z * z),
                    2.0 * (y * z - x * w),
                ],
                [
                    2.0 * (x * z - y * w),
                    2.0 * (y * z + x * w),
                    1.0 - 2.0 * (x * x + y * y),
                ],
            ],
            translation,
        }
    }

    /// The unit quaternion `(x, y, z, w)` of the rotation (w >= 0).
    pub fn quaternion(&self) -> [f64; 4] {
        let r = &self.rotation;
        let tr = r[0][0] + r[1][1] + r[2][2];
        let q = if tr > 0.0 {
            let s = (tr + 1.0).sqrt() * 2.0;
            [
                (r[2][1] - r[1][2]) / s,
                (r[0][2] - r[2][0]) / s,
                (r[1][0] - r[0][1]) / s,
                0.25 * s,
            ]
        } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
            let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
            [
                0.25 * s,
                (r[0][1] + r[1][0]) / s,
                (r[0][2] + r[2][0]) / s,
                (r[2][1] - r[1][2]) / s,
            ]
        } else if r[1][1] > r[2][2] {
            let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
            [
                (r[0][1] + r[1][0]) / s,
                0.25 * s,
                (r[1][2] + r[2][1]) / s,
                (r[0][2] - r[2][0]) / s,
            ]
        } else {
            let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
            [
                (r[0][2] + r[2][0]) / s,
                (r[1][2] + r[2][1]) / s,
                0.25 * s,
                (r[1][0] - r[0][1]) / s,
            ]
        };
        let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        let sg = if q[3] < 0.0 { -1.0 } else { 1.0 };
        [sg * q[0] / n, sg * q[1] / n, sg * q[2] / n, sg * q[3] / n]
    }

    /// `s R p + t`.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        let mut x = [0.0; 3];
        for i in 0..3 {
            x[i] = self.scale * (r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2])
                + self.translation[i];
        }
        x
    }

    /// The inverse `p = R^T (x - t) / s`.
    pub fn inverse(&self) -> Similarity {
        let r = &self.rotation;
        let mut rt = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                rt[i][j] = r[j][i];
            }
        }
        let inv_s = 1.0 / self.scale;
        let t = self.translation;
        let mut ti = [0.0; 3];
        for i in 0..3 {
            ti[i] = -inv_s * (rt[i][0] * t[0] + rt[i][1] * t[1] + rt[i][2] * t[2]);
        }
        Similarity {
            scale: inv_s,
            rotation: rt,
            translation: ti,
        }
    }

    /// `self * other` (apply `other` first).
    pub fn compose(&self, other: &Similarity) -> Similarity {
        Similarity {
            scale: self.scale * other.scale,
            rotation: matmul(&self.rotation, &other.rotation),
            translation: self.apply(other.translation),
        }
    }

    /// Left increment by `delta = (dt, dw, ds)`.
    pub fn retract(&self, delta: &[f64]) -> Similarity {
        let e = so3_exp([delta[3], delta[4], delta[5]]);
        let es = delta[6].exp();
        let mut out = *self;
        out.scale = es * self.scale;
        for i in 0..3 {
            for j in 0..3 {
                out.rotation[i][j] = (0..3).map(|m| e[i][m] * self.rotation[m][j]).sum();
            }
            out.translation[i] =
                es * (0..3).map(|m| e[i][m] * self.translation[m]).sum::<f64>() + delta[i];
        }
        out
    }

    /// The 7x7 adjoint (row-major, tangent order `(dt, dw, ds)`): a right increment `delta`
    /// equals the left increment `Ad delta`, `T Exp(delta) = Exp(Ad delta) T`, with
    /// `Ad = [[s R, [t]x R, -t], [0, R, 0], [0, 0, 1]]`.
    pub fn adjoint(&self) -> [[f64; 7]; 7] {
        let r = &self.rotation;
        let t = self.translation;
        let s = self.scale;
        let tx = [[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]];
        let txr = matmul(&tx, r);
        let mut a = [[0.0; 7]; 7];
        for i in 0..3 {
            for j in 0..3 {
                a[i][j] = s * r[i][j];
                a[i][3 + j] = txr[i][j];
                a[3 + i][3 + j] = r[i][j];
            }
            a[i][6] = -t[i];
        }
        a[6][6] = 1.0;
        a
    }

    /// Whether every entry is finite and the scale positive.
    pub fn is_valid(&self) -> bool {
        self.scale.is_finite()
            && self.scale > 0.0
            && self.rotation.iter().flatten().all(|v| v.is_finite())
            && self.translation.iter().all(|v| v.is_finite())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
        (0..3).all(|k| (a[k] - b[k]).abs() <= tol)
    }

    #[test]
    fn inverse_compose_quaternion_and_adjoint() {
        let t = Similarity::identity()
            .retract(&[0.3, -1.2, 4.0, 0.4, -0.7, 1.1, 0.3])
            .retract(&[0.1, 0.2, -0.3, -0.2, 0.1, 0.5, -0.1]);
        let p = [0.7, -0.4, 2.0];
        assert!(close(t.inverse().apply(t.apply(p)), p, 1e-12));
        let u = Similarity::identity().retract(&[1.0, 0.5, -0.2, 0.1, 0.3, -0.4, 0.2]);
        assert!(close(t.compose(&u).apply(p), t.apply(u.apply(p)), 1e-12));
        let q = Similarity::from_quaternion(t.quaternion(), t.translation, t.scale);
        assert!(close(q.apply(p), t.apply(p), 1e-12));
        // T Exp(d) = Exp(Ad d) T, checked on a point for a small d (first order: exact up to
        // O(|d|^2), so compare against the linearisation with a tiny d).
        let d = [1e-6, -2e-6, 3e-6, 2e-6, -1e-6, 1.5e-6, -1e-6];
        let ad = t.adjoint();
        let mut dl = [0.0; 7];
        for i in 0..7 {
            dl[i] = (0..7).map(|j| ad[i][j] * d[j]).sum();
        }
        let right = t.compose(&Similarity::identity().retract(&d)).apply(p);
        let left = Similarity::identity().retract(&dl).compose(&t).apply(p);
        assert!(close(right, left, 1e-10), "{right:?} {left:?}");
    }
}
