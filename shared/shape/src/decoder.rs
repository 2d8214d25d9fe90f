//! The decoder F_theta(x, z): a DeepSDF-style MLP.
//!
//! 8 fully connected layers; input `[x (3), z (D)]` (D = 16 for the NF models, any code
//! dimension for a DeepSDF decoder, e.g. DSP-SLAM's 64); hidden width `W`; the input is
//! concatenated again to the input of layer 4 (`[a3, x, z]`); ReLU after layers 0-6; layer 7
//! maps to one output through `tanh`. `x` is a point in the normalized object frame (unit
//! sphere), the output the (clamped-trained) signed distance in that frame, negative inside.
//!
//! One batched pass gives the SDF of N points with one code, and from the stored activations
//! a second pass gives the analytic ds/dx (3) and ds/dz (D) of every point, or the gradients of
//! a training loss with respect to all weights.

use crate::gemm::{Backend, Epilogue, Init, InitF32, gemm_f32, gemm_fused, gemm_tn_acc};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Code dimension of the NF-DeepSDF models (the paper's 16; the flow G_phi is built for it)
/// and the default of a decoder.
pub const CODE_DIM: usize = 16;
/// Largest supported code dimension.
pub const MAX_CODE_DIM: usize = 256;
/// Number of fully connected layers.
pub const N_LAYERS: usize = 8;
/// The layer whose input re-injects `[x, z]`.
pub const SKIP_LAYER: usize = 4;
/// Columns of the input-gradient blocks of the backward pass for code dimension `d`:
/// `[ds/dz (d), ds/dx (3), 0...]`, padded to whole SIMD vectors (24 for d = 16).
fn in_pad(d: usize) -> usize {
    (d + 3).div_ceil(8) * 8
}

/// One fully connected layer, `out = W in + b`.
#[derive(Debug, Clone, PartialEq)]
pub struct Linear {
    /// Input size.
    pub n_in: usize,
    /// Output size.
    pub n_out: usize,
    /// Weights, `n_out x n_in`, row-major.
    pub w: Vec<f64>,
    /// Biases, `n_out`.
    pub b: Vec<f64>,
    /// Transposed weights (`n_in x n_out`), kept in sync by [`Decoder::refresh`].
    wt: Vec<f64>,
    /// Layers 0 and 4 only: the weights of the `[x, z]` input as `n_out x in_pad(d)`, columns
    /// reordered to `[z, x, 0]` (the backward pass's input-gradient block).
    w_in: Vec<f64>,
    /// `wt` and `b` rounded to f32 ([`Decoder::forward_f32`]).
    wt32: Vec<f32>,
    b32: Vec<f32>,
}

impl Linear {
    fn new(n_in: usize, n_out: usize) -> Linear {
        Linear {
            n_in,
            n_out,
            w: vec![0.0; n_in * n_out],
            b: vec![0.0; n_out],
            wt: vec![0.0; n_in * n_out],
            w_in: Vec::new(),
            wt32: Vec::new(),
            b32: Vec::new(),
        }
    }
    fn refresh(&mut self, has_input: bool, d: usize) {
        for j in 0..self.n_out {
            for i in 0..self.n_in {
                self.wt[i * self.n_out + j] = self.w[j * self.n_in + i];
            }
        }
        self.wt32.clear();
        self.wt32.extend(self.wt.iter().map(|&v| v as f32));
        self.b32.clear();
        self.b32.extend(self.b.iter().map(|&v| v as f32));
        self.w_in.clear();
        if has_input {
            // The [x, z] input occupies the last 3 + d columns of W.
            let off = self.n_in - (3 + d);
            let p = in_pad(d);
            self.w_in.resize(self.n_out * p, 0.0);
            for j in 0..self.n_out {
                let row = &self.w[j * self.n_in + off..(j + 1) * self.n_in];
                self.w_in[j * p..j * p + d].copy_from_slice(&row[3..]);
                self.w_in[j * p + d..j * p + d + 3].copy_from_slice(&row[..3]);
            }
        }
    }
}

/// The decoder network F_theta.
#[derive(Debug, Clone, PartialEq)]
pub struct Decoder {
    /// Hidden width.
    pub width: usize,
    /// Code dimension D.
    pub code_dim: usize,
    /// The 8 layers.
    pub layers: Vec<Linear>,
    /// Matrix-product backend.
    pub backend: Backend,
}

/// Per-layer `(n_in, n_out)` for a width and a code dimension.
pub fn layer_shapes(width: usize, code_dim: usize) -> Vec<(usize, usize)> {
    let input = 3 + code_dim;
    (0..N_LAYERS)
        .map(|l| match l {
            0 => (input, width),
            SKIP_LAYER => (width + input, width),
            7 => (width, 1),
            _ => (width, width),
        })
        .collect()
}

/// Gradients of a loss with respect to every decoder parameter (same layout as the layers).
#[derive(Debug, Clone, PartialEq)]
pub struct DecoderGrads {
    /// Per layer `(dW, db)`.
    pub layers: Vec<(Vec<f64>, Vec<f64>)>,
}

impl DecoderGrads {
    /// Zero gradients for a decoder of this width and code dimension.
    pub fn zeros(width: usize, code_dim: usize) -> DecoderGrads {
        DecoderGrads {
            layers: layer_shapes(width, code_dim)
                .into_iter()
                .map(|(i, o)| (vec![0.0; i * o], vec![0.0; o]))
                .collect(),
        }
    }
    /// Sets all entries to zero.
    pub fn clear(&mut self) {
        for (w, b) in &mut self.layers {
            w.fill(0.0);
            b.fill(0.0);
        }
    }
}

/// Preallocated buffers for batched passes of up to `capacity` points; reusing one avoids any
/// allocation per call.
#[derive(Debug, Clone)]
pub struct Workspace {
    capacity: usize,
    width: usize,
    code_dim: usize,
    n: usize,
    /// Points of the last forward pass (`n x 3`).
    x: Vec<f64>,
    /// Post-activations of layers 0-6, each `capacity x width`.
    acts: Vec<Vec<f64>>,
    /// Output s (after tanh).
    out: Vec<f64>,
    g_a: Vec<f64>,
    g_b: Vec<f64>,
    /// Input gradients `[ds/dz, ds/dx, 0]` (`capacity x in_pad(d)`) through layer 4 and
    /// layer 0.
    g_in4: Vec<f64>,
    g_in0: Vec<f64>,
    c0: Vec<f64>,
    c4: Vec<f64>,
    z: Vec<f64>,
    /// dL/ds = 1 for every row ([`Decoder::backward_unit`]).
    ones: Vec<f64>,
}

impl Workspace {
    /// Buffers for up to `capacity` points at `width` and code dimension `code_dim`.
    pub fn new(width: usize, code_dim: usize, capacity: usize) -> Workspace {
        let p = in_pad(code_dim);
        Workspace {
            capacity,
            width,
            code_dim,
            n: 0,
            x: vec![0.0; capacity * 3],
            acts: (0..N_LAYERS - 1)
                .map(|_| vec![0.0; capacity * width])
                .collect(),
            out: vec![0.0; capacity],
            g_a: vec![0.0; capacity * width],
            g_b: vec![0.0; capacity * width],
            g_in4: vec![0.0; capacity * p],
            g_in0: vec![0.0; capacity * p],
            c0: vec![0.0; width],
            c4: vec![0.0; width],
            z: vec![0.0; code_dim],
            ones: vec![1.0; capacity],
        }
    }
    /// Maximum batch size.
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    /// Outputs s of the last forward pass.
    pub fn sdf(&self) -> &[f64] {
        &self.out[..self.n]
    }
}

/// Preallocated buffers for [`Decoder::forward_f32`] of up to `capacity` points.
#[derive(Debug, Clone)]
pub struct WorkspaceF32 {
    capacity: usize,
    width: usize,
    code_dim: usize,
    n: usize,
    x: Vec<f32>,
    /// Post-activations of layers 0-6, each `capacity x width`.
    acts: Vec<Vec<f32>>,
    c0: Vec<f32>,
    c4: Vec<f32>,
    out: Vec<f64>,
}

impl WorkspaceF32 {
    /// Buffers for up to `capacity` points at `width` and code dimension `code_dim`.
    pub fn new(width: usize, code_dim: usize, capacity: usize) -> WorkspaceF32 {
        WorkspaceF32 {
            capacity,
            width,
            code_dim,
            n: 0,
            x: vec![0.0; capacity * 3],
            acts: (0..N_LAYERS - 1)
                .map(|_| vec![0.0; capacity * width])
                .collect(),
            c0: vec![0.0; width],
            c4: vec![0.0; width],
            out: vec![0.0; capacity],
        }
    }
    /// Maximum batch size.
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    /// Outputs s of the last pass.
    pub fn sdf(&self) -> &[f64] {
        &self.out[..self.n]
    }
}

impl Decoder {
    /// A randomly initialised decoder (He-uniform hidden layers, small output layer, biases
    /// zero), deterministic for a seed.
    pub fn new(width: usize, code_dim: usize, seed: u64) -> Decoder {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut layers: Vec<Linear> = layer_shapes(width, code_dim)
            .into_iter()
            .map(|(i, o)| Linear::new(i, o))
            .collect();
        for (l, layer) in layers.iter_mut().enumerate() {
            let bound = if l == N_LAYERS - 1 {
                (1.0 / layer.n_in as f64).sqrt()
            } else {
                (6.0 / layer.n_in as f64).sqrt()
            };
            for w in &mut layer.w {
                *w = (rng.random::<f64>() * 2.0 - 1.0) * bound;
            }
        }
        let mut d = Decoder {
            width,
            code_dim,
            layers,
            backend: Backend::default(),
        };
        d.refresh();
        d
    }

    /// Builds a decoder from explicit layers (shapes checked).
    pub fn from_layers(
        width: usize,
        code_dim: usize,
        params: Vec<(Vec<f64>, Vec<f64>)>,
    ) -> Result<Decoder, String> {
        if code_dim == 0 || code_dim > MAX_CODE_DIM {
            return Err(format!(
                "code dimension {code_dim} unsupported (1..={MAX_CODE_DIM})"
            ));
        }
        let shapes = layer_shapes(width, code_dim);
        if params.len() != shapes.len() {
            return Err(format!(
                "{} layers, expected {}",
                params.len(),
                shapes.len()
            ));
        }
        let mut layers = Vec::new();
        for (l, ((w, b), (i, o))) in params.into_iter().zip(shapes).enumerate() {
            if w.len() != i * o || b.len() != o {
                return Err(format!(
                    "layer {l}: weight {} bias {}, expected {}x{} and {}",
                    w.len(),
                    b.len(),
                    o,
                    i,
                    o
                ));
            }
            if w.iter().chain(&b).any(|v| !v.is_finite()) {
                return Err(format!("layer {l}: non-finite parameter"));
            }
            let mut lin = Linear::new(i, o);
            lin.w = w;
            lin.b = b;
            layers.push(lin);
        }
        let mut d = Decoder {
            width,
            code_dim,
            layers,
            backend: Backend::default(),
        };
        d.refresh();
        Ok(d)
    }

    /// Re-derives internal caches after the public weights were changed.
    pub fn refresh(&mut self) {
        let d = self.code_dim;
        for (i, l) in self.layers.iter_mut().enumerate() {
            l.refresh(i == 0 || i == SKIP_LAYER, d);
        }
    }

    /// Number of parameters.
    pub fn n_params(&self) -> usize {
        self.layers.iter().map(|l| l.w.len() + l.b.len()).sum()
    }

    /// A workspace sized for this decoder.
    pub fn workspace(&self, capacity: usize) -> Workspace {
        Workspace::new(self.width, self.code_dim, capacity)
    }

    /// A workspace for [`Decoder::forward_f32`].
    pub fn workspace_f32(&self, capacity: usize) -> WorkspaceF32 {
        WorkspaceF32::new(self.width, self.code_dim, capacity)
    }

    /// [`Decoder::forward`] with the hidden layers in f32: the code's contributions to
    /// layers 0 and 4 and the output layer (dot product and `tanh`) in f64, the points and the
    /// hidden activations rounded to f32, every hidden product on the f32 SIMD kernel
    /// ([`crate::gemm::gemm_f32`], twice the lanes of f64). The SDF agrees with the f64 pass
    /// to about 1e-6 (tested); there is no backward pass in f32 (Jacobians stay f64).
    pub fn forward_f32(&self, points: &[[f64; 3]], z: &[f64], ws: &mut WorkspaceF32) {
        let n = points.len();
        let cd = self.code_dim;
        assert!(
            n <= ws.capacity && ws.width == self.width && ws.code_dim == cd && z.len() == cd,
            "workspace too small or code of the wrong dimension"
        );
        let w = self.width;
        ws.n = n;
        for (i, p) in points.iter().enumerate() {
            for k in 0..3 {
                ws.x[3 * i + k] = p[k] as f32;
            }
        }
        let l0 = &self.layers[0];
        let l4 = &self.layers[SKIP_LAYER];
        for j in 0..w {
            let mut c = l0.b[j];
            let mut c4 = l4.b[j];
            for k in 0..cd {
                c += l0.w[j * l0.n_in + 3 + k] * z[k];
                c4 += l4.w[j * l4.n_in + w + 3 + k] * z[k];
            }
            ws.c0[j] = c as f32;
            ws.c4[j] = c4 as f32;
        }
        gemm_f32(
            n,
            3,
            w,
            &ws.x,
            3,
            &l0.wt32,
            w,
            &mut ws.acts[0],
            w,
            InitF32::Row(&ws.c0),
            true,
        );
        for l in 1..N_LAYERS - 1 {
            let (prev, rest) = ws.acts.split_at_mut(l);
            let a_in = &prev[l - 1];
            let a_out = &mut rest[0];
            let lay = &self.layers[l];
            if l == SKIP_LAYER {
                let c4 = InitF32::Row(&ws.c4);
                gemm_f32(n, w, w, a_in, w, &lay.wt32, w, a_out, w, c4, false);
                let wx = &lay.wt32[w * w..];
                gemm_f32(
                    n,
                    3,
                    w,
                    &ws.x,
                    3,
                    wx,
                    w,
                    a_out,
                    w,
                    InitF32::Accumulate,
                    true,
                );
            } else {
                let b = InitF32::Row(&lay.b32);
                gemm_f32(n, w, w, a_in, w, &lay.wt32, w, a_out, w, b, true);
            }
        }
        let l7 = &self.layers[N_LAYERS - 1];
        let a6 = &ws.acts[N_LAYERS - 2];
        for r in 0..n {
            let mut o = l7.b[0];
            for (a, b) in a6[r * w..r * w + w].iter().zip(&l7.w) {
                o += *a as f64 * b;
            }
            ws.out[r] = o.tanh();
        }
    }

    /// Decoder input dimension, `3 + code_dim`.
    pub fn input_dim(&self) -> usize {
        3 + self.code_dim
    }

    /// Forward pass: SDF of `points` (normalized frame) for code `z`, into `ws.sdf()`.
    ///
    /// Panics if `points.len() > ws.capacity()`, the workspace was made for another decoder
    /// shape or `z` has the wrong length (programming errors, not data errors).
    pub fn forward(&self, points: &[[f64; 3]], z: &[f64], ws: &mut Workspace) {
        let n = points.len();
        let cd = self.code_dim;
        assert!(
            n <= ws.capacity && ws.width == self.width && ws.code_dim == cd && z.len() == cd,
            "workspace too small or code of the wrong dimension"
        );
        let w = self.width;
        ws.n = n;
        ws.z.copy_from_slice(z);
        for (i, p) in points.iter().enumerate() {
            ws.x[3 * i..3 * i + 3].copy_from_slice(p);
        }
        // Code contributions of layers 0 and 4 are the same for every point.
        let l0 = &self.layers[0];
        let l4 = &self.layers[SKIP_LAYER];
        for j in 0..w {
            let mut c = l0.b[j];
            let mut c4 = l4.b[j];
            for k in 0..cd {
                c += l0.w[j * l0.n_in + 3 + k] * z[k];
                c4 += l4.w[j * l4.n_in + w + 3 + k] * z[k];
            }
            ws.c0[j] = c;
            ws.c4[j] = c4;
        }
        // Layer 0: a0 = relu(c0 + x W0x^T), bias and ReLU fused into the product.
        let be = self.backend;
        gemm_fused(
            be,
            n,
            3,
            w,
            &ws.x,
            3,
            &l0.wt,
            w,
            &mut ws.acts[0],
            w,
            Init::Row(&ws.c0),
            Epilogue::Relu,
        );
        for l in 1..N_LAYERS - 1 {
            let (prev, rest) = ws.acts.split_at_mut(l);
            let a_in = &prev[l - 1];
            let a_out = &mut rest[0];
            let lay = &self.layers[l];
            if l == SKIP_LAYER {
                // c4 + a3 W4a^T, then the x part of the re-injected input (rows w..w+3 of
                // W4^T) and the ReLU.
                let (i4, e4) = (Init::Row(&ws.c4), Epilogue::None);
                gemm_fused(be, n, w, w, a_in, w, &lay.wt, w, a_out, w, i4, e4);
                let (x, wx) = (&ws.x, &lay.wt[w * w..]);
                let (ia, er) = (Init::Accumulate, Epilogue::Relu);
                gemm_fused(be, n, 3, w, x, 3, wx, w, a_out, w, ia, er);
            } else {
                let (ib, er) = (Init::Row(&lay.b), Epilogue::Relu);
                gemm_fused(be, n, w, w, a_in, w, &lay.wt, w, a_out, w, ib, er);
            }
        }
        let l7 = &self.layers[N_LAYERS - 1];
        let a6 = &ws.acts[N_LAYERS - 2];
        for r in 0..n {
            let mut o = l7.b[0];
            for (a, b) in a6[r * w..r * w + w].iter().zip(&l7.w) {
                o += a * b;
            }
            ws.out[r] = o.tanh();
        }
    }

    /// Backward pass after [`Decoder::forward`] on the same workspace.
    ///
    /// `seed[i]` is dL/ds for point i (use 1 for plain Jacobians). Writes per point
    /// `seed[i] * ds_i/dx_i` into `jac_x` (`n x 3`) and `seed[i] * ds_i/dz` into `jac_z`
    /// (row-major `n x code_dim`) when given, and accumulates dL/dtheta into `grads` when
    /// given.
    pub fn backward(
        &self,
        ws: &mut Workspace,
        seed: &[f64],
        jac_x: Option<&mut [[f64; 3]]>,
        jac_z: Option<&mut [f64]>,
        grads: Option<&mut DecoderGrads>,
    ) {
        self.backward_impl(ws, Some(seed), jac_x, jac_z, grads);
    }

    /// [`Decoder::backward`] with `dL/ds = 1` for every point: the plain Jacobians.
    pub fn backward_unit(
        &self,
        ws: &mut Workspace,
        jac_x: Option<&mut [[f64; 3]]>,
        jac_z: Option<&mut [f64]>,
    ) {
        self.backward_impl(ws, None, jac_x, jac_z, None);
    }

    fn backward_impl(
        &self,
        ws: &mut Workspace,
        seed: Option<&[f64]>,
        mut jac_x: Option<&mut [[f64; 3]]>,
        mut jac_z: Option<&mut [f64]>,
        mut grads: Option<&mut DecoderGrads>,
    ) {
        let n = ws.n;
        let w = self.width;
        let cd = self.code_dim;
        let ip = in_pad(cd);
        let be = self.backend;
        let ones = std::mem::take(&mut ws.ones);
        let seed = seed.unwrap_or(&ones[..n]);
        // g_a holds dL/d(pre-activation) of the current layer.
        let l7 = &self.layers[N_LAYERS - 1];
        {
            let a6 = &ws.acts[N_LAYERS - 2];
            for r in 0..n {
                let s = ws.out[r];
                let g7 = seed[r] * (1.0 - s * s);
                if let Some(g) = grads.as_deref_mut() {
                    let (dw, db) = &mut g.layers[N_LAYERS - 1];
                    db[0] += g7;
                    for (d, a) in dw.iter_mut().zip(&a6[r * w..r * w + w]) {
                        *d += g7 * a;
                    }
                }
                let g_row = &mut ws.g_a[r * w..r * w + w];
                for ((g, a), wj) in g_row.iter_mut().zip(&a6[r * w..r * w + w]).zip(&l7.w) {
                    let v = g7 * wj;
                    *g = if *a > 0.0 { v } else { 0.0 };
                }
            }
        }
        let want_jac = jac_x.is_some() || jac_z.is_some();
        // Layers 6 down to 1: g_a is dL/dpre_l; propagate to dL/dpre_{l-1}.
        for l in (1..N_LAYERS - 1).rev() {
            let lay = &self.layers[l];
            let a_in = &ws.acts[l - 1];
            if let Some(g) = grads.as_deref_mut() {
                let (dw, db) = &mut g.layers[l];
                for r in 0..n {
                    for (d, gv) in db.iter_mut().zip(&ws.g_a[r * w..r * w + w]) {
                        *d += gv;
                    }
                }
                gemm_tn_acc(n, w, w, &ws.g_a, w, a_in, w, dw, lay.n_in);
                if l == SKIP_LAYER {
                    // x columns (w..w+3) and the code columns (w+3..), z shared by all rows.
                    gemm_tn_acc(n, w, 3, &ws.g_a, w, &ws.x, 3, &mut dw[w..], lay.n_in);
                    for r in 0..n {
                        for j in 0..w {
                            let gv = ws.g_a[r * w + j];
                            if gv != 0.0 {
                                let row = &mut dw[j * lay.n_in + w + 3..(j + 1) * lay.n_in];
                                for (d, zk) in row.iter_mut().zip(&ws.z) {
                                    *d += gv * zk;
                                }
                            }
                        }
                    }
                }
            }
            // dL/dpre_{l-1} = mask(a_{l-1} > 0) * (g_a W_l), the mask fused into the product.
            let mask = Epilogue::Mask(a_in, w);
            gemm_fused(
                be,
                n,
                w,
                w,
                &ws.g_a,
                w,
                &lay.w,
                lay.n_in,
                &mut ws.g_b,
                w,
                Init::Zero,
                mask,
            );
            if l == SKIP_LAYER && want_jac {
                // The re-injected input's gradient, [z, x, 0] columns.
                let (gi, ie) = (&mut ws.g_in4, (Init::Zero, Epilogue::None));
                gemm_fused(be, n, w, ip, &ws.g_a, w, &lay.w_in, ip, gi, ip, ie.0, ie.1);
            }
            std::mem::swap(&mut ws.g_a, &mut ws.g_b);
        }
        // Layer 0.
        let l0 = &self.layers[0];
        if let Some(g) = grads {
            let (dw, db) = &mut g.layers[0];
            for r in 0..n {
                for j in 0..w {
                    let gv = ws.g_a[r * w + j];
                    if gv == 0.0 {
                        continue;
                    }
                    db[j] += gv;
                    let row = &mut dw[j * (3 + cd)..(j + 1) * (3 + cd)];
                    for k in 0..3 {
                        row[k] += gv * ws.x[3 * r + k];
                    }
                    for k in 0..cd {
                        row[3 + k] += gv * ws.z[k];
                    }
                }
            }
        }
        if want_jac {
            let (gi, ie) = (&mut ws.g_in0, (Init::Zero, Epilogue::None));
            gemm_fused(be, n, w, ip, &ws.g_a, w, &l0.w_in, ip, gi, ip, ie.0, ie.1);
            // Sum of the two paths (layer 4's first, as the chain rule is accumulated).
            for r in 0..n {
                let g4 = &ws.g_in4[r * ip..(r + 1) * ip];
                let g0 = &ws.g_in0[r * ip..(r + 1) * ip];
                if let Some(jz) = jac_z.as_deref_mut() {
                    let row = &mut jz[r * cd..(r + 1) * cd];
                    for k in 0..cd {
                        row[k] = g4[k] + g0[k];
                    }
                }
                if let Some(jx) = jac_x.as_deref_mut() {
                    for k in 0..3 {
                        jx[r][k] = g4[cd + k] + g0[cd + k];
                    }
                }
            }
        }
        ws.ones = ones;
    }

    /// Convenience: SDF values of `points` for code `z` (allocates; not for hot loops).
    pub fn sdf(&self, points: &[[f64; 3]], z: &[f64]) -> Vec<f64> {
        let mut out = Vec::with_capacity(points.len());
        let mut ws = self.workspace(points.len().clamp(1, 4096));
        for chunk in points.chunks(4096) {
            self.forward(chunk, z, &mut ws);
            out.extend_from_slice(ws.sdf());
        }
        out
    }
}
