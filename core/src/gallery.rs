//! The Swarm-ReID open-world gallery of one robot (paper III-B, ALGORITHM.md sections 1-5):
//! initialisation with candidate classes, classification against weighted centroids, the
//! unknown data manager (DBSCAN + the Eq. 5 merge rule), the optimisation (diversity gate and
//! entropy/diversity eviction), and the merge of peers' offers.
//!
//! Storage: every class keeps its members as one contiguous row-major block; the gallery keeps
//! all centroids as one `N x D` block, so classification is one pass of dot products over
//! contiguous memory.

use crate::class::Class;
use crate::config::{EvictionRule, ExchangeConfig, GalleryConfig};
use crate::engine::{ClassView, Decision, Engine, GallerySnapshot, GalleryState, RestoreError, SnapshotClass, Stats};
use crate::ids::{ClassKey, ObservationId, RobotId, SimTime};
use crate::kernels;
use crate::offer::{BoundedMap, BoundedSet, ClassSummary, Embedding, MergeReport, Offer, OfferRequest, SharedSample};
use crate::sample::{Observation, Sample, SampleMeta};
use crate::unknown::UnknownBuffer;
use std::collections::HashMap;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Init,
    General,
}

/// A candidate class of the initialisation stage.
#[derive(Clone, Debug, Default)]
struct Candidate {
    data: Vec<f32>,
    metas: Vec<SampleMeta>,
    seqs: Vec<u64>,
    /// Sum of the members (f64), their mean direction, and the angle from it to the farthest
    /// member: a ball that bounds every member, for exact pruning of the nearest-member search.
    sum: Vec<f64>,
    centroid: Vec<f32>,
    radius_rad: f64,
}

impl Candidate {
    fn refresh(&mut self, dim: usize) {
        let norm = self.sum.iter().map(|v| v * v).sum::<f64>().sqrt();
        self.centroid.resize(dim, 0.0);
        if norm > 1e-12 {
            for (c, v) in self.centroid.iter_mut().zip(&self.sum) {
                *c = (v / norm) as f32;
            }
        }
        let mut dots = vec![0.0f32; self.metas.len()];
        kernels::dots_rows(&self.data, &self.centroid, &mut dots);
        let lowest = dots.iter().copied().fold(1.0f32, f32::min);
        self.radius_rad = f64::from(lowest).clamp(-1.0, 1.0).acos();
    }

    fn add_to_sum(&mut self, x: &[f32], sign: f64) {
        self.sum.resize(x.len(), 0.0);
        for (s, &v) in self.sum.iter_mut().zip(x) {
            *s += sign * f64::from(v);
        }
    }
}

/// Where a new cluster (local or remote) went.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Placement {
    New,
    Into(usize),
}

/// One robot's Swarm-ReID gallery.
#[derive(Clone, Debug)]
pub struct SwarmReidGallery {
    cfg: GalleryConfig,
    xcfg: ExchangeConfig,
    robot: RobotId,
    dim: usize,
    phase: Phase,
    first_seen: Option<SimTime>,
    candidates: Vec<Candidate>,
    candidate_samples: usize,
    classes: Vec<Class>,
    /// `N x dim` copy of every class centroid, row k = `classes[k].centroid()`.
    centroids: Vec<f32>,
    /// Own and adopted class keys -> index.
    by_key: HashMap<ClassKey, usize>,
    /// Remote class keys merged into a local class -> index.
    aliases: BoundedMap<ClassKey, usize>,
    /// Remote observations already taken or refused as duplicates.
    seen: BoundedSet<(RobotId, ObservationId)>,
    unknowns: UnknownBuffer,
    since_cluster: usize,
    next_seq: u64,
    next_counter: u32,
    next_version: u64,
    stats: Stats,
    scratch: Vec<f32>,
}

impl SwarmReidGallery {
    /// A new, empty gallery. Both configs must have passed `validate()`.
    pub fn new(robot: RobotId, dim: usize, cfg: GalleryConfig, xcfg: ExchangeConfig) -> SwarmReidGallery {
        let unknowns = UnknownBuffer::new(dim, cfg.dbscan_eps, cfg.unknown_capacity);
        SwarmReidGallery {
            aliases: BoundedMap::new(xcfg.max_aliases),
            seen: BoundedSet::new(xcfg.max_seen),
            cfg,
            xcfg,
            robot,
            dim,
            phase: Phase::Init,
            first_seen: None,
            candidates: Vec::new(),
            candidate_samples: 0,
            classes: Vec::new(),
            centroids: Vec::new(),
            by_key: HashMap::new(),
            unknowns,
            since_cluster: 0,
            next_seq: 0,
            next_counter: 0,
            next_version: 0,
            stats: Stats::default(),
            scratch: Vec::new(),
        }
    }

    /// True once initialisation has promoted its candidate classes.
    pub fn initialised(&self) -> bool {
        self.phase == Phase::General
    }

    /// Samples waiting in the unknown buffer.
    pub fn unknown_len(&self) -> usize {
        self.unknowns.len()
    }

    /// Class keys with their swarm ids and sizes, sorted by key.
    pub fn class_summaries(&self) -> Vec<(ClassKey, ClassKey, usize)> {
        let mut v: Vec<_> = self.classes.iter().map(|c| (c.key, c.swarm_id, c.len())).collect();
        v.sort();
        v
    }

    fn weight(&self, meta: &SampleMeta) -> f32 {
        f32::from(meta.joints_visible) / f32::from(self.cfg.joints_total)
    }

    // ----- initialisation ---------------------------------------------------------------

    fn add_candidate(&mut self, sample: Sample) {
        let x = sample.embedding();
        let mut best: Option<(usize, f32)> = None;
        // Angular distance is a metric: a candidate whose bounding ball lies farther than
        // acos(1 - eps_init) from x has no member within eps_init, so it cannot be chosen.
        let reach = f64::from(1.0 - self.cfg.eps_init).clamp(-1.0, 1.0).acos() + 1e-3;
        for (c, cand) in self.candidates.iter().enumerate() {
            let to_centre = f64::from(kernels::dot(&cand.centroid, x)).clamp(-1.0, 1.0).acos();
            if to_centre - cand.radius_rad > reach {
                continue;
            }
            self.scratch.clear();
            self.scratch.resize(cand.metas.len(), 0.0);
            kernels::dots_rows(&cand.data, x, &mut self.scratch);
            let near = self.scratch.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            if best.is_none_or(|(_, b)| near > b) {
                best = Some((c, near));
            }
        }
        if cfg!(debug_assertions) {
            // The pruning is exact: the brute-force search picks the same candidate.
            let mut brute: Option<(usize, f32)> = None;
            for (c, cand) in self.candidates.iter().enumerate() {
                let near =
                    cand.data.chunks_exact(self.dim).map(|m| kernels::dot(m, x)).fold(f32::NEG_INFINITY, f32::max);
                if brute.is_none_or(|(_, b)| near > b) {
                    brute = Some((c, near));
                }
            }
            let within = |b: Option<(usize, f32)>| b.filter(|&(_, sim)| 1.0 - sim <= self.cfg.eps_init).map(|(c, _)| c);
            debug_assert_eq!(within(best), within(brute));
        }
        let seq = self.next_seq;
        self.next_seq += 1;
        let target = match best {
            Some((c, sim)) if 1.0 - sim <= self.cfg.eps_init => c,
            _ => {
                self.candidates.push(Candidate::default());
                self.candidates.len() - 1
            }
        };
        let cand = &mut self.candidates[target];
        cand.data.extend_from_slice(x);
        cand.metas.push(sample.meta);
        cand.seqs.push(seq);
        cand.add_to_sum(x, 1.0);
        cand.refresh(self.dim);
        self.candidate_samples += 1;
        // Bounded like the unknown buffer: drop the oldest candidate sample.
        while self.candidate_samples > self.cfg.unknown_capacity {
            let Some(oldest) = (0..self.candidates.len()).min_by_key(|&c| self.candidates[c].seqs[0]) else {
                break;
            };
            let cand = &mut self.candidates[oldest];
            let first: Vec<f32> = cand.data.drain(..self.dim).collect();
            cand.add_to_sum(&first, -1.0);
            cand.metas.remove(0);
            cand.seqs.remove(0);
            if !cand.metas.is_empty() {
                cand.refresh(self.dim);
            }
            self.candidate_samples -= 1;
            self.stats.unknown_overflow += 1;
            if cand.metas.is_empty() {
                self.candidates.remove(oldest);
            }
        }
    }

    fn maybe_finish_init(&mut self, now: SimTime) {
        let promotable = self.candidates.iter().filter(|c| c.metas.len() >= self.cfg.min_class_size).count();
        let timed_out = self.first_seen.is_some_and(|t| now.saturating_since(t) >= self.cfg.init_timeout_secs);
        if promotable >= self.cfg.min_classes || (timed_out && promotable >= 1) {
            self.finish_init(now);
        }
    }

    fn finish_init(&mut self, now: SimTime) {
        self.phase = Phase::General;
        let direct = self.classes.is_empty();
        let candidates = std::mem::take(&mut self.candidates);
        self.candidate_samples = 0;
        for cand in candidates {
            if cand.metas.len() >= self.cfg.min_class_size {
                // Classes adopted from peers during initialisation are matched like a cluster.
                let place = if direct { Placement::New } else { self.place_cluster(&cand.data) };
                self.absorb_cluster(place, &cand.data, &cand.metas, now);
            } else {
                for (row, meta) in cand.data.chunks_exact(self.dim).zip(cand.metas) {
                    self.buffer_unknown(row.to_vec(), meta);
                }
            }
        }
        self.maybe_cluster(now);
    }

    // ----- classification and the optimisation ------------------------------------------

    fn classify(&mut self, sample: Sample, now: SimTime) -> Decision {
        let n = self.classes.len();
        let good = self.cfg.good_joints(sample.meta.joints_visible);
        if n == 0 {
            return self.send_to_unknowns(sample, good, now);
        }
        let mut sims = vec![0.0f32; n];
        kernels::dots_rows(&self.centroids, sample.embedding(), &mut sims);
        let (top, accept) = if n == 1 {
            (0, 1.0 - sims[0] <= self.cfg.eps_init)
        } else {
            let (mut t1, mut t2) = (0, 1);
            if sims[t2] > sims[t1] {
                std::mem::swap(&mut t1, &mut t2);
            }
            for (k, &s) in sims.iter().enumerate().skip(2) {
                if s > sims[t1] {
                    t2 = t1;
                    t1 = k;
                } else if s > sims[t2] {
                    t2 = k;
                }
            }
            // p1 / p2 = exp((s1 - s2) / nu) >= tau, in the log domain.
            (t1, f64::from(sims[t1] - sims[t2]) / f64::from(self.cfg.nu) >= f64::from(self.cfg.tau).ln())
        };
        let near_enough = self.cfg.accept_max_distance.is_none_or(|m| 1.0 - sims[top] <= m);
        if !(accept && near_enough) {
            return self.send_to_unknowns(sample, good, now);
        }
        let stored = self.insert_accepted(top, sample, &sims, now);
        Decision::Accepted { class: self.classes[top].key, stored }
    }

    fn send_to_unknowns(&mut self, sample: Sample, good: bool, now: SimTime) -> Decision {
        if !good {
            return Decision::Unknown { buffered: false };
        }
        let (embedding, meta) = sample.into_parts();
        self.buffer_unknown(embedding, meta);
        self.maybe_cluster(now);
        Decision::Unknown { buffered: true }
    }

    /// The optimisation step for a confidently classified sample: the diversity gate, then the
    /// memory budget. Without the optimisation the sample is simply stored.
    fn insert_accepted(&mut self, i: usize, sample: Sample, sims: &[f32], now: SimTime) -> bool {
        let w = self.weight(&sample.meta);
        let (x, meta) = sample.into_parts();
        if !self.cfg.optimize {
            self.classes[i].push(&x, meta, w, None);
            self.classes[i].fresh.touch(None, now);
            self.bound_class(i);
            self.refresh_row(i);
            return true;
        }
        let mut dots = Vec::new();
        self.classes[i].member_dots(&x, &mut dots);
        if let Some(class_div) = self.classes[i].diversity() {
            let nearest = dots.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            // D_i(x_q) > D(C): the sample must add diversity.
            if 1.0 - nearest <= class_div {
                return false;
            }
        }
        let class = &mut self.classes[i];
        class.push(&x, meta, w, Some(&dots));
        class.fresh.touch(None, now);
        // The classification already computed x's similarity to every centroid: seed the
        // eviction cache with it (valid for the centroid versions of this instant).
        let row: Vec<(f32, u64)> = sims.iter().zip(&self.classes).map(|(&s, c)| (s, c.version)).collect();
        if let Some(last) = self.classes[i].other.last_mut() {
            *last = row;
        }
        self.refresh_row(i);
        self.bound_class(i);
        true
    }

    /// Re-copy class i's centroid into the centroid block and give it a new version stamp.
    fn refresh_row(&mut self, i: usize) {
        self.next_version += 1;
        self.classes[i].version = self.next_version;
        let d = self.dim;
        self.centroids[i * d..(i + 1) * d].copy_from_slice(self.classes[i].centroid());
    }

    /// Enforce the class's memory bound: the eviction rule with the optimisation, the oldest
    /// member first without it.
    fn bound_class(&mut self, i: usize) {
        if self.cfg.optimize {
            while self.classes[i].len() > self.cfg.memory_per_class {
                let victim = self.eviction_victim(i);
                self.classes[i].remove(victim);
                self.stats.evictions += 1;
                self.refresh_row(i);
            }
        } else {
            while self.classes[i].len() > self.cfg.max_members_unoptimized {
                let metas = self.classes[i].metas();
                let oldest = (0..metas.len()).min_by_key(|&m| (metas[m].observed_at, metas[m].id)).unwrap_or(0);
                self.classes[i].remove(oldest);
                self.stats.evictions += 1;
                self.refresh_row(i);
            }
        }
    }

    /// Bring class i's cache of member-to-other-centroid similarities up to date. Stale
    /// columns (centroids that moved since) are recomputed for all members in one product.
    fn refresh_other_cache(&mut self, i: usize) {
        let n_classes = self.classes.len();
        let d = self.dim;
        let class = &self.classes[i];
        let stale: Vec<usize> = (0..n_classes)
            .filter(|&k| {
                k != i && class.other.iter().any(|row| row.get(k).is_none_or(|e| e.1 != self.classes[k].version))
            })
            .collect();
        if stale.is_empty() {
            return;
        }
        let mut block = Vec::with_capacity(stale.len() * d);
        for &k in &stale {
            block.extend_from_slice(&self.centroids[k * d..(k + 1) * d]);
        }
        let mut sims = vec![0.0f32; class.len() * stale.len()];
        kernels::gemm_nt(class.data(), &block, d, &mut sims);
        let versions: Vec<u64> = stale.iter().map(|&k| self.classes[k].version).collect();
        let class = &mut self.classes[i];
        for (row, s) in class.other.iter_mut().zip(sims.chunks_exact(stale.len())) {
            row.resize(n_classes, (0.0, u64::MAX));
            for ((&k, &v), &sim) in stale.iter().zip(&versions).zip(s) {
                row[k] = (sim, v);
            }
        }
    }

    /// Class k's angular radius `min_m dot(x_m, centroid_k)`, cached per centroid version.
    fn radius(&mut self, k: usize) -> f32 {
        let class = &mut self.classes[k];
        if class.radius.0 != class.version {
            let mut dots = Vec::new();
            class.member_dots(class.centroid(), &mut dots);
            let r = dots.iter().copied().fold(1.0f32, f32::min);
            class.radius = (class.version, r);
        }
        class.radius.1
    }

    /// The member of class i the eviction rule removes (ALGORITHM.md section 4).
    fn eviction_victim(&mut self, i: usize) -> usize {
        let n_classes = self.classes.len();
        let gamma = f64::from(self.cfg.gamma);
        let inv_nu = 1.0 / f64::from(self.cfg.nu);
        if n_classes > 1 {
            self.refresh_other_cache(i);
        }
        let class = &self.classes[i];
        let n = class.len();
        let Some(gram) = class.gram() else { return 0 };
        let r: Vec<f64> = (0..n).map(|m| f64::from(class.weight(m))).collect();
        let div: Vec<f64> = (0..n).map(|m| f64::from(class.member_diversity(m))).collect();
        // Per member: the other classes' softmax mass Zo and Yo = sum e_k * s_k / nu.
        let (zo, yo): (Vec<f64>, Vec<f64>) = (0..n)
            .map(|m| {
                class.other[m].iter().enumerate().filter(|&(k, _)| k != i).fold((0.0, 0.0), |(z, y), (_, &(s, _))| {
                    let a = f64::from(s) * inv_nu;
                    let e = a.exp();
                    (z + e, y + e * a)
                })
            })
            .collect();
        // a[m] = dot(x_m, W) with W = sum r_j x_j; |W|^2 = sum r_m a[m].
        let a: Vec<f64> = (0..n).map(|m| gram[m].iter().zip(&r).map(|(&g, &rj)| f64::from(g) * rj).sum()).collect();
        let w2: f64 = a.iter().zip(&r).map(|(am, rm)| am * rm).sum();
        let entropy = |z_other: f64, y_other: f64, s_own: f64| {
            let a_own = s_own * inv_nu;
            let e = a_own.exp();
            let z = z_other + e;
            let y = y_other + e * a_own;
            z.ln() - y / z
        };
        match self.cfg.eviction {
            EvictionRule::Reference => {
                let ln_n = (n_classes as f64).ln();
                let mut best = (f64::INFINITY, 0);
                for x in 0..n {
                    let h_loo = if n_classes > 1 {
                        let norm2 = w2 - 2.0 * r[x] * a[x] + r[x] * r[x] * f64::from(gram[x][x]);
                        let norm = norm2.max(1e-24).sqrt();
                        (0..n)
                            .filter(|&m| m != x)
                            .map(|m| entropy(zo[m], yo[m], (a[m] - r[x] * f64::from(gram[m][x])) / norm))
                            .sum::<f64>()
                            / ln_n
                    } else {
                        0.0
                    };
                    let score = gamma * h_loo + (1.0 - gamma) * div[x];
                    if score < best.0 {
                        best = (score, x);
                    }
                }
                best.1
            }
            EvictionRule::PaperEq9 => {
                let ln_inv_n = -(n_classes as f64).ln();
                let norm = w2.max(1e-24).sqrt();
                let mut best = (f64::NEG_INFINITY, 0);
                for x in 0..n {
                    let h = if n_classes > 1 { entropy(zo[x], yo[x], a[x] / norm) } else { 0.0 };
                    let score = gamma * h * ln_inv_n - (1.0 - gamma) * div[x];
                    if score > best.0 {
                        best = (score, x);
                    }
                }
                best.1
            }
        }
    }

    // ----- the unknown data manager -----------------------------------------------------

    fn buffer_unknown(&mut self, embedding: Vec<f32>, meta: SampleMeta) {
        self.next_seq += 1;
        let dropped = self.unknowns.push(&embedding, meta, self.next_seq);
        self.stats.unknown_overflow += dropped as u64;
        self.since_cluster += 1;
    }

    fn maybe_cluster(&mut self, now: SimTime) {
        if self.since_cluster >= self.cfg.cluster_every {
            self.run_unknown_manager(now);
        }
    }

    /// DBSCAN over the whole buffer; noise is deleted, large clusters become or join classes,
    /// small clusters wait.
    fn run_unknown_manager(&mut self, now: SimTime) {
        self.since_cluster = 0;
        self.stats.clustering_runs += 1;
        let d = self.dim;
        let labels = self.unknowns.dbscan(self.cfg.dbscan_min_samples);
        let entries: Vec<(&[f32], &SampleMeta, u64)> = self.unknowns.iter().collect();
        let mut keep: Vec<bool> = labels.labels.iter().map(Option::is_some).collect();
        self.stats.noise_deleted += keep.iter().filter(|k| !**k).count() as u64;
        let mut clusters = Vec::new();
        for members in labels.clusters() {
            if members.len() < self.cfg.min_class_size {
                continue;
            }
            let mut rows = Vec::with_capacity(members.len() * d);
            let mut metas = Vec::with_capacity(members.len());
            for &m in &members {
                rows.extend_from_slice(entries[m].0);
                metas.push(*entries[m].1);
                keep[m] = false;
            }
            clusters.push((rows, metas));
        }
        self.unknowns.retain(&keep);
        for (rows, metas) in clusters {
            let place = self.place_cluster(&rows);
            self.absorb_cluster(place, &rows, &metas, now);
        }
    }

    /// Eq. 5, restricted to the candidate classes: where a new cluster `C_w` (rows of `data`)
    /// belongs.
    fn place_cluster(&mut self, data: &[f32]) -> Placement {
        let n_classes = self.classes.len();
        let n = data.len() / self.dim;
        if n_classes == 0 || n == 0 {
            return Placement::New;
        }
        // The (up to) 3 nearest centroids of every sample; count how often each class occurs.
        let mut sims = vec![0.0f32; n * n_classes];
        kernels::gemm_nt(data, &self.centroids, self.dim, &mut sims);
        let mut votes = vec![0u32; n_classes];
        let near = 3.min(n_classes);
        let mut order: Vec<usize> = Vec::with_capacity(n_classes);
        for row in sims.chunks_exact(n_classes) {
            order.clear();
            order.extend(0..n_classes);
            order.select_nth_unstable_by(near - 1, |&a, &b| row[b].total_cmp(&row[a]).then(a.cmp(&b)));
            for &k in &order[..near] {
                votes[k] += 1;
            }
        }
        let mut cands: Vec<usize> = (0..n_classes).filter(|&k| votes[k] > 0).collect();
        cands.sort_by(|&a, &b| votes[b].cmp(&votes[a]).then(a.cmp(&b)));
        cands.truncate(self.cfg.merge_candidates);
        // D = min over candidate classes and all sample pairs of (1 - cos). Exact pruning:
        // angular distance is a metric, so a sample x whose angle to centroid k exceeds class
        // k's angular radius plus acos(1 - alpha) has no member of k within alpha; only the
        // remaining pairs are computed. Pruned pairs are all farther than alpha, so the
        // decision (and the nearest class, when it is within alpha) is the same as without.
        let reach = f64::from(1.0 - self.cfg.alpha_merge).clamp(-1.0, 1.0).acos() + 1e-3;
        let mut best: Option<(f32, usize)> = None;
        let mut pair = Vec::new();
        for k in cands {
            let radius = f64::from(self.radius(k)).clamp(-1.0, 1.0).acos();
            let class = &self.classes[k];
            let mut nearest = f32::NEG_INFINITY;
            for (x, row) in data.chunks_exact(self.dim).zip(sims.chunks_exact(n_classes)) {
                let to_centroid = f64::from(row[k]).clamp(-1.0, 1.0).acos();
                if to_centroid - radius > reach {
                    continue;
                }
                class.member_dots(x, &mut pair);
                nearest = pair.iter().copied().fold(nearest, f32::max);
            }
            let dist = 1.0 - nearest;
            if nearest.is_finite() && best.is_none_or(|(b, _)| dist < b) {
                best = Some((dist, k));
            }
        }
        match best {
            Some((dist, k)) if dist < self.cfg.alpha_merge => Placement::Into(k),
            _ => Placement::New,
        }
    }

    /// Put a cluster's samples into a new class (with `key`, or a fresh own key) or into an
    /// existing one; then bound the class. Returns the class index.
    fn absorb_cluster(&mut self, place: Placement, data: &[f32], metas: &[SampleMeta], now: SimTime) -> usize {
        let i = match place {
            Placement::Into(k) => {
                self.stats.clusters_merged += 1;
                k
            }
            Placement::New => {
                let key = ClassKey { origin: self.robot, counter: self.next_counter };
                self.next_counter += 1;
                self.stats.classes_created += 1;
                self.new_class(key, key)
            }
        };
        self.extend_class(i, data, metas, None, now);
        i
    }

    fn new_class(&mut self, key: ClassKey, swarm_id: ClassKey) -> usize {
        let i = self.classes.len();
        self.classes.push(Class::new(key, swarm_id, self.dim, self.cfg.optimize));
        self.centroids.resize(self.centroids.len() + self.dim, 0.0);
        self.by_key.insert(key, i);
        i
    }

    /// Add samples to class i (no diversity gate: a cluster or a peer's members), bound it, and
    /// record the change as ours (`source = None`) or as news from a peer.
    fn extend_class(&mut self, i: usize, data: &[f32], metas: &[SampleMeta], source: Option<RobotId>, now: SimTime) {
        if metas.is_empty() {
            return;
        }
        for (row, meta) in data.chunks_exact(self.dim).zip(metas) {
            let w = self.weight(meta);
            self.classes[i].push(row, *meta, w, None);
        }
        self.classes[i].fresh.touch(source, now);
        self.refresh_row(i);
        self.bound_class(i);
    }

    // ----- the swarm merge ---------------------------------------------------------------

    /// Validate remote samples; split them into (all valid rows, fresh rows + metas).
    /// Validate remote samples; split them into (all valid rows if `need_all`, fresh rows +
    /// metas). A sample already seen (or our own) is a duplicate; it is only decoded when
    /// `need_all` asks for every row (to place a class not known yet).
    fn screen(
        &mut self,
        samples: &[SharedSample],
        need_all: bool,
        report: &mut MergeReport,
    ) -> (Vec<f32>, Vec<f32>, Vec<SampleMeta>) {
        let mut all = Vec::new();
        let mut fresh = Vec::new();
        let mut metas = Vec::new();
        for s in samples {
            let key = (s.meta.origin, s.meta.id);
            let duplicate = s.meta.origin == self.robot || self.seen.contains(&key);
            if duplicate && !need_all {
                report.samples_duplicate += 1;
                continue;
            }
            let sample = match s.to_sample(self.dim, self.cfg.joints_total) {
                Ok(x) if x.meta.joints_visible > 0 => x,
                _ => {
                    report.samples_rejected += 1;
                    continue;
                }
            };
            if need_all {
                all.extend_from_slice(sample.embedding());
            }
            if duplicate || !self.seen.insert(key) {
                report.samples_duplicate += 1;
                continue;
            }
            fresh.extend_from_slice(sample.embedding());
            metas.push(sample.meta);
        }
        (all, fresh, metas)
    }

    fn merge_class(&mut self, from: RobotId, summary: &ClassSummary, now: SimTime, report: &mut MergeReport) {
        let cap = self.xcfg.k_share.max(self.cfg.memory_per_class);
        if summary.members.len() > cap {
            report.truncated += (summary.members.len() - cap) as u32;
        }
        let members = &summary.members[..summary.members.len().min(cap)];
        let known = self.by_key.get(&summary.key).or_else(|| self.aliases.get(&summary.key)).copied();
        let (all, fresh, metas) = self.screen(members, known.is_none(), report);
        report.samples_taken += metas.len() as u32;
        let target = match known {
            Some(i) => {
                report.classes_updated += 1;
                Some(i)
            }
            None => {
                let probe = if all.is_empty() {
                    // Every member was ours or already seen: place the class by its centroid.
                    let mut c = summary.centroid.to_f32();
                    if c.len() != self.dim || c.iter().any(|v| !v.is_finite()) || !kernels::normalize(&mut c) {
                        report.samples_rejected += 1;
                        return;
                    }
                    c
                } else {
                    all
                };
                match self.place_cluster(&probe) {
                    Placement::Into(i) => {
                        report.classes_merged += 1;
                        self.aliases.insert(summary.key, i);
                        Some(i)
                    }
                    Placement::New if !metas.is_empty() => {
                        report.classes_added += 1;
                        Some(self.new_class(summary.key, summary.swarm_id))
                    }
                    Placement::New => None,
                }
            }
        };
        if let Some(i) = target {
            let class = &mut self.classes[i];
            if summary.swarm_id < class.swarm_id {
                class.swarm_id = summary.swarm_id;
                class.fresh.touch(Some(from), now);
            }
            self.extend_class(i, &fresh, &metas, Some(from), now);
        }
    }

    fn summary(&self, class: &Class) -> ClassSummary {
        let q = self.xcfg.quantize_f16;
        let members = class
            .diverse_members(self.xcfg.k_share)
            .into_iter()
            .map(|m| SharedSample { meta: class.metas()[m], embedding: Embedding::encode(class.member(m), q) })
            .collect();
        ClassSummary {
            key: class.key,
            swarm_id: class.swarm_id,
            size: class.len() as u32,
            centroid: Embedding::encode(class.centroid(), q),
            members,
        }
    }
}

impl Engine for SwarmReidGallery {
    fn robot(&self) -> RobotId {
        self.robot
    }

    fn dim(&self) -> usize {
        self.dim
    }

    fn observe(&mut self, now: SimTime, obs: Observation) -> Decision {
        let decision = match Sample::from_observation(obs, self.dim, self.cfg.joints_total) {
            Err(e) => Decision::Rejected(e.reason()),
            Ok(s) if s.meta.joints_visible == 0 => Decision::Filtered,
            Ok(s) => match self.phase {
                Phase::Init => {
                    self.first_seen.get_or_insert(now);
                    let d = if self.cfg.good_joints(s.meta.joints_visible) {
                        self.add_candidate(s);
                        Decision::Candidate
                    } else {
                        Decision::CandidateRefused
                    };
                    self.maybe_finish_init(now);
                    d
                }
                Phase::General => self.classify(s, now),
            },
        };
        self.stats.count(&decision);
        decision
    }

    fn offer(&mut self, now: SimTime, req: &OfferRequest) -> Offer {
        self.stats.offers_built += 1;
        let mut classes = Vec::new();
        if let Some(since) = req.classes_since {
            let mut picked: Vec<&Class> = self.classes.iter().filter(|c| c.fresh.news_for(req.to, since)).collect();
            picked.sort_by(|a, b| b.fresh.latest().cmp(&a.fresh.latest()).then(a.key.cmp(&b.key)));
            picked.truncate(self.xcfg.max_classes_per_offer);
            picked.sort_by_key(|c| c.key);
            classes = picked.into_iter().map(|c| self.summary(c)).collect();
        }
        let mut unknowns = Vec::new();
        let mut high_water = req.unknowns_after.unwrap_or(0);
        if let Some(after) = req.unknowns_after {
            for (x, meta, seq) in self.unknowns.iter().filter(|u| u.2 > after && u.1.origin == self.robot) {
                if unknowns.len() >= self.xcfg.max_unknowns_per_offer {
                    break;
                }
                unknowns.push(SharedSample { meta: *meta, embedding: Embedding::encode(x, self.xcfg.quantize_f16) });
                high_water = seq;
            }
        }
        Offer { from: self.robot, created_at: now, classes, unknowns, unknowns_high_water: high_water }
    }

    fn merge(&mut self, now: SimTime, offer: &Offer) -> MergeReport {
        let mut report = MergeReport::default();
        if offer.from == self.robot {
            return report;
        }
        let n = offer.classes.len().min(self.xcfg.max_classes_per_offer);
        report.truncated += (offer.classes.len() - n) as u32;
        for summary in &offer.classes[..n] {
            self.merge_class(offer.from, summary, now, &mut report);
        }
        let n = offer.unknowns.len().min(self.xcfg.max_unknowns_per_offer);
        report.truncated += (offer.unknowns.len() - n) as u32;
        let (_, fresh, metas) = self.screen(&offer.unknowns[..n], false, &mut report);
        for (row, meta) in fresh.chunks_exact(self.dim).zip(metas) {
            if self.cfg.good_joints(meta.joints_visible) {
                report.samples_taken += 1;
                self.buffer_unknown(row.to_vec(), meta);
            } else {
                report.samples_rejected += 1;
            }
        }
        self.maybe_cluster(now);
        self.stats.offers_merged += 1;
        self.stats.merge.add(&report);
        report
    }

    fn snapshot(&self) -> GallerySnapshot {
        let mut classes: Vec<SnapshotClass> = self
            .classes
            .iter()
            .map(|c| SnapshotClass {
                key: c.key,
                swarm_id: c.swarm_id,
                members: c.metas().to_vec(),
                embeddings: c.data().to_vec(),
            })
            .collect();
        classes.sort_by_key(|c| c.key);
        GallerySnapshot {
            robot: self.robot,
            dim: self.dim,
            classes,
            pending: self.unknowns.len() + self.candidate_samples,
        }
    }

    fn export(&self) -> GalleryState {
        let (pending, next_counter) = self.pending_and_counter();
        GalleryState { snapshot: self.snapshot(), pending, next_counter }
    }

    fn class_views(&self) -> Vec<ClassView<'_>> {
        let mut v: Vec<ClassView<'_>> = self
            .classes
            .iter()
            .map(|c| ClassView {
                key: c.key,
                swarm_id: c.swarm_id,
                members: std::borrow::Cow::Borrowed(c.metas()),
                embeddings: std::borrow::Cow::Borrowed(c.data()),
            })
            .collect();
        v.sort_by_key(|c| c.key);
        v
    }

    fn pending_and_counter(&self) -> (Vec<Observation>, u32) {
        let mut pending: Vec<(u64, Observation)> = self
            .unknowns
            .iter()
            .map(|(x, meta, seq)| (seq, Observation { embedding: x.to_vec(), meta: *meta }))
            .chain(self.candidates.iter().flat_map(|c| {
                c.data
                    .chunks_exact(self.dim)
                    .zip(&c.metas)
                    .zip(&c.seqs)
                    .map(|((x, meta), &seq)| (seq, Observation { embedding: x.to_vec(), meta: *meta }))
            }))
            .collect();
        // Arrival order, so that a restore re-buffers them as they came.
        pending.sort_by_key(|(seq, _)| *seq);
        (pending.into_iter().map(|(_, o)| o).collect(), self.next_counter)
    }

    fn restore(&mut self, now: SimTime, state: &GalleryState) -> Result<(), RestoreError> {
        let snap = &state.snapshot;
        if snap.robot != self.robot {
            return Err(RestoreError::WrongRobot { found: snap.robot.0, want: self.robot.0 });
        }
        if snap.dim != self.dim {
            return Err(RestoreError::WrongDim { found: snap.dim, want: self.dim });
        }
        if !self.classes.is_empty() || self.candidate_samples > 0 || self.unknowns.len() > 0 {
            return Err(RestoreError::NotEmpty);
        }
        // Check everything before taking anything: a bad state is refused whole.
        let mut keys = std::collections::HashSet::new();
        let mut classes = Vec::with_capacity(snap.classes.len());
        for c in &snap.classes {
            let bad = |reason: String| RestoreError::BadClass { class: format!("{:?}", c.key), reason };
            if !keys.insert(c.key) {
                return Err(bad("listed twice".into()));
            }
            if c.members.is_empty() || c.embeddings.len() != c.members.len() * self.dim {
                return Err(bad(format!("{} members but {} values", c.members.len(), c.embeddings.len())));
            }
            let mut rows = Vec::with_capacity(c.embeddings.len());
            for (row, meta) in c.embeddings.chunks_exact(self.dim).zip(&c.members) {
                let s = Sample::new(row.to_vec(), *meta, self.dim, self.cfg.joints_total)
                    .map_err(|e| bad(format!("member {:?}: {e}", meta.id)))?;
                rows.extend_from_slice(s.embedding());
            }
            classes.push((c, rows));
        }
        let mut pending = Vec::with_capacity(state.pending.len());
        for o in &state.pending {
            let s = Sample::new(o.embedding.clone(), o.meta, self.dim, self.cfg.joints_total).map_err(|e| {
                RestoreError::BadClass { class: "pending".into(), reason: format!("sample {:?}: {e}", o.meta.id) }
            })?;
            pending.push(s);
        }
        let own_max = snap.classes.iter().filter(|c| c.key.origin == self.robot).map(|c| c.key.counter + 1).max();
        self.next_counter = state.next_counter.max(own_max.unwrap_or(0));
        for (c, rows) in classes {
            let i = self.new_class(c.key, c.swarm_id);
            for meta in &c.members {
                if meta.origin != self.robot {
                    self.seen.insert((meta.origin, meta.id));
                }
            }
            self.extend_class(i, &rows, &c.members, None, now);
        }
        if self.classes.is_empty() {
            for s in pending {
                self.first_seen.get_or_insert(now);
                self.add_candidate(s);
            }
        } else {
            self.phase = Phase::General;
            for s in pending {
                let (x, meta) = s.into_parts();
                self.buffer_unknown(x, meta);
            }
        }
        Ok(())
    }

    fn stats(&self) -> &Stats {
        &self.stats
    }

    fn class_count(&self) -> usize {
        self.classes.len()
    }

    fn sample_count(&self) -> usize {
        self.classes.iter().map(Class::len).sum()
    }

    fn pending_count(&self) -> usize {
        self.unknowns.len() + self.candidate_samples
    }
}

#[cfg(test)]
pub(crate) mod tests;
