//! Shape accuracy of a reconstructed object: the paper's chamfer distances, to exact surfaces.
//!
//! - [`unidirectional_chamfer`] is the paper's d_UCD(S1, S2) (section V-B, Table IV): the mean
//!   over the ground-truth lidar points S1 inside the ground-truth box of the squared distance to
//!   the reconstructed shape S2. S2 is the reconstructed mesh's surface itself (closest point on
//!   its triangles), not a sample of it, so a perfect reconstruction scores 0 rather than the
//!   squared sample spacing. Table IV reports the value times 100 (metres squared here).
//! - [`bidirectional_chamfer`] is the paper's d_CD(S1, S2) (Tables I and II) between the
//!   reconstructed mesh and the ground-truth mesh, which KITTI lacks and the simulator has:
//!   `n` area-weighted samples of each surface measured to the other surface, the two means
//!   added. With exact surfaces on the receiving side this is the limit of the paper's
//!   point-set formula as the second set becomes dense.

use nfslam_mesh::{Mesh, SurfaceDistance};

/// d_UCD: mean squared distance from `points` to `surface`; `None` when there are no points or
/// the surface has no triangles.
pub fn unidirectional_chamfer(points: &[[f64; 3]], surface: &SurfaceDistance) -> Option<f64> {
    if points.is_empty() || surface.triangles() == 0 {
        return None;
    }
    Some(points.iter().map(|p| surface.sq_distance(*p)).sum::<f64>() / points.len() as f64)
}

/// d_CD between two meshes in the same frame: `n` surface samples of each (seeded) measured to
/// the other surface, mean squared distances added. `None` when either mesh has no area.
pub fn bidirectional_chamfer(a: &Mesh, b: &Mesh, n: usize, seed: u64) -> Option<f64> {
    let (sa, sb) = (
        a.sample_surface(n, seed),
        b.sample_surface(n, seed ^ 0x9e37),
    );
    if sa.is_empty() || sb.is_empty() {
        return None;
    }
    let (da, db) = (SurfaceDistance::new(a), SurfaceDistance::new(b));
    Some(unidirectional_chamfer(&sa, &db)? + unidirectional_chamfer(&sb, &da)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An axis-aligned closed box mesh with outward triangles.
    fn cuboid(lo: [f64; 3], hi: [f64; 3]) -> Mesh {
        let v = |i: usize| {
            [
                if i & 1 == 0 { lo[0] } else { hi[0] },
                if i & 2 == 0 { lo[1] } else { hi[1] },
                if i & 4 == 0 { lo[2] } else { hi[2] },
            ]
        };
        let quads = [
            [0, 2, 3, 1],
            [4, 5, 7, 6],
            [0, 1, 5, 4],
            [2, 6, 7, 3],
            [0, 4, 6, 2],
            [1, 3, 7, 5],
        ];
        let mut triangles = Vec::new();
        for q in quads {
            triangles.push([q[0], q[1], q[2]]);
            triangles.push([q[0], q[2], q[3]]);
        }
        Mesh {
            vertices: (0..8).map(v).collect(),
            normals: vec![],
            triangles,
        }
    }

    #[test]
    fn identical_surfaces_score_zero() {
        let m = cuboid([-2.0, -0.7, -0.9], [2.0, 0.7, 0.9]);
        let pts = m.sample_surface(500, 1);
        let d = unidirectional_chamfer(&pts, &SurfaceDistance::new(&m)).unwrap();
        assert!(d < 1e-20, "{d}");
        assert!(bidirectional_chamfer(&m, &m, 2000, 4).unwrap() < 1e-20);
    }

    #[test]
    fn an_inflated_box_scores_the_squared_offset() {
        // Points on a box grown by e on every side are exactly e from the original faces,
        // except near edges and corners (the nearest point there is an edge or corner at
        // e * sqrt 2 or e * sqrt 3); with e small against the faces that share is tiny.
        let e = 0.01;
        let inner = cuboid([-2.0, -0.7, -0.9], [2.0, 0.7, 0.9]);
        let outer = cuboid([-2.0 - e, -0.7 - e, -0.9 - e], [2.0 + e, 0.7 + e, 0.9 + e]);
        let pts = outer.sample_surface(4000, 2);
        let d = unidirectional_chamfer(&pts, &SurfaceDistance::new(&inner)).unwrap();
        assert!(d >= e * e * (1.0 - 1e-9) && d < e * e * 1.02, "{d}");
        let bi = bidirectional_chamfer(&inner, &outer, 4000, 3).unwrap();
        assert!((bi - 2.0 * e * e).abs() < 0.02 * 2.0 * e * e, "{bi}");
        assert!(unidirectional_chamfer(&[], &SurfaceDistance::new(&inner)).is_none());
        assert!(unidirectional_chamfer(&pts, &SurfaceDistance::new(&Mesh::default())).is_none());
    }
}
