//! The Swarm-ReID open-world gallery of one robot (paper Section III-B), one file per stage:
//! - [`init`]: initialisation with candidate classes;
//! - [`classify`]: the softmax over the weighted centroids and the ratio test;
//! - [`unknown`]: the unknown data manager (the buffer, DBSCAN, the Eq. 5 placement);
//! - [`optimise`]: the diversity gate and the memory budget, with [`eviction`]'s rule;
//! - [`merge`]: the offers robots exchange and the merge of a peer's offer (paper III-C).
//!
//! [`SwarmReidGallery::observe`] below routes a sample through them, so the pipeline reads in
//! one place. Storage ([`class`]): every class keeps its members as one contiguous block; the
//! gallery keeps all centroids as one `N x D` block, so classification is one pass of dot
//! products over contiguous memory. The project's notes on the algorithm and the reference
//! implementation it follows are `docs/algorithm.md`.

mod class;
mod classify;
mod eviction;
mod held;
mod init;
mod merge;
mod optimise;
mod state;
pub mod trace;
mod unknown;

use crate::config::{ExchangeConfig, GalleryConfig};
use crate::engine::{ClassView, Decision, Engine, GallerySnapshot, GalleryState, RestoreError, Stats};
use crate::ids::{ClassKey, ObservationId, RobotId, SimTime};
use crate::offer::{BoundedMap, BoundedSet, MergeReport, Offer, OfferRequest};
use crate::sample::{Observation, Sample, SampleMeta};
use class::Class;
use classify::Verdict;
use init::Candidate;
use std::collections::HashMap;
use trace::{Filter, RowOutcome, RowTrace, Stage, Trace};
use unknown::UnknownBuffer;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Init,
    General,
}

/// Where a new cluster (local or remote) goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Placement {
    /// A new class with a fresh own key.
    New,
    /// A new class with this key (a candidate's reserved counter).
    NewKey(ClassKey),
    Into(usize),
}

/// The trace being recorded, and the row of the `observe` call in progress.
#[derive(Clone, Debug)]
struct Tracer {
    trace: Trace,
    row: RowTrace,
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
    next_candidate: u64,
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
    /// The last publication stamp (classes, headers and members of offers; see [`merge`]).
    next_pub: u64,
    stats: Stats,
    /// Reused across calls: member dot products, centroid similarities.
    scratch: Vec<f32>,
    sims: Vec<f32>,
    evict: eviction::EvictionScratch,
    /// What each peer is known to hold of our own samples (named in offers, not sent).
    held: held::PeerHeld,
    trace: Option<Box<Tracer>>,
}

impl SwarmReidGallery {
    /// A new, empty gallery. Both configs must have passed `validate()`.
    pub fn new(robot: RobotId, dim: usize, cfg: GalleryConfig, xcfg: ExchangeConfig) -> SwarmReidGallery {
        let unknowns = UnknownBuffer::new(dim, cfg.dbscan_eps, cfg.pending_capacity());
        SwarmReidGallery {
            aliases: BoundedMap::new(xcfg.max_aliases),
            seen: BoundedSet::new(xcfg.max_seen),
            held: held::PeerHeld::new(xcfg.max_seen),
            cfg,
            xcfg,
            robot,
            dim,
            phase: Phase::Init,
            first_seen: None,
            candidates: Vec::new(),
            candidate_samples: 0,
            next_candidate: 0,
            classes: Vec::new(),
            centroids: Vec::new(),
            by_key: HashMap::new(),
            unknowns,
            since_cluster: 0,
            next_seq: 0,
            next_counter: 0,
            next_version: 0,
            next_pub: 0,
            stats: Stats::default(),
            scratch: Vec::new(),
            sims: Vec::new(),
            evict: eviction::EvictionScratch::default(),
            trace: None,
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

    /// Initialisation's progress: candidates with `min_class_size` members, and how many are
    /// needed (`None` once initialised).
    pub fn init_progress(&self) -> Option<(usize, usize)> {
        (self.phase == Phase::Init).then(|| {
            let full = self.candidates.iter().filter(|c| c.class.len() >= self.cfg.min_class_size).count();
            (full, self.cfg.min_classes)
        })
    }

    /// Class keys with their swarm ids and sizes, sorted by key.
    pub fn class_summaries(&self) -> Vec<(ClassKey, ClassKey, usize)> {
        let mut v: Vec<_> = self.classes.iter().map(|c| (c.key, c.swarm_id, c.len())).collect();
        v.sort();
        v
    }

    /// Start recording a [`Trace`] of every decision (for the differential oracle).
    pub fn trace_on(&mut self) {
        self.trace =
            Some(Box::new(Tracer { trace: Trace::default(), row: RowTrace::new(ObservationId(0), Stage::Init) }));
    }

    /// The trace recorded so far (empty if tracing is off); tracing goes on.
    pub fn take_trace(&mut self) -> Trace {
        self.trace.as_mut().map(|t| std::mem::take(&mut t.trace)).unwrap_or_default()
    }

    /// The classes in gallery order with their members in insertion order (the reference's
    /// list orders), and the unknown buffer oldest first.
    pub fn ordered_contents(&self) -> (Vec<(ClassKey, Vec<SampleMeta>)>, Vec<SampleMeta>) {
        let classes =
            self.classes.iter().map(|c| (c.key, c.in_order().iter().map(|&m| c.metas()[m]).collect())).collect();
        (classes, self.unknowns.iter().map(|e| *e.1).collect())
    }

    /// Route one valid sample through the stages.
    fn route(&mut self, now: SimTime, sample: Sample) -> Decision {
        let joints = sample.meta.joints_visible;
        let good = self.cfg.good_joints(joints);
        if let Some(t) = self.trace.as_mut() {
            t.row.joint_fraction = self.cfg.joint_fraction(joints);
        }
        if joints == 0 {
            // The reference's initial stage has one gate (`check_person`) for every row with
            // too few joints; its incremental stage first drops rows with none.
            let filter = if self.phase == Phase::Init { Filter::TooFewJoints } else { Filter::NoPerson };
            self.note_outcome(RowOutcome::Filtered(filter));
            return Decision::Filtered;
        }
        match self.phase {
            Phase::Init => {
                self.first_seen.get_or_insert(now);
                let d = if good {
                    self.add_candidate(sample);
                    Decision::Candidate
                } else {
                    self.note_outcome(RowOutcome::Filtered(Filter::TooFewJoints));
                    Decision::CandidateRefused
                };
                self.maybe_finish_init(now);
                d
            }
            Phase::General => match self.classify(sample.embedding(), now) {
                Verdict::Accept(i, confidence) => {
                    let stored = self.insert_accepted(i, sample);
                    let (class, swarm_id) = (self.classes[i].key, self.classes[i].swarm_id);
                    self.note_outcome(RowOutcome::Accepted { class });
                    Decision::Accepted { class, swarm_id, confidence, stored }
                }
                Verdict::Unknown if good => {
                    let id = sample.meta.id;
                    let (x, meta) = sample.into_parts();
                    self.note_outcome(RowOutcome::Unknown);
                    self.buffer_unknown(&x, &[meta]);
                    self.maybe_cluster(id);
                    Decision::Unknown { buffered: true }
                }
                Verdict::Unknown => {
                    self.note_outcome(RowOutcome::Filtered(Filter::TooFewJoints));
                    Decision::Unknown { buffered: false }
                }
            },
        }
    }

    /// The next arrival stamp (unknowns' sequence numbers and members' insertion order).
    fn bump_seq(&mut self) -> u64 {
        self.next_seq += 1;
        self.next_seq
    }

    fn note_outcome(&mut self, outcome: RowOutcome) {
        if let Some(t) = self.trace.as_mut() {
            t.row.outcome = outcome;
        }
    }

    // ----- class storage shared by the stages -------------------------------------------

    /// Re-copy class i's centroid into the centroid block and give it a new version stamp.
    fn refresh_row(&mut self, i: usize) {
        self.next_version += 1;
        self.classes[i].version = self.next_version;
        let d = self.dim;
        self.centroids[i * d..(i + 1) * d].copy_from_slice(self.classes[i].centroid());
    }

    fn new_class(&mut self, key: ClassKey, swarm_id: ClassKey) -> usize {
        self.adopt_class(Class::new(key, swarm_id, self.dim, self.cfg.optimize, self.cfg.class_bound()))
    }

    /// Append a class to the gallery (a new one, or a promoted candidate).
    fn adopt_class(&mut self, class: Class) -> usize {
        let i = self.classes.len();
        self.by_key.insert(class.key, i);
        self.classes.push(class);
        self.centroids.resize(self.centroids.len() + self.dim, 0.0);
        self.refresh_row(i);
        i
    }

    /// Put a cluster's samples into a new class or into an existing one; then bound the class.
    /// Returns the class index.
    fn absorb_cluster(&mut self, place: Placement, data: &[f32], metas: &[SampleMeta]) -> usize {
        let i = match place {
            Placement::Into(k) => {
                self.stats.clusters_merged += 1;
                k
            }
            Placement::New | Placement::NewKey(_) => {
                let key = match place {
                    Placement::NewKey(key) => key,
                    _ => {
                        self.next_counter += 1;
                        ClassKey { origin: self.robot, counter: self.next_counter - 1 }
                    }
                };
                self.stats.classes_created += 1;
                self.new_class(key, key)
            }
        };
        self.extend_class(i, data, metas, None, matches!(place, Placement::Into(_)));
        i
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
        let stage = if self.phase == Phase::Init { Stage::Init } else { Stage::Incremental };
        if let Some(t) = self.trace.as_mut() {
            t.row = RowTrace::new(obs.meta.id, stage);
        }
        let decision = match Sample::from_observation(obs, self.dim, self.cfg.joints_total) {
            Err(e) => Decision::Rejected(e.reason()),
            Ok(s) => self.route(now, s),
        };
        self.stats.count(&decision);
        if let Some(t) = self.trace.as_mut() {
            let row = t.row.clone();
            t.trace.rows.push(row);
        }
        decision
    }

    fn offer(&mut self, now: SimTime, req: &OfferRequest) -> Offer {
        self.build_offer(now, req)
    }

    fn tier_heads(&self) -> [u64; 4] {
        self.heads()
    }

    fn merge(&mut self, _now: SimTime, offer: &Offer) -> MergeReport {
        self.merge_offer(offer)
    }

    fn snapshot(&self) -> GallerySnapshot {
        self.snapshot_now()
    }

    fn export(&self) -> GalleryState {
        let (pending, next_counter) = self.pending_and_counter();
        GalleryState {
            snapshot: self.snapshot(),
            pending,
            next_counter,
            aliases: self.aliases(),
            masses: Vec::new(),
            seen: self.seen(),
        }
    }

    fn class_views(&self) -> Vec<ClassView<'_>> {
        self.views()
    }

    fn pending_and_counter(&self) -> (Vec<Observation>, u32) {
        self.pending_now()
    }

    fn aliases(&self) -> Vec<crate::engine::Alias> {
        self.aliases_now()
    }

    fn seen(&self) -> Vec<(RobotId, ObservationId)> {
        self.seen.iter().copied().collect()
    }

    fn restore(&mut self, now: SimTime, state: &GalleryState) -> Result<(), RestoreError> {
        self.restore_from(now, state)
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
