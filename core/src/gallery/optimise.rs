//! Stage 4, the optimisation (paper III-B, Eq. 8-9): a confidently classified sample enters its
//! class only if it adds diversity (`D_i(x_q) > D(C)`, strictly); a class over its memory budget
//! loses the member the eviction rule picks ([`super::eviction`]). Without the optimisation a
//! sample is simply stored, and a class keeps at most `max_members_unoptimized` members
//! (oldest dropped first, *chosen*).

use super::SwarmReidGallery;
use super::trace::{ClassEventTrace, Selection};
use crate::ids::{ObservationId, RobotId};
use crate::sample::{Sample, SampleMeta};

impl SwarmReidGallery {
    /// The optimisation step for a sample accepted into class i (its similarities to every
    /// centroid are in `self.sims`). Returns whether it is stored.
    pub(super) fn insert_accepted(&mut self, i: usize, sample: Sample) -> bool {
        let w = self.cfg.joint_fraction(sample.meta.joints_visible);
        let (x, meta) = sample.into_parts();
        if self.cfg.optimize {
            let class_div = self.classes[i].diversity();
            // D_i(x_q) > D(C): the sample must add diversity. (A trace records D_i(x_q), so
            // it reads every member; otherwise the scan stops at the first that refuses.)
            let refused = match (class_div, self.trace.as_mut()) {
                (Some(cd), None) => self.classes[i].gate_refuses(&x, cd, &mut self.scratch),
                (_, trace) => {
                    self.classes[i].member_dots(&x, &mut self.scratch);
                    let query_div = 1.0 - self.scratch.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    if let Some(t) = trace {
                        t.row.query_diversity = Some(query_div);
                        t.row.class_diversity = class_div;
                    }
                    class_div.is_some_and(|cd| query_div <= cd)
                }
            };
            if refused {
                self.note_selection(Selection::RejectedDiversity);
                return false;
            }
            let inv_nu = 1.0 / f64::from(self.cfg.nu);
            let stamp = self.bump_seq();
            let class = &mut self.classes[i];
            class.push(&x, meta, w, Some(&self.scratch), stamp);
            // The classification computed x's similarity to every centroid: the eviction
            // cache's row for it, valid for the centroids of this instant.
            class.cache.seed_last(&self.sims, i, inv_nu);
        } else {
            let stamp = self.bump_seq();
            self.classes[i].push(&x, meta, w, None, stamp);
        }
        self.refresh_row(i);
        let evicted = self.bound_class(i);
        let selection = match evicted.first() {
            None => Selection::Stored,
            Some(&(id, origin)) if id == meta.id && origin == meta.origin => Selection::RejectedBudget,
            Some(&(id, _)) => Selection::StoredEvicted(id),
        };
        self.note_selection(selection);
        selection != Selection::RejectedBudget
    }

    fn note_selection(&mut self, selection: Selection) {
        if let Some(t) = self.trace.as_mut() {
            t.row.selection = Some(selection);
        }
    }

    /// Enforce the class's memory bound: the eviction rule with the optimisation, the oldest
    /// member first without it. Returns the members removed.
    pub(super) fn bound_class(&mut self, i: usize) -> Vec<(ObservationId, RobotId)> {
        let (limit, rule) = if self.cfg.optimize {
            (self.cfg.memory_per_class, true)
        } else {
            (self.cfg.max_members_unoptimized, false)
        };
        let mut gone = Vec::new();
        while self.classes[i].len() > limit {
            let victim = if rule { self.eviction_victim(i) } else { self.classes[i].oldest() };
            let meta = self.classes[i].remove(victim);
            gone.push((meta.id, meta.origin));
            self.stats.evictions += 1;
            self.refresh_row(i);
        }
        gone
    }

    /// Add samples to class i, bound it, and record where they came from (`source = None`: a
    /// cluster of ours, no diversity gate, as in the reference; `Some(peer)`: a peer's members,
    /// which pass the diversity gate like a local sample when the optimisation is on and the
    /// class already has members). `merged` says whether the class existed before (for the
    /// trace). Returns how many the diversity gate refused.
    pub(super) fn extend_class(
        &mut self,
        i: usize,
        data: &[f32],
        metas: &[SampleMeta],
        source: Option<RobotId>,
        merged: bool,
    ) -> u32 {
        if metas.is_empty() {
            return 0;
        }
        let gated = source.is_some() && self.cfg.optimize;
        let (mut refused, mut appended) = (0, false);
        let before = self.trace.is_some().then(|| self.member_ids(i));
        self.classes[i].reserve(metas.len());
        for (row, meta) in data.chunks_exact(self.dim).zip(metas) {
            // D_i(x) > D(C), as for a local sample (Eq. 8). Passed, the gate leaves the row's
            // dot products with every member in the scratch, for the Gram matrix.
            let mut passed = false;
            if gated && let Some(cd) = self.classes[i].diversity() {
                if self.classes[i].gate_refuses(row, cd, &mut self.scratch) {
                    refused += 1;
                    continue;
                }
                passed = true;
            }
            let w = self.cfg.joint_fraction(meta.joints_visible);
            let stamp = self.bump_seq();
            let dots = passed.then_some(&self.scratch[..]);
            // The centroid once for the run, not once a member (the gate does not read it).
            self.classes[i].append(row, *meta, w, dots, stamp);
            appended = true;
        }
        if appended {
            self.classes[i].refresh_centroid();
        }
        self.refresh_row(i);
        let evicted = self.bound_class(i);
        if let Some(before) = before {
            let event = ClassEventTrace {
                class: self.classes[i].key,
                position: i,
                merged,
                cluster: metas.iter().map(|m| m.id).collect(),
                before: if merged { before } else { Vec::new() },
                after: self.member_ids(i),
                evicted: evicted.iter().map(|e| e.0).collect(),
            };
            if let Some(t) = self.trace.as_mut() {
                t.trace.class_events.push(event);
            }
        }
        refused
    }

    fn member_ids(&self, i: usize) -> Vec<ObservationId> {
        let c = &self.classes[i];
        c.in_order().iter().map(|&m| c.metas()[m].id).collect()
    }
}
