//! Similarity kernels on contiguous, row-major `f32` storage.
//!
//! Every vector the core stores is unit norm, so a cosine similarity is a dot product and a
//! cosine distance is `1 - dot`. Two shapes of work exist:
//! - one vector against a few rows (classify, the diversity gate, neighbour searches, the
//!   eviction cache's columns): [`dot`], [`dots_rows`], and [`gemm_nt`] when one side is thin,
//!   through explicit SIMD: four to eight fused multiply-add accumulators in the widest vector
//!   unit the CPU has (AVX-512, AVX2+FMA, or the SSE2 baseline), chosen at run time by `pulp`,
//!   so one portable binary runs at the machine's speed. The compiler alone cannot do it: without
//!   `-C target-cpu` it may only use SSE2, and Rust never reassociates or contracts float
//!   arithmetic, so a plain loop is one latency-bound chain of separate multiplies and adds.
//!   `pulp` (the SIMD layer of the `faer` linear algebra stack) gives this with no `unsafe` here;
//!   hand-written `std::arch` would need it;
//! - many rows against many rows (DBSCAN's neighbourhoods, evaluation, offers' placement):
//!   [`gemm_nt`] through `nalgebra`'s `gemm`, which hands dynamically sized `f32` products to
//!   `matrixmultiply` (cache-blocked, with run-time AVX/FMA dispatch).
//!
//! `benches/core.rs` measures the choices for both shapes (`kernels/*`); the README records the
//! figures. Results are bit-for-bit repeatable on one machine; machines with different vector
//! units sum in different orders, so the last bits (and decisions at exact ties) may differ.

use nalgebra::{DMatrixView, DMatrixViewMut};
use pulp::{Arch, Simd, WithSimd};
use std::sync::LazyLock;

const LANES: usize = 16;
/// A product with a side at most this wide runs one SIMD pass per row of the other side (no
/// packing); wider ones go to `matrixmultiply`. Below `SMALL` rows nalgebra's own loops would
/// take it (see [`gemm_nt`]).
pub const THIN: usize = 96;
const SMALL: usize = 8;

/// The vector unit, detected once.
static ARCH: LazyLock<Arch> = LazyLock::new(Arch::new);

/// Every dot product the kernels compute is summed the same way, whichever kernel computes it:
/// one vector accumulator over the vector-width chunks in order, the lanes reduced, then the
/// tail elements added one by one with fused multiply-adds. So `dot(a, b)`, an entry of
/// [`dots_rows`] and an entry of [`gemm_nt`]'s thin path are the same bits. Independent pairs
/// are interleaved (8 or 4 rows, or 4 x 4 pairs) so the accumulators' latency overlaps.
#[inline(always)]
fn finish<S: Simd>(simd: S, acc: S::f32s, a_tail: &[f32], b_tail: &[f32]) -> f32 {
    let mut total = simd.reduce_sum_f32s(acc);
    for (p, q) in a_tail.iter().zip(b_tail) {
        total = p.mul_add(*q, total);
    }
    total
}

/// Dot products of `x` with every row of `rows`.
struct Dots<'a> {
    rows: &'a [f32],
    x: &'a [f32],
    out: &'a mut [f32],
}

impl WithSimd for Dots<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let d = self.x.len();
        if d == 0 {
            self.out.fill(0.0);
            return;
        }
        // Eight rows at a time (eight accumulator chains, enough to keep two FMA units busy),
        // then four, then one by one; each row's sum is the same chain whichever group it is in.
        let (rows, out) = dots_group::<S, 8>(simd, self.rows, self.x, self.out);
        let (rows, out) = dots_group::<S, 4>(simd, rows, self.x, out);
        dots_group::<S, 1>(simd, rows, self.x, out);
    }
}

/// [`Dots`] over whole groups of `G` rows; returns the rows and outputs left over.
#[inline(always)]
fn dots_group<'r, 'o, S: Simd, const G: usize>(
    simd: S,
    rows: &'r [f32],
    x: &[f32],
    out: &'o mut [f32],
) -> (&'r [f32], &'o mut [f32]) {
    let d = x.len();
    let whole = out.len() / G * G;
    let (done, rest) = out.split_at_mut(whole);
    let (xh, xt) = S::as_simd_f32s(x);
    let zero = simd.splat_f32s(0.0);
    for (o, group) in done.chunks_exact_mut(G).zip(rows.chunks_exact(G * d)) {
        let split: [(&[S::f32s], &[f32]); G] = std::array::from_fn(|i| S::as_simd_f32s(&group[i * d..(i + 1) * d]));
        let mut acc = [zero; G];
        for (k, q) in xh.iter().enumerate() {
            for i in 0..G {
                acc[i] = simd.mul_add_f32s(split[i].0[k], *q, acc[i]);
            }
        }
        for i in 0..G {
            o[i] = finish(simd, acc[i], split[i].1, xt);
        }
    }
    (&rows[whole * d..], rest)
}

/// `out = a b^T` for a thin product, in register tiles of R x C pairs (each `b` row is read
/// once per R `a` rows instead of once per row): 4 x 4, and for the last 1-3 rows of `a`
/// 3 x 5, 2 x 8 or 1 x 8, so no tile computes a product it drops (a last block of 2 rows
/// padded to 4 did half its work for nothing: a 10-member class placed is 10 rows, not 12).
struct Thin<'a> {
    a: &'a [f32],
    b: &'a [f32],
    dim: usize,
    /// Distance between the starts of `b`'s rows (`dim`, or more to use each row's head).
    b_stride: usize,
    out: &'a mut [f32],
}

impl WithSimd for Thin<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let d = self.dim;
        let nb = (self.b.len() + self.b_stride - d) / self.b_stride;
        let b_rows: Vec<(&[S::f32s], &[f32])> =
            (0..nb).map(|j| S::as_simd_f32s(&self.b[j * self.b_stride..j * self.b_stride + d])).collect();
        // Whole rows only (a ragged end would be a row of fewer than `d` values).
        let (mut a, mut out) = (&self.a[..self.a.len() / d * d], self.out);
        while !a.is_empty() {
            let rows = (a.len() / d).min(4);
            let (a_block, a_rest) = a.split_at(rows * d);
            let (out_block, out_rest) = out.split_at_mut(rows * nb);
            match rows {
                4 => tiles::<S, 4, 4>(simd, a_block, &b_rows, out_block),
                3 => tiles::<S, 3, 5>(simd, a_block, &b_rows, out_block),
                2 => tiles::<S, 2, 8>(simd, a_block, &b_rows, out_block),
                _ => tiles::<S, 1, 8>(simd, a_block, &b_rows, out_block),
            }
            (a, out) = (a_rest, out_rest);
        }
    }
}

/// The products of the R rows of `a` with every row of `b` (split into vector chunks and
/// tail), into `out` (R x nb): tiles of R x C accumulators, then the last columns one at a
/// time. Each pair has its own accumulator over the chunks in order, so the tile's shape does
/// not change a bit of the result.
#[inline(always)]
fn tiles<S: Simd, const R: usize, const C: usize>(simd: S, a: &[f32], b: &[(&[S::f32s], &[f32])], out: &mut [f32]) {
    let nb = b.len();
    let d = a.len() / R;
    let zero = simd.splat_f32s(0.0);
    let a: [(&[S::f32s], &[f32]); R] = std::array::from_fn(|r| S::as_simd_f32s(&a[r * d..(r + 1) * d]));
    let chunks = a[0].0.len();
    let mut j = 0;
    while j + C <= nb {
        let bj: [(&[S::f32s], &[f32]); C] = std::array::from_fn(|c| b[j + c]);
        let mut acc = [[zero; C]; R];
        for k in 0..chunks {
            let bk: [S::f32s; C] = std::array::from_fn(|c| bj[c].0[k]);
            for (r, row) in acc.iter_mut().enumerate() {
                let ak = a[r].0[k];
                for c in 0..C {
                    row[c] = simd.mul_add_f32s(ak, bk[c], row[c]);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for c in 0..C {
                out[r * nb + j + c] = finish(simd, row[c], a[r].1, bj[c].1);
            }
        }
        j += C;
    }
    for (jj, bj) in b.iter().enumerate().skip(j) {
        let mut acc = [zero; R];
        for (k, q) in bj.0.iter().enumerate() {
            for r in 0..R {
                acc[r] = simd.mul_add_f32s(a[r].0[k], *q, acc[r]);
            }
        }
        for r in 0..R {
            out[r * nb + jj] = finish(simd, acc[r], a[r].1, bj.1);
        }
    }
}

/// Run `w` compiled for the widest vector unit the CPU has: its `#[inline(always)]`
/// `with_simd` body lands inside pulp's target-feature function, so plain element-wise loops
/// there are vectorised with AVX-512 or AVX2. (A closure would not do: the compiler need not
/// inline a large one, and outside the target-feature function it gets the SSE2 baseline.)
#[inline(always)]
pub(crate) fn vectorized<W: WithSimd>(w: W) -> W::Output {
    ARCH.dispatch(w)
}

/// Dot product of two equal-length slices.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    let mut out = [0.0f32];
    ARCH.dispatch(Dots { rows: a, x: b, out: &mut out });
    out[0]
}

/// `out[i] = dot(row_i, x)` for the `out.len()` rows of `rows` (row-major, `x.len()` columns).
#[inline]
pub fn dots_rows(rows: &[f32], x: &[f32], out: &mut [f32]) {
    debug_assert_eq!(rows.len(), x.len() * out.len());
    ARCH.dispatch(Dots { rows, x, out });
}

/// [`dots_rows`] as a plain loop (16 independent lanes, no SIMD of our own); public for the
/// benchmark's comparison.
pub fn dots_rows_slices(rows: &[f32], x: &[f32], out: &mut [f32]) {
    let dim = x.len();
    for (o, row) in out.iter_mut().zip(rows.chunks_exact(dim.max(1))) {
        *o = dot_slices(row, x);
    }
}

fn dot_slices(a: &[f32], b: &[f32]) -> f32 {
    let (ca, ra) = a.as_chunks::<LANES>();
    let (cb, rb) = b.as_chunks::<LANES>();
    let mut acc = [0.0f32; LANES];
    for (x, y) in ca.iter().zip(cb) {
        for i in 0..LANES {
            acc[i] += x[i] * y[i];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    let mut width = LANES / 2;
    while width > 0 {
        for i in 0..width {
            acc[i] += acc[i + width];
        }
        width /= 2;
    }
    acc[0] + tail
}

/// `out[i * nb + j] = dot(a_i, b_j)`: `a` holds `na` rows and `b` holds `nb` rows of `dim`
/// columns, both row-major; `out` is `na x nb`, row-major.
pub fn gemm_nt(a: &[f32], b: &[f32], dim: usize, out: &mut [f32]) {
    let (na, nb) = shape(a, b, dim, out);
    if na == 0 || nb == 0 {
        return;
    }
    // A thin side: packing for a blocked product costs more than it saves.
    if nb <= THIN || na <= THIN || dim <= SMALL {
        ARCH.dispatch(Thin { a, b, dim, b_stride: dim, out });
        return;
    }
    // Row-major (na x dim) is column-major (dim x na): A^T as a plain view, then A = its
    // transpose through strides. No copies; matrixmultiply takes arbitrary strides.
    let a_view = DMatrixView::from_slice_with_strides(a, na, dim, dim, 1);
    let bt_view = DMatrixView::from_slice(b, dim, nb);
    let mut out_view = DMatrixViewMut::from_slice_with_strides_mut(out, na, nb, nb, 1);
    out_view.gemm(1.0, &a_view, &bt_view, 0.0);
}

/// [`gemm_nt`] always through the thin 4 x 4 kernel, whatever the sizes: every entry is the
/// same bits as [`dot`] of its pair. For a product whose entries decide against a threshold
/// and must agree with one-by-one [`dots_rows`] (the unknown buffer's eps-graph); fast enough
/// up to a few hundred rows a side, where packing for a blocked product does not pay.
pub fn gemm_nt_exact(a: &[f32], b: &[f32], dim: usize, out: &mut [f32]) {
    let (na, nb) = shape(a, b, dim, out);
    if na == 0 || nb == 0 {
        return;
    }
    if dim == 0 {
        out.fill(0.0);
        return;
    }
    ARCH.dispatch(Thin { a, b, dim, b_stride: dim, out });
}

/// [`gemm_nt_exact`] against the first `head` values of each row of `b`, whose rows are
/// `b_stride` apart (no copy of the heads): `out[i][j] = dot(a_i, b_j[..head])`, `a` being
/// `na x head`.
pub fn gemm_nt_heads(a: &[f32], b: &[f32], b_stride: usize, head: usize, out: &mut [f32]) {
    assert!(head <= b_stride, "gemm_nt_heads: a head longer than the row");
    let na = a.len().checked_div(head).unwrap_or(0);
    let nb = b.len().checked_div(b_stride).unwrap_or(0);
    assert_eq!(out.len(), na * nb, "gemm_nt_heads: output is not na x nb");
    if na == 0 || nb == 0 {
        return;
    }
    if head == 0 {
        out.fill(0.0);
        return;
    }
    ARCH.dispatch(Thin { a, b: &b[..nb * b_stride], dim: head, b_stride, out });
}

/// The same product as [`gemm_nt`] with plain slices (one plain dot per pair). Kept public so
/// the benchmark can compare; the core calls [`gemm_nt`].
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

/// [`gemm_nt`] always through nalgebra / matrixmultiply; public for the benchmark.
pub fn gemm_nt_blocked(a: &[f32], b: &[f32], dim: usize, out: &mut [f32]) {
    let (na, nb) = shape(a, b, dim, out);
    if na <= SMALL || nb <= SMALL || dim <= SMALL {
        gemm_nt_slices(a, b, dim, out);
        return;
    }
    let a_view = DMatrixView::from_slice_with_strides(a, na, dim, dim, 1);
    let bt_view = DMatrixView::from_slice(b, dim, nb);
    let mut out_view = DMatrixViewMut::from_slice_with_strides_mut(out, na, nb, nb, 1);
    out_view.gemm(1.0, &a_view, &bt_view, 0.0);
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

/// The L2 norm, accumulated in f64 (so huge finite values cannot overflow) over 8 independent
/// lanes (a single running sum would be one long latency chain).
pub fn norm_f64(v: &[f32]) -> f64 {
    wide(|| norm_f64_plain(v))
}

/// A plain loop compiled for the widest vector unit the CPU has: `pulp` runs the closure
/// inside a function with that unit's target features enabled, so the compiler may vectorise
/// it with them (a build for the baseline x86-64 has SSE2 alone). It changes no bit: the loops
/// it runs are element by element or keep their order of summation, which the compiler never
/// changes for floats.
struct Wide<F>(F);

/// Run `f` as a plain loop for the widest vector unit ([`Wide`]); for loops elsewhere in the
/// core that are element by element (or keep their order of summation).
#[inline(always)]
pub fn wide<R>(f: impl FnOnce() -> R) -> R {
    ARCH.dispatch(Wide(f))
}

impl<R, F: FnOnce() -> R> WithSimd for Wide<F> {
    type Output = R;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _simd: S) -> R {
        (self.0)()
    }
}

#[inline(always)]
fn norm_f64_plain(v: &[f32]) -> f64 {
    let (chunks, tail) = v.as_chunks::<8>();
    let mut acc = [0.0f64; 8];
    for c in chunks {
        for i in 0..8 {
            acc[i] += f64::from(c[i]) * f64::from(c[i]);
        }
    }
    let tail: f64 = tail.iter().map(|&x| f64::from(x) * f64::from(x)).sum();
    (((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7])) + tail).sqrt()
}

/// `v[i] = (v[i] as f64 * inv) as f32`: the scaling of a normalisation.
pub fn scale_f64(v: &mut [f32], inv: f64) {
    wide(|| {
        for x in v.iter_mut() {
            *x = (f64::from(*x) * inv) as f32;
        }
    })
}

/// `out[i] = values[i] as f32 * scale`: an 8-bit vector decoded (`out` as long as `values`).
pub fn dequantize_i8(values: &[i8], scale: f32, out: &mut [f32]) {
    debug_assert_eq!(values.len(), out.len());
    wide(|| {
        for (o, &q) in out.iter_mut().zip(values) {
            *o = f32::from(q) * scale;
        }
    })
}

/// L2-normalise in place (f64 accumulation). Returns false, leaving `v` untouched, if its norm is
/// zero or not finite.
pub fn normalize(v: &mut [f32]) -> bool {
    let norm = norm_f64(v);
    if !(norm.is_finite() && norm > 0.0) {
        return false;
    }
    scale_f64(v, 1.0 / norm);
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
        for (na, nb, dim) in [(1, 1, 3), (7, 9, 33), (40, 30, 512), (3, 0, 8), (120, 100, 64), (50, 200, 17)] {
            let a = pseudo(na * dim, 3);
            let b = pseudo(nb * dim, 4);
            let mut x = vec![0.0; na * nb];
            let mut y = vec![0.0; na * nb];
            let mut z = vec![0.0; na * nb];
            gemm_nt(&a, &b, dim, &mut x);
            gemm_nt_slices(&a, &b, dim, &mut y);
            gemm_nt_blocked(&a, &b, dim, &mut z);
            for ((p, q), r) in x.iter().zip(&y).zip(&z) {
                assert!((p - q).abs() < 1e-4 && (p - r).abs() < 1e-4);
            }
        }
    }

    /// Every kernel sums a pair the same way: `dot`, `dots_rows` and the thin `gemm_nt` give the
    /// same bits, whatever the blocking.
    #[test]
    fn every_kernel_gives_the_same_bits() {
        // Every tile shape (4 x 4, 3 x 5, 2 x 8, 1 x 8) with and without its column remainder,
        // and dims with and without a tail.
        let mut shapes = vec![(9, 7, 37), (4, 4, 16), (13, 6, 512), (1, 5, 3)];
        for na in 1..=7 {
            for nb in [1, 3, 5, 8, 9, 13, 17] {
                for dim in [5, 16, 37, 512] {
                    shapes.push((na, nb, dim));
                }
            }
        }
        for (na, nb, dim) in shapes {
            let a = pseudo(na * dim, 7);
            let b = pseudo(nb * dim, 8);
            let mut g = vec![0.0; na * nb];
            gemm_nt(&a, &b, dim, &mut g);
            for i in 0..na {
                let mut row = vec![0.0; nb];
                dots_rows(&b, &a[i * dim..(i + 1) * dim], &mut row);
                for j in 0..nb {
                    let one = dot(&a[i * dim..(i + 1) * dim], &b[j * dim..(j + 1) * dim]);
                    assert_eq!(g[i * nb + j].to_bits(), one.to_bits(), "{na}x{nb}x{dim} ({i},{j})");
                    assert_eq!(row[j].to_bits(), one.to_bits());
                }
            }
        }
    }

    /// The product against the heads of strided rows is the dots of the heads, bit for bit.
    #[test]
    fn the_heads_product_is_the_dots_of_the_heads() {
        for (na, nb, dim, head) in [(5, 37, 64, 24), (130, 101, 256, 96), (1, 9, 19, 7), (3, 4, 8, 8)] {
            let a = pseudo(na * head, 5);
            let b = pseudo(nb * dim, 6);
            let mut g = vec![0.0; na * nb];
            gemm_nt_heads(&a, &b, dim, head, &mut g);
            for i in 0..na {
                for j in 0..nb {
                    let one = dot(&a[i * head..(i + 1) * head], &b[j * dim..j * dim + head]);
                    assert_eq!(g[i * nb + j].to_bits(), one.to_bits(), "{na}x{nb}x{dim}/{head} ({i},{j})");
                }
            }
        }
    }

    /// `gemm_nt_exact` keeps the same bits when both sides are wide (where `gemm_nt` packs).
    #[test]
    fn the_exact_product_is_the_dots_at_any_size() {
        for (na, nb, dim) in [(130, 101, 256), (97, 200, 37), (3, 150, 512)] {
            let a = pseudo(na * dim, 3);
            let b = pseudo(nb * dim, 4);
            let mut g = vec![0.0; na * nb];
            gemm_nt_exact(&a, &b, dim, &mut g);
            for i in 0..na {
                let mut row = vec![0.0; nb];
                dots_rows(&b, &a[i * dim..(i + 1) * dim], &mut row);
                for j in 0..nb {
                    assert_eq!(g[i * nb + j].to_bits(), row[j].to_bits(), "{na}x{nb}x{dim} ({i},{j})");
                }
            }
        }
    }

    /// The SIMD dot agrees with an f64 sum for every length (heads, tails, no head at all).
    #[test]
    fn simd_dots_match_f64_for_every_length() {
        for len in 0..70 {
            let a = pseudo(len * 3, 5);
            let x = pseudo(len, 6);
            let mut out = [0.0f32; 3];
            dots_rows(&a, &x, &mut out);
            for (r, &o) in out.iter().enumerate() {
                let want: f64 =
                    a[r * len..(r + 1) * len].iter().zip(&x).map(|(p, q)| f64::from(*p) * f64::from(*q)).sum();
                assert!((f64::from(o) - want).abs() < 1e-5, "len {len}");
            }
        }
    }

    /// The loops run for the widest vector unit give the bits of the same loops compiled for
    /// the baseline: every length (tails of the 8 lanes), huge and tiny values.
    #[test]
    fn wide_loops_are_the_plain_loops() {
        for len in 0..70 {
            for scale in [1.0f32, 1e-30, 3e30] {
                let v: Vec<f32> = pseudo(len, len as u32 + 3).iter().map(|x| x * scale).collect();
                assert_eq!(norm_f64(&v).to_bits(), norm_f64_plain(&v).to_bits(), "{len} {scale}");
                let inv = 1.0 / norm_f64_plain(&v);
                let mut a = v.clone();
                scale_f64(&mut a, inv);
                let b: Vec<f32> = v.iter().map(|&x| (f64::from(x) * inv) as f32).collect();
                assert_eq!(
                    a.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                    b.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
                );
                let q: Vec<i8> = (0..len).map(|i| (i as i64 * 37 % 255 - 127) as i8).collect();
                let mut out = vec![0.0; len];
                dequantize_i8(&q, scale * 0.007, &mut out);
                for (o, &q) in out.iter().zip(&q) {
                    assert_eq!(o.to_bits(), (f32::from(q) * (scale * 0.007)).to_bits());
                }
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
