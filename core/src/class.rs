//! Storage of one gallery class: members as one contiguous row-major `f32` block, their weights
//! and provenance, the weighted centroid, and (when the optimisation is on) the members' Gram
//! matrix and a cache of their similarities to the other classes' centroids.
//!
//! Members are removed with `swap_remove` everywhere, so all parallel arrays stay aligned.

use crate::ids::ClassKey;
use crate::kernels;
use crate::offer::Freshness;
use crate::sample::SampleMeta;

#[derive(Clone, Debug)]
pub(crate) struct Class {
    pub key: ClassKey,
    /// Min-register over the keys of every class merged into this one (itself included).
    pub swarm_id: ClassKey,
    /// Gallery-unique stamp of the current centroid; changes whenever the centroid does.
    pub version: u64,
    /// When it last changed, and from where (the gallery records it).
    pub(crate) fresh: Freshness,
    dim: usize,
    data: Vec<f32>,
    weights: Vec<f32>,
    metas: Vec<SampleMeta>,
    /// Sum of `r_j x_j` in f64, so adds and removes do not drift.
    wsum: Vec<f64>,
    centroid: Vec<f32>,
    /// `gram[m][j] = dot(x_m, x_j)`; kept only when the optimisation is on.
    gram: Option<Vec<Vec<f32>>>,
    /// The largest off-diagonal Gram entry (the closest pair), kept with the Gram matrix.
    closest_pair: f32,
    /// `other[m][k] = (dot(x_m, centroid_k), version of centroid k when computed)`.
    pub(crate) other: Vec<Vec<(f32, u64)>>,
    /// `(version, min_m dot(x_m, centroid))`: the class's angular radius, for pruning Eq. 5.
    pub(crate) radius: (u64, f32),
}

impl Class {
    pub fn new(key: ClassKey, swarm_id: ClassKey, dim: usize, track_gram: bool) -> Class {
        Class {
            key,
            swarm_id,
            version: 0,
            fresh: Freshness::default(),
            dim,
            data: Vec::new(),
            weights: Vec::new(),
            metas: Vec::new(),
            wsum: vec![0.0; dim],
            centroid: vec![0.0; dim],
            gram: track_gram.then(Vec::new),
            closest_pair: f32::NEG_INFINITY,
            other: Vec::new(),
            radius: (u64::MAX, 0.0),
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

    pub fn weight(&self, m: usize) -> f32 {
        self.weights[m]
    }

    pub fn gram(&self) -> Option<&[Vec<f32>]> {
        self.gram.as_deref()
    }

    /// `out[m] = dot(x_m, x)` for every member.
    pub fn member_dots(&self, x: &[f32], out: &mut Vec<f32>) {
        out.clear();
        out.resize(self.len(), 0.0);
        kernels::dots_rows(&self.data, x, out);
    }

    /// Add a member. `dots` are its dot products with the current members (computed if `None`
    /// and a Gram matrix is kept). The centroid is recomputed; the caller stamps the version.
    pub fn push(&mut self, x: &[f32], meta: SampleMeta, weight: f32, dots: Option<&[f32]>) {
        debug_assert_eq!(x.len(), self.dim);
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
            self.closest_pair = dots.iter().copied().fold(self.closest_pair, f32::max);
            if let Some(gram) = self.gram.as_mut() {
                for (row, &d) in gram.iter_mut().zip(dots) {
                    row.push(d);
                }
                let mut row = dots.to_vec();
                row.push(self_dot);
                gram.push(row);
            }
        }
        self.data.extend_from_slice(x);
        self.weights.push(weight);
        self.metas.push(meta);
        self.other.push(Vec::new());
        for (s, &v) in self.wsum.iter_mut().zip(x) {
            *s += f64::from(weight) * f64::from(v);
        }
        self.refresh_centroid();
    }

    /// Remove member `m` (swap-remove); returns its provenance.
    pub fn remove(&mut self, m: usize) -> SampleMeta {
        let w = f64::from(self.weights[m]);
        let last = self.len() - 1;
        for (s, &v) in self.wsum.iter_mut().zip(&self.data[m * self.dim..(m + 1) * self.dim]) {
            *s -= w * f64::from(v);
        }
        if m != last {
            let (head, tail) = self.data.split_at_mut(last * self.dim);
            head[m * self.dim..(m + 1) * self.dim].copy_from_slice(&tail[..self.dim]);
        }
        self.data.truncate(last * self.dim);
        self.weights.swap_remove(m);
        self.other.swap_remove(m);
        if let Some(gram) = self.gram.as_mut() {
            gram.swap_remove(m);
            for row in gram.iter_mut() {
                row.swap_remove(m);
            }
            self.closest_pair = f32::NEG_INFINITY;
            for (a, row) in gram.iter().enumerate() {
                for (b, &s) in row.iter().enumerate() {
                    if a != b && s > self.closest_pair {
                        self.closest_pair = s;
                    }
                }
            }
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
        self.len() == 0 || self.wsum.iter().map(|s| s * s).sum::<f64>() < 1e-12
    }

    fn refresh_centroid(&mut self) {
        let norm = self.wsum.iter().map(|s| s * s).sum::<f64>().sqrt();
        if norm > 1e-12 && norm.is_finite() {
            for (c, s) in self.centroid.iter_mut().zip(&self.wsum) {
                *c = (s / norm) as f32;
            }
        } else if self.len() > 0 {
            self.centroid.copy_from_slice(&self.data[..self.dim]);
        }
    }

    /// `D(C)`: the smallest pairwise distance between members; `None` below two members or
    /// without a Gram matrix.
    pub fn diversity(&self) -> Option<f32> {
        let gram = self.gram.as_ref()?;
        (gram.len() >= 2).then_some(1.0 - self.closest_pair)
    }

    /// `D_i(x_m)`: member m's distance to its nearest other member (2.0 if alone).
    pub fn member_diversity(&self, m: usize) -> f32 {
        match self.gram.as_ref() {
            Some(gram) => {
                let best = gram[m]
                    .iter()
                    .enumerate()
                    .filter(|&(j, _)| j != m)
                    .map(|(_, &s)| s)
                    .fold(f32::NEG_INFINITY, f32::max);
                if best.is_finite() { 1.0 - best } else { 2.0 }
            }
            None => {
                let x = self.member(m);
                let best = (0..self.len())
                    .filter(|&j| j != m)
                    .map(|j| kernels::dot(self.member(j), x))
                    .fold(f32::NEG_INFINITY, f32::max);
                if best.is_finite() { 1.0 - best } else { 2.0 }
            }
        }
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
        let first = argmax(&to_centroid);
        let mut chosen = vec![first];
        // nearest[m]: best similarity of m to any chosen member.
        let mut nearest: Vec<f32> = (0..n).map(|m| self.sim(m, first)).collect();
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
            for (m, s) in nearest.iter_mut().enumerate() {
                *s = s.max(self.sim(m, p));
            }
        }
        chosen
    }

    fn sim(&self, a: usize, b: usize) -> f32 {
        match self.gram.as_ref() {
            Some(g) => g[a][b],
            None => kernels::dot(self.member(a), self.member(b)),
        }
    }
}

/// Index of the largest value (the first on ties); 0 for an empty slice.
pub(crate) fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}
