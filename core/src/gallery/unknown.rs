//! Stage 3, the unknown data manager (paper III-B): the buffer of samples no class accepted, with
//! its DBSCAN neighbourhood graph kept up to date as samples come and go; every `cluster_every`
//! new unknowns DBSCAN over the whole buffer; noise deleted, small clusters left waiting, and
//! each cluster of `min_class_size` placed by Eq. 5: merged into the nearest of its candidate
//! classes, or a new class.
//!
//! The buffer stores its live vectors densely (a leaving sample's row takes the last row). A new
//! sample is stored at once and linked into the graph when DBSCAN next needs it: the samples
//! that arrived since the last run (about `cluster_every` of them) are searched together, one
//! matrix product against the live rows, which reads each live row once per batch instead of
//! once per sample. Free slots are never scanned. Recomputing a Gram matrix for each DBSCAN run
//! would cost ~2 GMAC at 2,000 x 512; the kept eps-graph is exactly the one that matrix would
//! give, so the clusters are the same (tested against DBSCAN from scratch).

use super::trace::{ClusterTrace, ClusteringTrace, Placed};
use super::{Placement, SwarmReidGallery};
use crate::config::Profile;
use crate::dbscan::{self, Labels};
use crate::ids::ObservationId;
use crate::kernels;
use crate::sample::SampleMeta;
use std::collections::VecDeque;

/// How far below the eps threshold the linking screen's bound must be to skip a pair's exact
/// dot: far above the rounding of the two products for unit rows of up to a few thousand
/// values (~1e-5 at 256, ~2e-4 at 4,096) and of the bound itself in f32 (~3e-7).
const SCREEN_SLACK: f32 = 1e-3;

#[derive(Clone, Debug)]
struct Slot {
    meta: SampleMeta,
    seq: u64,
    /// Row of the dense block.
    pos: u32,
    /// Live slots within eps (empty until linked).
    neighbours: Vec<u32>,
    /// Whether `neighbours` has been computed (see [`UnknownBuffer::link`]).
    linked: bool,
}

#[derive(Clone, Debug)]
pub(crate) struct UnknownBuffer {
    dim: usize,
    min_sim: f32,
    capacity: Option<usize>,
    /// `len x dim`, row-major, live rows only (in no particular order).
    data: Vec<f32>,
    /// Each row's norm over its values after the first `head`, for the linking screen (see
    /// [`UnknownBuffer::link`]).
    tail_norms: Vec<f32>,
    head: usize,
    /// Pairs the linking screen let through to their exact dot, and all pairs it saw.
    exact_dots: u64,
    screened_pairs: u64,
    /// Dense row -> slot.
    slot_at: Vec<u32>,
    slots: Vec<Option<Slot>>,
    free: Vec<u32>,
    /// Live slots, oldest first: the order DBSCAN and offers see.
    order: VecDeque<u32>,
    /// Stored slots not yet linked into the graph, in arrival order.
    unlinked: Vec<u32>,
    scratch: Vec<f32>,
    rows_scratch: Vec<f32>,
}

impl UnknownBuffer {
    pub fn new(dim: usize, eps: f32, capacity: Option<usize>) -> UnknownBuffer {
        UnknownBuffer {
            dim,
            min_sim: 1.0 - eps,
            capacity: capacity.map(|c| c.max(1)),
            data: Vec::new(),
            tail_norms: Vec::new(),
            head: dim * 3 / 8,
            exact_dots: 0,
            screened_pairs: 0,
            slot_at: Vec::new(),
            slots: Vec::new(),
            free: Vec::new(),
            order: VecDeque::new(),
            unlinked: Vec::new(),
            scratch: Vec::new(),
            rows_scratch: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.order.len()
    }

    /// Add samples (unit rows of `rows`, in arrival order). Returns how many samples were
    /// dropped, oldest first, to stay within the capacity: the same set and graph as adding
    /// them one by one.
    pub fn push_batch(&mut self, rows: &[f32], metas: &[SampleMeta], seqs: &[u64]) -> usize {
        let d = self.dim;
        let mut skip = 0;
        let mut dropped = 0;
        if let Some(cap) = self.capacity {
            let over = (self.len() + metas.len()).saturating_sub(cap);
            let old = over.min(self.len());
            for _ in 0..old {
                if let Some(s) = self.order.pop_front() {
                    self.release(s);
                }
            }
            skip = over - old;
            dropped = over;
        }
        let rows = &rows[skip * d..];
        let (metas, seqs) = (&metas[skip..], &seqs[skip..]);
        for (i, meta) in metas.iter().enumerate() {
            let slot = match self.free.pop() {
                Some(s) => s,
                None => {
                    self.slots.push(None);
                    (self.slots.len() - 1) as u32
                }
            };
            let pos = self.slot_at.len() as u32;
            self.slot_at.push(slot);
            let row = &rows[i * d..(i + 1) * d];
            self.data.extend_from_slice(row);
            self.tail_norms.push(kernels::norm_f64(&row[self.head..]) as f32);
            self.slots[slot as usize] =
                Some(Slot { meta: *meta, seq: seqs[i], pos, neighbours: Vec::new(), linked: false });
            self.order.push_back(slot);
            self.unlinked.push(slot);
        }
        dropped
    }

    /// Link the samples stored since the last call into the eps-graph: each pair counted once
    /// (a new sample against the linked ones and the new ones before it). The graph is then
    /// exactly the one of all live pairs within eps, as if each sample had been linked on
    /// arrival, by [`kernels::dot`] of each pair.
    ///
    /// A screen spares most of those dot products. With `x = (x_h, x_t)` split after the first
    /// three eighths of the values, `x . y <= x_h . y_h + |x_t| |y_t|` (Cauchy-Schwarz on the
    /// rest), and the heads' products for all new rows against all live rows are one product
    /// of 3/8 the size. A pair whose bound is below the threshold by more than [`SCREEN_SLACK`]
    /// (far above the rounding of both products for unit rows, ~1e-5) cannot be within eps:
    /// only the others get their exact dot, and the decision is that dot's, as without the
    /// screen. On the oracle stream (256 values; different people at a median similarity of
    /// 0.5, eps 0.1) the bound lets 4% of random pairs through, against 28% with a quarter of
    /// the values and 3% with half.
    fn link(&mut self) {
        /// New rows per product: bounds the scratch to `LINK_CHUNK x live` (a reference-profile
        /// robot's leftovers are unbounded) without changing a bit.
        const LINK_CHUNK: usize = 128;
        if self.unlinked.is_empty() {
            return;
        }
        let (d, h) = (self.dim, self.head);
        let live = self.slot_at.len();
        // Index of each unlinked slot among the new ones (u32::MAX: already linked).
        let mut rank = vec![u32::MAX; self.slots.len()];
        for (i, &s) in self.unlinked.iter().enumerate() {
            rank[s as usize] = i as u32;
        }
        let unlinked = std::mem::take(&mut self.unlinked);
        let cut = self.min_sim - SCREEN_SLACK;
        for (c, chunk) in unlinked.chunks(LINK_CHUNK).enumerate() {
            // (An unlinked slot is always live: `release` takes it off the list.)
            let at: Vec<usize> =
                chunk.iter().map(|&s| self.slots[s as usize].as_ref().map_or(0, |x| x.pos as usize)).collect();
            self.rows_scratch.clear();
            for &p in &at {
                self.rows_scratch.extend_from_slice(&self.data[p * d..p * d + h]);
            }
            self.scratch.clear();
            self.scratch.resize(chunk.len() * live, 0.0);
            kernels::gemm_nt_heads(&self.rows_scratch, &self.data, d, h, &mut self.scratch);
            for (k, (&slot, &p)) in chunk.iter().zip(&at).enumerate() {
                let i = (c * LINK_CHUNK + k) as u32;
                let tn = self.tail_norms[p];
                let row = &self.scratch[k * live..(k + 1) * live];
                self.screened_pairs += live as u64;
                for (pos, (&head_sim, &tail)) in row.iter().zip(&self.tail_norms).enumerate() {
                    if head_sim + tn * tail < cut {
                        continue;
                    }
                    let other = self.slot_at[pos];
                    // A pair of new samples is linked from the later one.
                    if rank[other as usize] != u32::MAX && rank[other as usize] >= i {
                        continue;
                    }
                    self.exact_dots += 1;
                    let sim = kernels::dot(&self.data[p * d..(p + 1) * d], &self.data[pos * d..(pos + 1) * d]);
                    if sim < self.min_sim {
                        continue;
                    }
                    if let Some(o) = self.slots[other as usize].as_mut() {
                        o.neighbours.push(slot);
                    }
                    if let Some(me) = self.slots[slot as usize].as_mut() {
                        me.neighbours.push(other);
                    }
                }
            }
        }
        for &slot in &unlinked {
            if let Some(me) = self.slots[slot as usize].as_mut() {
                me.linked = true;
            }
        }
        self.unlinked = unlinked;
        self.unlinked.clear();
    }

    fn release(&mut self, slot: u32) {
        let Some(s) = self.slots[slot as usize].take() else { return };
        if !s.linked {
            // Nobody links to it yet; it leaves the batch waiting to be linked.
            self.unlinked.retain(|&u| u != slot);
        }
        for n in s.neighbours {
            if let Some(o) = self.slots[n as usize].as_mut() {
                o.neighbours.retain(|&m| m != slot);
            }
        }
        // The last dense row takes the freed one.
        let d = self.dim;
        let pos = s.pos as usize;
        let last = self.slot_at.len() - 1;
        if pos != last {
            self.data.copy_within(last * d..(last + 1) * d, pos * d);
            self.tail_norms[pos] = self.tail_norms[last];
            let moved = self.slot_at[last];
            self.slot_at[pos] = moved;
            if let Some(m) = self.slots[moved as usize].as_mut() {
                m.pos = pos as u32;
            }
        }
        self.slot_at.pop();
        self.data.truncate(last * d);
        self.tail_norms.truncate(last);
        self.free.push(slot);
    }

    /// The live samples, oldest first: (vector, provenance, sequence number).
    pub fn iter(&self) -> impl Iterator<Item = (&[f32], &SampleMeta, u64)> {
        self.order.iter().filter_map(|&s| self.entry(s))
    }

    /// The live samples whose sequence number is above `seq`, oldest first: [`Self::iter`]
    /// without its first ones, found by a binary search. The numbers rise along the buffer
    /// (each sample is pushed with the next one), so they are a suffix of it.
    pub fn iter_after(&self, seq: u64) -> impl Iterator<Item = (&[f32], &SampleMeta, u64)> {
        let start = self.order.partition_point(|&s| self.slots[s as usize].as_ref().is_some_and(|x| x.seq <= seq));
        self.order.range(start..).filter_map(|&s| self.entry(s))
    }

    fn entry(&self, slot: u32) -> Option<(&[f32], &SampleMeta, u64)> {
        let slot = self.slots[slot as usize].as_ref()?;
        let p = slot.pos as usize;
        Some((&self.data[p * self.dim..(p + 1) * self.dim], &slot.meta, slot.seq))
    }

    /// DBSCAN over the buffer; labels index the samples in [`Self::iter`] order.
    pub fn dbscan(&mut self, min_samples: usize) -> Labels {
        self.link();
        let mut position = vec![usize::MAX; self.slots.len()];
        for (i, &s) in self.order.iter().enumerate() {
            position[s as usize] = i;
        }
        // Read in place: every listed neighbour is a live slot (its position is set).
        let slot = |i: usize| self.slots[self.order[i] as usize].as_ref();
        dbscan::dbscan_by(
            self.order.len(),
            min_samples,
            |i| slot(i).map_or(0, |s| s.neighbours.len()),
            |i| slot(i).into_iter().flat_map(|s| s.neighbours.iter().map(|&n| position[n as usize])),
        )
    }

    /// Keep the samples whose flag (in [`Self::iter`] order) is true.
    pub fn retain(&mut self, keep: &[bool]) {
        let order: Vec<u32> = self.order.iter().copied().collect();
        self.order.clear();
        for (i, s) in order.into_iter().enumerate() {
            if keep.get(i).copied().unwrap_or(true) {
                self.order.push_back(s);
            } else {
                self.release(s);
            }
        }
    }
}

/// Eq. 5's view of one cluster: its candidate classes (gallery indices, in gallery order) and
/// their votes, the minimum distance to each, and where it goes.
pub(super) struct PlacementInfo {
    pub candidates: Vec<usize>,
    pub votes: Vec<(usize, u32)>,
    pub min_dist: Vec<f32>,
    pub tie: bool,
}

impl SwarmReidGallery {
    /// Add an unknown sample; it counts toward the next clustering.
    pub(super) fn buffer_unknown(&mut self, rows: &[f32], metas: &[SampleMeta]) {
        self.push_unknowns(rows, metas);
        self.since_cluster += metas.len();
    }

    /// Seed the buffer without counting toward the clustering schedule (initialisation's
    /// leftovers: the reference's counter starts at 0 after them).
    pub(super) fn seed_unknowns(&mut self, rows: &[f32], metas: &[SampleMeta]) {
        self.push_unknowns(rows, metas);
    }

    fn push_unknowns(&mut self, rows: &[f32], metas: &[SampleMeta]) {
        let seqs: Vec<u64> = metas.iter().map(|_| self.bump_seq()).collect();
        let dropped = self.unknowns.push_batch(rows, metas, &seqs);
        self.stats.unknown_overflow += dropped as u64;
    }

    pub(super) fn maybe_cluster(&mut self, trigger: ObservationId) {
        if self.since_cluster >= self.cfg.cluster_every {
            self.run_unknown_manager(trigger);
        }
    }

    /// DBSCAN over the whole buffer; noise is deleted, large clusters become or join classes,
    /// small clusters wait.
    fn run_unknown_manager(&mut self, trigger: ObservationId) {
        self.since_cluster = 0;
        self.stats.clustering_runs += 1;
        let d = self.dim;
        let labels = self.unknowns.dbscan(self.cfg.dbscan_min_samples);
        let entries: Vec<(&[f32], &SampleMeta, u64)> = self.unknowns.iter().collect();
        let mut keep: Vec<bool> = labels.labels.iter().map(Option::is_some).collect();
        let noise: Vec<usize> = (0..keep.len()).filter(|&i| !keep[i]).collect();
        self.stats.noise_deleted += noise.len() as u64;
        let mut groups: Vec<(Option<usize>, Vec<usize>)> = Vec::new();
        // The reference counts the labels with np.unique, noise (-1, first) included: noise of
        // min_class_size rows is a cluster there.
        if self.cfg.profile == Profile::Reference && noise.len() >= self.cfg.min_class_size {
            groups.push((None, noise.clone()));
        }
        groups.extend(
            labels
                .clusters()
                .into_iter()
                .enumerate()
                .filter(|(_, m)| m.len() >= self.cfg.min_class_size)
                .map(|(l, m)| (Some(l), m)),
        );
        let mut clusters = Vec::with_capacity(groups.len());
        for (label, members) in groups {
            let mut rows = Vec::with_capacity(members.len() * d);
            let mut metas = Vec::with_capacity(members.len());
            for &m in &members {
                rows.extend_from_slice(entries[m].0);
                metas.push(*entries[m].1);
                keep[m] = false;
            }
            clusters.push((label, rows, metas));
        }
        let mut trace = self.trace.is_some().then(|| ClusteringTrace {
            trigger,
            pool: entries.iter().map(|e| e.1.id).collect(),
            labels: labels.labels.clone(),
            noise: noise.iter().map(|&i| entries[i].1.id).collect(),
            clusters: Vec::new(),
            pool_after: 0,
            classes_after: 0,
        });
        self.unknowns.retain(&keep);
        for (label, rows, metas) in clusters {
            let (place, info) = self.place_cluster(&rows);
            let i = self.absorb_cluster(place, &rows, &metas);
            if let Some(t) = trace.as_mut() {
                let key = |k: usize| self.classes[k].key;
                t.clusters.push(ClusterTrace {
                    label,
                    rows: metas.iter().map(|m| m.id).collect(),
                    candidates: info.candidates.iter().map(|&k| key(k)).collect(),
                    votes: info.votes.iter().map(|&(k, v)| (key(k), v)).collect(),
                    min_dist: info.min_dist,
                    tie: info.tie,
                    placed: match place {
                        Placement::Into(_) => Placed::Merged(key(i)),
                        Placement::New | Placement::NewKey(_) => Placed::New(key(i)),
                    },
                });
            }
        }
        if let (Some(mut t), Some(tr)) = (trace, self.trace.as_mut()) {
            t.pool_after = self.unknowns.len();
            t.classes_after = self.classes.len();
            tr.row.clustering = Some(tr.trace.clusterings.len());
            tr.trace.clusterings.push(t);
        }
    }

    /// Eq. 5, restricted to the candidate classes: where a new cluster `C_w` (rows of `data`)
    /// belongs. The candidates are the (up to) `merge_candidates` classes that occur most often
    /// among the 3 nearest centroids of the cluster's samples (ties: the later class, as the
    /// reference's reversed ascending sort of the counts gives them); `D` is the minimum
    /// distance over them and all sample pairs, evaluated in gallery order (the first minimum
    /// wins); `D < alpha_merge` merges into that class.
    pub(super) fn place_cluster(&mut self, data: &[f32]) -> (Placement, PlacementInfo) {
        let n_classes = self.classes.len();
        let n = data.len() / self.dim;
        let mut info = PlacementInfo { candidates: Vec::new(), votes: Vec::new(), min_dist: Vec::new(), tie: false };
        if n_classes == 0 || n == 0 {
            return (Placement::New, info);
        }
        let mut sims = vec![0.0f32; n * n_classes];
        kernels::gemm_nt(data, &self.centroids, self.dim, &mut sims);
        let mut votes = vec![0u32; n_classes];
        let mut order = [0usize; 3];
        for row in sims.chunks_exact(n_classes) {
            for &k in nearest_centroids(row, &mut order) {
                votes[k] += 1;
            }
        }
        let mut ranked: Vec<usize> = (0..n_classes).filter(|&k| votes[k] > 0).collect();
        ranked.sort_by(|&a, &b| votes[b].cmp(&votes[a]).then(b.cmp(&a)));
        let take = self.cfg.merge_candidates.min(ranked.len());
        info.tie = take < ranked.len() && votes[ranked[take]] == votes[ranked[take - 1]];
        info.votes = ranked.iter().map(|&k| (k, votes[k])).collect();
        info.votes.sort();
        let mut cands = ranked[..take].to_vec();
        cands.sort_unstable();
        // D = min over candidate classes and all sample pairs of (1 - cos). Exact pruning:
        // angular distance is a metric, so a sample x whose angle to centroid k exceeds class
        // k's angular radius plus acos(1 - alpha) has no member of k within alpha; only the
        // remaining pairs are computed. Pruned pairs are all farther than alpha, so the
        // decision (and the nearest class, when it is within alpha) is the same as without.
        let exact = self.trace.is_some();
        let reach = f64::from(1.0 - self.cfg.alpha_merge).clamp(-1.0, 1.0).acos() + 1e-3;
        let mut best: Option<(f32, usize)> = None;
        let (mut pair, mut kept) = (Vec::new(), Vec::new());
        for &k in &cands {
            // The angles compared in cosines: below `prune_below`, a sample lies farther than
            // the radius plus the reach from the centroid (cos decreases on [0, pi]).
            let angle = f64::from(self.radius(k)).clamp(-1.0, 1.0).acos() + reach;
            let prune_below = if angle < std::f64::consts::PI { angle.cos() } else { f64::NEG_INFINITY };
            let class = &self.classes[k];
            // The samples not pruned, against every member in one thin product (the same bits
            // as one dot per pair; twice the speed of one sample's dots at a time).
            kept.clear();
            for (x, row) in data.chunks_exact(self.dim).zip(sims.chunks_exact(n_classes)) {
                if !exact && f64::from(row[k]) < prune_below {
                    continue;
                }
                kept.extend_from_slice(x);
            }
            pair.clear();
            pair.resize(kept.len() / self.dim * class.len(), 0.0);
            kernels::gemm_nt_exact(&kept, class.data(), self.dim, &mut pair);
            let nearest = pair.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let dist = 1.0 - nearest;
            info.min_dist.push(if nearest.is_finite() { dist } else { f32::NAN });
            if nearest.is_finite() && best.is_none_or(|(b, _)| dist < b) {
                best = Some((dist, k));
            }
        }
        info.candidates = cands;
        let place = match best {
            Some((dist, k)) if dist < self.cfg.alpha_merge => Placement::Into(k),
            _ => Placement::New,
        };
        (place, info)
    }

    /// Class k's angular radius `min_m dot(x_m, centroid_k)` (a rigorous lower bound of it),
    /// cached per centroid version.
    fn radius(&mut self, k: usize) -> f32 {
        let class = &mut self.classes[k];
        if class.radius.0 != class.version {
            class.radius = (class.version, class.radius_lower_bound());
        }
        class.radius.1
    }
}

/// The (up to) `K` indices of the largest values of `row` (the lower index first among equal
/// values, by `f32::total_cmp`), in one pass: each index enters a sorted list of `K` if it
/// beats the last. A set that is unique under that total order, so it is the set a full sort or
/// `select_nth_unstable_by` with the same comparator gives; those took a tenth of a merge.
fn nearest_centroids<'t, const K: usize>(row: &[f32], top: &'t mut [usize; K]) -> &'t [usize] {
    let want = K.min(row.len());
    if want == 0 {
        return &[];
    }
    // `total_cmp`'s order as integers (what it computes inside), with the held list's values
    // kept beside it: the common case, a value below the last held, is one integer compare.
    let key = |v: f32| {
        let b = v.to_bits() as i32;
        b ^ (((b >> 31) as u32) >> 1) as i32
    };
    let mut keys = [i32::MIN; K];
    let mut held = 0;
    for (k, &v) in row.iter().enumerate() {
        let kv = key(v);
        // Equal values keep the lower (earlier) index, so a newcomer must be strictly larger.
        if held == want && kv <= keys[want - 1] {
            continue;
        }
        let mut at = held.min(want - 1);
        while at > 0 && kv > keys[at - 1] {
            top[at] = top[at - 1];
            keys[at] = keys[at - 1];
            at -= 1;
        }
        top[at] = k;
        keys[at] = kv;
        held = (held + 1).min(want);
    }
    &top[..held]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::SplitMix64;

    fn meta(i: u64) -> SampleMeta {
        crate::gallery::tests::meta(i, 0, 17)
    }

    /// A unit row near `centre`: Gaussian noise of norm about `spread` added, normalised.
    fn noisy_unit(rng: &mut SplitMix64, centre: &[f32], spread: f32) -> Vec<f32> {
        let dim = centre.len() as f32;
        let mut x: Vec<f32> = centre.iter().map(|v| v + spread * rng.normal() as f32 / dim.sqrt()).collect();
        kernels::normalize(&mut x);
        x
    }

    /// The incremental graph gives the clusters that DBSCAN on the buffer's rows gives, through
    /// arrivals one by one and in batches, evictions of the oldest and removals; the samples
    /// stay in sequence order, and `iter_after` finds the same suffix as a filter.
    #[test]
    fn incremental_graph_matches_dbscan_from_scratch() {
        let dim = 8;
        let mut rng = SplitMix64::new(4);
        let centres: Vec<Vec<f32>> = (0..5).map(|_| rng.unit(dim)).collect();
        for capacity in [Some(60), None] {
            let mut buf = UnknownBuffer::new(dim, 0.1, capacity);
            let mut i = 0u64;
            while i < 400 {
                let batch = 1 + rng.below(if i.is_multiple_of(3) { 9 } else { 1 }) as u64;
                let mut rows = Vec::new();
                let mut metas = Vec::new();
                for k in i..i + batch {
                    let c = &centres[rng.below(5)];
                    let x = noisy_unit(&mut rng, c, 0.12);
                    rows.extend(x);
                    metas.push(meta(k));
                }
                let seqs: Vec<u64> = (i..i + batch).collect();
                buf.push_batch(&rows, &metas, &seqs);
                i += batch;
                if i % 37 < batch {
                    let keep: Vec<bool> = (0..buf.len()).map(|k| k % 3 != 0).collect();
                    buf.retain(&keep);
                }
                let rows: Vec<f32> = buf.iter().flat_map(|(r, _, _)| r.iter().copied()).collect();
                let scratch = dbscan::dbscan(&rows, dim, 0.1, 2);
                assert_eq!(buf.dbscan(2), scratch, "after {i} arrivals, capacity {capacity:?}");
                // Oldest first, and the batch pushes kept arrival order.
                let seqs: Vec<u64> = buf.iter().map(|e| e.2).collect();
                assert!(seqs.windows(2).all(|w| w[0] < w[1]));
                // The suffix after any number is the filter's.
                for after in [0, i / 2, i.saturating_sub(3), i, i + 5] {
                    let search: Vec<u64> = buf.iter_after(after).map(|e| e.2).collect();
                    let filtered: Vec<u64> = seqs.iter().copied().filter(|&q| q > after).collect();
                    assert_eq!(search, filtered, "after {after}");
                }
            }
            if capacity.is_some() {
                assert_eq!(buf.len(), 60);
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 1000, ..Default::default() })]

        /// Random buffers: after every batch push and every removal, the kept eps-graph gives
        /// the clusters DBSCAN gives from scratch on the buffer's rows, and one-by-one pushes of
        /// the same rows build the same buffer.
        #[test]
        fn batched_neighbour_search_is_the_graph_from_scratch(
            seed in proptest::prelude::any::<u64>(), dim in 3usize..12, cap in proptest::option::of(5usize..40),
            steps in 5usize..30,
        ) {
            let mut rng = SplitMix64::new(seed);
            let centres: Vec<Vec<f32>> = (0..4).map(|_| rng.unit(dim)).collect();
            let mut batched = UnknownBuffer::new(dim, 0.1, cap);
            let mut single = UnknownBuffer::new(dim, 0.1, cap);
            let mut next = 0u64;
            for step in 0..steps {
                let b = 1 + rng.below(12);
                let mut rows = Vec::new();
                let mut metas = Vec::new();
                let mut seqs = Vec::new();
                for _ in 0..b {
                    let c = &centres[rng.below(4)];
                    let x = noisy_unit(&mut rng, c, 0.15);
                    single.push_batch(&x, &[meta(next)], &[next]);
                    rows.extend(x);
                    metas.push(meta(next));
                    seqs.push(next);
                    next += 1;
                }
                batched.push_batch(&rows, &metas, &seqs);
                if step % 4 == 3 {
                    let keep: Vec<bool> = (0..batched.len()).map(|_| rng.below(3) != 0).collect();
                    batched.retain(&keep);
                    single.retain(&keep);
                }
                let scratch_rows: Vec<f32> = batched.iter().flat_map(|(r, _, _)| r.iter().copied()).collect();
                proptest::prop_assert_eq!(batched.dbscan(2), dbscan::dbscan(&scratch_rows, dim, 0.1, 2));
                proptest::prop_assert_eq!(batched.dbscan(2), single.dbscan(2));
                let a: Vec<u64> = batched.iter().map(|e| e.2).collect();
                let b: Vec<u64> = single.iter().map(|e| e.2).collect();
                proptest::prop_assert_eq!(a, b);
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 4000, ..Default::default() })]

        /// The one-pass selection is the literal one (`select_nth_unstable_by` with the same
        /// comparator), ties and signed zeros included.
        #[test]
        fn nearest_centroids_is_the_literal_selection(
            row in proptest::collection::vec(proptest::sample::select(vec![
                f32::NEG_INFINITY, -1.0f32, -0.5001, -0.0, 0.0, 1e-40, 0.25, 0.5, 0.5001, 1.0, f32::NAN, -f32::NAN,
            ]), 1..40),
            want in 1usize..11,
        ) {
            let mut ours = match want {
                1 => nearest_centroids(&row, &mut [0; 1]).to_vec(),
                2 => nearest_centroids(&row, &mut [0; 2]).to_vec(),
                3 => nearest_centroids(&row, &mut [0; 3]).to_vec(),
                5 => nearest_centroids(&row, &mut [0; 5]).to_vec(),
                _ => nearest_centroids(&row, &mut [0; 10]).to_vec(),
            };
            let want = if [1, 2, 3, 5].contains(&want) { want } else { 10 };
            let mut order: Vec<usize> = (0..row.len()).collect();
            let near = want.min(row.len());
            order.select_nth_unstable_by(near - 1, |&a, &b| row[b].total_cmp(&row[a]).then(a.cmp(&b)));
            let mut literal = order[..near].to_vec();
            ours.sort_unstable();
            literal.sort_unstable();
            proptest::prop_assert_eq!(ours, literal);
        }
    }

    /// More new samples than one linking product takes (several chunks, pairs across chunks)
    /// still give the graph from scratch.
    #[test]
    fn linking_in_chunks_is_the_graph_from_scratch() {
        let dim = 6;
        let mut rng = SplitMix64::new(21);
        let centres: Vec<Vec<f32>> = (0..5).map(|_| rng.unit(dim)).collect();
        let mut buf = UnknownBuffer::new(dim, 0.1, None);
        let mut rows = Vec::new();
        for i in 0..300u64 {
            let c = &centres[rng.below(5)];
            let x = noisy_unit(&mut rng, c, 0.1);
            buf.push_batch(&x, &[meta(i)], &[i]);
            rows.extend(x);
        }
        let labels = buf.dbscan(2);
        assert!(labels.clusters().len() >= 2);
        assert_eq!(labels, dbscan::dbscan(&rows, dim, 0.1, 2));
    }

    /// Wide rows (256 values) of a few people, spread so that many same-person pairs sit near
    /// the eps threshold: with the linking screen, the graph is still exactly the one of every
    /// pair's dot (through batches, removals and the capacity), and the screen spares most
    /// of the exact dots.
    #[test]
    fn the_linking_screen_keeps_the_exact_graph() {
        let dim = 256;
        let mut rng = SplitMix64::new(5);
        let centres: Vec<Vec<f32>> = (0..8).map(|_| rng.unit(dim)).collect();
        let mut buf = UnknownBuffer::new(dim, 0.1, Some(500));
        let mut next = 0u64;
        let mut near = 0;
        for round in 0..8 {
            let (mut rows, mut metas, mut seqs) = (Vec::new(), Vec::new(), Vec::new());
            for _ in 0..100 {
                let c = &centres[rng.below(8)];
                let s = [0.25, 0.33, 0.4][rng.below(3)];
                rows.extend(noisy_unit(&mut rng, c, s));
                metas.push(meta(next));
                seqs.push(next);
                next += 1;
            }
            buf.push_batch(&rows, &metas, &seqs);
            if round % 3 == 2 {
                let keep: Vec<bool> = (0..buf.len()).map(|_| rng.below(4) != 0).collect();
                buf.retain(&keep);
            }
            let live: Vec<&[f32]> = buf.iter().map(|e| e.0).collect();
            let graph: Vec<Vec<usize>> = (0..live.len())
                .map(|i| {
                    (0..live.len())
                        .filter(|&j| {
                            let s = kernels::dot(live[j], live[i]);
                            near += usize::from(j > i && (s - 0.9).abs() < 0.01);
                            j != i && s >= 0.9
                        })
                        .collect()
                })
                .collect();
            assert_eq!(buf.dbscan(2), dbscan::dbscan_graph(&graph, 2), "round {round}");
        }
        assert!(near > 500, "pairs near the threshold: {near}");
        let share = buf.exact_dots as f64 / buf.screened_pairs as f64;
        assert!(share < 0.3, "exact dots for {share:.2} of the pairs");
    }

    /// A batch larger than the capacity keeps its newest rows, as one-by-one pushes would.
    #[test]
    fn an_oversized_batch_keeps_its_newest_rows() {
        let dim = 4;
        let mut rng = SplitMix64::new(8);
        let mut buf = UnknownBuffer::new(dim, 0.1, Some(5));
        let rows: Vec<f32> = (0..8).flat_map(|_| rng.unit(dim)).collect();
        let metas: Vec<SampleMeta> = (0..8).map(meta).collect();
        let seqs: Vec<u64> = (0..8).collect();
        assert_eq!(buf.push_batch(&rows, &metas, &seqs), 3);
        assert_eq!(buf.iter().map(|e| e.2).collect::<Vec<_>>(), vec![3, 4, 5, 6, 7]);
    }
}
