//! Small dense row-major matrix products used by the decoder.
//!
//! Three backends compute the same products:
//! * [`Backend::Simd`] (default): register-blocked row kernels on `pulp`'s safe, runtime-
//!   dispatched SIMD (AVX-512 / AVX2+FMA / scalar). Every output element is one chain of
//!   fused multiply-adds in the same order on every instruction set, so the results are
//!   bit-identical across platforms (the scalar tail uses `f64::mul_add` too).
//! * [`Backend::Native`]: plain loops whose inner loop is a contiguous axpy (SSE2 on the
//!   baseline target; portable reference).
//! * [`Backend::Faer`]: faer's matmul, sequential. Measured hazard: faer 0.24's x86 kernels
//!   (`private-gemm-x86`, hand-written assembly) return with the AVX-512 upper register state
//!   dirty (no `vzeroupper`), after which every SSE-encoded instruction, glibc's `exp`/`log`
//!   included, pays AVX-SSE transition penalties: the flow's w -> z took 1.6-4.5 ms instead
//!   of 0.1 ms after one decoder pass (`examples/flow_timing.rs native|faer`). The `Simd`
//!   backend's dispatched functions are compiled by LLVM, which emits `vzeroupper` on return.

/// Which matrix-product implementation the decoder uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Backend {
    /// Hand-written loops.
    Native,
    /// faer `matmul` with `Par::Seq` (leaves the AVX upper state dirty; see the module doc).
    Faer,
    /// Runtime-dispatched SIMD row kernels (default).
    #[default]
    Simd,
}

/// How the accumulators of a product start.
#[derive(Debug, Clone, Copy)]
pub enum Init<'a> {
    /// From zero: `C` is overwritten.
    Zero,
    /// From `C`: `C += A B`.
    Accumulate,
    /// From a row broadcast to every output row (`m` values): `C = 1 r^T + A B` (biases).
    Row(&'a [f64]),
}

/// What happens to every output element before it is stored.
#[derive(Debug, Clone, Copy)]
pub enum Epilogue<'a> {
    /// Stored as is.
    None,
    /// ReLU: `v if v > 0 else 0` (NaN gives 0).
    Relu,
    /// ReLU derivative mask `(M, ldm)`: `v if M[r][j] > 0 else 0`.
    Mask(&'a [f64], usize),
}

/// Operands of one product (shared by the kernels below).
#[derive(Clone, Copy)]
struct Operands<'a> {
    n: usize,
    k: usize,
    a: &'a [f64],
    lda: usize,
    b: &'a [f64],
    ldb: usize,
    ldc: usize,
    init: Init<'a>,
    epi: Epilogue<'a>,
}

/// The SIMD kernel as a `pulp` operation: `C[n x m] = init + A[n x k] B[k x m]`, then the
/// epilogue.
struct SimdGemm<'a> {
    op: Operands<'a>,
    m: usize,
    c: &'a mut [f64],
}

/// Vectors per register block of one output row.
const NB: usize = 4;

/// The initial accumulators of output row `r`, columns `col..col + B * lanes`.
#[inline(always)]
fn init_block<S: pulp::Simd, const B: usize>(
    simd: S,
    op: &Operands,
    c: &[f64],
    r: usize,
    col: usize,
) -> [S::f64s; B] {
    let lanes = S::F64_LANES;
    let mut x = [simd.splat_f64s(0.0); B];
    let src = match op.init {
        Init::Zero => return x,
        Init::Accumulate => &c[r * op.ldc + col..r * op.ldc + col + B * lanes],
        Init::Row(row) => &row[col..col + B * lanes],
    };
    let (v, _) = S::as_simd_f64s(src);
    x.copy_from_slice(&v[..B]);
    x
}

/// Applies the epilogue to row `r`'s block and stores it.
#[inline(always)]
fn store_block<S: pulp::Simd, const B: usize>(
    simd: S,
    op: &Operands,
    c: &mut [f64],
    r: usize,
    col: usize,
    mut x: [S::f64s; B],
) {
    let lanes = S::F64_LANES;
    let zero = simd.splat_f64s(0.0);
    match op.epi {
        Epilogue::None => {}
        Epilogue::Relu => {
            for v in x.iter_mut() {
                *v = simd.select_f64s(simd.greater_than_f64s(*v, zero), *v, zero);
            }
        }
        Epilogue::Mask(mm, ldm) => {
            let (mv, _) = S::as_simd_f64s(&mm[r * ldm + col..r * ldm + col + B * lanes]);
            for (v, m) in x.iter_mut().zip(mv) {
                *v = simd.select_f64s(simd.greater_than_f64s(*m, zero), *v, zero);
            }
        }
    }
    let (out, _) = S::as_mut_simd_f64s(&mut c[r * op.ldc + col..r * op.ldc + col + B * lanes]);
    out[..B].copy_from_slice(&x);
}

/// Columns `col..col + B * lanes` of every output row: rows in pairs share each load of B
/// (the kernel is load-bound otherwise), then the odd row. Every output element is the same
/// chain of fused multiply-adds (from its initial value, over `i = 0..k` in order) however the
/// rows and columns are blocked.
#[inline(always)]
fn column_block<S: pulp::Simd, const B: usize>(simd: S, op: &Operands, c: &mut [f64], col: usize) {
    let lanes = S::F64_LANES;
    let (n, k) = (op.n, op.k);
    let mut r = 0;
    while r + 2 <= n {
        let mut x0 = init_block::<S, B>(simd, op, c, r, col);
        let mut x1 = init_block::<S, B>(simd, op, c, r + 1, col);
        let a0 = &op.a[r * op.lda..r * op.lda + k];
        let a1 = &op.a[(r + 1) * op.lda..(r + 1) * op.lda + k];
        for i in 0..k {
            let s0 = simd.splat_f64s(a0[i]);
            let s1 = simd.splat_f64s(a1[i]);
            let o = i * op.ldb + col;
            let (bh, _) = S::as_simd_f64s(&op.b[o..o + B * lanes]);
            for j in 0..B {
                x0[j] = simd.mul_add_f64s(s0, bh[j], x0[j]);
                x1[j] = simd.mul_add_f64s(s1, bh[j], x1[j]);
            }
        }
        store_block::<S, B>(simd, op, c, r, col, x0);
        store_block::<S, B>(simd, op, c, r + 1, col, x1);
        r += 2;
    }
    if r < n {
        let mut x0 = init_block::<S, B>(simd, op, c, r, col);
        let a0 = &op.a[r * op.lda..r * op.lda + k];
        for (i, &av) in a0.iter().enumerate() {
            let s0 = simd.splat_f64s(av);
            let o = i * op.ldb + col;
            let (bh, _) = S::as_simd_f64s(&op.b[o..o + B * lanes]);
            for j in 0..B {
                x0[j] = simd.mul_add_f64s(s0, bh[j], x0[j]);
            }
        }
        store_block::<S, B>(simd, op, c, r, col, x0);
    }
}

/// The initial value of one output element (scalar paths).
#[inline(always)]
fn init_scalar(op: &Operands, c: &[f64], r: usize, col: usize) -> f64 {
    match op.init {
        Init::Zero => 0.0,
        Init::Accumulate => c[r * op.ldc + col],
        Init::Row(row) => row[col],
    }
}

/// The epilogue of one output element (scalar paths).
#[inline(always)]
fn epilogue_scalar(op: &Operands, r: usize, col: usize, v: f64) -> f64 {
    match op.epi {
        Epilogue::None => v,
        Epilogue::Relu => {
            if v > 0.0 {
                v
            } else {
                0.0
            }
        }
        Epilogue::Mask(mm, ldm) => {
            if mm[r * ldm + col] > 0.0 {
                v
            } else {
                0.0
            }
        }
    }
}

impl pulp::WithSimd for SimdGemm<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) {
        let SimdGemm { op, m, c } = self;
        let lanes = S::F64_LANES;
        let nv = m / lanes; // full vectors per row
        let m_full = nv * lanes;
        // Blocks of NB vectors held in registers over the whole k loop, then one block of
        // the remaining 1-3 vectors. No skipping of ReLU zeros: the branch mispredicts on
        // about half of the entries and costs more than the fused multiply-adds it saves.
        let mut v0 = 0;
        while v0 < nv {
            let nb = (nv - v0).min(NB);
            let col = v0 * lanes;
            match nb {
                4 => column_block::<S, 4>(simd, &op, c, col),
                3 => column_block::<S, 3>(simd, &op, c, col),
                2 => column_block::<S, 2>(simd, &op, c, col),
                _ => column_block::<S, 1>(simd, &op, c, col),
            }
            v0 += nb;
        }
        for r in 0..op.n {
            for col in m_full..m {
                let mut acc = init_scalar(&op, c, r, col);
                for i in 0..op.k {
                    acc = op.a[r * op.lda + i].mul_add(op.b[i * op.ldb + col], acc);
                }
                c[r * op.ldc + col] = epilogue_scalar(&op, r, col, acc);
            }
        }
    }
}

/// `C[n x m] (+)= A[n x k] * B[k x m]`, all row-major with the given row strides.
/// With `accumulate == false`, `C` is overwritten.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    backend: Backend,
    n: usize,
    k: usize,
    m: usize,
    a: &[f64],
    lda: usize,
    b: &[f64],
    ldb: usize,
    c: &mut [f64],
    ldc: usize,
    accumulate: bool,
) {
    let init = if accumulate {
        Init::Accumulate
    } else {
        Init::Zero
    };
    gemm_fused(
        backend,
        n,
        k,
        m,
        a,
        lda,
        b,
        ldb,
        c,
        ldc,
        init,
        Epilogue::None,
    );
}

/// `C[n x m] = epilogue(init + A[n x k] * B[k x m])`, row-major with the given strides: one
/// pass over `C` instead of a bias copy, the product and a ReLU (or mask) pass. On the `Simd`
/// backend every element is one chain of fused multiply-adds from its initial value, so the
/// result is bit-identical to the separate passes.
#[allow(clippy::too_many_arguments)]
pub fn gemm_fused(
    backend: Backend,
    n: usize,
    k: usize,
    m: usize,
    a: &[f64],
    lda: usize,
    b: &[f64],
    ldb: usize,
    c: &mut [f64],
    ldc: usize,
    init: Init,
    epi: Epilogue,
) {
    if n == 0 || m == 0 {
        return;
    }
    let op = Operands {
        n,
        k,
        a,
        lda,
        b,
        ldb,
        ldc,
        init,
        epi,
    };
    if backend == Backend::Simd {
        pulp::Arch::new().dispatch(SimdGemm { op, m, c });
        return;
    }
    // Reference backends: initial values, the accumulating product, then the epilogue.
    for r in 0..n {
        for col in 0..m {
            c[r * ldc + col] = init_scalar(&op, c, r, col);
        }
    }
    if k > 0 {
        match backend {
            Backend::Faer => {
                use faer::{Accum, MatMut, MatRef, Par};
                let a =
                    MatRef::from_row_major_slice_with_stride(&a[..(n - 1) * lda + k], n, k, lda);
                let b =
                    MatRef::from_row_major_slice_with_stride(&b[..(k - 1) * ldb + m], k, m, ldb);
                // faer 0.24.4's `from_row_major_slice_with_stride_mut` builds a column-major
                // view (row stride 1), so build the row-major view as a transposed
                // column-major one.
                let cm = MatMut::from_column_major_slice_with_stride_mut(
                    &mut c[..(n - 1) * ldc + m],
                    m,
                    n,
                    ldc,
                )
                .transpose_mut();
                faer::linalg::matmul::matmul(cm, Accum::Add, a, b, 1.0, Par::Seq);
            }
            _ => {
                for r in 0..n {
                    let crow = &mut c[r * ldc..r * ldc + m];
                    let arow = &a[r * lda..r * lda + k];
                    for (i, &av) in arow.iter().enumerate() {
                        if av == 0.0 {
                            continue; // ReLU zeros are common
                        }
                        let brow = &b[i * ldb..i * ldb + m];
                        for (cv, &bv) in crow.iter_mut().zip(brow) {
                            *cv += av * bv;
                        }
                    }
                }
            }
        }
    }
    if !matches!(epi, Epilogue::None) {
        for r in 0..n {
            for col in 0..m {
                c[r * ldc + col] = epilogue_scalar(&op, r, col, c[r * ldc + col]);
            }
        }
    }
}

/// How the accumulators of an f32 product ([`gemm_f32`]) start.
#[derive(Debug, Clone, Copy)]
pub enum InitF32<'a> {
    /// From `C`: `C += A B`.
    Accumulate,
    /// From a row broadcast to every output row (biases).
    Row(&'a [f32]),
}

/// Operands of one f32 product.
#[derive(Clone, Copy)]
struct OperandsF32<'a> {
    n: usize,
    k: usize,
    a: &'a [f32],
    lda: usize,
    b: &'a [f32],
    ldb: usize,
    ldc: usize,
    init: InitF32<'a>,
    relu: bool,
}

/// The f32 SIMD kernel: `C[n x m] = relu?(init + A[n x k] B[k x m])`.
struct SimdGemmF32<'a> {
    op: OperandsF32<'a>,
    m: usize,
    c: &'a mut [f32],
}

#[inline(always)]
fn init_block_f32<S: pulp::Simd, const B: usize>(
    simd: S,
    op: &OperandsF32,
    c: &[f32],
    r: usize,
    col: usize,
) -> [S::f32s; B] {
    let lanes = S::F32_LANES;
    let mut x = [simd.splat_f32s(0.0); B];
    let src = match op.init {
        InitF32::Accumulate => &c[r * op.ldc + col..r * op.ldc + col + B * lanes],
        InitF32::Row(row) => &row[col..col + B * lanes],
    };
    let (v, _) = S::as_simd_f32s(src);
    x.copy_from_slice(&v[..B]);
    x
}

#[inline(always)]
fn store_block_f32<S: pulp::Simd, const B: usize>(
    simd: S,
    op: &OperandsF32,
    c: &mut [f32],
    r: usize,
    col: usize,
    mut x: [S::f32s; B],
) {
    let lanes = S::F32_LANES;
    if op.relu {
        let zero = simd.splat_f32s(0.0);
        for v in x.iter_mut() {
            *v = simd.select_f32s(simd.greater_than_f32s(*v, zero), *v, zero);
        }
    }
    let (out, _) = S::as_mut_simd_f32s(&mut c[r * op.ldc + col..r * op.ldc + col + B * lanes]);
    out[..B].copy_from_slice(&x);
}

/// The f32 analogue of [`column_block`]: rows in pairs, one chain of fused multiply-adds per
/// output element in the same order on every instruction set.
#[inline(always)]
fn column_block_f32<S: pulp::Simd, const B: usize>(
    simd: S,
    op: &OperandsF32,
    c: &mut [f32],
    col: usize,
) {
    let lanes = S::F32_LANES;
    let (n, k) = (op.n, op.k);
    let mut r = 0;
    // Rows in fours: with 16 lanes a width-32 row is only 2 vectors, and two rows per load
    // of B would leave the kernel load-bound.
    while r + 4 <= n {
        let mut x = [
            init_block_f32::<S, B>(simd, op, c, r, col),
            init_block_f32::<S, B>(simd, op, c, r + 1, col),
            init_block_f32::<S, B>(simd, op, c, r + 2, col),
            init_block_f32::<S, B>(simd, op, c, r + 3, col),
        ];
        for i in 0..k {
            let o = i * op.ldb + col;
            let (bh, _) = S::as_simd_f32s(&op.b[o..o + B * lanes]);
            for (q, xq) in x.iter_mut().enumerate() {
                let sq = simd.splat_f32s(op.a[(r + q) * op.lda + i]);
                for j in 0..B {
                    xq[j] = simd.mul_add_f32s(sq, bh[j], xq[j]);
                }
            }
        }
        for (q, xq) in x.into_iter().enumerate() {
            store_block_f32::<S, B>(simd, op, c, r + q, col, xq);
        }
        r += 4;
    }
    while r + 2 <= n {
        let mut x0 = init_block_f32::<S, B>(simd, op, c, r, col);
        let mut x1 = init_block_f32::<S, B>(simd, op, c, r + 1, col);
        let a0 = &op.a[r * op.lda..r * op.lda + k];
        let a1 = &op.a[(r + 1) * op.lda..(r + 1) * op.lda + k];
        for i in 0..k {
            let s0 = simd.splat_f32s(a0[i]);
            let s1 = simd.splat_f32s(a1[i]);
            let o = i * op.ldb + col;
            let (bh, _) = S::as_simd_f32s(&op.b[o..o + B * lanes]);
            for j in 0..B {
                x0[j] = simd.mul_add_f32s(s0, bh[j], x0[j]);
                x1[j] = simd.mul_add_f32s(s1, bh[j], x1[j]);
            }
        }
        store_block_f32::<S, B>(simd, op, c, r, col, x0);
        store_block_f32::<S, B>(simd, op, c, r + 1, col, x1);
        r += 2;
    }
    if r < n {
        let mut x0 = init_block_f32::<S, B>(simd, op, c, r, col);
        let a0 = &op.a[r * op.lda..r * op.lda + k];
        for (i, &av) in a0.iter().enumerate() {
            let s0 = simd.splat_f32s(av);
            let o = i * op.ldb + col;
            let (bh, _) = S::as_simd_f32s(&op.b[o..o + B * lanes]);
            for j in 0..B {
                x0[j] = simd.mul_add_f32s(s0, bh[j], x0[j]);
            }
        }
        store_block_f32::<S, B>(simd, op, c, r, col, x0);
    }
}

impl pulp::WithSimd for SimdGemmF32<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) {
        let SimdGemmF32 { op, m, c } = self;
        let lanes = S::F32_LANES;
        let nv = m / lanes;
        let m_full = nv * lanes;
        let mut v0 = 0;
        while v0 < nv {
            let nb = (nv - v0).min(NB);
            let col = v0 * lanes;
            match nb {
                4 => column_block_f32::<S, 4>(simd, &op, c, col),
                3 => column_block_f32::<S, 3>(simd, &op, c, col),
                2 => column_block_f32::<S, 2>(simd, &op, c, col),
                _ => column_block_f32::<S, 1>(simd, &op, c, col),
            }
            v0 += nb;
        }
        for r in 0..op.n {
            for col in m_full..m {
                let mut acc = match op.init {
                    InitF32::Accumulate => c[r * op.ldc + col],
                    InitF32::Row(row) => row[col],
                };
                for i in 0..op.k {
                    acc = op.a[r * op.lda + i].mul_add(op.b[i * op.ldb + col], acc);
                }
                // ReLU as in the SIMD blocks: v if v > 0 else 0 (NaN gives 0).
                c[r * op.ldc + col] = if !op.relu || acc > 0.0 { acc } else { 0.0 };
            }
        }
    }
}

/// `C[n x m] = relu?(init + A[n x k] * B[k x m])` in f32, row-major with the given strides, on
/// `pulp`'s runtime-dispatched SIMD (16 lanes on AVX-512 against 8 for f64). Every output
/// element is one chain of fused multiply-adds from its initial value, so the result is the
/// same on every instruction set. Used by [`crate::decoder::Decoder::forward_f32`].
#[allow(clippy::too_many_arguments)]
pub fn gemm_f32(
    n: usize,
    k: usize,
    m: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    init: InitF32,
    relu: bool,
) {
    if n == 0 || m == 0 {
        return;
    }
    let op = OperandsF32 {
        n,
        k,
        a,
        lda,
        b,
        ldb,
        ldc,
        init,
        relu,
    };
    pulp::Arch::new().dispatch(SimdGemmF32 { op, m, c });
}

/// `C[m x k] += A[n x m]^T * B[n x k]` (weight gradients), row-major with strides.
#[allow(clippy::too_many_arguments)]
pub fn gemm_tn_acc(
    n: usize,
    m: usize,
    k: usize,
    a: &[f64],
    lda: usize,
    b: &[f64],
    ldb: usize,
    c: &mut [f64],
    ldc: usize,
) {
    for r in 0..n {
        let arow = &a[r * lda..r * lda + m];
        let brow = &b[r * ldb..r * ldb + k];
        for (j, &av) in arow.iter().enumerate() {
            if av == 0.0 {
                continue;
            }
            let crow = &mut c[j * ldc..j * ldc + k];
            for (cv, &bv) in crow.iter_mut().zip(brow) {
                *cv += av * bv;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_product_matches_the_naive_one() {
        // 11 rows: blocks of four, a pair and a single row; 37 columns: full vectors plus a
        // scalar tail on every instruction set.
        let (n, k, m) = (11, 6, 37);
        let a: Vec<f32> = (0..n * k).map(|i| ((i * 37 % 11) as f32) - 5.0).collect();
        let b: Vec<f32> = (0..k * m)
            .map(|i| ((i * 13 % 7) as f32) * 0.5 - 1.0)
            .collect();
        let bias: Vec<f32> = (0..m).map(|j| j as f32 * 0.25 - 4.0).collect();
        let mut c = vec![7.0f32; n * m];
        gemm_f32(n, k, m, &a, k, &b, m, &mut c, m, InitF32::Row(&bias), true);
        for r in 0..n {
            for j in 0..m {
                let v: f32 = bias[j] + (0..k).map(|i| a[r * k + i] * b[i * m + j]).sum::<f32>();
                assert!((c[r * m + j] - v.max(0.0)).abs() < 1e-4, "{r} {j}");
            }
        }
        let c0 = c.clone();
        gemm_f32(n, k, m, &a, k, &b, m, &mut c, m, InitF32::Accumulate, false);
        for r in 0..n {
            for j in 0..m {
                let v: f32 = (0..k).map(|i| a[r * k + i] * b[i * m + j]).sum();
                assert!((c[r * m + j] - c0[r * m + j] - v).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn backends_agree_with_naive_product() {
        let (n, k, m) = (7, 5, 4);
        let a: Vec<f64> = (0..n * 6).map(|i| ((i * 37 % 11) as f64) - 5.0).collect();
        let b: Vec<f64> = (0..k * 9)
            .map(|i| ((i * 13 % 7) as f64) * 0.5 - 1.0)
            .collect();
        let mut naive = vec![0.0; n * m];
        for r in 0..n {
            for j in 0..m {
                naive[r * m + j] = (0..k).map(|i| a[r * 6 + i] * b[i * 9 + j]).sum();
            }
        }
        for be in [Backend::Native, Backend::Faer, Backend::Simd] {
            let mut c = vec![1.0; n * m];
            gemm(be, n, k, m, &a, 6, &b, 9, &mut c, m, false);
            for (x, y) in c.iter().zip(&naive) {
                assert!((x - y).abs() < 1e-12, "{be:?}: {x} vs {y}");
            }
            gemm(be, n, k, m, &a, 6, &b, 9, &mut c, m, true);
            for (x, y) in c.iter().zip(&naive) {
                assert!((x - 2.0 * y).abs() < 1e-12);
            }
        }
        // Contiguous operands: both backends.
        let ac: Vec<f64> = (0..n * k).map(|i| ((i * 37 % 11) as f64) - 5.0).collect();
        let bc: Vec<f64> = (0..k * m)
            .map(|i| ((i * 13 % 7) as f64) * 0.5 - 1.0)
            .collect();
        for be in [Backend::Native, Backend::Faer, Backend::Simd] {
            let mut c = vec![1.0; n * m];
            gemm(be, n, k, m, &ac, k, &bc, m, &mut c, m, false);
            for r in 0..n {
                for j in 0..m {
                    let want: f64 = (0..k).map(|i| ac[r * k + i] * bc[i * m + j]).sum();
                    assert!((c[r * m + j] - want).abs() < 1e-12, "{be:?}");
                }
            }
        }
        // Transposed accumulation: C[6 x 3] += A[n x 6]^T B[n x 3].
        let b2: Vec<f64> = (0..n * 3).map(|i| (i as f64) * 0.25 - 2.0).collect();
        let mut c = vec![0.5; 6 * 3];
        gemm_tn_acc(n, 6, 3, &a, 6, &b2, 3, &mut c, 3);
        for j in 0..6 {
            for i in 0..3 {
                let want: f64 = 0.5 + (0..n).map(|r| a[r * 6 + j] * b2[r * 3 + i]).sum::<f64>();
                assert!((c[j * 3 + i] - want).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn fused_products_match_separate_passes_on_every_backend() {
        // Shapes of the decoder (widths 24 / 32, the padded 24-column input block, the
        // 51-column skip layer) and odd ones (scalar tails, an odd row).
        for &(n, k, m) in &[(7, 32, 32), (6, 32, 24), (5, 24, 51), (9, 3, 19), (4, 0, 8)] {
            let lda = k + 2;
            let ldb = m + 3;
            let ldc = m + 1;
            let a: Vec<f64> = (0..n * lda)
                .map(|i| ((i * 37 % 23) as f64) * 0.125 - 1.3)
                .collect();
            let b: Vec<f64> = (0..k.max(1) * ldb)
                .map(|i| ((i * 13 % 17) as f64) * 0.0625 - 0.5)
                .collect();
            let row: Vec<f64> = (0..m).map(|j| (j as f64) * 0.3 - 2.0).collect();
            let mask: Vec<f64> = (0..n * ldc)
                .map(|i| if i % 3 == 0 { -1.0 } else { 1.0 })
                .collect();
            let c0: Vec<f64> = (0..n * ldc).map(|i| (i % 5) as f64 - 2.0).collect();
            for be in [Backend::Native, Backend::Faer, Backend::Simd] {
                for init_kind in 0..3 {
                    for epi_kind in 0..3 {
                        let init = match init_kind {
                            0 => Init::Zero,
                            1 => Init::Accumulate,
                            _ => Init::Row(&row),
                        };
                        let epi = match epi_kind {
                            0 => Epilogue::None,
                            1 => Epilogue::Relu,
                            _ => Epilogue::Mask(&mask, ldc),
                        };
                        let mut c = c0.clone();
                        gemm_fused(be, n, k, m, &a, lda, &b, ldb, &mut c, ldc, init, epi);
                        for r in 0..n {
                            for j in 0..m {
                                let start = match init_kind {
                                    0 => 0.0,
                                    1 => c0[r * ldc + j],
                                    _ => row[j],
                                };
                                let mut v = start
                                    + (0..k).map(|i| a[r * lda + i] * b[i * ldb + j]).sum::<f64>();
                                v = match epi_kind {
                                    0 => v,
                                    1 => v.max(0.0),
                                    _ if mask[r * ldc + j] > 0.0 => v,
                                    _ => 0.0,
                                };
                                let got = c[r * ldc + j];
                                assert!(
                                    (got - v).abs() < 1e-12,
                                    "{be:?} {n}x{k}x{m} init {init_kind} epi {epi_kind}: {got} vs {v}"
                                );
                            }
                            // Padding columns of C are untouched.
                            assert_eq!(
                                c[r * ldc + m..r * ldc + ldc],
                                c0[r * ldc + m..r * ldc + ldc]
                            );
                        }
                    }
                }
            }
        }
    }
}
