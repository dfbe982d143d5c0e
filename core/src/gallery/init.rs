//! Stage 1, initialisation (paper III-B): candidate classes grow from samples whose nearest
//! candidate member is within `eps_init`; once `min_classes` candidates have `min_class_size`
//! members (or, under the default profile, after the time-out with at least one), they become
//! the gallery's first classes and the other candidates' samples seed the unknown buffer
//! without counting toward its clustering schedule.
//!
//! As in the reference, a candidate that already has `min_class_size` members runs each new
//! sample through the optimisation's diversity test and memory budget at once, with itself as
//! the only class: the entropy term and the diversity term's weight (`ln 1`) vanish, so an
//! eviction removes its oldest member. A candidate gets its class counter when it first
//! reaches `min_class_size` members (the reference's class ids).

use super::class::Class;
use super::trace::{InitTrace, RowOutcome, Selection};
use super::{Phase, Placement, SwarmReidGallery};
use crate::ids::{ClassKey, SimTime};
use crate::kernels;
use crate::sample::{Sample, SampleMeta};

/// A candidate class of the initialisation stage.
#[derive(Clone, Debug)]
pub(super) struct Candidate {
    pub class: Class,
    /// Creation order (the reference's candidate list position).
    pub serial: u64,
    /// The class counter it was given on reaching `min_class_size` members.
    pub counter: Option<u32>,
    /// For exact pruning of the nearest-member search: the cosine of `radius + reach`, where
    /// `radius` is the angle from the centroid to the farthest member (a ball that bounds every
    /// member) and `reach` the search's angle ([`search_reach`]), or -infinity from pi on. A
    /// sample whose similarity to the centroid is below it lies farther than `reach` from
    /// every member (angular distance is a metric). Angles compared in cosines: one `cos` per
    /// refresh instead of one `acos` per sample and candidate.
    pub prune_below: f64,
}

/// The nearest-member search's angle: `acos(1 - eps_init)`, and 1e-3 rad for the rounding of
/// the dots and the angles (far above it).
fn search_reach(eps_init: f32) -> f64 {
    f64::from(1.0 - eps_init).clamp(-1.0, 1.0).acos() + 1e-3
}

impl Candidate {
    fn refresh_radius(&mut self, eps_init: f32) {
        let mut dots = Vec::new();
        self.class.member_dots(self.class.centroid(), &mut dots);
        let lowest = dots.iter().copied().fold(1.0f32, f32::min);
        let angle = f64::from(lowest).clamp(-1.0, 1.0).acos() + search_reach(eps_init);
        self.prune_below = if angle < std::f64::consts::PI { angle.cos() } else { f64::NEG_INFINITY };
    }
}

impl SwarmReidGallery {
    /// A sample that passed the person filter during initialisation.
    pub(super) fn add_candidate(&mut self, sample: Sample) {
        let x = sample.embedding();
        let mut best: Option<(usize, f32)> = None;
        // Angular distance is a metric: a candidate whose bounding ball lies farther than
        // acos(1 - eps_init) from x has no member within eps_init, so it cannot be chosen
        // (`Candidate::prune_below`).
        // The best candidate's member dots, kept for its push below.
        let mut best_dots = Vec::new();
        for (c, cand) in self.candidates.iter().enumerate() {
            if f64::from(kernels::dot(cand.class.centroid(), x)) < cand.prune_below {
                continue;
            }
            cand.class.member_dots(x, &mut self.scratch);
            let near = self.scratch.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            if best.is_none_or(|(_, b)| near > b) {
                best = Some((c, near));
                std::mem::swap(&mut self.scratch, &mut best_dots);
            }
        }
        if cfg!(debug_assertions) {
            // The pruning is exact: the brute-force search picks the same candidate.
            let mut brute: Option<(usize, f32)> = None;
            for (c, cand) in self.candidates.iter().enumerate() {
                let near = (0..cand.class.len())
                    .map(|m| kernels::dot(cand.class.member(m), x))
                    .fold(f32::NEG_INFINITY, f32::max);
                if brute.is_none_or(|(_, b)| near > b) {
                    brute = Some((c, near));
                }
            }
            let within = |b: Option<(usize, f32)>| b.filter(|&(_, sim)| 1.0 - sim <= self.cfg.eps_init).map(|(c, _)| c);
            debug_assert_eq!(within(best), within(brute));
        }
        let w = self.cfg.joint_fraction(sample.meta.joints_visible);
        let (x, meta) = sample.into_parts();
        let target = match best {
            Some((c, sim)) if 1.0 - sim <= self.cfg.eps_init => c,
            _ => {
                let serial = self.next_candidate;
                self.next_candidate += 1;
                let unset = ClassKey { origin: self.robot, counter: u32::MAX };
                let mut class = Class::new(unset, unset, self.dim, self.cfg.optimize, self.cfg.class_bound());
                class.push(&x, meta, w, None, self.bump_seq());
                let mut cand = Candidate { class, serial, counter: None, prune_below: 0.0 };
                cand.refresh_radius(self.cfg.eps_init);
                self.candidates.push(cand);
                self.candidate_samples += 1;
                self.note_candidate(self.candidates.len() - 1, false, Selection::NewCandidate);
                self.bound_candidates();
                return;
            }
        };
        let dots = best_dots;
        let min_size = self.cfg.min_class_size;
        let len = self.candidates[target].class.len();
        let (selection, became) = if len < min_size {
            let stamp = self.bump_seq();
            self.candidates[target].class.push(&x, meta, w, Some(&dots), stamp);
            self.candidate_samples += 1;
            let became = len + 1 == min_size && self.candidates[target].counter.is_none();
            if became {
                self.candidates[target].counter = Some(self.next_counter);
                self.next_counter += 1;
            }
            (Selection::Appended, became)
        } else {
            (self.select_into_candidate(target, &x, meta, w, &dots), false)
        };
        self.candidates[target].refresh_radius(self.cfg.eps_init);
        self.note_candidate(target, became, selection);
        self.bound_candidates();
    }

    /// The selection step for a full candidate, with itself as the only class.
    fn select_into_candidate(&mut self, c: usize, x: &[f32], meta: SampleMeta, w: f32, dots: &[f32]) -> Selection {
        let budget = if self.cfg.optimize { self.cfg.memory_per_class } else { self.cfg.max_members_unoptimized };
        let stamp = self.bump_seq();
        let class = &mut self.candidates[c].class;
        if self.cfg.optimize {
            let query_div = 1.0 - dots.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let class_div = class.diversity();
            if let Some(t) = self.trace.as_mut() {
                t.row.query_diversity = Some(query_div);
                t.row.class_diversity = class_div;
            }
            if class_div.is_some_and(|cd| query_div <= cd) {
                return Selection::RejectedDiversity;
            }
        }
        class.push(x, meta, w, Some(dots), stamp);
        self.candidate_samples += 1;
        if class.len() <= budget {
            return Selection::Stored;
        }
        let oldest = class.oldest();
        let gone = class.remove(oldest);
        self.candidate_samples -= 1;
        self.stats.evictions += 1;
        if gone.id == meta.id && gone.origin == meta.origin {
            Selection::RejectedBudget
        } else {
            Selection::StoredEvicted(gone.id)
        }
    }

    fn note_candidate(&mut self, c: usize, became_class: bool, selection: Selection) {
        if let Some(t) = self.trace.as_mut() {
            let cand = &self.candidates[c];
            t.row.outcome = RowOutcome::Candidate { candidate: cand.serial, class: cand.counter, became_class };
            t.row.selection = Some(selection);
        }
    }

    /// Under the default profile the candidates are bounded like the unknown buffer: drop the
    /// oldest candidate sample.
    fn bound_candidates(&mut self) {
        let Some(cap) = self.cfg.pending_capacity() else { return };
        while self.candidate_samples > cap {
            let Some(c) = (0..self.candidates.len())
                .min_by_key(|&c| self.candidates[c].class.metas()[self.candidates[c].class.oldest()].observed_at)
            else {
                break;
            };
            let cand = &mut self.candidates[c];
            let oldest = cand.class.oldest();
            cand.class.remove(oldest);
            self.candidate_samples -= 1;
            self.stats.unknown_overflow += 1;
            if cand.class.len() == 0 {
                self.candidates.remove(c);
            } else {
                cand.refresh_radius(self.cfg.eps_init);
            }
        }
    }

    pub(super) fn maybe_finish_init(&mut self, now: SimTime) {
        let promotable = self.candidates.iter().filter(|c| c.class.len() >= self.cfg.min_class_size).count();
        let timed_out = self
            .cfg
            .init_timeout()
            .is_some_and(|limit| self.first_seen.is_some_and(|t| now.saturating_since(t) >= limit));
        if promotable >= self.cfg.min_classes || (timed_out && promotable >= 1) {
            self.finish_init();
        }
    }

    fn finish_init(&mut self) {
        self.phase = Phase::General;
        let direct = self.classes.is_empty();
        let candidates = std::mem::take(&mut self.candidates);
        self.candidate_samples = 0;
        let mut left_rows = Vec::new();
        let mut left_metas = Vec::new();
        let mut trace_candidates = Vec::new();
        for mut cand in candidates {
            if self.trace.is_some() {
                let c = &cand.class;
                trace_candidates.push((cand.counter, c.in_order().iter().map(|&m| c.metas()[m].id).collect()));
            }
            if cand.class.len() >= self.cfg.min_class_size {
                let counter = cand.counter.unwrap_or_else(|| {
                    self.next_counter += 1;
                    self.next_counter - 1
                });
                let key = ClassKey { origin: self.robot, counter };
                if direct {
                    cand.class.key = key;
                    cand.class.swarm_id = key;
                    self.stats.classes_created += 1;
                    let i = self.adopt_class(cand.class);
                    // A no-op unless the budget is below min_class_size (the selection step
                    // kept every larger candidate within it).
                    self.bound_class(i);
                } else {
                    // Classes adopted from peers during initialisation: place it like a cluster.
                    let order = cand.class.in_order();
                    let rows: Vec<f32> = order.iter().flat_map(|&m| cand.class.member(m).iter().copied()).collect();
                    let metas: Vec<SampleMeta> = order.iter().map(|&m| cand.class.metas()[m]).collect();
                    let (place, _) = self.place_cluster(&rows);
                    let place = match place {
                        Placement::Into(k) => Placement::Into(k),
                        Placement::New | Placement::NewKey(_) => Placement::NewKey(key),
                    };
                    self.absorb_cluster(place, &rows, &metas);
                }
            } else {
                for m in cand.class.in_order() {
                    left_rows.extend_from_slice(cand.class.member(m));
                    left_metas.push(cand.class.metas()[m]);
                }
            }
        }
        self.seed_unknowns(&left_rows, &left_metas);
        if let Some(t) = self.trace.as_mut() {
            t.row.init_end = true;
            let classes =
                self.classes.iter().map(|c| (c.key, c.in_order().iter().map(|&m| c.metas()[m].id).collect())).collect();
            t.trace.init = Some(InitTrace {
                end: t.row.id,
                classes,
                candidates: trace_candidates,
                unknown_pool: left_metas.iter().map(|m| m.id).collect(),
            });
        }
    }
}
