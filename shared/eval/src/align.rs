//! Umeyama (1991) least-squares alignment of point sets: `gt ~ s R est + t`.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use nfslam_geometry::{Se3, Sim3};

use crate::io::EvalError;

/// Result of an alignment: the similarity mapping estimated positions onto ground truth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Alignment {
    /// Rotation.
    pub rotation: Rotation3<f64>,
    /// Translation.
    pub translation: Vector3<f64>,
    /// Scale (1 for an SE3 alignment).
    pub scale: f64,
}

impl Alignment {
    /// Applies the alignment to a point.
    pub fn apply_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * p) + self.translation
    }

    /// Applies the alignment to a pose `T_world_camera` (rotation composed, position mapped).
    pub fn apply_pose(&self, p: &Se3) -> Se3 {
        Se3::from_parts(
            self.apply_point(&p.translation.vector).into(),
            UnitQuaternion::from_rotation_matrix(&self.rotation) * p.rotation,
        )
    }

    /// The alignment as a Sim3.
    pub fn to_sim3(&self) -> Sim3 {
        Sim3::from_parts(
            self.translation.into(),
            UnitQuaternion::from_rotation_matrix(&self.rotation),
            self.scale,
        )
    }
}

/// Least-squares `(s, R, t)` minimising `sum |dst_i - (s R src_i + t)|^2`
/// (Umeyama, "Least-squares estimation of transformation parameters between two point
/// patterns", PAMI 1991); `with_scale = false` fixes `s = 1` (SE3 alignment).
pub fn umeyama(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    with_scale: bool,
) -> Result<Alignment, EvalError> {
    if src.len() != dst.len() {
        return Err(EvalError::Association(format!(
            "{} source vs {} target points",
            src.len(),
            dst.len()
        )));
    }
    if src.len() < 3 {
        return Err(EvalError::NotEnough(format!(
            "alignment needs at least 3 positions, got {}",
            src.len()
        )));
    }
    let n = src.len() as f64;
    let mu_s = src.iter().sum::<Vector3<f64>>() / n;
    let mu_d = dst.iter().sum::<Vector3<f64>>() / n;
    let mut sigma = Matrix3::zeros();
    let mut var_s = 0.0;
    for (s, d) in src.iter().zip(dst) {
        let (a, b) = (s - mu_s, d - mu_d);
        sigma += b * a.transpose();
        var_s += a.norm_squared();
    }
    sigma /= n;
    var_s /= n;
    let svd = sigma.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Vector3::new(1.0, 1.0, 1.0);
    if u.determinant() * v_t.determinant() < 0.0 {
        d.z = -1.0;
    }
    let r = u * Matrix3::from_diagonal(&d) * v_t;
    let scale = if with_scale {
        if var_s <= 0.0 {
            return Err(EvalError::NotEnough(
                "estimated positions are all identical; scale undefined".into(),
            ));
        }
        svd.singular_values.dot(&d) / var_s
    } else {
        1.0
    };
    let translation = mu_d - scale * (r * mu_s);
    Ok(Alignment {
        rotation: Rotation3::from_matrix_unchecked(r),
        translation,
        scale,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn recovers_a_known_similarity() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let src: Vec<Vector3<f64>> = (0..50)
            .map(|_| Vector3::new(rng.random(), rng.random(), rng.random()) * 10.0)
            .collect();
        let r = Rotation3::from_euler_angles(0.3, -1.2, 2.0);
        let t = Vector3::new(4.0, -2.0, 7.0);
        let s = 1.7;
        let dst: Vec<_> = src.iter().map(|p| s * (r * p) + t).collect();
        let a = umeyama(&src, &dst, true).unwrap();
        assert!((a.scale - s).abs() < 1e-10);
        assert!((a.rotation.matrix() - r.matrix()).norm() < 1e-10);
        assert!((a.translation - t).norm() < 1e-9);
        // SE3 only: rotation still exact for a scaled set? No: but with s = 1 it is exact.
        let dst1: Vec<_> = src.iter().map(|p| r * p + t).collect();
        let b = umeyama(&src, &dst1, false).unwrap();
        assert_eq!(b.scale, 1.0);
        assert!((b.translation - t).norm() < 1e-9);
        assert!(umeyama(&src[..2], &dst[..2], true).is_err());
    }
}
