//! Triangle rasteriser with a z-buffer: one pass gives depth, the object id and the
//! perspective-correct barycentrics of the visible triangle at every pixel (a G-buffer);
//! shading, instance masks and ground truth are all read from it.

/// A triangle mesh in world coordinates with per-vertex normals and texture coordinates.
///
/// Texture coordinates are 3D and mean what the object's surface kind says (metres along a
/// surface, or object-frame positions for vehicles); they are anchored to the world, so both
/// cameras of the stereo pair see the same texture.
#[derive(Clone, Debug, Default)]
pub struct MeshObject {
    /// Vertex positions (world frame).
    pub positions: Vec<[f64; 3]>,
    /// Unit vertex normals (world frame).
    pub normals: Vec<[f32; 3]>,
    /// Texture coordinates.
    pub tex: Vec<[f32; 3]>,
    /// Triangles.
    pub tris: Vec<[u32; 3]>,
    /// Index of the surface description (material, instance) of this object.
    pub surface: u32,
    /// Bounding sphere centre.
    pub centre: [f64; 3],
    /// Bounding sphere radius.
    pub radius: f64,
    /// Skip triangles facing away from the camera (closed meshes with outward
    /// counter-clockwise triangles, such as marching-cubes output).
    pub cull_back: bool,
}

impl MeshObject {
    /// Starts an empty object for surface `surface`.
    pub fn new(surface: u32) -> Self {
        Self {
            surface,
            ..Default::default()
        }
    }

    /// Adds a vertex; returns its index.
    pub fn vertex(&mut self, p: [f64; 3], n: [f64; 3], t: [f64; 3]) -> u32 {
        self.positions.push(p);
        self.normals.push([n[0] as f32, n[1] as f32, n[2] as f32]);
        self.tex.push([t[0] as f32, t[1] as f32, t[2] as f32]);
        (self.positions.len() - 1) as u32
    }

    /// Adds a quad `a b c d` (two triangles).
    pub fn quad(&mut self, a: u32, b: u32, c: u32, d: u32) {
        self.tris.push([a, b, c]);
        self.tris.push([a, c, d]);
    }

    /// Computes the bounding sphere (call after adding all vertices).
    pub fn finish(&mut self) {
        if self.positions.is_empty() {
            return;
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in &self.positions {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        self.centre = [
            (lo[0] + hi[0]) / 2.0,
            (lo[1] + hi[1]) / 2.0,
            (lo[2] + hi[2]) / 2.0,
        ];
        self.radius = self
            .positions
            .iter()
            .map(|p| {
                ((p[0] - self.centre[0]).powi(2)
                    + (p[1] - self.centre[1]).powi(2)
                    + (p[2] - self.centre[2]).powi(2))
                .sqrt()
            })
            .fold(0.0, f64::max);
    }
}

/// A pinhole view: world -> camera rotation and translation, intrinsics and image size.
#[derive(Clone, Copy, Debug)]
pub struct View {
    /// Rotation world -> camera, row-major.
    pub r: [[f64; 3]; 3],
    /// Translation world -> camera.
    pub t: [f64; 3],
    /// Focal lengths and principal point.
    pub fx: f64,
    /// Focal length y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Near plane depth (metres).
    pub near: f64,
    /// Far limit for object culling (metres).
    pub far: f64,
}

impl View {
    /// World point to camera coordinates.
    #[inline]
    pub fn to_camera(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.r;
        [
            r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + self.t[0],
            r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + self.t[1],
            r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + self.t[2],
        ]
    }

    /// Whether a bounding sphere can be visible.
    fn sphere_visible(&self, c: [f64; 3], radius: f64) -> bool {
        let p = self.to_camera(c);
        if p[2] + radius < self.near || p[2] - radius > self.far {
            return false;
        }
        // Side planes of the frustum (normalised normals).
        let planes = [(self.fx, self.cx), (-self.fx, self.width as f64 - self.cx)];
        for (f, c0) in planes {
            // x/z >= -c0/f  <=>  f*x + c0*z >= 0 (for the left plane).
            let (nx, nz) = (f, c0);
            let len = (nx * nx + nz * nz).sqrt();
            if (nx * p[0] + nz * p[2]) / len < -radius {
                return false;
            }
        }
        let planes_y = [(self.fy, self.cy), (-self.fy, self.height as f64 - self.cy)];
        for (f, c0) in planes_y {
            let len = (f * f + c0 * c0).sqrt();
            if (f * p[1] + c0 * p[2]) / len < -radius {
                return false;
            }
        }
        true
    }
}

/// Marker for pixels that see no object.
pub const NO_OBJECT: u32 = u32::MAX;

/// Per-pixel result of rasterisation.
#[derive(Clone, Debug)]
pub struct GBuffer {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// Camera depth z (metres), `f32::INFINITY` where nothing is seen.
    pub depth: Vec<f32>,
    /// Object index or [`NO_OBJECT`].
    pub object: Vec<u32>,
    /// Triangle index within the object.
    pub tri: Vec<u32>,
    /// Perspective-correct barycentrics (b1, b2) of the visible point in its triangle.
    pub bary: Vec<[f32; 2]>,
}

impl GBuffer {
    fn new(width: usize, height: usize) -> Self {
        let n = width * height;
        Self {
            width,
            height,
            depth: vec![f32::INFINITY; n],
            object: vec![NO_OBJECT; n],
            tri: vec![0; n],
            bary: vec![[0.0; 2]; n],
        }
    }
}

/// A clipped vertex: camera position and barycentrics in the original triangle.
#[derive(Clone, Copy)]
struct CVert {
    p: [f64; 3],
    b: [f64; 3],
}

fn lerp_v(a: &CVert, b: &CVert, t: f64) -> CVert {
    CVert {
        p: [
            a.p[0] + (b.p[0] - a.p[0]) * t,
            a.p[1] + (b.p[1] - a.p[1]) * t,
            a.p[2] + (b.p[2] - a.p[2]) * t,
        ],
        b: [
            a.b[0] + (b.b[0] - a.b[0]) * t,
            a.b[1] + (b.b[1] - a.b[1]) * t,
            a.b[2] + (b.b[2] - a.b[2]) * t,
        ],
    }
}

/// Rasterises the objects seen by `view` into a G-buffer (deterministic: fixed object and
/// triangle order, strict depth test so the first of two equal depths wins).
pub fn rasterise(objects: &[MeshObject], view: &View) -> GBuffer {
    let mut g = GBuffer::new(view.width, view.height);
    let mut cam = Vec::new();
    for (oi, obj) in objects.iter().enumerate() {
        if obj.tris.is_empty() || !view.sphere_visible(obj.centre, obj.radius) {
            continue;
        }
        cam.clear();
        cam.extend(obj.positions.iter().map(|p| view.to_camera(*p)));
        for (ti, t) in obj.tris.iter().enumerate() {
            let v = [
                CVert {
                    p: cam[t[0] as usize],
                    b: [1.0, 0.0, 0.0],
                },
                CVert {
                    p: cam[t[1] as usize],
                    b: [0.0, 1.0, 0.0],
                },
                CVert {
                    p: cam[t[2] as usize],
                    b: [0.0, 0.0, 1.0],
                },
            ];
            if obj.cull_back {
                let (a, b, c) = (v[0].p, v[1].p, v[2].p);
                let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                let e2 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
                let n = [
                    e1[1] * e2[2] - e1[2] * e2[1],
                    e1[2] * e2[0] - e1[0] * e2[2],
                    e1[0] * e2[1] - e1[1] * e2[0],
                ];
                if n[0] * a[0] + n[1] * a[1] + n[2] * a[2] >= 0.0 {
                    continue;
                }
            }
            let n_in = v.iter().filter(|x| x.p[2] >= view.near).count();
            match n_in {
                0 => continue,
                3 => draw(&mut g, view, &v, oi as u32, ti as u32),
                _ => {
                    // Sutherland-Hodgman against z = near: at most a quad.
                    let mut poly: [CVert; 4] = [v[0]; 4];
                    let mut n = 0;
                    for i in 0..3 {
                        let a = &v[i];
                        let b = &v[(i + 1) % 3];
                        let ain = a.p[2] >= view.near;
                        let bin = b.p[2] >= view.near;
                        if ain {
                            poly[n] = *a;
                            n += 1;
                        }
                        if ain != bin {
                            let t = (view.near - a.p[2]) / (b.p[2] - a.p[2]);
                            poly[n] = lerp_v(a, b, t);
                            n += 1;
                        }
                    }
                    draw(
                        &mut g,
                        view,
                        &[poly[0], poly[1], poly[2]],
                        oi as u32,
                        ti as u32,
                    );
                    if n == 4 {
                        draw(
                            &mut g,
                            view,
                            &[poly[0], poly[2], poly[3]],
                            oi as u32,
                            ti as u32,
                        );
                    }
                }
            }
        }
    }
    g
}

fn draw(g: &mut GBuffer, view: &View, v: &[CVert; 3], obj: u32, tri: u32) {
    let mut sx = [0.0; 3];
    let mut sy = [0.0; 3];
    let mut iz = [0.0; 3];
    for i in 0..3 {
        let z = v[i].p[2];
        iz[i] = 1.0 / z;
        sx[i] = view.fx * v[i].p[0] * iz[i] + view.cx;
        sy[i] = view.fy * v[i].p[1] * iz[i] + view.cy;
    }
    let area = (sx[1] - sx[0]) * (sy[2] - sy[0]) - (sx[2] - sx[0]) * (sy[1] - sy[0]);
    if area.abs() < 1e-12 || !area.is_finite() {
        return;
    }
    let w = view.width as f64;
    let h = view.height as f64;
    let x0 = sx[0].min(sx[1]).min(sx[2]).ceil().max(0.0);
    let x1 = sx[0].max(sx[1]).max(sx[2]).floor().min(w - 1.0);
    let y0 = sy[0].min(sy[1]).min(sy[2]).ceil().max(0.0);
    let y1 = sy[0].max(sy[1]).max(sy[2]).floor().min(h - 1.0);
    if x0 > x1 || y0 > y1 {
        return;
    }
    let inv_area = 1.0 / area;
    // Edge functions e_i(x, y) = A_i x + B_i y + C_i, normalised so they are barycentrics.
    let mut ea = [0.0; 3];
    let mut eb = [0.0; 3];
    let mut ec = [0.0; 3];
    for i in 0..3 {
        let j = (i + 1) % 3;
        let k = (i + 2) % 3;
        // Barycentric of vertex i is the edge function of edge (j, k).
        ea[i] = (sy[j] - sy[k]) * inv_area;
        eb[i] = (sx[k] - sx[j]) * inv_area;
        ec[i] = (sx[j] * sy[k] - sx[k] * sy[j]) * inv_area;
    }
    let eps = -1e-9;
    for y in (y0 as usize)..=(y1 as usize) {
        let yf = y as f64;
        // Exact span of the row inside all three half-planes l_i(x) >= eps.
        let mut lo = x0;
        let mut hi = x1;
        for i in 0..3 {
            let c = eb[i] * yf + ec[i];
            if ea[i] > 0.0 {
                lo = lo.max(((eps - c) / ea[i]).ceil());
            } else if ea[i] < 0.0 {
                hi = hi.min(((eps - c) / ea[i]).floor());
            } else if c < eps {
                lo = hi + 1.0;
            }
        }
        if lo > hi {
            continue;
        }
        let row = y * g.width;
        let (xs, xe) = (lo as usize, hi as usize);
        let mut l = [0.0; 3];
        for i in 0..3 {
            l[i] = ea[i] * lo + eb[i] * yf + ec[i];
        }
        for x in xs..=xe {
            let s = l[0] * iz[0] + l[1] * iz[1] + l[2] * iz[2];
            let z = 1.0 / s;
            let idx = row + x;
            if (z as f32) < g.depth[idx] && s > 0.0 {
                g.depth[idx] = z as f32;
                g.object[idx] = obj;
                g.tri[idx] = tri;
                // Perspective-correct weights of the clipped vertices, then the original
                // triangle's barycentrics.
                let w0 = (l[0] * iz[0] * z).max(0.0);
                let w1 = (l[1] * iz[1] * z).max(0.0);
                let w2 = (l[2] * iz[2] * z).max(0.0);
                let b1 = w0 * v[0].b[1] + w1 * v[1].b[1] + w2 * v[2].b[1];
                let b2 = w0 * v[0].b[2] + w1 * v[1].b[2] + w2 * v[2].b[2];
                g.bary[idx] = [b1 as f32, b2 as f32];
            }
            for i in 0..3 {
                l[i] += ea[i];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view() -> View {
        View {
            r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            t: [0.0; 3],
            fx: 100.0,
            fy: 100.0,
            cx: 50.0,
            cy: 40.0,
            width: 100,
            height: 80,
            near: 0.1,
            far: 100.0,
        }
    }

    #[test]
    fn plane_depth_and_barycentrics_are_exact() {
        // A slanted quad z = 5 + 0.5 x covering the view.
        let mut o = MeshObject::new(0);
        let f = |x: f64, y: f64| [x, y, 5.0 + 0.5 * x];
        let a = o.vertex(f(-4.0, -3.5), [0.0; 3], [0.0; 3]);
        let b = o.vertex(f(4.0, -3.5), [0.0; 3], [0.0; 3]);
        let c = o.vertex(f(4.0, 3.5), [0.0; 3], [0.0; 3]);
        let d = o.vertex(f(-4.0, 3.5), [0.0; 3], [0.0; 3]);
        o.quad(a, b, c, d);
        o.finish();
        let v = view();
        let g = rasterise(&[o.clone()], &v);
        for y in (0..80).step_by(7) {
            for x in (0..100).step_by(9) {
                let i = y * 100 + x;
                assert_eq!(g.object[i], 0, "pixel {x} {y}");
                // Ray through the pixel hits z = 5 + 0.5 x with x = (u - cx) z / fx.
                let k = (x as f64 - 50.0) / 100.0;
                let z = 5.0 / (1.0 - 0.5 * k);
                assert!(
                    (g.depth[i] as f64 - z).abs() < 1e-4 * z,
                    "{} vs {z}",
                    g.depth[i]
                );
                // The barycentric point reproduces the 3D position.
                let t = o.tris[g.tri[i] as usize];
                let [b1, b2] = g.bary[i];
                let (b1, b2) = (b1 as f64, b2 as f64);
                let p: Vec<f64> = (0..3)
                    .map(|k| {
                        (1.0 - b1 - b2) * o.positions[t[0] as usize][k]
                            + b1 * o.positions[t[1] as usize][k]
                            + b2 * o.positions[t[2] as usize][k]
                    })
                    .collect();
                assert!((p[2] - z).abs() < 1e-3, "{p:?} {z}");
                assert!((p[0] - k * z).abs() < 1e-3);
            }
        }
    }

    #[test]
    fn near_plane_clipping_keeps_the_visible_part() {
        // A ground plane y = 1 from z = -10 to z = 50.
        let mut o = MeshObject::new(0);
        let a = o.vertex([-5.0, 1.0, -10.0], [0.0; 3], [0.0; 3]);
        let b = o.vertex([5.0, 1.0, -10.0], [0.0; 3], [0.0; 3]);
        let c = o.vertex([5.0, 1.0, 50.0], [0.0; 3], [0.0; 3]);
        let d = o.vertex([-5.0, 1.0, 50.0], [0.0; 3], [0.0; 3]);
        o.quad(a, b, c, d);
        o.finish();
        let v = view();
        let g = rasterise(&[o], &v);
        // Bottom row centre: ray y/z = 39/100 hits y = 1 at z = 100/39 (row 79).
        let i = 79 * 100 + 50;
        let z = 100.0 / 39.0;
        assert!((g.depth[i] as f64 - z).abs() < 1e-3, "{}", g.depth[i]);
        // Above the horizon there is nothing.
        assert_eq!(g.object[10 * 100 + 50], NO_OBJECT);
    }
}
