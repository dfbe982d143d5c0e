//! Similarity kernels on contiguous, row-major `f32` storage.
//!
//! Every vector the core stores is unit norm, so a cosine similarity is a dot product and a
//! cosine distance is `1 - dot`. Two shapes of work exist:
//! - one vector against a few rows (classify, the diversity gate): [`dots_rows`], through
//!   nalgebra's `gemv_tr`, a few per cent faster than a loop of [`dot`] (plain slices, 16
//!   independent accumulators that the compiler vectorises);
//! - many rows against many rows (DBSCAN's neighbourhoods, the eviction cache, evaluation):
//!   [`gemm_nt`], through `nalgebra`'s `gemm`, which hands dynamically sized `f32` products to
//!   `matrixmultiply` (cache-blocked, with run-time AVX/FMA dispatch).
//!
//! `benches/core.rs` measures both choices for both shapes (`kernels/*`); the README records the
//! figures. Results are bit-for-bit repeatable on one machine; across machines with different
//! vector units the last bits of `gemm_nt` may differ (its summation order follows the kernel
//! that `matrixmultiply` picks at run time).

use nalgebra::{DMatrixView, DMatrixViewMut, DVectorView, DVectorViewMut};

const LANES: usize = 16;
/// Products with a side this small skip `nalgebra` (see [`gemm_nt`]).
const SMALL: usize = 8;

/// Dot product of two equal-length slices.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    // Fixed-size chunks: the compiler sees 16 independent lanes without bounds checks.
    let (ca, ra) = a.as_chunks::<LANES>();
    let (cb, rb) = b.as_chunks::<LANES>();
    let mut acc = [0.0f32; LANES];
    for (x, y) in ca.iter().zip(cb) {
        for i in 0..LANES {
            acc[i] += x[i] * y[i];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    // Pairwise reduction in a fixed order: deterministic and vector-friendly.
    let mut width = LANES / 2;
    while width > 0 {
        for i in 0..width {
            acc[i] += acc[i + width];
        }
        width /= 2;
    }
    acc[0] + tail
}

/// `out[i] = dot(row_i, x)` for the `out.len()` rows of `rows` (row-major, `x.len()` columns).
/// Through nalgebra's `gemv_tr` (measured a few per cent faster than a loop of [`dot`] at
/// 50 x 512); tiny inputs take the plain loop (see [`gemm_nt`] on nalgebra's small path).
#[inline]
pub fn dots_rows(rows: &[f32], x: &[f32], out: &mut [f32]) {
    let dim = x.len();
    debug_assert_eq!(rows.len(), dim * out.len());
    if out.len() <= SMALL || dim <= SMALL {
        dots_rows_slices(rows, x, out);
        return;
    }
    let m = DMatrixView::from_slice(rows, dim, out.len());
    let xv = DVectorView::from_slice(x, dim);
    let mut o = DVectorViewMut::from_slice(out, m.ncols());
    o.gemv_tr(1.0, &m, &xv, 0.0);
}

/// [`dots_rows`] as a loop of [`dot`]; public for the benchmark's comparison.
pub fn dots_rows_slices(rows: &[f32], x: &[f32], out: &mut [f32]) {
    let dim = x.len();
    for (o, row) in out.iter_mut().zip(rows.chunks_exact(dim.max(1))) {
        *o = dot(row, x);
    }
}

/// `out[i * nb + j] = dot(a_i, b_j)`: `a` holds `na` rows and `b` holds `nb` rows of `dim`
/// columns, both row-major; `out` is `na x nb`, row-major.
pub fn gemm_nt(a: &[f32], b: &[f32], dim: usize, out: &mut [f32]) {
    let (na, nb) = shape(a, b, dim, out);
    if na == 0 || nb == 0 {
        return;
    }
    // nalgebra sends products with any side of at most 5 to its own loops, which mis-index
    // row-major strided views (a debug-build precondition panic in `blas_uninit.rs`); such small
    // products gain nothing from blocking anyway, so they take the plain path.
    if na <= SMALL || nb <= SMALL || dim <= SMALL {
        gemm_nt_slices(a, b, dim, out);
        return;
    }
    // Row-major (na x dim) is column-major (dim x na): A^T as a plain view, then A = its
    // transpose through strides. No copies; matrixmultiply takes arbitrary strides.
    let a_view = DMatrixView::from_slice_with_strides(a, na, dim, dim, 1);
    let bt_view = DMatrixView::from_slice(b, dim, nb);
    let mut out_view = DMatrixViewMut::from_slice_with_strides_mut(out, na, nb, nb, 1);
    out_view.gemm(1.0, &a_view, &bt_view, 0.0);
}

/// The same product as [`gemm_nt`] with plain slices (one [`dot`] per pair). Kept public so the
/// benchmark can compare the two; the core calls [`gemm_nt`].
pub fn gemm_nt_slices(a: &[f32], b: &[f32], dim: usize, out: &mut [f32]) {
    let (_, nb) = shape(a, b, dim, out);
    if dim == 0 {
        out.fill(0.0);
        return;
    }
    for (row_out, ai) in out.chunks_exact_mut(nb.max(1)).zip(a.chunks_exact(dim)) {
        dots_rows_slices(b, ai, row_out);
    }
}

fn shape(a: &[f32], b: &[f32], dim: usize, out: &[f32]) -> (usize, usize) {
    let na = a.len().checked_div(dim).unwrap_or(0);
    let nb = b.len().checked_div(dim).unwrap_or(0);
    assert_eq!(out.len(), na * nb, "gemm_nt: output is not na x nb");
    (na, nb)
}

/// Index of the largest value (the first on ties); 0 for an empty slice.
pub fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

/// L2-normalise in place (f64 accumulation). Returns false, leaving `v` untouched, if its norm is
/// zero or not finite.
pub fn normalize(v: &mut [f32]) -> bool {
    let norm = v.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>().sqrt();
    if !(norm.is_finite() && norm > 0.0) {
        return false;
    }
    let inv = 1.0 / norm;
    for x in v.iter_mut() {
        *x = (f64::from(*x) * inv) as f32;
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pseudo(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s as f32 / u32::MAX as f32) - 0.5
            })
            .collect()
    }

    #[test]
    fn dot_matches_naive_for_odd_lengths() {
        for len in [0, 1, 7, 16, 17, 100, 512] {
            let a = pseudo(len, 1);
            let b = pseudo(len, 2);
            let naive: f64 = a.iter().zip(&b).map(|(x, y)| f64::from(*x) * f64::from(*y)).sum();
            assert!((f64::from(dot(&a, &b)) - naive).abs() < 1e-4, "len {len}");
        }
    }

    #[test]
    fn gemm_paths_agree() {
        for (na, nb, dim) in [(1, 1, 3), (7, 9, 33), (40, 30, 512), (3, 0, 8)] {
            let a = pseudo(na * dim, 3);
            let b = pseudo(nb * dim, 4);
            let mut x = vec![0.0; na * nb];
            let mut y = vec![0.0; na * nb];
            gemm_nt(&a, &b, dim, &mut x);
            gemm_nt_slices(&a, &b, dim, &mut y);
            for (p, q) in x.iter().zip(&y) {
                assert!((p - q).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn normalize_refuses_zero() {
        let mut z = vec![0.0f32; 4];
        assert!(!normalize(&mut z));
        let mut v = vec![3.0f32, 4.0];
        assert!(normalize(&mut v));
        assert!((v[0] - 0.6).abs() < 1e-6 && (v[1] - 0.8).abs() < 1e-6);
    }
}
