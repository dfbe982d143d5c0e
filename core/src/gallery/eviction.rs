//! The eviction rule of the optimisation (paper III-B, Eq. 9, as the reference implements it):
//! when a class is over its memory budget, remove the member `x` that minimises
//! `gamma * H_loo(x) + (1 - gamma) * ln N * D_i(x)`, where `H_loo(x)` sums the entropy of every
//! other member's class probabilities after `x` is removed and the centroid recomputed, and
//! `D_i(x)` is `x`'s distance to its nearest other member. Ties go to the earliest member.
//!
//! Computed literally this is `n^2` exponentials and logarithms per eviction (51 x 50 of each
//! at the default budget). Three things make it cheap without changing a decision:
//! - each member's similarities to the other centroids, and their exponentials, are cached per
//!   centroid version ([`OtherCache`]), so only columns whose centroid moved are recomputed;
//! - the leave-one-out centroid is closed-form: with `W = sum r_j x_j`, `a_m = x_m . W` and
//!   `|W|^2 = sum r_m a_m`, removing `x` gives `x_m . c_x = (a_m - r_x g_mx) / |W - r_x x_x|`;
//! - a screen: each member's entropy, as a function of its own logit `u`, is expanded to second
//!   order around its logit with the whole class (`n` exponentials and logarithms in all), with
//!   a rigorous bound on the remainder from `|H'''(u)| <= p(1 - p)(2 + |u - mean of the other
//!   logits|)` over the range the removals move `u` in. That gives every candidate's score
//!   within an interval in `O(n^2)` multiply-adds. When one interval lies wholly below all the
//!   others, that candidate is the argmin; otherwise only the candidates whose interval reaches
//!   below the best upper end are scored exactly, with the closed form. Either way the member
//!   chosen is the one the closed form chooses over all candidates (property-tested, and
//!   tested against the reference's literal computation).

use super::SwarmReidGallery;
use super::class::{Class, OtherCache, gram_weighted_sums, shifted_exp, weighted_sums_into};
use crate::config::EvictionRule;
use crate::kernels;
use pulp::{Simd, WithSimd};

/// The rule's inputs for one class: its Gram matrix (`n x stride`), weights, members'
/// diversities and insertion stamps, and per member the other classes' summed probability
/// mass `zo = sum_k exp(u_k)` and `yo = sum_k exp(u_k) u_k` (logits shifted by `-1 / nu`).
#[derive(Clone, Copy, Debug)]
pub(crate) struct EvictionInput<'a> {
    pub n: usize,
    pub gram: &'a [f32],
    pub stride: usize,
    pub weights: &'a [f32],
    pub div: &'a [f32],
    pub stamps: &'a [u64],
    pub zo: &'a [f64],
    pub yo: &'a [f64],
    pub n_classes: usize,
    pub gamma: f64,
    pub inv_nu: f64,
    /// `(1 - gamma) ln N`, the diversity term's weight.
    pub div_weight: f64,
}

/// The buffers of one eviction, reused by the next: a class's eviction takes a few
/// microseconds, and its two dozen fresh vectors (the largest the Gram matrix in f64, 20 kB at
/// 51 members) were a tenth of that. Nothing carries over: each use sizes and fills what it
/// reads, so the results are those of fresh buffers.
#[derive(Clone, Debug, Default)]
pub(crate) struct EvictionScratch {
    /// The rule's inputs as the gallery gathers them (see [`EvictionInput`]).
    div: Vec<f32>,
    stamps: Vec<u64>,
    zo: Vec<f64>,
    yo: Vec<f64>,
    terms: Vec<f64>,
    /// [`SwarmReidGallery::refresh_other_cache`]'s centroid versions, rows and products.
    versions: Vec<u64>,
    picked: Vec<usize>,
    block: Vec<f32>,
    products: Vec<f32>,
    screen: ScreenScratch,
}

/// [`EvictionInput::victim_screened_in`]'s buffers.
#[derive(Clone, Debug, Default)]
pub(crate) struct ScreenScratch {
    /// The Gram matrix in f64, `n x n`.
    gram: Vec<f64>,
    /// The per-member and per-candidate vectors, named where the screen takes them apart.
    f: [Vec<f64>; 17],
    coef: Vec<[f64; 4]>,
    survivors: Vec<usize>,
}

/// `v` as `n` zeros.
fn zeroed<T: Copy + Default>(v: &mut Vec<T>, n: usize) -> &mut Vec<T> {
    v.clear();
    v.resize(n, T::default());
    v
}

impl EvictionInput<'_> {
    fn g(&self, a: usize, b: usize) -> f64 {
        f64::from(self.gram[a * self.stride + b])
    }

    fn oldest(&self) -> usize {
        (0..self.n).min_by_key(|&m| self.stamps[m]).unwrap_or(0)
    }

    /// Row `m` of the Gram matrix (it is symmetric: also column `m`).
    fn row(&self, m: usize) -> &[f32] {
        &self.gram[m * self.stride..m * self.stride + self.n]
    }

    /// `a_m = x_m . W`, and `|W - r_x x_x|` for every `x`.
    fn closed_form(&self) -> (Vec<f64>, f64, Vec<f64>) {
        let n = self.n;
        let r = |m: usize| f64::from(self.weights[m]);
        // a_m = sum_j r_j g_jm, summed in j order for every m at once (element-wise over m).
        let a = gram_weighted_sums(self.gram, self.stride, self.weights, n);
        let w2: f64 = (0..n).map(|m| r(m) * a[m]).sum();
        let norms = (0..n).map(|x| (w2 - 2.0 * r(x) * a[x] + r(x) * r(x) * self.g(x, x)).max(1e-24).sqrt()).collect();
        (a, w2, norms)
    }

    /// [`Self::closed_form`] from the Gram rows in f64 (`n x n`; the same products in the same
    /// order, so the same bits), into `a` and `norms`; returns `|W|^2`.
    fn closed_form_in(&self, gram: &[f64], a: &mut Vec<f64>, norms: &mut Vec<f64>) -> f64 {
        let n = self.n;
        let r = |m: usize| f64::from(self.weights[m]);
        weighted_sums_into(gram, n, &self.weights[..n], zeroed(a, n));
        let w2: f64 = (0..n).map(|m| r(m) * a[m]).sum();
        norms.clear();
        norms.extend((0..n).map(|x| (w2 - 2.0 * r(x) * a[x] + r(x) * r(x) * gram[x * n + x]).max(1e-24).sqrt()));
        w2
    }

    fn diversity_term(&self, x: usize) -> f64 {
        self.div_weight * f64::from(self.div[x])
    }

    /// The exact score of removing `x`.
    fn score(&self, a: &[f64], norms: &[f64], x: usize) -> f64 {
        let rx = f64::from(self.weights[x]);
        let mut h = 0.0;
        for (m, &g) in self.row(x).iter().enumerate() {
            if m != x {
                let s = (a[m] - rx * f64::from(g)) / norms[x];
                h += entropy(self.zo[m], self.yo[m], (s - 1.0) * self.inv_nu);
            }
        }
        self.gamma * h + self.diversity_term(x)
    }

    /// The rule evaluated exactly for every member.
    pub fn victim_exact(&self) -> usize {
        if self.n_classes <= 1 {
            return self.oldest();
        }
        let (a, _, norms) = self.closed_form();
        self.argmin((0..self.n).map(|x| (x, self.score(&a, &norms, x))))
    }

    /// The rule with the screen: the same member as [`Self::victim_exact`].
    #[cfg(test)]
    pub fn victim(&self) -> usize {
        self.victim_screened().0
    }

    /// The member, and how many candidates were scored exactly (in fresh buffers).
    #[cfg(test)]
    pub fn victim_screened(&self) -> (usize, usize) {
        self.victim_screened_in(&mut ScreenScratch::default())
    }

    /// [`Self::victim_screened`] in reused buffers.
    pub fn victim_screened_in(&self, scratch: &mut ScreenScratch) -> (usize, usize) {
        let n = self.n;
        if self.n_classes <= 1 {
            return (self.oldest(), 0);
        }
        if n <= 2 {
            return (self.victim_exact(), n);
        }
        let ScreenScratch { gram, f, coef, survivors } = scratch;
        let [a, norms, h0, d1, d2, centre, e_centre, kappa, rho, reach, third, lin, quad, rem, lower, upper, kr] = f;
        // The Gram rows as f64, once, for the closed form and the screen's pass.
        gram.clear();
        for m in 0..n {
            gram.extend(self.row(m).iter().map(|&g| f64::from(g)));
        }
        let w2 = self.closed_form_in(gram, a, norms);
        let (a, norms) = (&a[..], &norms[..]);
        let n0 = w2.max(1e-24).sqrt();
        let nu = self.inv_nu;
        // Each member's entropy H, its first two derivatives in its own logit u, and what the
        // remainder bound needs. With p its own probability, t = u - ln zo (p = sigmoid t) and
        // the other logits' mean m_o = yo / zo: H' = -p (1 - p)(u - m_o),
        // H'' = -p (1 - p) [(1 - 2p)(u - m_o) + 1], and |H'''| <= p (1 - p)(|u - m_o| + 2).
        let h0 = zeroed(h0, n);
        let d1 = zeroed(d1, n);
        let d2 = zeroed(d2, n);
        let centre = zeroed(centre, n);
        let e_centre = zeroed(e_centre, n);
        for m in 0..n {
            let c = (a[m] / n0 - 1.0) * nu;
            centre[m] = c;
            let zo = self.zo[m];
            if zo > 0.0 {
                let e = c.exp();
                let z = zo + e;
                let p = e / z;
                let q = p * (1.0 - p);
                let gap = c - self.yo[m] / zo;
                h0[m] = z.ln() - (self.yo[m] + e * c) / z;
                d1[m] = -q * gap;
                d2[m] = -q * ((1.0 - 2.0 * p) * gap + 1.0);
                e_centre[m] = e;
            }
        }
        kappa.clear();
        kappa.extend(norms.iter().map(|&nx| 1.0 / nx - 1.0 / n0));
        rho.clear();
        rho.extend((0..n).map(|x| f64::from(self.weights[x]) / norms[x]));
        let (kappa, rho) = (&kappa[..], &rho[..]);
        // Removing x moves member m's own logit by d_mx = (a_m kappa_x - rho_x g_mx) / nu, so
        // by at most w_m = (|a_m| max |kappa| + max rho) / nu (|g| <= 1): the range each
        // member's logit can take, in O(n).
        let k_max = kappa.iter().fold(0.0f64, |m, k| m.max(k.abs()));
        let r_max = rho.iter().fold(0.0f64, |m, r| m.max(r.abs()));
        reach.clear();
        reach.extend(a.iter().map(|am| (am.abs() * k_max + r_max * 1.0001) * nu));
        let moves = Moves { input: self, a, kappa, rho };
        // The bound on |H'''| over each member's range [c - w, c + w]: p (1 - p) is largest
        // where t is nearest 0; with r = e^t, p (1 - p) = r / (1 + r)^2, and r at the ends is
        // bracketed by e^c (1 - w) / zo and e^c (1 + w + w^2) / zo (valid for w < 1).
        third.clear();
        third.extend((0..n).map(|m| {
            let zo = self.zo[m];
            if zo <= 0.0 {
                return 0.0;
            }
            let w = reach[m];
            let (lo, hi) = (centre[m] - w, centre[m] + w);
            let q = if w >= 1.0 {
                0.25
            } else {
                let (at_lo, at_hi) = (e_centre[m] * (1.0 - w) / zo, e_centre[m] * (1.0 + w + w * w) / zo);
                let peak = |r: f64| r / ((1.0 + r) * (1.0 + r));
                if at_lo > 1.0 {
                    peak(at_lo)
                } else if at_hi < 1.0 {
                    peak(at_hi)
                } else {
                    0.25
                }
            };
            let mean_other = self.yo[m] / zo;
            q * (2.0 + (lo - mean_other).abs().max((hi - mean_other).abs()))
        }));
        // Pass 2: every candidate's second-order terms and remainder bound, accumulated over m
        // for all x at once (element-wise over x); the m = x terms leave the expansion after
        // (the remainder keeps its own, which only loosens the bound).
        let total: f64 = h0.iter().sum();
        let (lin, quad, rem) = (zeroed(lin, n), zeroed(quad, n), zeroed(rem, n));
        expand(moves, gram, [d1, d2, third], kr, coef, [lin, quad, rem]);
        let (lower, upper) = (zeroed(lower, n), zeroed(upper, n));
        for x in 0..n {
            let d = (a[x] * kappa[x] - rho[x] * self.g(x, x)) * nu;
            let own = d1[x] * d + 0.5 * d2[x] * d * d;
            let approx = self.gamma * (total - h0[x] + lin[x] + quad[x] - own) + self.diversity_term(x);
            let err = self.gamma * rem[x];
            lower[x] = approx - err;
            upper[x] = approx + err;
        }
        // Rounding in both computations is far below this.
        let slack = 1e-9 * (1.0 + self.gamma * total.abs());
        let best_upper = upper.iter().copied().fold(f64::INFINITY, f64::min);
        survivors.clear();
        survivors.extend((0..n).filter(|&x| lower[x] <= best_upper + slack));
        if let [only] = survivors[..] {
            // Every other candidate's score is above this one's upper bound: it is the argmin,
            // and the only one (an equal score would have survived too).
            return (only, 0);
        }
        let scored = survivors.len();
        (self.argmin(survivors.iter().map(|&x| (x, self.score(a, norms, x)))), scored)
    }

    /// The paper's Eq. 9 read literally: argmax of `gamma H(x) ln(1/N) - (1 - gamma) D_i(x)`,
    /// `H(x)` the entropy of `x`'s own class probabilities (no leave-one-out).
    pub fn victim_eq9(&self) -> usize {
        let (a, w2, _) = self.closed_form();
        let norm = w2.max(1e-24).sqrt();
        let ln_inv_n = -(self.n_classes as f64).ln();
        let mut best = (f64::NEG_INFINITY, u64::MAX, 0);
        for (x, &ax) in a.iter().enumerate() {
            let h =
                if self.n_classes > 1 { entropy(self.zo[x], self.yo[x], (ax / norm - 1.0) * self.inv_nu) } else { 0.0 };
            let score = self.gamma * h * ln_inv_n - (1.0 - self.gamma) * f64::from(self.div[x]);
            if score > best.0 || (score == best.0 && self.stamps[x] < best.1) {
                best = (score, self.stamps[x], x);
            }
        }
        best.2
    }

    /// The lowest score; among equal scores the earliest member (the reference's first
    /// minimum in list order).
    fn argmin(&self, scores: impl Iterator<Item = (usize, f64)>) -> usize {
        let mut best = (f64::INFINITY, u64::MAX, self.oldest());
        for (x, s) in scores {
            if s < best.0 || (s == best.0 && self.stamps[x] < best.1) {
                best = (s, self.stamps[x], x);
            }
        }
        best.2
    }
}

/// What removing member x does to member m's own logit: `d_mx = (a_m kappa_x - rho_x g_mx) / nu`.
#[derive(Clone, Copy)]
struct Moves<'a> {
    input: &'a EvictionInput<'a>,
    a: &'a [f64],
    kappa: &'a [f64],
    rho: &'a [f64],
}

/// The screen's pass: for every candidate x at once (element-wise over x), the first- and
/// second-order terms `sum_m H'_m d_mx`, `sum_m H''_m d_mx^2 / 2` and the remainder bound
/// `sum_m B_m |d_mx|^3 / 6`, over all m (the caller takes the m = x terms out).
struct Expand<'a> {
    /// The Gram rows in f64, `n x n` (the generic vector API has no f32 -> f64 conversion).
    gram: &'a [f64],
    a: &'a [f64],
    /// `kappa / nu` and `-rho / nu` of each candidate, one after the other: `[kn.., rn..]`.
    kr: &'a [f64],
    /// Per member `[a_m, H'_m, H''_m / 2, B_m / 6]`.
    coef: &'a [[f64; 4]],
    lin: &'a mut [f64],
    quad: &'a mut [f64],
    rem: &'a mut [f64],
}

/// The screen's pass ([`Expand`]) for `moves`, with the Gram rows in f64 (`n x n`), the
/// members' `[H', H'', B]` and the candidates' sums zeroed in `out`; `kr` and `coef` are
/// buffers.
fn expand(
    moves: Moves,
    gram: &[f64],
    [d1, d2, third]: [&[f64]; 3],
    kr: &mut Vec<f64>,
    coef: &mut Vec<[f64; 4]>,
    [lin, quad, rem]: [&mut [f64]; 3],
) {
    let Moves { input, a, kappa, rho } = moves;
    let n = input.n;
    kr.clear();
    kr.extend(kappa[..n].iter().map(|k| k * input.inv_nu));
    kr.extend(rho[..n].iter().map(|r| -r * input.inv_nu));
    coef.clear();
    coef.extend((0..n).map(|m| [a[m], d1[m], 0.5 * d2[m], third[m] / 6.0]));
    kernels::vectorized(Expand { gram, a, kr, coef, lin, quad, rem });
}

impl WithSimd for Expand<'_> {
    type Output = ();
    /// Candidates in blocks of two vectors, each block's three sums kept in registers while m
    /// runs over the members, in 8 vector operations per member: `kappa` and `rho` are scaled
    /// by `1 / nu` once, and the products fused. This rounds differently from the plain
    /// formula, by ~1e-16 of each term: the screen's slack (1e-9 of the total) covers it, so
    /// the intervals stay rigorous and the member chosen is the same (tested against the plain
    /// loop, and against the exact rule).
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let Expand { gram, a, kr, coef, .. } = self;
        let n = a.len();
        let (kn, rn) = kr.split_at(n);
        let lanes = core::mem::size_of::<S::f64s>() / core::mem::size_of::<f64>();
        let zero = simd.splat_f64s(0.0);
        let load = |v: &[f64], x: usize| {
            if x + lanes <= n {
                S::as_simd_f64s(&v[x..x + lanes]).0[0]
            } else if x < n {
                simd.partial_load_f64s(&v[x..n])
            } else {
                zero
            }
        };
        let mut x = 0;
        while x < n {
            let block = [x, x + lanes];
            let k = block.map(|b| load(kn, b));
            let r = block.map(|b| load(rn, b));
            let (mut lin, mut quad, mut rem) = ([zero; 2], [zero; 2], [zero; 2]);
            for (m, c) in coef.iter().enumerate() {
                let [am, g1, g2, b3] = c.map(|v| simd.splat_f64s(v));
                let row = &gram[m * n..(m + 1) * n];
                for j in 0..2 {
                    if block[j] < n {
                        // d = (a_m kappa_x - rho_x g_mx) / nu
                        let d = simd.mul_add_f64s(r[j], load(row, block[j]), simd.mul_f64s(am, k[j]));
                        let d2 = simd.mul_f64s(d, d);
                        lin[j] = simd.mul_add_f64s(g1, d, lin[j]);
                        quad[j] = simd.mul_add_f64s(g2, d2, quad[j]);
                        rem[j] = simd.mul_add_f64s(b3, simd.mul_f64s(simd.abs_f64s(d), d2), rem[j]);
                    }
                }
            }
            for j in 0..2 {
                if block[j] < n {
                    let end = n.min(block[j] + lanes);
                    simd.partial_store_f64s(&mut self.lin[block[j]..end], lin[j]);
                    simd.partial_store_f64s(&mut self.quad[block[j]..end], quad[j]);
                    simd.partial_store_f64s(&mut self.rem[block[j]..end], rem[j]);
                }
            }
            x += 2 * lanes;
        }
    }
}

/// Entropy (nats) of the class probabilities of a member with own logit `u` and the other
/// classes' mass `zo = sum e^{u_k}`, `yo = sum e^{u_k} u_k`: `ln Z - (yo + u e^u) / Z`.
#[inline]
fn entropy(zo: f64, yo: f64, u: f64) -> f64 {
    if zo <= 0.0 {
        return 0.0; // one class: p = 1
    }
    let e = u.exp();
    let z = zo + e;
    z.ln() - (yo + e * u) / z
}

impl SwarmReidGallery {
    /// Bring class i's cache of member-to-other-centroid similarities up to date: rows pushed
    /// without a seed get every column, and columns whose centroid moved since are recomputed
    /// for all members, each in one product.
    pub(super) fn refresh_other_cache(&mut self, i: usize) {
        let n_classes = self.classes.len();
        let d = self.dim;
        let inv_nu = 1.0 / f64::from(self.cfg.nu);
        let EvictionScratch { versions, picked, block, products, .. } = &mut self.evict;
        versions.clear();
        versions.extend(self.classes.iter().map(|c| c.version));
        let class = &mut self.classes[i];
        let (n, room) = (class.len(), class.room());
        class.cache.activate(n, room);
        class.cache.reserve_columns(n_classes);
        picked.clear();
        picked.extend((0..n).filter(|&m| !class.cache.row_valid[m]));
        if !picked.is_empty() {
            block.clear();
            for &m in picked.iter() {
                block.extend_from_slice(class.member(m));
            }
            kernels::gemm_nt(block, &self.centroids, d, zeroed(products, picked.len() * n_classes));
            let cache = &mut class.cache;
            for (&m, row) in picked.iter().zip(products.chunks_exact(n_classes)) {
                write_row(cache, m, row.iter().copied().enumerate(), i, inv_nu);
                cache.row_valid[m] = true;
            }
        }
        picked.clear();
        picked.extend((0..n_classes).filter(|&k| k != i && class.cache.col_version[k] != versions[k]));
        let stale = &picked[..];
        if !stale.is_empty() && n > 0 {
            block.clear();
            for &k in stale {
                block.extend_from_slice(&self.centroids[k * d..(k + 1) * d]);
            }
            kernels::gemm_nt(class.data(), block, d, zeroed(products, n * stale.len()));
            let cache = &mut class.cache;
            for (m, row) in products.chunks_exact(stale.len()).enumerate() {
                write_row(cache, m, stale.iter().copied().zip(row.iter().copied()), i, inv_nu);
            }
        }
        for &k in stale {
            class.cache.col_version[k] = versions[k];
        }
    }

    /// The member of class i the eviction rule removes.
    pub(super) fn eviction_victim(&mut self, i: usize) -> usize {
        let n_classes = self.classes.len();
        if n_classes > 1 {
            self.refresh_other_cache(i);
        }
        let class = &self.classes[i];
        let EvictionScratch { div, stamps, zo, yo, terms, screen, .. } = &mut self.evict;
        other_mass(class, n_classes, 1.0 / f64::from(self.cfg.nu), [zo, yo, terms]);
        div.clear();
        div.extend((0..class.len()).map(|m| class.member_diversity(m)));
        stamps.clear();
        stamps.extend((0..class.len()).map(|m| class.stamp(m)));
        let (gram, stride) = class.gram_block();
        let input = EvictionInput {
            n: class.len(),
            gram,
            stride,
            weights: class.weights(),
            div,
            stamps,
            zo,
            yo,
            n_classes,
            gamma: f64::from(self.cfg.gamma),
            inv_nu: 1.0 / f64::from(self.cfg.nu),
            div_weight: (1.0 - f64::from(self.cfg.gamma)) * (n_classes as f64).ln(),
        };
        match self.cfg.eviction {
            EvictionRule::Reference => input.victim_screened_in(screen).0,
            EvictionRule::PaperEq9 => input.victim_eq9(),
        }
    }
}

fn write_row(cache: &mut OtherCache, m: usize, entries: impl Iterator<Item = (usize, f32)>, own: usize, inv_nu: f64) {
    let s = cache.stride;
    for (k, v) in entries {
        if k != own {
            cache.sims[m * s + k] = v;
            cache.exps[m * s + k] = shifted_exp(v, inv_nu);
        }
    }
}

/// Per member, the other classes' `zo = sum_k e^{u_k}` and `yo = sum_k e^{u_k} u_k` (the own
/// column's exponential is kept at 0, so it adds nothing).
/// `terms` is a buffer.
fn other_mass(class: &Class, n_classes: usize, inv_nu: f64, [zo, yo, terms]: [&mut Vec<f64>; 3]) {
    let n = class.len();
    let (zo, yo) = (zeroed(zo, n), zeroed(yo, n));
    if n_classes > 1 {
        kernels::vectorized(Mass { cache: &class.cache, n_classes, inv_nu, zo, yo, terms: zeroed(terms, n_classes) });
    }
}

/// [`other_mass`]'s sums, in eight lanes per row (one running sum would be one long latency
/// chain), element-wise within a row. Each row's terms `e_k u_k` are formed first, element-wise
/// into a scratch row, and the two sums then add plain f64 lanes: the compiler keeps both
/// passes in full vectors, where the fused loop (a conversion, two products and two sums per
/// lane) was left half scalar. The same operations in the same order: the same bits.
struct Mass<'a> {
    cache: &'a OtherCache,
    n_classes: usize,
    inv_nu: f64,
    zo: &'a mut [f64],
    yo: &'a mut [f64],
    /// One row's terms (a buffer).
    terms: &'a mut [f64],
}

impl WithSimd for Mass<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let s = self.cache.stride;
        let terms = self.terms;
        for (m, (zo, yo)) in self.zo.iter_mut().zip(self.yo.iter_mut()).enumerate() {
            let sims = &self.cache.sims[m * s..m * s + self.n_classes];
            let exps = &self.cache.exps[m * s..m * s + self.n_classes];
            for ((t, &v), &e) in terms.iter_mut().zip(sims).zip(exps) {
                *t = e * ((f64::from(v) - 1.0) * self.inv_nu);
            }
            *zo = lane_sum(exps);
            *yo = lane_sum(terms);
        }
    }
}

/// A sum in eight interleaved lanes (lane `i` adds the values at `i`, `i + 8`, ...; a tail of
/// fewer than eight goes to the first lanes), combined pairwise.
#[inline(always)]
fn lane_sum(v: &[f64]) -> f64 {
    let mut z = [0.0f64; 8];
    let (chunks, tail) = v.as_chunks::<8>();
    for c in chunks {
        for i in 0..8 {
            z[i] += c[i];
        }
    }
    for (i, &x) in tail.iter().enumerate() {
        z[i] += x;
    }
    ((z[0] + z[4]) + (z[2] + z[6])) + ((z[1] + z[5]) + (z[3] + z[7]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::SplitMix64;
    use proptest::prelude::*;

    /// A random class of `n` members around one centre, `others` other centroids (some near it,
    /// for ambiguous members), weights of 9 to 17 joints, stamps a permutation.
    pub(crate) struct Case {
        dim: usize,
        members: Vec<Vec<f32>>,
        weights: Vec<f32>,
        others: Vec<Vec<f32>>,
        stamps: Vec<u64>,
        gamma: f64,
        inv_nu: f64,
    }

    fn unit(mut v: Vec<f32>) -> Vec<f32> {
        assert!(kernels::normalize(&mut v));
        v
    }

    pub(crate) fn case(seed: u64, n: usize, others: usize, dim: usize, spread: f32) -> Case {
        let mut rng = SplitMix64::new(seed);
        let centre = rng.unit(dim);
        let noisy = |rng: &mut SplitMix64, c: &[f32], s: f32| {
            unit(c.iter().map(|x| x + s * rng.normal() as f32 / (dim as f32).sqrt()).collect())
        };
        let members = (0..n).map(|_| noisy(&mut rng, &centre, spread)).collect();
        let others = (0..others)
            .map(|k| if k % 3 == 0 { noisy(&mut rng, &centre, 2.0 * spread) } else { rng.unit(dim) })
            .collect();
        let weights = (0..n).map(|_| (9 + rng.below(9)) as f32 / 17.0).collect();
        let mut stamps: Vec<u64> = (0..n as u64).collect();
        for i in (1..n).rev() {
            stamps.swap(i, rng.below(i + 1));
        }
        let nu = [0.05, 0.1, 0.2][rng.below(3)];
        Case { dim, members, weights, others, stamps, gamma: 0.6, inv_nu: 1.0 / nu }
    }

    fn dot32(a: &[f32], b: &[f32]) -> f32 {
        kernels::dot(a, b)
    }

    /// The fast path's inputs, as the gallery builds them (f32 products, cached exponentials).
    pub(crate) fn run(c: &Case, check: impl FnOnce(&EvictionInput)) {
        let n = c.members.len();
        let gram: Vec<f32> = (0..n)
            .flat_map(|a| (0..n).map(move |b| (a, b)))
            .map(|(a, b)| dot32(&c.members[a], &c.members[b]))
            .collect();
        let div: Vec<f32> = (0..n)
            .map(|m| {
                let near = (0..n)
                    .filter(|&j| j != m)
                    .map(|j| gram[m * n + j])
                    .filter(|&s| s < 1.0)
                    .fold(f32::NEG_INFINITY, f32::max);
                if near.is_finite() { 1.0 - near } else { 2.0 }
            })
            .collect();
        let (mut zo, mut yo) = (vec![0.0; n], vec![0.0; n]);
        for m in 0..n {
            for o in &c.others {
                let s = dot32(&c.members[m], o);
                let e = shifted_exp(s, c.inv_nu);
                zo[m] += e;
                yo[m] += e * ((f64::from(s) - 1.0) * c.inv_nu);
            }
        }
        let input = EvictionInput {
            n,
            gram: &gram,
            stride: n,
            weights: &c.weights,
            div: &div,
            stamps: &c.stamps,
            zo: &zo,
            yo: &yo,
            n_classes: c.others.len() + 1,
            gamma: c.gamma,
            inv_nu: c.inv_nu,
            div_weight: (1.0 - c.gamma) * ((c.others.len() + 1) as f64).ln(),
        };
        check(&input);
    }

    /// The reference's computation, literally: for each candidate, the class without it, its
    /// weighted centroid, every other member's softmax over the cosine distances to all
    /// centroids, the entropy in bits summed, the diversity term weighted by log2 N; the first
    /// minimum in list (stamp) order. Returns the victim and the gap to the runner-up.
    fn literal(c: &Case) -> (usize, f64) {
        let n = c.members.len();
        let nc = c.others.len() + 1;
        let f = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>();
        let cos = |a: &[f64], b: &[f64]| {
            let d: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            let na: f64 = a.iter().map(|x| x * x).sum::<f64>().sqrt();
            let nb: f64 = b.iter().map(|x| x * x).sum::<f64>().sqrt();
            d / (na * nb)
        };
        let xs: Vec<Vec<f64>> = c.members.iter().map(|m| f(m)).collect();
        let os: Vec<Vec<f64>> = c.others.iter().map(|o| f(o)).collect();
        let nu = 1.0 / c.inv_nu;
        let alpha2 = (nc as f64).log2() * (1.0 - c.gamma);
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&m| c.stamps[m]);
        let mut scores = Vec::new();
        for &x in &order {
            let mut centroid = vec![0.0f64; c.dim];
            let mut wsum = 0.0;
            for m in (0..n).filter(|&m| m != x) {
                let w = f64::from(c.weights[m]);
                wsum += w;
                for (cj, v) in centroid.iter_mut().zip(&xs[m]) {
                    *cj += w * v;
                }
            }
            centroid.iter_mut().for_each(|v| *v /= wsum);
            let mut h = 0.0;
            for m in (0..n).filter(|&m| m != x) {
                let mut d = vec![1.0 - cos(&xs[m], &centroid)];
                d.extend(os.iter().map(|o| 1.0 - cos(&xs[m], o)));
                let e: Vec<f64> = d.iter().map(|v| (-v / nu).exp()).collect();
                let z: f64 = e.iter().sum();
                h -= e.iter().map(|v| v / z).filter(|&p| p > 0.0).map(|p| p * p.log2()).sum::<f64>();
            }
            let div = (0..n)
                .filter(|&j| j != x)
                .map(|j| 1.0 - cos(&xs[x], &xs[j]))
                .filter(|&v| v > 0.0)
                .fold(f64::INFINITY, f64::min);
            scores.push((x, c.gamma * h + alpha2 * div.min(2.0)));
        }
        let best = scores.iter().copied().fold((usize::MAX, f64::INFINITY), |b, s| if s.1 < b.1 { s } else { b });
        let gap = scores.iter().filter(|s| s.0 != best.0).map(|s| s.1 - best.1).fold(f64::INFINITY, f64::min);
        (best.0, gap)
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]

        /// The screened rule removes the member the exact closed form removes, and that is the
        /// member the reference's literal computation removes wherever its two best scores are
        /// not a floating-point tie (f32 products here, f64 there).
        #[test]
        fn the_fast_eviction_is_the_literal_rule(
            seed in any::<u64>(), n in 3usize..40, others in 0usize..12, dim in 4usize..24, spread in 0.1f32..1.2,
        ) {
            let c = case(seed, n, others, dim, spread);
            let (want, gap) = literal(&c);
            run(&c, |input| {
                let exact = input.victim_exact();
                assert_eq!(input.victim(), exact, "screened vs exact");
                if gap > 1e-5 {
                    assert_eq!(exact, want, "closed form vs literal (gap {gap})");
                }
            });
        }
    }

    /// The screen's pass in register blocks gives the plain per-member loop's sums to within
    /// 1e-13 of the sum of the terms' magnitudes, far inside the screen's slack, for class
    /// sizes around and between the blocks (1 to 70 members).
    #[test]
    fn the_blocked_expansion_is_the_plain_loop() {
        let mut rng = SplitMix64::new(11);
        for n in 1..=70usize {
            let c = case(n as u64, n, 5, 16, 0.5);
            run(&c, |input| {
                let a: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
                let kappa: Vec<f64> = (0..n).map(|_| 1e-3 * rng.normal()).collect();
                let rho: Vec<f64> = (0..n).map(|_| 0.05 * rng.normal()).collect();
                let d1: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
                let d2: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
                let third: Vec<f64> = (0..n).map(|_| rng.normal().abs()).collect();
                let zeros = || [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
                let (mut want, mut size, mut got) = (zeros(), zeros(), zeros());
                for m in 0..n {
                    let (g1, g2, b3) = (d1[m], 0.5 * d2[m], third[m] / 6.0);
                    for x in 0..n {
                        let d = (a[m] * kappa[x] - rho[x] * input.g(m, x)) * input.inv_nu;
                        let terms = [g1 * d, g2 * d * d, b3 * (d * d * d).abs()];
                        for i in 0..3 {
                            want[i][x] += terms[i];
                            size[i][x] += terms[i].abs();
                        }
                    }
                }
                let moves = Moves { input, a: &a, kappa: &kappa, rho: &rho };
                let gram: Vec<f64> = (0..n).flat_map(|m| input.row(m).iter().map(|&g| f64::from(g))).collect();
                let [lin, quad, rem] = &mut got;
                let (mut kr, mut coef) = (Vec::new(), Vec::new());
                expand(moves, &gram, [&d1, &d2, &third], &mut kr, &mut coef, [lin, quad, rem]);
                for i in 0..3 {
                    for x in 0..n {
                        let err = (want[i][x] - got[i][x]).abs();
                        assert!(
                            err <= 1e-13 * size[i][x],
                            "n = {n}, sum {i}, x = {x}: {} vs {}",
                            want[i][x],
                            got[i][x]
                        );
                    }
                }
            });
        }
    }

    /// The screen scores few candidates exactly on a class like the gallery's (51 members, 50
    /// classes): it is what makes the rule cheap.
    #[test]
    fn the_screen_leaves_few_candidates() {
        let mut scored = Vec::new();
        for seed in 0..20 {
            let c = case(seed, 51, 49, 64, 0.6);
            run(&c, |input| {
                let (v, k) = input.victim_screened();
                assert_eq!(v, input.victim_exact());
                scored.push(k);
            });
        }
        scored.sort_unstable();
        eprintln!("candidates scored exactly, of 51: {scored:?}");
        assert!(scored[scored.len() / 2] <= 3, "median candidates scored exactly: {scored:?}");
    }
}
