//! Scoring a swarm: which true detections the harness withholds as queries, and every robot's
//! gallery, labelled by the harness's ground truth, scored against them.
//!
//! The protocol (`docs/algorithm.md`, "Evaluation"): a run withholds `query_fraction` of its
//! true detections, at least `min_queries` and at most `max_queries`, chosen uniformly by
//! selection sampling over a count of the run's true detections made beforehand (the world does
//! not depend on the robots, so a second world of the same seed counts them). The same world
//! and seed give the same queries whatever the exchange, which is what paired comparisons of two
//! strategies stand on. The torchreid-style figures (CMC, mAP) skip the queries whose person has
//! no class in a robot's gallery and are the mean over the robots with at least one query left
//! (`robots_scored`); the strict figures count them as misses and are the mean over every robot.

use crate::parallel::Workers;
use crate::run_config::RunConfig;
use crate::world::World;
use std::collections::hash_map::Entry;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::hash::{BuildHasherDefault, Hasher};
use swarm_reid_core::eval::{self, LabelledGallery};
use swarm_reid_core::synth::SplitMix64;
use swarm_reid_core::{GallerySnapshot, ObservationId, RobotId, SimTime};

/// The ranks CMC is computed to.
pub const MAX_RANK: usize = 20;

/// A run's withheld queries, their unit rows in one row-major block: scoring ranks them from
/// it as it stands (a copy of every query's row at each scoring was 8 MB of an 8 x 50 run's
/// peak), and a curve point takes a sample of them.
#[derive(Clone, Debug, Default)]
pub struct Queries {
    dim: usize,
    rows: Vec<f32>,
    persons: Vec<i64>,
    at: Vec<SimTime>,
}

impl Queries {
    /// Withhold one more query, its embedding normalised.
    pub fn push(&mut self, embedding: &[f32], person: i64, at: SimTime) {
        if self.persons.is_empty() {
            self.dim = embedding.len();
        }
        assert_eq!(embedding.len(), self.dim, "every query has the run's dimension");
        let start = self.rows.len();
        self.rows.extend_from_slice(embedding);
        swarm_reid_core::kernels::normalize(&mut self.rows[start..]);
        self.persons.push(person);
        self.at.push(at);
    }

    pub fn len(&self) -> usize {
        self.persons.len()
    }

    pub fn is_empty(&self) -> bool {
        self.persons.is_empty()
    }

    /// The rows, `len() x dim`.
    pub fn rows(&self) -> &[f32] {
        &self.rows
    }

    /// Each query's person.
    pub fn persons(&self) -> &[i64] {
        &self.persons
    }

    /// At most about `most` of the queries withheld by `now`, evenly spaced in time (every
    /// `ceil(n / most)`-th, from the first): a curve point's query set.
    pub fn sample(&self, now: SimTime, most: usize) -> Queries {
        let seen = self.at.partition_point(|&t| t <= now);
        let stride = seen.div_ceil(most).max(1);
        let mut out = Queries { dim: self.dim, ..Queries::default() };
        for i in (0..seen).step_by(stride) {
            out.rows.extend_from_slice(&self.rows[i * self.dim..(i + 1) * self.dim]);
            out.persons.push(self.persons[i]);
            out.at.push(self.at[i]);
        }
        out
    }

    /// A fingerprint of the query set (person and time of each, in order, FNV-1a): two runs
    /// whose fingerprints agree scored the same queries, so their per-query outcomes pair.
    pub fn fingerprint(&self) -> u64 {
        fnv1a(
            self.persons
                .iter()
                .zip(&self.at)
                .flat_map(|(p, t)| p.to_le_bytes().into_iter().chain(t.0.to_le_bytes()))
                .map(u64::from),
        )
    }
}

/// How many queries a run withholds, from how many true detections.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct QueryPlan {
    /// True detections (of a person, not false positives) over the whole run.
    pub true_detections: u64,
    /// Queries to withhold: `query_fraction` of them, clamped to `[min_queries, max_queries]`,
    /// and to at most 90% of them.
    pub queries: u64,
}

impl QueryPlan {
    /// Count the run's true detections on a world of its own (a pure function of the world
    /// config, the seed and the duration).
    pub fn of(cfg: &RunConfig) -> QueryPlan {
        let mut world = World::counting(cfg.world.clone(), cfg.seed);
        let mut n = 0u64;
        for _ in 0..steps(cfg) {
            n += world.step().iter().flat_map(|f| &f.detections).filter(|d| d.person >= 0).count() as u64;
        }
        QueryPlan::from_count(cfg, n)
    }

    pub fn from_count(cfg: &RunConfig, true_detections: u64) -> QueryPlan {
        let want = (cfg.query_fraction * true_detections as f64).round() as u64;
        let k = want.clamp(cfg.min_queries as u64, cfg.max_queries.max(cfg.min_queries) as u64);
        QueryPlan { true_detections, queries: k.min(true_detections * 9 / 10) }
    }

    /// The draw: call [`QueryDraw::is_query`] once per true detection, in the world's order.
    pub fn draw(&self, seed: u64) -> QueryDraw {
        QueryDraw { left: self.true_detections, wanted: self.queries, rng: SplitMix64::new(seed ^ 0x0009_0E21) }
    }
}

/// The world steps of a run.
pub fn steps(cfg: &RunConfig) -> u64 {
    (cfg.duration_secs / cfg.world.dt_secs).round() as u64
}

/// Selection sampling (Knuth's Algorithm S): exactly `wanted` of `left` detections, uniformly.
#[derive(Clone, Debug)]
pub struct QueryDraw {
    left: u64,
    wanted: u64,
    rng: SplitMix64,
}

impl QueryDraw {
    /// Is the next true detection a query?
    pub fn is_query(&mut self) -> bool {
        let u = self.rng.next_f64();
        if self.left == 0 {
            return false;
        }
        let take = (self.left as f64) * u < self.wanted as f64;
        self.left -= 1;
        if take {
            self.wanted -= 1;
        }
        take
    }
}

/// Ground truth: the person of each stored observation.
pub type Truth = HashMap<(RobotId, ObservationId), i64>;

/// Label a snapshot, moving its embeddings out (its classes keep their members, for
/// [`swarm_id_agreement`]).
pub fn label(s: &mut GallerySnapshot, truth: &Truth) -> LabelledGallery {
    eval::label_snapshot_taking(s, |m| truth.get(&(m.origin, m.id)).copied().unwrap_or(-1))
}

/// A swarm's scores against one query set.
#[derive(Clone, Debug, PartialEq)]
pub struct SwarmScores {
    /// CMC@1..[`MAX_RANK`] and mAP, torchreid-style: means over the robots with at least one
    /// evaluated query (0 when there is none).
    pub cmc: Vec<f64>,
    pub map: f64,
    /// Robots with at least one evaluated query.
    pub robots_scored: usize,
    /// Strict CMC@1..[`MAX_RANK`] and strict mAP: skipped queries are misses; means over every
    /// robot.
    pub strict_cmc: Vec<f64>,
    pub strict_map: f64,
    /// Mean over every robot.
    pub skipped_fraction: f64,
    /// Per robot, its strict rank-1 hits: bit `q % 64` of word `q / 64` for query `q`.
    pub hits: Vec<Vec<u64>>,
    pub quality: Vec<eval::Quality>,
}

impl SwarmScores {
    /// CMC@k (1-based), torchreid-style.
    pub fn cmc_at(&self, k: usize) -> f64 {
        self.cmc.get(k.wrapping_sub(1)).copied().unwrap_or(0.0)
    }
    pub fn strict_cmc1(&self) -> f64 {
        self.strict_cmc.first().copied().unwrap_or(0.0)
    }
}

/// Score every robot's gallery against `queries`.
pub fn score(galleries: Vec<LabelledGallery>, queries: &Queries) -> SwarmScores {
    let mut gathered = Gathered::default();
    for g in galleries {
        gathered.add(g);
    }
    gathered.score(queries)
}

/// A swarm's galleries gathered for scoring, one at a time: each gallery's rows join one block
/// of the distinct samples (by their bits) as it comes, and its own copy of them is let go. The
/// robots of a swarm that exchanges hold mostly the same samples (8 robots x 50 people, 10 m:
/// 80 MB of rows, 40 MB distinct), so scoring holds about one robot's gallery beside the block,
/// not a copy of every robot's, and the product of the queries with the distinct samples is a
/// fraction of the per-robot products, which were most of a run's time.
///
/// The numbers are the bits of [`eval::evaluate`] on each gallery alone: each similarity comes
/// from the same kind of product (`matrixmultiply`, whose entry does not depend on the other
/// rows and columns), and a gallery thin enough that [`eval::evaluate`] would take the thin
/// kernel keeps its rows and is scored by it directly.
#[derive(Debug, Default)]
pub struct Gathered {
    dim: usize,
    /// The distinct rows; the first row of each fingerprint, and after each row the next of
    /// its fingerprint (`NONE`: the last). One chain through the rows, not a vector per
    /// fingerprint (an allocation per distinct row), under a hasher that only mixes the
    /// fingerprint, which is a hash already (SipHash of it and the vectors were 2-3% of an
    /// 8 x 50 run, 2026-12-21).
    rows: Vec<f32>,
    index: HashMap<u64, u32, BuildHasherDefault<Fingerprint>>,
    next: Vec<u32>,
    /// The galleries (without their rows when they are ranked from the block).
    galleries: Vec<LabelledGallery>,
    /// Per gallery, its rows' places in the block (empty for a gallery scored alone).
    maps: Vec<Vec<u32>>,
    /// Every gallery scored alone, with no block.
    solo: bool,
}

impl Gathered {
    /// Galleries that share no sample (robots that do not communicate): each is scored alone,
    /// for the same bits, without the block's copy, its fingerprints and the per-gallery
    /// gather of similarities from the block's product (15-20% of a run without
    /// communication, where every row is distinct).
    pub fn solo() -> Gathered {
        Gathered { solo: true, ..Gathered::default() }
    }

    /// Ranked from the block (else scored alone).
    fn shared(&self, samples: usize, dim: usize) -> bool {
        !self.solo && self.dim > 0 && samples > swarm_reid_core::kernels::THIN && dim == self.dim
    }

    /// The next robot's gallery.
    pub fn add(&mut self, mut g: LabelledGallery) {
        if self.galleries.is_empty() {
            self.dim = g.dim;
        }
        if !self.shared(g.len(), g.dim) {
            self.maps.push(Vec::new());
            self.galleries.push(g);
            return;
        }
        // Room for every row of this gallery at once, not the doubling of a growing vector.
        self.rows.reserve_exact(g.features.len());
        let map = g.features.chunks_exact(self.dim).map(|row| self.place(row)).collect();
        g.features = Vec::new();
        self.maps.push(map);
        self.galleries.push(g);
    }

    /// The next robot's gallery from its snapshot, labelled by `truth`: the rows of a gallery
    /// ranked from the block go into it straight from the snapshot's classes (each class's let
    /// go as it is read), never gathered into a labelled gallery's copy first, which was a
    /// robot's whole gallery more at the peak of a run's memory (the last robot's gathering).
    /// The snapshot keeps its members, not its rows.
    pub fn add_snapshot(&mut self, s: &mut GallerySnapshot, truth: &Truth) {
        if self.galleries.is_empty() {
            self.dim = s.dim;
        }
        if !self.shared(s.samples(), s.dim) {
            self.add(label(s, truth));
            return;
        }
        let g = eval::label_snapshot_rowless(s, |m| truth.get(&(m.origin, m.id)).copied().unwrap_or(-1));
        self.rows.reserve_exact(g.len() * self.dim);
        let mut map = Vec::with_capacity(g.len());
        for class in &mut s.classes {
            let rows = std::mem::take(&mut class.embeddings);
            map.extend(rows.chunks_exact(self.dim).map(|row| self.place(row)));
        }
        self.maps.push(map);
        self.galleries.push(g);
    }

    /// The block's index of `row`, copied in when no row of the same bits is there yet.
    fn place(&mut self, row: &[f32]) -> u32 {
        let dim = self.dim;
        let rows = &mut self.rows;
        // The key is a few of the row's values, not all of them: rows of different samples
        // differ in every value, so the first eight and the last tell them apart, and the bit
        // comparison below settles any collision. (Hashing all 512 values was 4% of a run.)
        let key = row.iter().take(8).chain(row.last()).map(|v| u64::from(v.to_bits()));
        let u = (rows.len() / dim) as u32;
        let same = |v: u32| {
            let v = v as usize;
            rows[v * dim..(v + 1) * dim].iter().zip(row).all(|(a, b)| a.to_bits() == b.to_bits())
        };
        match self.index.entry(fnv1a(key)) {
            Entry::Vacant(e) => {
                e.insert(u);
            }
            Entry::Occupied(e) => {
                let mut v = *e.get();
                loop {
                    if same(v) {
                        return v;
                    }
                    match self.next[v as usize] {
                        NONE => break,
                        w => v = w,
                    }
                }
                // A new row of a fingerprint that is there already: the chain's last links it.
                self.next[v as usize] = u;
            }
        }
        rows.extend_from_slice(row);
        self.next.push(NONE);
        u
    }

    /// The galleries gathered, in order (the rows of those ranked from the block are gone).
    pub fn galleries(&self) -> &[LabelledGallery] {
        &self.galleries
    }

    /// Score every gallery against `queries`.
    pub fn score(self, queries: &Queries) -> SwarmScores {
        self.score_on(queries, &Workers::one())
    }

    /// [`Self::score`], the galleries ranked side by side on `workers` (the same bits).
    pub fn score_on(mut self, queries: &Queries, workers: &Workers) -> SwarmScores {
        self.rows.shrink_to_fit();
        let nq = queries.len();
        let mut out = SwarmScores {
            cmc: vec![0.0; MAX_RANK],
            map: 0.0,
            robots_scored: 0,
            strict_cmc: vec![0.0; MAX_RANK],
            strict_map: 0.0,
            skipped_fraction: 0.0,
            hits: Vec::with_capacity(self.galleries.len()),
            quality: self.galleries.iter().map(eval::quality).collect(),
        };
        for s in self.evaluate(queries.rows(), queries.persons(), workers) {
            if s.evaluated > 0 {
                out.robots_scored += 1;
                for (m, v) in out.cmc.iter_mut().zip(&s.cmc) {
                    *m += v;
                }
                out.map += s.map;
            }
            // CMC@k over every query: the evaluated share of the queries hit by rank k.
            let covered = if nq == 0 { 0.0 } else { s.evaluated as f64 / nq as f64 };
            for (m, v) in out.strict_cmc.iter_mut().zip(&s.cmc) {
                *m += v * covered;
            }
            out.strict_map += s.strict_map;
            out.skipped_fraction += s.skipped_fraction;
            let mut bits = vec![0u64; nq.div_ceil(64)];
            for (i, o) in s.per_query.iter().enumerate() {
                if o.hit() {
                    bits[i / 64] |= 1 << (i % 64);
                }
            }
            out.hits.push(bits);
        }
        let scored = out.robots_scored.max(1) as f64;
        out.cmc.iter_mut().for_each(|v| *v /= scored);
        out.map /= scored;
        let n = self.galleries.len().max(1) as f64;
        out.strict_cmc.iter_mut().for_each(|v| *v /= n);
        out.strict_map /= n;
        out.skipped_fraction /= n;
        out
    }

    /// Every gallery against the queries (`nq x dim`, row-major), as [`eval::evaluate`] scores
    /// each.
    fn evaluate(&self, queries: &[f32], labels: &[i64], workers: &Workers) -> Vec<eval::Scores> {
        let (nq, dim) = (labels.len(), self.dim);
        let distinct = self.rows.len().checked_div(dim).unwrap_or(0);
        let mut rankers: Vec<Option<eval::Ranker<'_>>> = self
            .galleries
            .iter()
            .map(|g| self.shared(g.len(), g.dim).then(|| eval::Ranker::new(g, labels, None, MAX_RANK)))
            .collect();
        // With threads, each block's product is split by the distinct rows into two halves
        // computed side by side, into one buffer of the block's size ([left | right], each
        // row-major). Each half keeps the kernel the whole would take (both sides above
        // `THIN`), and an entry of that product does not depend on the other rows and columns,
        // so the same bits. Then the block's rankers side by side.
        let split = if workers.threads() > 1 && distinct > 2 * swarm_reid_core::kernels::THIN {
            distinct / 2
        } else {
            distinct
        };
        let rows = &self.rows;
        let mut all = Vec::new();
        for start in (0..nq).step_by(eval::BLOCK) {
            let end = (start + eval::BLOCK).min(nq);
            if distinct == 0 {
                break;
            }
            let n = end - start;
            let block = &queries[start * dim..end * dim];
            all.clear();
            all.resize(n * distinct, 0.0);
            let (left, right) = all.split_at_mut(n * split);
            workers.join(
                || swarm_reid_core::kernels::gemm_nt(block, &rows[..split * dim], dim, left),
                || swarm_reid_core::kernels::gemm_nt(block, &rows[split * dim..], dim, right),
            );
            let (left, right) = all.split_at(n * split);
            let rest = distinct - split;
            let mut work: Vec<(&mut eval::Ranker<'_>, &Vec<u32>)> =
                rankers.iter_mut().zip(&self.maps).filter_map(|(r, m)| Some((r.as_mut()?, m))).collect();
            workers.each_with(&mut work, Vec::new, |own: &mut Vec<f32>, (ranker, map)| {
                // One query's similarities to this gallery at a time, gathered from the
                // block's (`get`, not indexing: a gather with no panic in it, which the
                // compiler vectorises) and ranked while they are in cache: the whole block's
                // gathered at once was 7.7 MB a gallery at 8 x 50, written out and read back.
                own.clear();
                own.resize(map.len(), 0.0);
                for q in 0..n {
                    let l = left.get(q * split..(q + 1) * split).unwrap_or(&[]);
                    let r = right.get(q * rest..(q + 1) * rest).unwrap_or(&[]);
                    swarm_reid_core::kernels::wide(|| {
                        if rest == 0 {
                            for (d, &u) in own.iter_mut().zip(map.iter()) {
                                *d = l.get(u as usize).copied().unwrap_or(0.0);
                            }
                        } else {
                            for (d, &u) in own.iter_mut().zip(map.iter()) {
                                let u = u as usize;
                                *d = if u < split { l.get(u) } else { r.get(u - split) }.copied().unwrap_or(0.0);
                            }
                        }
                    });
                    ranker.query(start + q, own);
                }
            });
        }
        let mut work: Vec<(&LabelledGallery, Option<eval::Ranker<'_>>)> = self.galleries.iter().zip(rankers).collect();
        workers.each(&mut work, |_, (g, ranker)| match ranker.take() {
            Some(r) => r.finish(),
            None if g.is_empty() => eval::Scores::all_skipped(nq, MAX_RANK),
            None => eval::evaluate(g, queries, labels, None, MAX_RANK),
        })
    }
}

/// The end of a chain of rows in [`Gathered`]'s index.
const NONE: u32 = u32::MAX;

/// The hasher of [`Gathered`]'s index, whose keys are FNV-1a fingerprints already: it only
/// spreads their bits (the finaliser of MurmurHash3), so every bit counts in the table's
/// buckets and tags.
#[derive(Default)]
struct Fingerprint(u64);

impl Hasher for Fingerprint {
    fn finish(&self) -> u64 {
        let mut h = self.0;
        h ^= h >> 33;
        h = h.wrapping_mul(0xff51_afd7_ed55_8ccd);
        h ^= h >> 33;
        h = h.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
        h ^ (h >> 33)
    }

    fn write(&mut self, bytes: &[u8]) {
        // (Only `write_u64` is used; any other key is folded in as FNV-1a would.)
        self.0 = fnv1a(std::iter::once(self.0).chain(bytes.iter().map(|&b| u64::from(b))));
    }

    fn write_u64(&mut self, v: u64) {
        self.0 = v;
    }
}

/// FNV-1a over a sequence of values (bytes, or whole words).
fn fnv1a(values: impl Iterator<Item = u64>) -> u64 {
    values.fold(0xcbf2_9ce4_8422_2325, |h, v| (h ^ v).wrapping_mul(0x0000_0100_0000_01B3))
}

/// How often the swarm ids the robots hand out are the person's own: for each person, the
/// swarm id most of the swarm's published accepted decisions on that person carry (ties: the
/// smaller id) is its majority id; a decision is correct when it carries it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct IdCorrectness {
    /// Published accepted decisions on true detections, per robot, and how many were correct.
    pub decisions: Vec<u64>,
    pub correct: Vec<u64>,
}

impl IdCorrectness {
    /// Over the whole swarm (`None` without a decision).
    pub fn fraction(&self) -> Option<f64> {
        let n: u64 = self.decisions.iter().sum();
        (n > 0).then(|| self.correct.iter().sum::<u64>() as f64 / n as f64)
    }

    /// Per robot (`None` for a robot without a decision).
    pub fn by_robot(&self) -> Vec<Option<f64>> {
        self.decisions.iter().zip(&self.correct).map(|(&n, &c)| (n > 0).then(|| c as f64 / n as f64)).collect()
    }
}

/// [`IdCorrectness`] of the decisions `ids` of `robots` robots; decisions on false positives
/// (no person) are left out.
pub fn id_correctness(ids: &[crate::fleet::Identified], truth: &Truth, robots: usize) -> IdCorrectness {
    let person_of = |i: &crate::fleet::Identified| {
        truth.get(&(RobotId(i.robot), ObservationId(i.observation))).copied().filter(|&p| p >= 0)
    };
    let mut votes: BTreeMap<i64, BTreeMap<swarm_reid_core::ClassKey, u64>> = BTreeMap::new();
    for i in ids {
        if let Some(p) = person_of(i) {
            *votes.entry(p).or_default().entry(i.swarm_id).or_default() += 1;
        }
    }
    // max_by_key keeps the last maximum: iterate keys in reverse so ties go to the smaller id.
    let majority: BTreeMap<i64, swarm_reid_core::ClassKey> = votes
        .into_iter()
        .filter_map(|(p, v)| v.into_iter().rev().max_by_key(|&(_, n)| n).map(|(k, _)| (p, k)))
        .collect();
    let mut out = IdCorrectness { decisions: vec![0; robots], correct: vec![0; robots] };
    for i in ids {
        let (Some(p), Some(slot)) = (person_of(i), out.decisions.get_mut(i.robot as usize)) else { continue };
        *slot += 1;
        if majority.get(&p) == Some(&i.swarm_id) {
            out.correct[i.robot as usize] += 1;
        }
    }
    out
}

/// Swarm-id agreement (see [`crate::report::RunReport::swarm_id_agreement`]).
pub fn swarm_id_agreement(snapshots: &[GallerySnapshot], galleries: &[LabelledGallery]) -> Option<f64> {
    // person -> robot -> swarm ids of that robot's classes labelled with the person
    let mut by_person: BTreeMap<i64, BTreeMap<usize, BTreeSet<swarm_reid_core::ClassKey>>> = BTreeMap::new();
    for (r, (s, g)) in snapshots.iter().zip(galleries).enumerate() {
        let mut offset = 0;
        for class in &s.classes {
            if let Some(&label) = g.labels.get(offset)
                && label >= 0
            {
                by_person.entry(label).or_default().entry(r).or_default().insert(class.swarm_id);
            }
            offset += class.members.len();
        }
    }
    let (mut pairs, mut agree) = (0u64, 0u64);
    for robots in by_person.values() {
        let sets: Vec<&BTreeSet<_>> = robots.values().collect();
        for i in 0..sets.len() {
            for j in i + 1..sets.len() {
                pairs += 1;
                if !sets[i].is_disjoint(sets[j]) {
                    agree += 1;
                }
            }
        }
    }
    (pairs > 0).then(|| agree as f64 / pairs as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn published_swarm_ids_are_scored_against_each_persons_majority_id() {
        use crate::fleet::Identified;
        use swarm_reid_core::ClassKey;
        let k = |o: u32, c: u32| ClassKey { origin: RobotId(o), counter: c };
        // Observations 1-4 of person 7 (robots 0 and 1), 5-6 of person 8, 9 a false positive.
        let truth: Truth = [(0, 1, 7), (0, 2, 7), (1, 3, 7), (1, 4, 7), (0, 5, 8), (1, 6, 8), (1, 9, -1)]
            .into_iter()
            .map(|(r, o, p)| ((RobotId(r), ObservationId(o)), p))
            .collect();
        let id = |robot: u32, observation: u64, swarm_id: ClassKey| Identified { robot, observation, swarm_id };
        let ids = [
            id(0, 1, k(0, 0)),
            id(0, 2, k(0, 0)),
            id(1, 3, k(0, 0)),
            id(1, 4, k(1, 0)), // the minority id of person 7
            id(0, 5, k(1, 1)), // person 8: a tie, the smaller id wins
            id(1, 6, k(0, 3)),
            id(1, 9, k(0, 0)),  // no person: not scored
            id(1, 99, k(0, 0)), // not a true detection: not scored
        ];
        let c = id_correctness(&ids, &truth, 3);
        assert_eq!(c.decisions, [3, 3, 0]);
        assert_eq!(c.correct, [2, 2, 0]);
        assert_eq!(c.fraction(), Some(4.0 / 6.0));
        assert_eq!(c.by_robot(), [Some(2.0 / 3.0), Some(2.0 / 3.0), None]);
        assert_eq!(id_correctness(&[], &truth, 2).fraction(), None);
    }

    fn gallery(rows: &[([f32; 2], i64)]) -> LabelledGallery {
        LabelledGallery {
            dim: 2,
            features: rows.iter().flat_map(|(f, _)| *f).collect(),
            labels: rows.iter().map(|r| r.1).collect(),
            truths: rows.iter().map(|r| r.1).collect(),
            class_of: rows.iter().map(|r| r.1 as usize).collect(),
            n_classes: 2,
            cams: None,
        }
    }

    fn queries(rows: &[([f32; 2], i64)]) -> Queries {
        let mut q = Queries::default();
        for (e, person) in rows {
            q.push(e, *person, SimTime(0));
        }
        q
    }

    /// A robot with nothing to score counts in the strict means (as misses) and is left out
    /// of the torchreid-style ones, in every figure alike.
    #[test]
    fn a_robot_without_evaluable_queries_is_left_out_of_cmc_and_map_and_a_miss_in_strict() {
        let covers = gallery(&[([1.0, 0.0], 1), ([0.0, 1.0], 2)]);
        let empty = gallery(&[]);
        let other_people = gallery(&[([1.0, 0.0], 7)]);
        let refs = queries(&[([1.0, 0.0], 1), ([0.0, 1.0], 2)]);
        let s = score(vec![covers.clone(), empty, other_people], &refs);
        assert_eq!(s.robots_scored, 1);
        assert_eq!((s.cmc_at(1), s.map), (1.0, 1.0), "the mean over the one robot that scored");
        assert!((s.strict_cmc1() - 1.0 / 3.0).abs() < 1e-12 && (s.strict_map - 1.0 / 3.0).abs() < 1e-12);
        assert!((s.skipped_fraction - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(s.hits, vec![vec![0b11], vec![0], vec![0]]);
        // Strict CMC@k is CMC@k times the share evaluated, per robot.
        assert!((s.strict_cmc[19] - 1.0 / 3.0).abs() < 1e-12);
        let nobody = score(vec![gallery(&[])], &refs);
        assert_eq!((nobody.robots_scored, nobody.cmc_at(1), nobody.strict_cmc1()), (0, 0.0, 0.0));
        assert_eq!(score(vec![covers], &refs).cmc_at(1), 1.0);
    }

    /// Galleries that share rows, in other orders: scored through the distinct rows, every
    /// figure and every query's outcome is the same bits as scoring each gallery alone.
    #[test]
    fn scoring_shared_samples_once_gives_the_same_bits_as_each_gallery_alone() {
        let dim = 64;
        let mut rng = SplitMix64::new(3);
        let unit = |rng: &mut SplitMix64| {
            let mut v: Vec<f32> = (0..dim).map(|_| rng.next_f64() as f32 - 0.5).collect();
            swarm_reid_core::kernels::normalize(&mut v);
            v
        };
        let mut pool: Vec<(Vec<f32>, i64)> = (0..400).map(|i| (unit(&mut rng), (i % 23) as i64)).collect();
        // Three rows that share row 5's fingerprint (its first eight values and its last) and
        // differ from it and each other in between: one chain of four in the index.
        for k in 1..=3 {
            let mut v = pool[5].0.clone();
            v[20] += 0.01 * k as f32;
            pool.push((v, 7));
        }
        let make = |picks: &mut dyn Iterator<Item = usize>| {
            let rows: Vec<&(Vec<f32>, i64)> = picks.map(|i| &pool[i]).collect();
            LabelledGallery {
                dim,
                features: rows.iter().flat_map(|r| r.0.iter().copied()).collect(),
                labels: rows.iter().map(|r| r.1).collect(),
                truths: rows.iter().map(|r| r.1).collect(),
                class_of: rows.iter().map(|r| r.1 as usize).collect(),
                n_classes: 23,
                cams: None,
            }
        };
        let galleries = vec![
            make(&mut (0..300).chain(400..403)),
            make(&mut (100..400).rev().chain([402, 5, 401])),
            make(&mut (0..400).step_by(3)),
            make(&mut (0..50)), // thin: scored alone
            make(&mut (0..0)),
        ];
        let queries: Vec<f32> = (0..300).flat_map(|_| unit(&mut rng)).collect();
        let labels: Vec<i64> = (0..300).map(|i| (i % 29) as i64).collect();
        let mut gathered = Gathered::default();
        for g in galleries.clone() {
            gathered.add(g);
        }
        // One copy of each distinct row; a gallery ranked from the block lets its own go, a
        // thin one keeps it.
        assert_eq!(gathered.rows.len(), 403 * dim);
        // Row 5 and the three that share its fingerprint: four places, each found again.
        let (first, second) = (&gathered.maps[0], &gathered.maps[1]);
        assert_eq!(&first[300..], &[300, 301, 302]);
        assert_eq!(first[5], 5);
        assert_eq!(&second[300..], &[302, 5, 301]);
        assert!(gathered.galleries()[0].features.is_empty() && gathered.galleries()[2].features.is_empty());
        assert_eq!(gathered.galleries()[3].features.len(), 50 * dim);
        let together = gathered.evaluate(&queries, &labels, &Workers::one());
        // On threads (three blocks: two products side by side, then one; the rankers side by
        // side): the same bits.
        assert_eq!(gathered.evaluate(&queries, &labels, &Workers::new(3)), together);
        for (g, t) in galleries.iter().zip(&together) {
            let alone = if g.is_empty() {
                eval::Scores::all_skipped(labels.len(), MAX_RANK)
            } else {
                eval::evaluate(g, &queries, &labels, None, MAX_RANK)
            };
            assert_eq!(&alone, t);
        }
        assert!(together[0].evaluated > 100 && together[0].per_query.iter().any(|o| o.hit()));
        // Scored alone, without the block: the same scores, and no row copied.
        let mut solo = Gathered::solo();
        for g in galleries.clone() {
            solo.add(g);
        }
        assert!(solo.rows.is_empty() && solo.galleries()[0].features.len() == 303 * dim);
        assert_eq!(solo.evaluate(&queries, &labels, &Workers::one()), together);
        assert_eq!(solo.evaluate(&queries, &labels, &Workers::new(2)), together);
    }

    /// Gathered from snapshots (each class's rows straight into the block) is the same as from
    /// the labelled galleries: the same block, the same maps, the same scores; the snapshots
    /// keep their members and let their rows go.
    #[test]
    fn gathering_from_snapshots_is_gathering_their_labelled_galleries() {
        use swarm_reid_core::engine::SnapshotClass;
        use swarm_reid_core::{ClassKey, SampleMeta};
        let dim = 32;
        let mut rng = SplitMix64::new(9);
        let mut truth = Truth::new();
        let mut pool = Vec::new();
        for i in 0..260u64 {
            let mut v: Vec<f32> = (0..dim).map(|_| rng.next_f64() as f32 - 0.5).collect();
            swarm_reid_core::kernels::normalize(&mut v);
            let meta = SampleMeta {
                id: ObservationId(i),
                origin: RobotId((i % 2) as u32),
                joints_visible: 17,
                observed_at: SimTime(i),
                track: None,
            };
            truth.insert((meta.origin, meta.id), (i % 7) as i64);
            pool.push((meta, v));
        }
        let snapshot = |robot: u32, picks: &[std::ops::Range<usize>]| GallerySnapshot {
            robot: RobotId(robot),
            dim,
            classes: picks
                .iter()
                .enumerate()
                .map(|(c, r)| SnapshotClass {
                    key: ClassKey { origin: RobotId(robot), counter: c as u32 },
                    swarm_id: ClassKey { origin: RobotId(robot), counter: c as u32 },
                    members: pool[r.clone()].iter().map(|p| p.0).collect(),
                    embeddings: pool[r.clone()].iter().flat_map(|p| p.1.iter().copied()).collect(),
                })
                .collect(),
            pending: 0,
        };
        let snaps = [snapshot(0, &[0..90, 90..200]), snapshot(1, &[150..260, 0..40]), snapshot(2, &[5..20, 20..30])];
        let (mut from_snaps, mut from_labelled) = (Gathered::default(), Gathered::default());
        for s in &snaps {
            let mut a = s.clone();
            from_snaps.add_snapshot(&mut a, &truth);
            assert!(a.classes.iter().all(|c| c.embeddings.is_empty()) && a.samples() == s.samples());
            from_labelled.add(label(&mut s.clone(), &truth));
        }
        assert_eq!(from_snaps.rows, from_labelled.rows);
        assert_eq!(from_snaps.maps, from_labelled.maps);
        assert_eq!(from_snaps.rows.len(), 260 * dim, "every distinct row once");
        let mut q = Queries::default();
        for (i, p) in pool.iter().enumerate().step_by(3) {
            q.push(&p.1, (i % 7) as i64, SimTime(0));
        }
        let (a, b) = (from_snaps.score(&q), from_labelled.score(&q));
        assert_eq!((a.cmc, a.map, a.hits, a.quality), (b.cmc, b.map, b.hits, b.quality));
        assert!(a.map > 0.0);
    }

    /// A curve point's queries: those withheld by then, every `ceil(n / most)`-th; the
    /// fingerprint tells query sets apart by person and time.
    #[test]
    fn a_sample_takes_every_stride_th_query_withheld_by_then() {
        let mut q = Queries::default();
        for i in 0..10u64 {
            q.push(&[3.0, 4.0], i as i64, SimTime(i * 100));
        }
        assert_eq!(&q.rows()[..2], &[0.6, 0.8], "stored normalised");
        let s = q.sample(SimTime(650), 3);
        assert_eq!(s.persons(), &[0, 3, 6], "7 seen, every 3rd");
        assert_eq!(s.rows().len(), 6);
        assert_eq!(q.sample(SimTime(10_000), 100).persons().len(), 10);
        assert!(q.sample(SimTime(0), 5).persons() == [0]);
        assert_eq!(q.fingerprint(), q.sample(SimTime(10_000), 10).fingerprint());
        assert_ne!(q.fingerprint(), s.fingerprint());
    }

    #[test]
    fn the_draw_takes_exactly_the_planned_queries() {
        for (n, k) in [(0, 0), (10, 0), (10, 10), (1000, 137)] {
            let mut d = QueryPlan { true_detections: n, queries: k }.draw(5);
            let taken = (0..n + 5).filter(|_| d.is_query()).count() as u64;
            assert_eq!(taken, k, "{k} of {n}");
        }
    }
}
