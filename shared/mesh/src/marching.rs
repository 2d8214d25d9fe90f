//! Zero level set extraction ("marching cubes", Kuhn-tetrahedra variant).
//!
//! Each cubic cell is split into the 6 tetrahedra of the Kuhn (Freudenthal) triangulation
//! (all sharing the cell's main diagonal). Neighbouring cells split their shared faces along
//! the same diagonal, so the piecewise-linear zero set is consistent across cells with no
//! ambiguous cases: the output is watertight and consistently oriented wherever the level set
//! is closed inside the grid. Triangles are oriented so that their right-hand normal points
//! towards positive field values (outside, for an SDF that is negative inside).
//!
//! Coarse to fine: the field is first evaluated on the corners of blocks of `BLOCK` cells; a
//! block is skipped when all its corners have the same sign and every corner value exceeds
//! `LIPSCHITZ_MARGIN` times half the block diagonal in magnitude (every point of the block is
//! within half a diagonal of some corner, so this is safe for a field whose slope is at most that
//! margin, e.g. a signed distance function). Only vertices of the remaining blocks
//! are evaluated, in batches.

use crate::Mesh;
use std::collections::HashMap;

/// Cells per coarse block edge.
const BLOCK: usize = 4;
/// Assumed bound on the field's slope when skipping blocks (1 for an exact SDF).
const LIPSCHITZ_MARGIN: f64 = 1.5;
/// A batched field evaluator.
type Eval<'a> = dyn FnMut(&[[f64; 3]], &mut [f64]) + 'a;

/// Maximum number of points passed to one call of the evaluator.
const BATCH: usize = 8192;

/// Work done by one marching cubes run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MarchingStats {
    /// Field evaluations for the level set (grid vertices, coarse and fine).
    pub grid_evaluations: usize,
    /// Field evaluations for the vertex normals (6 per output vertex).
    pub normal_evaluations: usize,
    /// Coarse blocks in the grid.
    pub blocks: usize,
    /// Coarse blocks that were refined.
    pub active_blocks: usize,
}

/// Extracts the zero level set of `eval` on the box `[min, max]` with `resolution` cells per
/// axis; see the module docs. `eval(points, values)` must fill `values[i]` with the field at
/// `points[i]` (negative inside). Normals come from central differences of the field.
pub fn marching_cubes(
    eval: impl FnMut(&[[f64; 3]], &mut [f64]),
    min: [f64; 3],
    max: [f64; 3],
    resolution: usize,
) -> Mesh {
    marching_cubes_with_stats(eval, min, max, resolution).0
}

/// Kuhn tetrahedra of the unit cube as local corner ids (`x + 2y + 4z`), and their orientation.
fn kuhn_tets() -> [([usize; 4], f64); 6] {
    let perms = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let mut out = [([0usize; 4], 0.0); 6];
    for (t, p) in perms.iter().enumerate() {
        let mut ids = [0usize; 4];
        let mut c = [0usize; 3];
        for k in 0..3 {
            c[p[k]] = 1;
            ids[k + 1] = c[0] + 2 * c[1] + 4 * c[2];
        }
        let pos = |id: usize| {
            [
                (id & 1) as f64,
                ((id >> 1) & 1) as f64,
                ((id >> 2) & 1) as f64,
            ]
        };
        let (a, b, c2, d) = (pos(ids[0]), pos(ids[1]), pos(ids[2]), pos(ids[3]));
        let det = crate::dot(
            crate::sub(b, a),
            crate::cross(crate::sub(c2, a), crate::sub(d, a)),
        );
        out[t] = (ids, det.signum());
    }
    out
}

fn parity(p: &[usize; 4]) -> bool {
    let mut inv = 0;
    for i in 0..4 {
        for j in i + 1..4 {
            if p[i] > p[j] {
                inv += 1;
            }
        }
    }
    inv % 2 == 0
}

/// [`marching_cubes`] that also reports the work done.
pub fn marching_cubes_with_stats(
    mut eval: impl FnMut(&[[f64; 3]], &mut [f64]),
    min: [f64; 3],
    max: [f64; 3],
    resolution: usize,
) -> (Mesh, MarchingStats) {
    let n = resolution.max(1);
    let nv = n + 1;
    let h = [
        (max[0] - min[0]) / n as f64,
        (max[1] - min[1]) / n as f64,
        (max[2] - min[2]) / n as f64,
    ];
    let vid = |i: usize, j: usize, k: usize| (k * nv + j) * nv + i;
    let pos = |i: usize, j: usize, k: usize| {
        [
            min[0] + i as f64 * h[0],
            min[1] + j as f64 * h[1],
            min[2] + k as f64 * h[2],
        ]
    };
    let mut values = vec![f64::NAN; nv * nv * nv];
    let mut stats = MarchingStats::default();
    let mut pts: Vec<[f64; 3]> = Vec::new();
    let mut ids: Vec<usize> = Vec::new();
    let mut out_vals: Vec<f64> = Vec::new();
    let mut flush = |pts: &mut Vec<[f64; 3]>,
                     ids: &mut Vec<usize>,
                     values: &mut [f64],
                     eval: &mut Eval|
     -> usize {
        let count = pts.len();
        for (pc, ic) in pts.chunks(BATCH).zip(ids.chunks(BATCH)) {
            out_vals.clear();
            out_vals.resize(pc.len(), 0.0);
            eval(pc, &mut out_vals);
            for (&id, &v) in ic.iter().zip(out_vals.iter()) {
                // A NaN from the field is treated as outside (positive) so the grid stays
                // well defined; it cannot create a surface on its own.
                values[id] = if v.is_nan() { f64::MAX } else { v };
            }
        }
        pts.clear();
        ids.clear();
        count
    };

    // Coarse blocks.
    let nb = n.div_ceil(BLOCK);
    let bcorner = |b: usize| (b * BLOCK).min(n);
    for bk in 0..=nb {
        for bj in 0..=nb {
            for bi in 0..=nb {
                let (i, j, k) = (bcorner(bi), bcorner(bj), bcorner(bk));
                let id = vid(i, j, k);
                if values[id].is_nan() && !ids.contains(&id) {
                    pts.push(pos(i, j, k));
                    ids.push(id);
                }
            }
        }
    }
    stats.grid_evaluations += flush(&mut pts, &mut ids, &mut values, &mut eval);
    stats.blocks = nb * nb * nb;
    let mut active = vec![false; nb * nb * nb];
    for bk in 0..nb {
        for bj in 0..nb {
            for bi in 0..nb {
                let (i0, i1) = (bcorner(bi), bcorner(bi + 1));
                let (j0, j1) = (bcorner(bj), bcorner(bj + 1));
                let (k0, k1) = (bcorner(bk), bcorner(bk + 1));
                let diag = (((i1 - i0) as f64 * h[0]).powi(2)
                    + ((j1 - j0) as f64 * h[1]).powi(2)
                    + ((k1 - k0) as f64 * h[2]).powi(2))
                .sqrt();
                let mut pos_any = false;
                let mut neg_any = false;
                let mut min_abs = f64::INFINITY;
                for &(i, j, k) in &[
                    (i0, j0, k0),
                    (i1, j0, k0),
                    (i0, j1, k0),
                    (i1, j1, k0),
                    (i0, j0, k1),
                    (i1, j0, k1),
                    (i0, j1, k1),
                    (i1, j1, k1),
                ] {
                    let v = values[vid(i, j, k)];
                    if v < 0.0 {
                        neg_any = true;
                    } else {
                        pos_any = true;
                    }
                    min_abs = min_abs.min(v.abs());
                }
                let skip = !(pos_any && neg_any) && min_abs > LIPSCHITZ_MARGIN * 0.5 * diag;
                if !skip {
                    active[(bk * nb + bj) * nb + bi] = true;
                    stats.active_blocks += 1;
                    for k in k0..=k1 {
                        for j in j0..=j1 {
                            for i in i0..=i1 {
                                let id = vid(i, j, k);
                                if values[id].is_nan() {
                                    values[id] = f64::INFINITY; // mark as queued
                                    pts.push(pos(i, j, k));
                                    ids.push(id);
                                }
                            }
                        }
                    }
                    if pts.len() >= BATCH {
                        stats.grid_evaluations += flush(&mut pts, &mut ids, &mut values, &mut eval);
                    }
                }
            }
        }
    }
    stats.grid_evaluations += flush(&mut pts, &mut ids, &mut values, &mut eval);

    // Polygonise active cells.
    let tets = kuhn_tets();
    let mut mesh = Mesh::default();
    let mut edge_vertex: HashMap<(usize, usize), u32> = HashMap::new();
    let mut corner_id = [0usize; 8];
    let mut corner_val = [0f64; 8];
    let mut corner_pos = [[0f64; 3]; 8];
    for bk in 0..nb {
        for bj in 0..nb {
            for bi in 0..nb {
                if !active[(bk * nb + bj) * nb + bi] {
                    continue;
                }
                for k in bcorner(bk)..bcorner(bk + 1) {
                    for j in bcorner(bj)..bcorner(bj + 1) {
                        for i in bcorner(bi)..bcorner(bi + 1) {
                            let mut any_neg = false;
                            let mut any_pos = false;
                            for c in 0..8 {
                                let (ci, cj, ck) = (i + (c & 1), j + ((c >> 1) & 1), k + (c >> 2));
                                corner_id[c] = vid(ci, cj, ck);
                                corner_val[c] = values[corner_id[c]];
                                corner_pos[c] = pos(ci, cj, ck);
                                if corner_val[c] < 0.0 {
                                    any_neg = true;
                                } else {
                                    any_pos = true;
                                }
                            }
                            if !(any_neg && any_pos) {
                                continue;
                            }
                            for (tet, orient) in &tets {
                                polygonise_tet(
                                    tet,
                                    *orient,
                                    &corner_id,
                                    &corner_val,
                                    &corner_pos,
                                    &mut mesh,
                                    &mut edge_vertex,
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    // Normals from the field gradient (central differences, batched).
    let hd = 0.25 * h[0].min(h[1]).min(h[2]);
    let mut grad_pts = Vec::with_capacity(mesh.vertices.len() * 6);
    for v in &mesh.vertices {
        for a in 0..3 {
            let mut p = *v;
            p[a] += hd;
            grad_pts.push(p);
            p[a] -= 2.0 * hd;
            grad_pts.push(p);
        }
    }
    let mut gv = vec![0.0; grad_pts.len()];
    for (pc, vc) in grad_pts.chunks(BATCH).zip(gv.chunks_mut(BATCH)) {
        eval(pc, vc);
    }
    stats.normal_evaluations = grad_pts.len();
    let mut face_normals = vec![[0.0; 3]; mesh.vertices.len()];
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.triangle(t);
        let n = crate::cross(crate::sub(b, a), crate::sub(c, a));
        for &vi in &mesh.triangles[t] {
            for q in 0..3 {
                face_normals[vi as usize][q] += n[q];
            }
        }
    }
    mesh.normals = (0..mesh.vertices.len())
        .map(|i| {
            let g = [
                gv[6 * i] - gv[6 * i + 1],
                gv[6 * i + 2] - gv[6 * i + 3],
                gv[6 * i + 4] - gv[6 * i + 5],
            ];
            let l = crate::norm(g);
            if l.is_finite() && l > 0.0 {
                [g[0] / l, g[1] / l, g[2] / l]
            } else {
                let f = face_normals[i];
                let l = crate::norm(f).max(f64::MIN_POSITIVE);
                [f[0] / l, f[1] / l, f[2] / l]
            }
        })
        .collect();
    (mesh, stats)
}

fn polygonise_tet(
    tet: &[usize; 4],
    orient: f64,
    corner_id: &[usize; 8],
    corner_val: &[f64; 8],
    corner_pos: &[[f64; 3]; 8],
    mesh: &mut Mesh,
    edge_vertex: &mut HashMap<(usize, usize), u32>,
) {
    let inside: Vec<usize> = (0..4).filter(|&q| corner_val[tet[q]] < 0.0).collect();
    let n_in = inside.len();
    if n_in == 0 || n_in == 4 {
        return;
    }
    // Local order: inside vertices first, made an even permutation of the tet order.
    let mut perm = [0usize; 4];
    let mut m = 0;
    for &q in &inside {
        perm[m] = q;
        m += 1;
    }
    for q in 0..4 {
        if corner_val[tet[q]] >= 0.0 {
            perm[m] = q;
            m += 1;
        }
    }
    if !parity(&perm) {
        // Swap two vertices on the same side to make the permutation even.
        if n_in == 3 {
            perm.swap(0, 1);
        } else {
            perm.swap(2, 3);
        }
    }
    let mut vert = |a: usize, b: usize| -> u32 {
        let (ca, cb) = (tet[perm[a]], tet[perm[b]]);
        let (ga, gb) = (corner_id[ca], corner_id[cb]);
        let key = (ga.min(gb), ga.max(gb));
        if let Some(&v) = edge_vertex.get(&key) {
            return v;
        }
        // Interpolate from the lower global id so the point does not depend on the cell.
        let (c0, c1) = if ga < gb { (ca, cb) } else { (cb, ca) };
        let (s0, s1) = (corner_val[c0], corner_val[c1]);
        let t = (s0 / (s0 - s1)).clamp(0.0, 1.0);
        let (p0, p1) = (corner_pos[c0], corner_pos[c1]);
        let p = [
            p0[0] + t * (p1[0] - p0[0]),
            p0[1] + t * (p1[1] - p0[1]),
            p0[2] + t * (p1[2] - p0[2]),
        ];
        let id = mesh.vertices.len() as u32;
        mesh.vertices.push(p);
        edge_vertex.insert(key, id);
        id
    };
    let emit = |tri: [u32; 3], flip: bool, mesh: &mut Mesh| {
        if flip {
            mesh.triangles.push([tri[0], tri[2], tri[1]]);
        } else {
            mesh.triangles.push(tri);
        }
    };
    match n_in {
        1 => {
            // Shrunk face (1, 2, 3): in a positive tet its normal points away from vertex 0.
            let tri = [vert(0, 1), vert(0, 2), vert(0, 3)];
            emit(tri, orient < 0.0, mesh);
        }
        3 => {
            // The triangle (e03, e13, e23) shrinks face (0, 1, 2) towards the lone outside
            // vertex 3; in a positive tet that face's right-hand normal points towards vertex 3.
            let tri = [vert(0, 3), vert(1, 3), vert(2, 3)];
            emit(tri, orient < 0.0, mesh);
        }
        _ => {
            let q = [vert(0, 2), vert(0, 3), vert(1, 3), vert(1, 2)];
            emit([q[0], q[1], q[2]], orient < 0.0, mesh);
            emit([q[0], q[2], q[3]], orient < 0.0, mesh);
        }
    }
}
