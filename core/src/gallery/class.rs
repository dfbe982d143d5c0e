//! Storage of one gallery class, and of an initialisation candidate: the members as one
//! contiguous row-major `f32` block with their weights, provenance and insertion stamps; the
//! weighted sum (f64, so adds and removes do not drift) and the unit centroid; with the
//! optimisation, the members' Gram matrix with each row's nearest other member (so `D(C)` and
//! every `D_i(x)` are read, not recomputed), and the cache of the members' similarities to the
//! other classes' centroids that the eviction rule reads.
//!
//! Members are removed with `swap_remove`, so parallel arrays stay aligned and nothing shifts.
//! The reference keeps its members in Python lists (append, pop) and some of its choices take
//! the first of a tie in list order; the insertion stamp is that order.

use crate::ids::ClassKey;
use crate::kernels;
use crate::offer::Published;
use crate::sample::SampleMeta;
use pulp::{Simd, WithSimd};

#[derive(Clone, Debug)]
pub(crate) struct Class {
    pub key: ClassKey,
    /// Min-register over the keys of every class merged into this one (itself included).
    pub swarm_id: ClassKey,
    /// Gallery-unique stamp of the current centroid; changes whenever the centroid does.
    pub version: u64,
    /// Its place in the gallery's publication sequences (offers).
    pub(crate) published: Published,
    /// The version whose diverse members were last published.
    pub(crate) published_version: u64,
    dim: usize,
    data: Vec<f32>,
    weights: Vec<f32>,
    metas: Vec<SampleMeta>,
    /// Arrival stamps (the gallery's sequence numbers): their order is the reference's list
    /// order.
    stamps: Vec<u64>,
    /// Per member: the publication stamp of its first offer (0: never offered).
    shared: Vec<u64>,
    /// The highest stamp `set_shared` gave (an upper bound of the members' stamps).
    max_shared: u64,
    wsum: Vec<f64>,
    centroid: Vec<f32>,
    /// Kept only when the optimisation is on.
    gram: Option<Gram>,
    /// The eviction rule's view of the other classes (filled by the gallery).
    pub(crate) cache: OtherCache,
    /// `(version, min_m dot(x_m, centroid))`: the class's angular radius, for pruning Eq. 5.
    pub(crate) radius: (u64, f32),
    /// `(version, k, members)`: [`Class::diverse_members`] as of that version (offers repeat
    /// it every exchange period).
    diverse: (u64, usize, Vec<usize>),
    /// The most members the class is expected to hold (its bound and the one member over it
    /// before an eviction): see [`rows_for`].
    bound: usize,
    /// The member that last refused a sample in [`Class::gate_refuses`], where its next scan
    /// starts: only the order of that scan, never a decision, depends on it.
    gate_hint: usize,
}

/// The room for `need` members in a class with room for `room`, expected to hold at most
/// `bound`: a quarter more each time up to the bound, then the bound, then what is asked beyond
/// it (a merged offer's members, reserved at once, before the bound is enforced again). Plain
/// doubling left a full class of 51 members in room for 64, and the many classes that stop
/// short of the bound (a swarm's classes hold some 32 members) in up to twice their storage
/// (the member rows, the eviction cache and the Gram matrix are all per member). Growing by a
/// quarter moves a class 13 times on its way to 51 members instead of 5, a few hundred
/// kilobytes each: no measurable time; the 8 x 50 run's peak RSS fell by 3-5%
/// (`docs/notebook.md`, "Time and memory of a run").
fn rows_for(room: usize, need: usize, bound: usize) -> usize {
    // (Not `clamp(4, bound)`: a bound below 4 is valid, and clamp panics on it.)
    if need <= bound { (room + room / 4).max(4).min(bound).max(need) } else { need.max(room + room / 4) }
}

impl Class {
    /// A class of members of `dim` values, expected to hold at most `bound` of them (storage
    /// grows to it, and beyond only when asked); `track_gram` keeps the Gram matrix.
    pub fn new(key: ClassKey, swarm_id: ClassKey, dim: usize, track_gram: bool, bound: usize) -> Class {
        Class {
            key,
            swarm_id,
            version: 0,
            published: Published::default(),
            published_version: u64::MAX,
            dim,
            data: Vec::new(),
            weights: Vec::new(),
            metas: Vec::new(),
            stamps: Vec::new(),
            shared: Vec::new(),
            max_shared: 0,
            wsum: vec![0.0; dim],
            centroid: vec![0.0; dim],
            gram: track_gram.then(Gram::default),
            cache: OtherCache::default(),
            radius: (u64::MAX, 0.0),
            diverse: (u64::MAX, 0, Vec::new()),
            bound: bound.max(1),
            gate_hint: 0,
        }
    }

    /// The members the storage has room for. Read from a per-member vector, not kept aside:
    /// a clone's vectors have no more room than their length, and this stays true of it.
    pub(super) fn room(&self) -> usize {
        self.weights.capacity()
    }

    /// Make room for `extra` more members (see [`rows_for`]).
    pub fn reserve(&mut self, extra: usize) {
        let need = self.len() + extra;
        let room = self.room();
        if need <= room {
            return;
        }
        let rows = rows_for(room, need, self.bound);
        let more = rows - self.len();
        self.data.reserve_exact(more * self.dim);
        self.weights.reserve_exact(more);
        self.metas.reserve_exact(more);
        self.stamps.reserve_exact(more);
        self.shared.reserve_exact(more);
        self.cache.reserve_rows(rows);
        if let Some(gram) = self.gram.as_mut() {
            gram.reserve_rows(rows);
        }
    }

    pub fn len(&self) -> usize {
        self.metas.len()
    }

    pub fn centroid(&self) -> &[f32] {
        &self.centroid
    }

    pub fn data(&self) -> &[f32] {
        &self.data
    }

    pub fn member(&self, m: usize) -> &[f32] {
        &self.data[m * self.dim..(m + 1) * self.dim]
    }

    pub fn metas(&self) -> &[SampleMeta] {
        &self.metas
    }

    #[cfg(test)]
    pub fn weight(&self, m: usize) -> f32 {
        self.weights[m]
    }

    pub fn weights(&self) -> &[f32] {
        &self.weights
    }

    pub fn stamp(&self, m: usize) -> u64 {
        self.stamps[m]
    }

    /// The publication stamp of member m's first offer (0: never offered).
    pub fn shared(&self, m: usize) -> u64 {
        self.shared[m]
    }

    pub fn set_shared(&mut self, m: usize, stamp: u64) {
        self.shared[m] = stamp;
        self.max_shared = self.max_shared.max(stamp);
    }

    /// No member has a publication stamp above this one.
    pub fn max_shared(&self) -> u64 {
        self.max_shared
    }

    /// Member indices in insertion order (the reference's list order).
    pub fn in_order(&self) -> Vec<usize> {
        let mut idx: Vec<usize> = (0..self.len()).collect();
        idx.sort_by_key(|&m| self.stamps[m]);
        idx
    }

    /// The member inserted first.
    pub fn oldest(&self) -> usize {
        (0..self.len()).min_by_key(|&m| self.stamps[m]).unwrap_or(0)
    }

    /// `out[m] = dot(x_m, x)` for every member.
    pub fn member_dots(&self, x: &[f32], out: &mut Vec<f32>) {
        out.clear();
        out.resize(self.len(), 0.0);
        kernels::dots_rows(&self.data, x, out);
    }

    /// Eq. 8's refusal of `x` by a class of diversity `cd`: `1 - max_m dot(x_m, x) <= cd`.
    /// On `false`, `out` holds every member's dot product, as [`Class::member_dots`] gives
    /// them (the accepted sample's row of the Gram matrix).
    ///
    /// Most samples of a covered person are refused (99% of the benchmark's), and one member
    /// within `cd` settles it: the members are read four rows at a time, from the four that
    /// refused the last sample on, and the scan stops at the first that refuses. Exact: each
    /// dot is the same per-row computation whichever rows share a call, and `1 - v <= cd` for
    /// one member implies it for the maximum (`1 - v` is monotone in `v` under rounding);
    /// when no member refuses alone, the literal test over all of them decides. (Scanning the
    /// members nearest the centroid first read fewer rows in the benchmark, about 13 of 50
    /// against 21, but keeping that order per centroid version cost more than it saved: the demo
    /// replay ran 1.24x slower.)
    pub fn gate_refuses(&mut self, x: &[f32], cd: f32, out: &mut Vec<f32>) -> bool {
        const STEP: usize = 4;
        let (n, d) = (self.len(), self.dim);
        out.clear();
        out.resize(n, 0.0);
        if n > 0 {
            let first = self.gate_hint.min(n - 1) / STEP * STEP;
            let mut b = first;
            loop {
                let e = (b + STEP).min(n);
                kernels::dots_rows(&self.data[b * d..e * d], x, &mut out[b..e]);
                if let Some(k) = out[b..e].iter().position(|&v| 1.0 - v <= cd) {
                    self.gate_hint = b + k;
                    return true;
                }
                b = if e == n { 0 } else { e };
                if b == first {
                    break;
                }
            }
        }
        1.0 - out.iter().copied().fold(f32::NEG_INFINITY, f32::max) <= cd
    }

    /// Add a member with arrival stamp `stamp` (increasing). `dots` are its dot products with
    /// the current members (computed if `None` and a Gram matrix is kept). The centroid is
    /// recomputed; the caller stamps the version.
    pub fn push(&mut self, x: &[f32], meta: SampleMeta, weight: f32, dots: Option<&[f32]>, stamp: u64) {
        self.append(x, meta, weight, dots, stamp);
        self.refresh_centroid();
    }

    /// [`Class::push`] without recomputing the centroid, for a run of members added at once:
    /// the centroid stays as it was until [`Class::refresh_centroid`], which gives the same
    /// bits as after each push (it is a function of the weighted sum alone).
    pub fn append(&mut self, x: &[f32], meta: SampleMeta, weight: f32, dots: Option<&[f32]>, stamp: u64) {
        debug_assert_eq!(x.len(), self.dim);
        self.reserve(1);
        if self.gram.is_some() {
            let owned;
            let dots = match dots {
                Some(d) => d,
                None => {
                    let mut d = Vec::new();
                    self.member_dots(x, &mut d);
                    owned = d;
                    &owned
                }
            };
            let self_dot = kernels::dot(x, x);
            if let Some(gram) = self.gram.as_mut() {
                gram.push(dots, self_dot);
            }
        }
        self.data.extend_from_slice(x);
        self.weights.push(weight);
        self.metas.push(meta);
        self.stamps.push(stamp);
        self.shared.push(0);
        self.cache.push_row();
        let wsum = &mut self.wsum;
        kernels::wide(|| {
            for (s, &v) in wsum.iter_mut().zip(x) {
                *s += f64::from(weight) * f64::from(v);
            }
        });
    }

    /// Remove member `m` (swap-remove: the last member takes its place); returns its
    /// provenance.
    pub fn remove(&mut self, m: usize) -> SampleMeta {
        let w = f64::from(self.weights[m]);
        let last = self.len() - 1;
        let (wsum, row) = (&mut self.wsum, &self.data[m * self.dim..(m + 1) * self.dim]);
        kernels::wide(|| {
            for (s, &v) in wsum.iter_mut().zip(row) {
                *s -= w * f64::from(v);
            }
        });
        if m != last {
            let (head, tail) = self.data.split_at_mut(last * self.dim);
            head[m * self.dim..(m + 1) * self.dim].copy_from_slice(&tail[..self.dim]);
        }
        self.data.truncate(last * self.dim);
        self.weights.swap_remove(m);
        self.stamps.swap_remove(m);
        self.shared.swap_remove(m);
        self.cache.swap_remove_row(m);
        if let Some(gram) = self.gram.as_mut() {
            gram.swap_remove(m);
        }
        let meta = self.metas.swap_remove(m);
        if self.is_empty_sum() {
            // All members gone (or cancelled out): recompute from what is left.
            self.wsum.iter_mut().for_each(|s| *s = 0.0);
            for j in 0..self.len() {
                let wj = f64::from(self.weights[j]);
                for (s, &v) in self.wsum.iter_mut().zip(&self.data[j * self.dim..(j + 1) * self.dim]) {
                    *s += wj * f64::from(v);
                }
            }
        }
        self.refresh_centroid();
        meta
    }

    fn is_empty_sum(&self) -> bool {
        self.len() == 0 || sum_squares(&self.wsum) < 1e-12
    }

    /// The centroid from the weighted sum (the members' mean direction).
    pub fn refresh_centroid(&mut self) {
        let norm = sum_squares(&self.wsum).sqrt();
        if norm > 1e-12 && norm.is_finite() {
            let (centroid, wsum) = (&mut self.centroid, &self.wsum);
            kernels::wide(|| {
                for (c, s) in centroid.iter_mut().zip(wsum) {
                    *c = (s / norm) as f32;
                }
            });
        } else if self.len() > 0 {
            self.centroid.copy_from_slice(&self.data[..self.dim]);
        }
    }

    /// A lower bound on `min_m dot(x_m, centroid)` (the class's angular radius as a cosine),
    /// for pruning, read from the Gram matrix: the centroid is `s / |s|` with `s` the weighted
    /// sum, so `dot(x_m, s) = sum_j w_j G[j][m]`, n^2 values the class holds instead of n rows
    /// of `dim` (a tenth of the reads). Lowered by a bound on the rounding of both ways of
    /// computing it (each f32 dot of unit vectors errs by at most `gamma_dim = dim u / (1 - dim
    /// u)`; the Gram's errors are weighted by `sum |w| / |s|`), so it is never above the literal
    /// minimum and pruning with it stays exact. Without a Gram matrix (or a sum that cancelled
    /// out, where the centroid is the first member) it is the literal minimum.
    pub fn radius_lower_bound(&self) -> f32 {
        let n = self.len();
        let norm = sum_squares(&self.wsum).sqrt();
        let literal = || {
            let mut dots = Vec::new();
            self.member_dots(&self.centroid, &mut dots);
            dots.iter().copied().fold(1.0f32, f32::min)
        };
        let Some(gram) = self.gram.as_ref() else { return literal() };
        if n == 0 || !(norm > 1e-12 && norm.is_finite()) {
            return literal();
        }
        let along = gram_weighted_sums(&gram.g, gram.stride, &self.weights, n);
        let lowest = along.iter().copied().fold(f64::INFINITY, f64::min) / norm;
        let u = f64::from(f32::EPSILON) / 2.0;
        let gamma = self.dim as f64 * u / (1.0 - self.dim as f64 * u);
        let weight: f64 = self.weights.iter().map(|&w| f64::from(w).abs()).sum();
        let slack = 2.0 * gamma * (1.0 + weight / norm) + 1e-6;
        (lowest - slack) as f32
    }

    /// The Gram matrix as `(n x stride block, stride)`; empty without one.
    pub fn gram_block(&self) -> (&[f32], usize) {
        match self.gram.as_ref() {
            Some(g) => (&g.g, g.stride),
            None => (&[], 0),
        }
    }

    /// `D(C)`: the smallest non-zero distance between two members, as the reference takes it
    /// (exact duplicates do not count); `None` below two members or without a Gram matrix.
    pub fn diversity(&self) -> Option<f32> {
        let gram = self.gram.as_ref()?;
        if self.len() < 2 {
            return None;
        }
        let closest = gram.nearest.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        Some(if closest.is_finite() { 1.0 - closest } else { f32::INFINITY })
    }

    /// `D_i(x_m)`: member m's distance to its nearest other member (zero distances left out,
    /// as in `D(C)`); 2.0, the largest cosine distance, when it has none.
    pub fn member_diversity(&self, m: usize) -> f32 {
        let best = match self.gram.as_ref() {
            Some(gram) => gram.nearest[m],
            None => {
                let x = self.member(m);
                (0..self.len())
                    .filter(|&j| j != m)
                    .map(|j| kernels::dot(self.member(j), x))
                    .filter(|&s| s < 1.0)
                    .fold(f32::NEG_INFINITY, f32::max)
            }
        };
        if best.is_finite() { 1.0 - best } else { 2.0 }
    }

    /// Make [`Class::diverse_cached`] current for `k` members.
    pub fn refresh_diverse(&mut self, k: usize) {
        if self.diverse.0 != self.version || self.diverse.1 != k {
            self.diverse = (self.version, k, self.diverse_members(k));
        }
    }

    /// The members [`Class::refresh_diverse`] chose last.
    pub fn diverse_cached(&self) -> &[usize] {
        &self.diverse.2
    }

    /// Up to `k` members chosen greedily for diversity: first the member nearest the centroid,
    /// then repeatedly the member farthest from all chosen (farthest-point sampling).
    pub fn diverse_members(&self, k: usize) -> Vec<usize> {
        let n = self.len();
        if n == 0 || k == 0 {
            return Vec::new();
        }
        let mut to_centroid = Vec::new();
        self.member_dots(&self.centroid, &mut to_centroid);
        let first = kernels::argmax(&to_centroid);
        let mut chosen = vec![first];
        // nearest[m]: best similarity of m to any chosen member.
        let mut nearest = Vec::new();
        self.sims_to(first, &mut nearest);
        let mut to_pick = Vec::new();
        while chosen.len() < k.min(n) {
            let mut pick = None;
            let mut lowest = f32::INFINITY;
            for (m, &s) in nearest.iter().enumerate() {
                if !chosen.contains(&m) && s < lowest {
                    lowest = s;
                    pick = Some(m);
                }
            }
            let Some(p) = pick else { break };
            chosen.push(p);
            self.sims_to(p, &mut to_pick);
            for (s, &t) in nearest.iter_mut().zip(&to_pick) {
                *s = s.max(t);
            }
        }
        chosen
    }

    /// `out[m] = dot(x_m, x_p)` for every member: read from the Gram matrix, or without one in
    /// one pass over the rows (each the bits of the pair's `kernels::dot`; one call a pair was
    /// a tenth of a run without the optimisation, whose classes hold up to 1,000 members).
    fn sims_to(&self, p: usize, out: &mut Vec<f32>) {
        match self.gram.as_ref() {
            Some(g) => {
                out.clear();
                out.extend((0..self.len()).map(|m| g.get(m, p)));
            }
            None => self.member_dots(self.member(p), out),
        }
    }
}

/// `sum v^2` in eight lanes (a single running sum is one long latency chain).
fn sum_squares(v: &[f64]) -> f64 {
    kernels::wide(|| sum_squares_plain(v))
}

#[inline(always)]
fn sum_squares_plain(v: &[f64]) -> f64 {
    let (chunks, tail) = v.as_chunks::<8>();
    let mut acc = [0.0f64; 8];
    for c in chunks {
        for i in 0..8 {
            acc[i] += c[i] * c[i];
        }
    }
    let tail: f64 = tail.iter().map(|x| x * x).sum();
    (((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]))) + tail
}

/// `a_m = sum_j w_j g_jm` for the `n` members of a Gram block (`n x stride`, symmetric, so
/// also `x_m . sum_j w_j x_j`), summed in j order for every m at once (element-wise over m):
/// the eviction rule's closed form and the class radius both read it.
pub(crate) fn gram_weighted_sums(gram: &[f32], stride: usize, weights: &[f32], n: usize) -> Vec<f64> {
    let mut a = vec![0.0f64; n];
    weighted_sums_into(gram, stride, &weights[..n], &mut a);
    a
}

/// [`gram_weighted_sums`] into `a` (zeroed, one entry per member), from Gram rows of f32 or of
/// f64 (the same products in the same order, so the same bits either way).
pub(crate) fn weighted_sums_into<T: Copy + Into<f64>>(gram: &[T], stride: usize, weights: &[f32], a: &mut [f64]) {
    kernels::vectorized(WeightedRows { gram, stride, weights, a });
}

struct WeightedRows<'a, T> {
    gram: &'a [T],
    stride: usize,
    weights: &'a [f32],
    a: &'a mut [f64],
}

impl<T: Copy + Into<f64>> WithSimd for WeightedRows<'_, T> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let n = self.a.len();
        for (j, &w) in self.weights.iter().enumerate() {
            let rj = f64::from(w);
            for (am, &g) in self.a.iter_mut().zip(&self.gram[j * self.stride..j * self.stride + n]) {
                *am += g.into() * rj;
            }
        }
    }
}

/// The members' Gram matrix, `n x stride` row-major (the stride is the class's room), and per row
/// the largest similarity to another member at a distance above zero.
#[derive(Clone, Debug, Default)]
struct Gram {
    stride: usize,
    n: usize,
    g: Vec<f32>,
    nearest: Vec<f32>,
}

impl Gram {
    fn get(&self, a: usize, b: usize) -> f32 {
        self.g[a * self.stride + b]
    }

    /// Room for `rows` members: the stride becomes `rows` if it is less.
    fn reserve_rows(&mut self, rows: usize) {
        if rows <= self.stride {
            return;
        }
        let n = self.n;
        let mut g = vec![0.0f32; rows * rows];
        for r in 0..n {
            g[r * rows..r * rows + n].copy_from_slice(&self.g[r * self.stride..r * self.stride + n]);
        }
        self.g = g;
        self.stride = rows;
        self.nearest.reserve_exact(rows - n);
    }

    /// Add a member (room for it was made by [`Class::reserve`]).
    fn push(&mut self, dots: &[f32], self_dot: f32) {
        debug_assert_eq!(dots.len(), self.n);
        let n = self.n;
        if n + 1 > self.stride {
            self.reserve_rows((2 * self.stride).max(8).max(n + 1));
        }
        let s = self.stride;
        let mut near = f32::NEG_INFINITY;
        for (r, &d) in dots.iter().enumerate() {
            self.g[r * s + n] = d;
            if d < 1.0 {
                near = near.max(d);
                if d > self.nearest[r] {
                    self.nearest[r] = d;
                }
            }
        }
        self.g[n * s..n * s + n].copy_from_slice(dots);
        self.g[n * s + n] = self_dot;
        self.nearest.push(near);
        self.n = n + 1;
    }

    fn swap_remove(&mut self, m: usize) {
        let n = self.n;
        let last = n - 1;
        let s = self.stride;
        // Rows whose nearest member is m must look again once it is gone.
        let mut rescan: Vec<usize> =
            (0..n).filter(|&r| r != m && self.nearest[r] == self.g[r * s + m] && self.nearest[r].is_finite()).collect();
        if m != last {
            for r in 0..n {
                self.g[r * s + m] = self.g[r * s + last];
            }
            self.g.copy_within(last * s..last * s + n, m * s);
            self.g[m * s + m] = self.g[last * s + last];
            for r in &mut rescan {
                if *r == last {
                    *r = m;
                }
            }
        }
        self.nearest.swap_remove(m);
        self.n = last;
        for r in rescan {
            let row = &self.g[r * s..r * s + last];
            self.nearest[r] = row
                .iter()
                .enumerate()
                .filter(|&(j, &d)| j != r && d < 1.0)
                .map(|(_, &d)| d)
                .fold(f32::NEG_INFINITY, f32::max);
        }
    }
}

/// The members' similarities to the other classes' centroids, and `exp((s - 1) / nu)` of each
/// (the unnormalised class probability, shifted so it cannot overflow), `n x stride`
/// row-major. Column `k` is valid for the version of class k's centroid in `col_version`; a
/// row pushed without a seed is invalid until the next refresh.
///
/// Only the eviction rule reads it, so a class keeps none until its first eviction
/// ([`OtherCache::activate`]): most classes never exceed their budget (every class a swarm
/// passes around, the classes of a run without the optimisation), and the cache is the largest
/// per-member item (`stride x 12` bytes, about 2 kB with 160 classes). The first refresh
/// recomputes every column anyway (all are stale until then), so the decisions are the same.
#[derive(Clone, Debug, Default)]
pub(crate) struct OtherCache {
    /// Rows are kept (from the first eviction on).
    pub active: bool,
    pub stride: usize,
    pub sims: Vec<f32>,
    pub exps: Vec<f64>,
    pub col_version: Vec<u64>,
    pub row_valid: Vec<bool>,
}

impl OtherCache {
    /// Room for `rows` rows at the current stride (a wider stride keeps the room).
    fn reserve_rows(&mut self, rows: usize) {
        if !self.active {
            return;
        }
        let want = rows * self.stride;
        self.sims.reserve_exact(want.saturating_sub(self.sims.len()));
        self.exps.reserve_exact(want.saturating_sub(self.exps.len()));
        self.row_valid.reserve_exact(rows.saturating_sub(self.row_valid.len()));
    }

    fn push_row(&mut self) {
        if !self.active {
            return;
        }
        self.sims.resize(self.sims.len() + self.stride, 0.0);
        self.exps.resize(self.exps.len() + self.stride, 0.0);
        self.row_valid.push(false);
    }

    fn swap_remove_row(&mut self, m: usize) {
        if !self.active {
            return;
        }
        let n = self.row_valid.len();
        let last = n - 1;
        let s = self.stride;
        if m != last && s > 0 {
            self.sims.copy_within(last * s..n * s, m * s);
            self.exps.copy_within(last * s..n * s, m * s);
        }
        self.sims.truncate(last * s);
        self.exps.truncate(last * s);
        self.row_valid.swap_remove(m);
    }

    /// Start keeping rows, for a class of `rows` members with room for `room`: every row is
    /// valid and every column stale (it has none yet), so the next refresh computes each entry
    /// in one product, as a refresh of a cache kept from the start would (its columns were all
    /// stale until its first refresh, and the rows' seeds overwritten).
    pub fn activate(&mut self, rows: usize, room: usize) {
        if self.active {
            return;
        }
        *self = OtherCache { active: true, row_valid: Vec::with_capacity(room.max(rows)), ..OtherCache::default() };
        self.row_valid.resize(rows, true);
    }

    /// Make room for `classes` columns (new columns are stale).
    pub fn reserve_columns(&mut self, classes: usize) {
        if classes <= self.stride {
            return;
        }
        let n = self.row_valid.len();
        // Classes come one at a time and rarely: a little headroom, no doubling (the cache is
        // the largest per-class item, `n x stride x 12` bytes). The rows keep their room.
        let stride = classes + 8;
        let rows = self.row_valid.capacity().max(n);
        let mut sims = Vec::with_capacity(rows * stride);
        let mut exps = Vec::with_capacity(rows * stride);
        sims.resize(n * stride, 0.0f32);
        exps.resize(n * stride, 0.0f64);
        for r in 0..n {
            sims[r * stride..r * stride + self.stride]
                .copy_from_slice(&self.sims[r * self.stride..(r + 1) * self.stride]);
            exps[r * stride..r * stride + self.stride]
                .copy_from_slice(&self.exps[r * self.stride..(r + 1) * self.stride]);
        }
        self.sims = sims;
        self.exps = exps;
        self.col_version.resize(stride, u64::MAX);
        self.stride = stride;
    }

    /// Seed the newest row with its similarities to every centroid as they are now (the
    /// classification computed them): valid for every column whose version is current, and the
    /// stale ones are recomputed for all rows at the next refresh anyway.
    pub fn seed_last(&mut self, sims: &[f32], own: usize, inv_nu: f64) {
        if !self.active {
            return;
        }
        self.reserve_columns(sims.len());
        let s = self.stride;
        let r = self.row_valid.len() - 1;
        for (k, &v) in sims.iter().enumerate() {
            self.sims[r * s + k] = v;
            self.exps[r * s + k] = if k == own { 0.0 } else { shifted_exp(v, inv_nu) };
        }
        self.row_valid[r] = true;
    }
}

/// `exp((s - 1) / nu)`: a class's unnormalised probability, shifted by the largest possible
/// logit `1 / nu` so it stays in (0, 1]. Softmax and entropy do not change under the shift.
#[inline]
pub(crate) fn shifted_exp(s: f32, inv_nu: f64) -> f64 {
    ((f64::from(s) - 1.0) * inv_nu).exp()
}

#[cfg(test)]
mod tests {
    use super::{Class, rows_for};
    use crate::ids::{ClassKey, RobotId};
    use crate::sample::SampleMeta;

    /// Member `i` of robot 0, seen at time `i`.
    fn meta(i: u64) -> SampleMeta {
        crate::gallery::tests::meta(i, 0, 17)
    }

    /// A class fills its room up to the bound and no further, a clone included (its vectors
    /// come with no room beyond their length).
    #[test]
    fn a_class_and_its_clone_grow_to_the_bound() {
        let key = ClassKey { origin: RobotId(0), counter: 0 };
        let mut c = Class::new(key, key, 4, true, 51);
        let x = |i: u64| [1.0, (i as f32).sin(), (i as f32).cos(), 0.5];
        for i in 0..40 {
            c.push(&x(i), meta(i), 1.0, None, i);
        }
        let mut d = c.clone();
        for i in 40..51 {
            c.push(&x(i), meta(i), 1.0, None, i);
            d.push(&x(i), meta(i), 1.0, None, i);
        }
        for k in [&c, &d] {
            assert_eq!((k.len(), k.room()), (51, 51));
            assert!(k.data.capacity() <= 51 * 4 && k.cache.row_valid.capacity() <= 51);
            assert_eq!(k.gram_block().1, 51);
        }
        assert_eq!(c.gram_block().0[..51 * 51], d.gram_block().0[..51 * 51]);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 2000, ..Default::default() })]

        /// The Gram matrix's radius is never above the literal one (`min_m dot(x_m, centroid)`
        /// from the rows), and close to it, through pushes and removes of weighted members,
        /// tight classes and diffuse ones alike.
        #[test]
        fn the_gram_radius_bounds_the_literal_one(
            seed in proptest::prelude::any::<u64>(), dim in 2usize..700, spread in 0.0f32..3.0,
            ops in proptest::collection::vec((proptest::prelude::any::<bool>(), 0.1f32..2.0), 1..40),
        ) {
            let key = ClassKey { origin: RobotId(0), counter: 0 };
            let mut c = Class::new(key, key, dim, true, 20);
            let mut rng = crate::synth::SplitMix64::new(seed);
            let centre = rng.unit(dim);
            for (i, &(add, w)) in ops.iter().enumerate() {
                if add || c.len() < 2 {
                    let mut x: Vec<f32> = centre.iter().map(|&v| v + spread * rng.normal() as f32 / (dim as f32).sqrt()).collect();
                    crate::kernels::normalize(&mut x);
                    c.push(&x, meta(i as u64), w, None, i as u64);
                } else {
                    c.remove(rng.below(c.len()));
                }
                let mut dots = Vec::new();
                c.member_dots(c.centroid(), &mut dots);
                let literal = dots.iter().copied().fold(1.0f32, f32::min);
                let bound = c.radius_lower_bound();
                proptest::prop_assert!(bound <= literal, "{bound} > {literal}");
                proptest::prop_assert!(literal - bound < 2e-3, "{bound} far below {literal}");
            }
        }

        /// The diversity gate's early-stopping scan refuses exactly when the literal test over
        /// every member does (`1 - max_m dot <= D`), and a sample it lets through gets every
        /// member's dot product, bit for bit: through pushes and removes (a stale starting
        /// member included), for thresholds at, around and away from the sample's own distance.
        #[test]
        fn the_gate_scan_is_the_literal_gate(
            seed in proptest::prelude::any::<u64>(), dim in 1usize..600, spread in 0.0f32..3.0,
            ops in proptest::collection::vec((0u8..4, -0.05f32..0.05), 1..80),
        ) {
            let key = ClassKey { origin: RobotId(0), counter: 0 };
            let mut c = Class::new(key, key, dim, true, 60);
            let mut rng = crate::synth::SplitMix64::new(seed);
            let centre = rng.unit(dim);
            let sample = |rng: &mut crate::synth::SplitMix64| {
                let mut x: Vec<f32> = centre.iter().map(|&v| v + spread * rng.normal() as f32 / (dim as f32).sqrt()).collect();
                crate::kernels::normalize(&mut x);
                x
            };
            let (mut got, mut literal) = (Vec::new(), Vec::new());
            for (i, &(op, shift)) in ops.iter().enumerate() {
                match op {
                    0 | 1 => c.push(&sample(&mut rng), meta(i as u64), 1.0, None, i as u64),
                    2 if c.len() > 0 => { c.remove(rng.below(c.len())); }
                    _ => c.version += 1,
                }
                let x = if c.len() > 0 && op == 3 { c.member(rng.below(c.len())).to_vec() } else { sample(&mut rng) };
                c.member_dots(&x, &mut literal);
                let own = 1.0 - literal.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let near = f32::from_bits(own.to_bits().wrapping_add(rng.below(3) as u32).wrapping_sub(1));
                for cd in [own, near, own + shift, c.diversity().unwrap_or(0.0), f32::INFINITY, -1.0] {
                    let refused = c.gate_refuses(&x, cd, &mut got);
                    proptest::prop_assert_eq!(refused, own <= cd, "cd {} own {}", cd, own);
                    if !refused {
                        proptest::prop_assert_eq!(
                            got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                            literal.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                        );
                    }
                }
            }
        }
    }

    /// The weighted sum's norm, for the widest vector unit, is the plain loop's, bit for bit.
    #[test]
    fn the_wide_sum_of_squares_is_the_plain_one() {
        let mut rng = crate::synth::SplitMix64::new(9);
        for len in 0..80 {
            let v: Vec<f64> = (0..len).map(|_| rng.normal() * 1e3).collect();
            assert_eq!(super::sum_squares(&v).to_bits(), super::sum_squares_plain(&v).to_bits(), "{len}");
        }
    }

    #[test]
    fn room_grows_by_a_quarter_up_to_the_bound_then_takes_what_is_asked() {
        let mut room = 0;
        let mut steps = Vec::new();
        for need in 1..=51 {
            if need > room {
                room = rows_for(room, need, 51);
                steps.push(room);
            }
        }
        assert_eq!(steps, [4, 5, 6, 7, 8, 10, 12, 15, 18, 22, 27, 33, 41, 51]);
        // Past the bound (a merge's members before the bound is enforced): what is asked, and
        // a quarter more when a single push asks.
        assert_eq!(rows_for(51, 61, 51), 63);
        assert_eq!(rows_for(51, 70, 51), 70);
        // Bounds below the first step of 4 (a memory budget of 1 or 2) are valid.
        assert_eq!(rows_for(0, 1, 3), 3);
        assert_eq!(rows_for(0, 1, 1), 1);
        assert_eq!(rows_for(1, 2, 1), 2);
    }
}
