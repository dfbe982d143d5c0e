//! Evaluation of a gallery a robot built (paper IV-A-1; `docs/algorithm.md`, "Evaluation").
//!
//! Every stored sample is labelled with its class's label, the majority true identity of the
//! class's members (ties: the smallest id), so mis-clustering costs accuracy. Queries are ranked
//! against all labelled samples by cosine distance (ties by gallery index); CMC@k and AP follow
//! torchreid's `eval_market1501`: a query whose identity has no sample in the gallery is skipped
//! (and counted), CMC is the cumulative first-hit indicator, AP the mean of the precision at each
//! relevant rank. When both query and gallery cameras are given, gallery samples of the query's
//! label seen by the query's camera are removed first, as torchreid does. The *strict* CMC@1
//! and *strict* mAP count skipped queries as misses (AP 0).
//!
//! Ground truth is a function the caller supplies: the core never stores it.

use crate::engine::GallerySnapshot;
use crate::kernels;
use crate::sample::SampleMeta;
use std::collections::{BTreeMap, BTreeSet};

/// A gallery with every sample labelled.
#[derive(Clone, Debug, PartialEq)]
pub struct LabelledGallery {
    pub dim: usize,
    /// `len x dim`, row-major, unit rows.
    pub features: Vec<f32>,
    /// The class-majority label of each sample.
    pub labels: Vec<i64>,
    /// The true identity of each sample.
    pub truths: Vec<i64>,
    /// Class index (into the snapshot's classes) of each sample.
    pub class_of: Vec<usize>,
    pub n_classes: usize,
    /// Camera of each sample, if known (for torchreid's same-camera filter).
    pub cams: Option<Vec<i64>>,
}

impl LabelledGallery {
    pub fn len(&self) -> usize {
        self.labels.len()
    }
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }
}

/// Label a snapshot: `truth` maps a sample's provenance to its true identity.
pub fn label_snapshot(snapshot: &GallerySnapshot, truth: impl Fn(&SampleMeta) -> i64) -> LabelledGallery {
    let mut g = labels_of(snapshot, truth);
    for class in &snapshot.classes {
        g.features.extend_from_slice(&class.embeddings);
    }
    g
}

/// [`label_snapshot`], moving the embeddings out of the snapshot (its classes keep their
/// members): a swarm's galleries are scored without a second copy of every sample in memory.
pub fn label_snapshot_taking(snapshot: &mut GallerySnapshot, truth: impl Fn(&SampleMeta) -> i64) -> LabelledGallery {
    let mut g = labels_of(snapshot, truth);
    for class in &mut snapshot.classes {
        g.features.extend_from_slice(&std::mem::take(&mut class.embeddings));
    }
    g
}

/// [`label_snapshot`] without the features (left empty, the snapshot's embeddings untouched):
/// for a caller that takes the rows its own way, class by class.
pub fn label_snapshot_rowless(snapshot: &GallerySnapshot, truth: impl Fn(&SampleMeta) -> i64) -> LabelledGallery {
    let mut g = labels_of(snapshot, truth);
    g.features = Vec::new();
    g
}

/// Everything of a labelled gallery but its features, for which room is reserved.
fn labels_of(snapshot: &GallerySnapshot, truth: impl Fn(&SampleMeta) -> i64) -> LabelledGallery {
    let mut g = LabelledGallery {
        dim: snapshot.dim,
        features: Vec::with_capacity(snapshot.samples() * snapshot.dim),
        labels: Vec::new(),
        truths: Vec::new(),
        class_of: Vec::new(),
        n_classes: snapshot.classes.len(),
        cams: None,
    };
    for (c, class) in snapshot.classes.iter().enumerate() {
        let truths: Vec<i64> = class.members.iter().map(&truth).collect();
        let label = majority(&truths);
        g.labels.extend(std::iter::repeat_n(label, truths.len()));
        g.class_of.extend(std::iter::repeat_n(c, truths.len()));
        g.truths.extend(truths);
    }
    g
}

/// The most frequent value, the smallest on ties; -1 for an empty slice.
pub fn majority(values: &[i64]) -> i64 {
    let mut counts: BTreeMap<i64, usize> = BTreeMap::new();
    for &v in values {
        *counts.entry(v).or_default() += 1;
    }
    // BTreeMap iterates in ascending key order; max_by_key keeps the last maximum, so compare
    // on (count, Reverse(key)) to keep the smallest id.
    counts.into_iter().max_by_key(|&(k, n)| (n, std::cmp::Reverse(k))).map(|(k, _)| k).unwrap_or(-1)
}

/// Retrieval scores of one gallery against one query set.
#[derive(Clone, Debug, PartialEq)]
pub struct Scores {
    /// `cmc[k - 1]` = CMC@k over the evaluated (not skipped) queries.
    pub cmc: Vec<f64>,
    pub map: f64,
    /// CMC@1 with skipped queries counted as misses.
    pub strict_cmc1: f64,
    /// mAP with skipped queries counted as AP 0.
    pub strict_map: f64,
    pub skipped_fraction: f64,
    pub queries: usize,
    pub evaluated: usize,
    /// Each query's outcome, in query order: what paired comparisons of two galleries on the
    /// same queries need.
    pub per_query: Vec<Outcome>,
}

/// One query against one gallery.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Outcome {
    /// 0-based rank of the first sample of the query's identity; `None`: skipped (no sample).
    pub first_rank: Option<u32>,
    /// Average precision (0 when skipped).
    pub ap: f32,
}

impl Outcome {
    /// A strict rank-1 hit.
    pub fn hit(&self) -> bool {
        self.first_rank == Some(0)
    }
}

impl Scores {
    /// The scores of an empty gallery: every query skipped.
    pub fn all_skipped(queries: usize, max_rank: usize) -> Scores {
        Scores {
            cmc: vec![0.0; max_rank],
            map: 0.0,
            strict_cmc1: 0.0,
            strict_map: 0.0,
            skipped_fraction: if queries == 0 { 0.0 } else { 1.0 },
            queries,
            evaluated: 0,
            per_query: vec![Outcome { first_rank: None, ap: 0.0 }; queries],
        }
    }

    /// CMC@k (1-based); 0 if k is beyond the computed ranks or nothing was evaluated.
    pub fn cmc_at(&self, k: usize) -> f64 {
        if k == 0 { 0.0 } else { self.cmc.get(k - 1).copied().unwrap_or(0.0) }
    }
}

/// Queries are ranked in blocks of this many (one similarity product per block).
pub const BLOCK: usize = 128;

/// Score `queries` (row-major `labels.len() x dim`, unit rows) against `gallery`, CMC up to
/// `max_rank`.
pub fn evaluate(
    gallery: &LabelledGallery,
    queries: &[f32],
    query_labels: &[i64],
    query_cams: Option<&[i64]>,
    max_rank: usize,
) -> Scores {
    let nq = query_labels.len();
    let ng = gallery.len();
    let d = gallery.dim;
    let mut ranker = Ranker::new(gallery, query_labels, query_cams, max_rank);
    let mut sims = Vec::new();
    for start in (0..nq).step_by(BLOCK) {
        let end = (start + BLOCK).min(nq);
        sims.clear();
        sims.resize((end - start) * ng, 0.0);
        if ng > 0 {
            kernels::gemm_nt(&queries[start * d..end * d], &gallery.features, d, &mut sims);
        }
        ranker.block(start, &sims);
    }
    ranker.finish()
}

/// [`evaluate`] one block of queries at a time, from similarities computed by the caller (who
/// may compute them once for several galleries that share samples).
#[derive(Debug)]
pub struct Ranker<'a> {
    gallery: &'a LabelledGallery,
    query_labels: &'a [i64],
    query_cams: Option<&'a [i64]>,
    cmc_hits: Vec<u64>,
    ap_sum: f64,
    evaluated: usize,
    strict_hits: usize,
    /// Scratch: the relevant samples in ranking order, and the irrelevant ones ahead of each.
    ranked: Ranked,
    ahead: Vec<usize>,
    /// Scratch: each gallery sample's bucket in `ranked`'s index.
    keys: Vec<u32>,
    /// The gallery's samples by label, in gallery order (a query's relevant samples).
    by_label: BTreeMap<i64, Vec<u32>>,
    per_query: Vec<Outcome>,
}

/// A query's relevant samples in ranking order (higher similarity first, ties by gallery
/// index), with an index of buckets over their similarities: where an irrelevant sample falls
/// among them is a binary search within its bucket, not over all of them, and no search at all
/// when its bucket holds no relevant sample (most buckets, with several a sample). The
/// baseline's classes are large, so most of its gallery scores above the least similar
/// relevant sample, and those searches (with a gather for every probe) were 60% of an 8 x 50
/// baseline run.
///
/// Exact: a bucket is a monotone function of the similarity (a difference, a product by a
/// positive scale and a saturating truncation, each correctly rounded), so every relevant
/// sample in an earlier bucket is more similar than the searched one and every one in a later
/// bucket less, and the search within the bucket uses the ranking order itself. Which function
/// it is (its precision, its number of buckets) moves no rank.
#[derive(Debug, Default)]
struct Ranked {
    /// (similarity, gallery index), in ranking order.
    rel: Vec<(f32, u32)>,
    /// `start[b]`: the first position whose bucket is at least `b` (`buckets + 2` entries).
    start: Vec<u32>,
    /// `slot[b]`: the position of every sample in bucket `b` when the bucket holds no relevant
    /// sample (`start[b]`), else [`Ranked::SEARCH`]; `slot[buckets + 1]`, the key of a sample
    /// below every relevant one, is `rel.len()`.
    slot: Vec<u32>,
    hi: f32,
    scale: f32,
    buckets: usize,
}

impl Ranked {
    /// Fewer relevant samples than this are searched whole.
    const MIN_INDEXED: usize = 16;
    /// At most this many buckets per relevant sample. With many samples to place, more
    /// buckets than relevant samples leave most buckets empty, so most searches end at the
    /// bucket: an 8 x 50 baseline run (most of its gallery above the least similar relevant
    /// sample), 2026-12-21, interleaved: one bucket a sample 15.2-19.4 s (9 runs), four
    /// 10.8-16.1 s (6), eight 14.1-15.2 s (5); the same report. With few (Swarm-ReID's small
    /// classes), building the larger index costs more than it saves: a query's index has this
    /// many only when it has this many samples to place per relevant one.
    const MAX_BUCKETS_PER_SAMPLE: usize = 8;
    /// A bucket that holds a relevant sample: its samples are searched.
    const SEARCH: u32 = u32::MAX;

    /// Index `rel` (already in ranking order) with `per_sample` buckets per relevant sample.
    fn index(&mut self, per_sample: usize) {
        self.start.clear();
        self.slot.clear();
        self.buckets = 0;
        let (Some(first), Some(last)) = (self.rel.first(), self.rel.last()) else { return };
        let (hi, lo) = (first.0, last.0);
        let span = hi - lo;
        if self.rel.len() < Self::MIN_INDEXED || !(span.is_finite() && span > 0.0) {
            return;
        }
        self.buckets = self.rel.len() * per_sample.max(1);
        self.hi = hi;
        self.scale = self.buckets as f32 / span;
        let mut k = 0;
        for b in 0..self.buckets + 2 {
            while k < self.rel.len() && (self.bucket(self.rel[k].0) as usize) < b {
                k += 1;
            }
            self.start.push(k as u32);
        }
        self.slot.extend(self.start.windows(2).map(|w| if w[0] == w[1] { w[0] } else { Self::SEARCH }));
        self.slot.push(self.rel.len() as u32);
    }

    #[inline(always)]
    fn bucket(&self, sim: f32) -> u32 {
        // (A negative product, a sample above every relevant one, saturates to 0.)
        (((self.hi - sim) * self.scale) as u32).min(self.buckets as u32)
    }

    /// How many relevant samples rank before gallery sample `g` of similarity `sim`.
    fn position(&self, sim: f32, g: u32) -> usize {
        if self.buckets == 0 {
            return self.rel.partition_point(|&r| Self::before(r, sim, g));
        }
        self.search(self.bucket(sim) as usize, sim, g)
    }

    /// [`Ranked::position`] of a sample in bucket `b`.
    fn search(&self, b: usize, sim: f32, g: u32) -> usize {
        let (from, to) = (self.start[b] as usize, self.start[b + 1] as usize);
        from + self.rel[from..to].partition_point(|&r| Self::before(r, sim, g))
    }

    /// Whether relevant sample `(s, r)` ranks before gallery sample `g` of similarity `sim`.
    #[inline(always)]
    fn before((s, r): (f32, u32), sim: f32, g: u32) -> bool {
        s > sim || (s == sim && r < g)
    }

    /// Every sample of `row` at or above `floor` (the least similar relevant sample) counted
    /// into `ahead` at its position among the relevant samples (`ahead[rel.len()]` takes those
    /// after all of them); the relevant samples are counted too, each at its own position.
    /// Needs an index (`buckets > 0`). The buckets are computed in one pass the compiler
    /// vectorises, and only the samples of a bucket that holds a relevant sample are searched.
    fn place_all(&self, row: &[f32], floor: f32, keys: &mut Vec<u32>, ahead: &mut [usize]) {
        debug_assert!(self.buckets > 0 && ahead.len() == self.rel.len() + 1);
        let below = self.buckets as u32 + 1;
        keys.clear();
        keys.resize(row.len(), 0);
        kernels::wide(|| {
            for (k, &sim) in keys.iter_mut().zip(row) {
                let b = self.bucket(sim);
                *k = if sim < floor { below } else { b };
            }
        });
        const RUN: usize = 64;
        for (c, run) in keys.chunks(RUN).enumerate() {
            // Runs wholly below the floor (most of a gallery of small classes) at a glance.
            if run.iter().fold(true, |all, &k| all & (k == below)) {
                continue;
            }
            for (j, &k) in run.iter().enumerate() {
                let slot = self.slot[k as usize];
                if slot != Self::SEARCH {
                    ahead[slot as usize] += 1;
                } else {
                    let g = c * RUN + j;
                    ahead[self.search(k as usize, row[g], g as u32)] += 1;
                }
            }
        }
    }
}

impl<'a> Ranker<'a> {
    pub fn new(
        gallery: &'a LabelledGallery,
        query_labels: &'a [i64],
        query_cams: Option<&'a [i64]>,
        max_rank: usize,
    ) -> Ranker<'a> {
        Ranker {
            gallery,
            query_labels,
            query_cams,
            cmc_hits: vec![0; max_rank],
            ap_sum: 0.0,
            evaluated: 0,
            strict_hits: 0,
            ranked: Ranked::default(),
            ahead: Vec::new(),
            keys: Vec::new(),
            by_label: gallery.labels.iter().enumerate().fold(BTreeMap::new(), |mut m, (g, &l)| {
                m.entry(l).or_insert_with(Vec::new).push(g as u32);
                m
            }),
            per_query: Vec::with_capacity(query_labels.len()),
        }
    }

    /// Queries `start..start + n`, with `sims` their `n x gallery.len()` similarities
    /// (row-major); blocks come in query order.
    pub fn block(&mut self, start: usize, sims: &[f32]) {
        let ng = self.gallery.len();
        let n = sims.len().checked_div(ng).unwrap_or_else(|| BLOCK.min(self.query_labels.len() - start));
        for q in start..start + n {
            let row = if ng == 0 { &[][..] } else { &sims[(q - start) * ng..(q - start + 1) * ng] };
            self.query(q, row);
        }
    }

    /// Query `q` alone, with `row` its similarity to every gallery sample; queries come in
    /// order (the next is `q + 1`). For a caller that gathers one query's row at a time (a row
    /// stays in cache from its gathering to its ranking).
    pub fn query(&mut self, q: usize, row: &[f32]) {
        debug_assert_eq!(q, self.per_query.len(), "queries are ranked in order");
        debug_assert_eq!(row.len(), self.gallery.len());
        let gallery = self.gallery;
        let ql = self.query_labels[q];
        let qc = self.query_cams.map(|c| c[q]);
        // Ranking order: higher similarity first, ties by gallery index. Rather than sort
        // the whole gallery, sort the relevant samples and count, for each, the irrelevant
        // ones ranked before it (binary search): O(M log R) instead of O(M log M).
        let keep = |g: usize| match (qc, &gallery.cams) {
            (Some(qc), Some(gc)) => !(gallery.labels[g] == ql && gc[g] == qc),
            _ => true,
        };
        // The relevant samples, sorted in place. (`+ 0.0` ranks a similarity of -0 as 0, as
        // the comparisons below do: sorted apart, a mix of both made the search's answer
        // depend on its probes.)
        let ranked = &mut self.ranked;
        ranked.rel.clear();
        let relevant = self.by_label.get(&ql).map_or(&[][..], Vec::as_slice);
        ranked.rel.extend(relevant.iter().filter(|&&g| keep(g as usize)).map(|&g| (row[g as usize] + 0.0, g)));
        ranked.rel.sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let ahead = &mut self.ahead;
        ahead.clear();
        ahead.resize(ranked.rel.len() + 1, 0);
        if let Some(&(floor, _)) = ranked.rel.last() {
            // Ranked after every relevant sample: it changes no precision. (The camera
            // filter only removes samples of the query's label, so every irrelevant sample
            // counts.) One bucket per relevant sample, and more when the samples to place
            // outnumber them (an index costs about its buckets to build).
            let above = kernels::wide(|| row.iter().filter(|&&sim| sim >= floor).count());
            let per_sample = if above >= Ranked::MAX_BUCKETS_PER_SAMPLE * ranked.rel.len() {
                Ranked::MAX_BUCKETS_PER_SAMPLE
            } else {
                1
            };
            ranked.index(per_sample);
            if ranked.buckets > 0 && qc.is_none() {
                // Every sample at or above the floor, the relevant ones included: each of
                // those lands at its own position, and is taken out again below.
                ranked.place_all(row, floor, &mut self.keys, ahead);
                for a in &mut ahead[..ranked.rel.len()] {
                    *a -= 1;
                }
            } else {
                for (g, &sim) in row.iter().enumerate() {
                    // Most of the gallery is here, so one comparison settles it.
                    if sim < floor || gallery.labels[g] == ql {
                        continue;
                    }
                    ahead[ranked.position(sim, g as u32)] += 1;
                }
            }
        }
        ahead.pop();
        let mut first_hit = None;
        let mut precision_sum = 0.0;
        let mut irrelevant_ahead = 0usize;
        for (k, &n) in ahead.iter().enumerate() {
            irrelevant_ahead += n;
            let rank = k + irrelevant_ahead; // 0-based
            precision_sum += (k + 1) as f64 / (rank + 1) as f64;
            first_hit.get_or_insert(rank);
        }
        let hits = ahead.len();
        let Some(first) = first_hit else {
            self.per_query.push(Outcome { first_rank: None, ap: 0.0 });
            return;
        };
        self.evaluated += 1;
        let ap = precision_sum / hits as f64;
        self.ap_sum += ap;
        self.per_query.push(Outcome { first_rank: Some(first as u32), ap: ap as f32 });
        if first == 0 {
            self.strict_hits += 1;
        }
        for h in self.cmc_hits.iter_mut().skip(first) {
            *h += 1;
        }
    }

    pub fn finish(self) -> Scores {
        let nq = self.query_labels.len();
        let evaluated = self.evaluated;
        let frac = |x: f64, n: usize| if n == 0 { 0.0 } else { x / n as f64 };
        Scores {
            cmc: self.cmc_hits.iter().map(|&h| frac(h as f64, evaluated)).collect(),
            map: frac(self.ap_sum, evaluated),
            strict_cmc1: frac(self.strict_hits as f64, nq),
            strict_map: frac(self.ap_sum, nq),
            skipped_fraction: frac((nq - evaluated) as f64, nq),
            queries: nq,
            evaluated,
            per_query: self.per_query,
        }
    }
}

/// How well the classes match the true identities.
#[derive(Clone, Debug, PartialEq)]
pub struct Quality {
    pub classes: usize,
    /// Distinct true identities among the stored samples (negative ids, used for false
    /// positives, excluded).
    pub identities: usize,
    /// Share of stored samples whose true identity is their class's majority.
    pub purity: f64,
    /// Classes per distinct class label: 1 when no identity is split over several classes.
    pub fragmentation: f64,
    pub samples: usize,
}

pub fn quality(g: &LabelledGallery) -> Quality {
    let identities: BTreeSet<i64> = g.truths.iter().copied().filter(|&t| t >= 0).collect();
    let pure = g.labels.iter().zip(&g.truths).filter(|(l, t)| l == t).count();
    let class_labels: BTreeSet<i64> = (0..g.len()).map(|i| g.labels[i]).collect();
    let nonempty: BTreeSet<usize> = g.class_of.iter().copied().collect();
    Quality {
        classes: g.n_classes,
        identities: identities.len(),
        purity: if g.is_empty() { 0.0 } else { pure as f64 / g.len() as f64 },
        fragmentation: if class_labels.is_empty() { 0.0 } else { nonempty.len() as f64 / class_labels.len() as f64 },
        samples: g.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gallery(features: &[[f32; 2]], labels: &[i64]) -> LabelledGallery {
        LabelledGallery {
            dim: 2,
            features: features
                .iter()
                .flat_map(|f| {
                    let mut v = f.to_vec();
                    kernels::normalize(&mut v);
                    v
                })
                .collect(),
            labels: labels.to_vec(),
            truths: labels.to_vec(),
            class_of: labels.iter().map(|&l| l as usize).collect(),
            n_classes: 3,
            cams: None,
        }
    }

    /// Hand-computed: the query [1, 0] ranks the gallery by angle:
    /// g0 (0 deg, label 1), g1 (~5.7 deg, label 2), g2 (~11.3 deg, label 1), g3 (90 deg, label 2).
    /// Query label 1: hits at ranks 1 and 3 -> AP = (1/1 + 2/3) / 2 = 5/6, CMC@1 = 1.
    /// Query label 2: hits at ranks 2 and 4 -> AP = (1/2 + 2/4) / 2 = 1/2, CMC@1 = 0, CMC@2 = 1.
    /// Query label 3: no sample -> skipped.
    #[test]
    fn golden_cmc_and_map() {
        let g = gallery(&[[1.0, 0.0], [1.0, 0.1], [1.0, 0.2], [0.0, 1.0]], &[1, 2, 1, 2]);
        let q = [1.0, 0.0, 1.0, 0.0, 1.0, 0.0];
        let s = evaluate(&g, &q, &[1, 2, 3], None, 3);
        assert_eq!(s.evaluated, 2);
        assert!((s.cmc_at(1) - 0.5).abs() < 1e-12);
        assert!((s.cmc_at(2) - 1.0).abs() < 1e-12);
        assert!((s.map - (5.0 / 6.0 + 0.5) / 2.0).abs() < 1e-12);
        assert!((s.strict_cmc1 - 1.0 / 3.0).abs() < 1e-12);
        assert!((s.strict_map - (5.0 / 6.0 + 0.5) / 3.0).abs() < 1e-12);
        assert!((s.skipped_fraction - 1.0 / 3.0).abs() < 1e-12);
        let ranks: Vec<Option<u32>> = s.per_query.iter().map(|o| o.first_rank).collect();
        assert_eq!(ranks, [Some(0), Some(1), None]);
        assert!((s.per_query[0].ap - 5.0 / 6.0).abs() < 1e-6 && s.per_query[2].ap == 0.0);
        assert_eq!(s.per_query.iter().filter(|o| o.hit()).count(), 1);
    }

    /// The bucket index finds the same place among the relevant samples as a binary search over
    /// all of them, for similarities with many ties, above, below and between the relevant ones.
    #[test]
    fn the_bucket_index_places_as_the_whole_search_does() {
        let mut rng = crate::synth::SplitMix64::new(17);
        for (n, levels) in [(5usize, 4u64), (16, 3), (40, 1000), (300, 7), (2000, 50), (700, 1_000_000)] {
            // Similarities on a coarse grid (ties) in [-1, 1], some exactly 0 and -0.
            let sim = |rng: &mut crate::synth::SplitMix64| {
                let v = (rng.next_u64() % (levels + 1)) as f32 / levels as f32 * 2.0 - 1.0;
                if v == 0.0 && rng.next_u64().is_multiple_of(2) { -0.0 } else { v }
            };
            let mut ranked =
                Ranked { rel: (0..n as u32).map(|g| (sim(&mut rng) + 0.0, g * 3)).collect(), ..Ranked::default() };
            ranked.rel.sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
            ranked.index(if levels % 2 == 0 { Ranked::MAX_BUCKETS_PER_SAMPLE } else { 1 });
            assert_eq!(ranked.buckets > 0, n >= Ranked::MIN_INDEXED && levels > 1, "n {n}");
            for probe in 0..3 * n as u32 {
                let s = if probe % 11 == 0 { 1.5 } else { sim(&mut rng) };
                let g = probe * 3 + probe % 3;
                let whole = ranked.rel.partition_point(|&(rs, r)| rs > s || (rs == s && r < g));
                assert_eq!(ranked.position(s, g), whole, "n {n}, levels {levels}, sim {s}, g {g}");
            }
            // All of a row at once: every sample at or above the floor counted at its place,
            // the relevant ones (at their own gallery index) included.
            if ranked.buckets > 0 {
                let floor = ranked.rel[n - 1].0;
                let len = 3 * n + 200;
                let mut row: Vec<f32> = (0..len).map(|_| sim(&mut rng)).collect();
                row[len - 1] = 1.5;
                for &(s, g) in &ranked.rel {
                    row[g as usize] = s;
                }
                let mut want = vec![0usize; n + 1];
                for (g, &s) in row.iter().enumerate() {
                    if s >= floor {
                        want[ranked.rel.partition_point(|&(rs, r)| rs > s || (rs == s && r < g as u32))] += 1;
                    }
                }
                let (mut keys, mut got) = (Vec::new(), vec![0usize; n + 1]);
                ranked.place_all(&row, floor, &mut keys, &mut got);
                assert_eq!(got, want, "n {n}, levels {levels}");
            }
        }
    }

    #[test]
    fn ties_rank_by_gallery_index() {
        // Two identical vectors: the lower index ranks first.
        let g = gallery(&[[1.0, 0.0], [1.0, 0.0]], &[5, 6]);
        let s = evaluate(&g, &[1.0, 0.0], &[6], None, 2);
        assert_eq!(s.cmc_at(1), 0.0);
        assert_eq!(s.cmc_at(2), 1.0);
        assert!((s.map - 0.5).abs() < 1e-12);
    }

    #[test]
    fn same_camera_samples_of_the_query_identity_are_removed() {
        let mut g = gallery(&[[1.0, 0.0], [0.0, 1.0]], &[1, 1]);
        g.cams = Some(vec![0, 1]);
        let s = evaluate(&g, &[1.0, 0.0], &[1], Some(&[0]), 1);
        // g0 (same cam, same label) is removed: the only hit is g1, at rank 1.
        assert_eq!(s.cmc_at(1), 1.0);
    }

    #[test]
    fn majority_breaks_ties_to_smallest() {
        assert_eq!(majority(&[3, 2, 3, 2]), 2);
        assert_eq!(majority(&[7, 7, 1]), 7);
        assert_eq!(majority(&[]), -1);
    }

    #[test]
    fn quality_of_a_split_identity() {
        let mut g = gallery(&[[1.0, 0.0], [1.0, 0.1], [0.0, 1.0], [0.0, 1.0]], &[1, 1, 1, 2]);
        g.class_of = vec![0, 0, 1, 1];
        g.labels = vec![1, 1, 1, 1]; // class 1 is {1, 2}: tie -> label 1
        g.n_classes = 2;
        let q = quality(&g);
        assert_eq!(q.identities, 2);
        assert!((q.purity - 0.75).abs() < 1e-12);
        assert!((q.fragmentation - 2.0).abs() < 1e-12);
    }
}
