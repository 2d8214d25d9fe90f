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

/// The SIMD kernel as a `pulp` operation: `C[n x m] (+)= A[n x k] B[k x m]`.
struct SimdGemm<'a> {
    n: usize,
    k: usize,
    m: usize,
    a: &'a [f64],
    lda: usize,
    b: &'a [f64],
    ldb: usize,
    c: &'a mut [f64],
    ldc: usize,
    accumulate: bool,
}

/// Vectors per register block of one output row.
const NB: usize = 4;

impl pulp::WithSimd for SimdGemm<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) {
        let SimdGemm {
            n,
            k,
            m,
            a,
            lda,
            b,
            ldb,
            c,
            ldc,
            accumulate,
        } = self;
        let lanes = S::F64_LANES;
        let nv = m / lanes; // full vectors per row
        let m_full = nv * lanes;
        let nblk = nv / NB;
        // Row pairs first: blocks of NB vectors of two rows share each load of B (the kernel
        // is load-bound otherwise). Every output element is still the same chain of fused
        // multiply-adds, so pairing does not change any result.
        let n_pair = if nblk > 0 { n / 2 * 2 } else { 0 };
        let mut r = 0;
        while r < n_pair {
            let (c_lo, c_hi) = c.split_at_mut((r + 1) * ldc);
            let (h0, _) = S::as_mut_simd_f64s(&mut c_lo[r * ldc..r * ldc + m]);
            let (h1, _) = S::as_mut_simd_f64s(&mut c_hi[..m]);
            let a0 = &a[r * lda..r * lda + k];
            let a1 = &a[(r + 1) * lda..(r + 1) * lda + k];
            for blk in 0..nblk {
                let v0 = blk * NB;
                let mut x0 = [simd.splat_f64s(0.0); NB];
                let mut x1 = [simd.splat_f64s(0.0); NB];
                if accumulate {
                    x0.copy_from_slice(&h0[v0..v0 + NB]);
                    x1.copy_from_slice(&h1[v0..v0 + NB]);
                }
                for i in 0..k {
                    let s0 = simd.splat_f64s(a0[i]);
                    let s1 = simd.splat_f64s(a1[i]);
                    let o = i * ldb + v0 * lanes;
                    let (bh, _) = S::as_simd_f64s(&b[o..o + NB * lanes]);
                    for j in 0..NB {
                        x0[j] = simd.mul_add_f64s(s0, bh[j], x0[j]);
                        x1[j] = simd.mul_add_f64s(s1, bh[j], x1[j]);
                    }
                }
                h0[v0..v0 + NB].copy_from_slice(&x0);
                h1[v0..v0 + NB].copy_from_slice(&x1);
            }
            r += 2;
        }
        for r in 0..n {
            let arow = &a[r * lda..r * lda + k];
            let crow = &mut c[r * ldc..r * ldc + m];
            let (c_head, c_tail) = S::as_mut_simd_f64s(&mut crow[..m]);
            // Blocks of NB vectors held in registers over the whole k loop (rows not done in
            // pairs above), then single vectors. No skipping of ReLU zeros: the branch
            // mispredicts on about half of the entries and costs more than the fused
            // multiply-adds it saves.
            let mut v0 = if r < n_pair { nblk * NB } else { 0 };
            while v0 + NB <= nv {
                let mut acc = [simd.splat_f64s(0.0); NB];
                if accumulate {
                    acc.copy_from_slice(&c_head[v0..v0 + NB]);
                }
                for (i, &av) in arow.iter().enumerate() {
                    let s = simd.splat_f64s(av);
                    let o = i * ldb + v0 * lanes;
                    let (bh, _) = S::as_simd_f64s(&b[o..o + NB * lanes]);
                    for j in 0..NB {
                        acc[j] = simd.mul_add_f64s(s, bh[j], acc[j]);
                    }
                }
                c_head[v0..v0 + NB].copy_from_slice(&acc);
                v0 += NB;
            }
            while v0 < nv {
                let mut acc = if accumulate {
                    c_head[v0]
                } else {
                    simd.splat_f64s(0.0)
                };
                for (i, &av) in arow.iter().enumerate() {
                    let o = i * ldb + v0 * lanes;
                    let (bh, _) = S::as_simd_f64s(&b[o..o + lanes]);
                    acc = simd.mul_add_f64s(simd.splat_f64s(av), bh[0], acc);
                }
                c_head[v0] = acc;
                v0 += 1;
            }
            for (t, cv) in c_tail.iter_mut().enumerate() {
                let col = m_full + t;
                let mut acc = if accumulate { *cv } else { 0.0 };
                for (i, &av) in arow.iter().enumerate() {
                    acc = av.mul_add(b[i * ldb + col], acc);
                }
                *cv = acc;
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
    if n == 0 || m == 0 {
        return;
    }
    match backend {
        Backend::Simd => {
            if k == 0 {
                if !accumulate {
                    for r in 0..n {
                        c[r * ldc..r * ldc + m].fill(0.0);
                    }
                }
                return;
            }
            pulp::Arch::new().dispatch(SimdGemm {
                n,
                k,
                m,
                a,
                lda,
                b,
                ldb,
                c,
                ldc,
                accumulate,
            });
        }
        Backend::Native => {
            for r in 0..n {
                let crow = &mut c[r * ldc..r * ldc + m];
                if !accumulate {
                    crow.fill(0.0);
                }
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
        Backend::Faer => {
            use faer::{Accum, MatMut, MatRef, Par};
            if k == 0 {
                if !accumulate {
                    for r in 0..n {
                        c[r * ldc..r * ldc + m].fill(0.0);
                    }
                }
                return;
            }
            let a = MatRef::from_row_major_slice_with_stride(&a[..(n - 1) * lda + k], n, k, lda);
            let b = MatRef::from_row_major_slice_with_stride(&b[..(k - 1) * ldb + m], k, m, ldb);
            // faer 0.24.4's `from_row_major_slice_with_stride_mut` builds a column-major view
            // (row stride 1), so build the row-major view as a transposed column-major one.
            let cm = MatMut::from_column_major_slice_with_stride_mut(
                &mut c[..(n - 1) * ldc + m],
                m,
                n,
                ldc,
            )
            .transpose_mut();
            let acc = if accumulate {
                Accum::Add
            } else {
                Accum::Replace
            };
            faer::linalg::matmul::matmul(cm, acc, a, b, 1.0, Par::Seq);
        }
    }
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
}
