//! The swarm exchange (paper III-C): the offer a robot builds for a peer, and the merge of a
//! peer's offer.
//!
//! An offer holds only what the peer lacks (anti-entropy): every publication (a class offered
//! for the first time with its k most diverse members, a lowered swarm id, a member that joined
//! the k most diverse later, an own unknown) carries a stamp of its tier, and the peer's digest
//! says through which stamp it holds each tier. What came from the peer is never sent back.
//! Members of a class new to the peer that it is known to hold ([`super::held`]) are named, not
//! sent, and the receiver places the class with its own copies of their rows.
//!
//! On merge, a remote class is placed like a new cluster (Eq. 5 against the local classes): into
//! the matching local class, whose key is then an alias of it, or as a class of its own; a later
//! offer of the same class updates rather than duplicates. Remote samples are validated like
//! local ones and taken at most once (the seen set); remote unknowns join the unknown buffer.

use super::class::Class;
use super::{Placement, SwarmReidGallery};
use crate::ids::{ObservationId, RobotId, SimTime};
use crate::kernels;
use crate::offer::{
    Chunk, ClassSummary, Embedding, Item, MergeReport, Offer, OfferRequest, SampleKey, SharedSample, Tier,
};
use crate::sample::SampleMeta;
use std::collections::{HashMap, HashSet};

/// Our own rows for the samples an offer names as held here: key -> row index in `rows`.
#[derive(Default)]
struct NamedRows {
    index: HashMap<SampleKey, usize>,
    rows: Vec<f32>,
}

impl SwarmReidGallery {
    /// Stamp what changed since the last offer: a class offered for the first time is born
    /// (with its k most diverse members); a lowered swarm id is a header change; a member that
    /// entered the k most diverse after birth is a new member. Every item gets its own stamp,
    /// so each tier is one sequence a peer's digest can hold a prefix of.
    fn publish(&mut self) {
        let k = self.xcfg.k_share;
        // New diverse members wait until they are a material share of the k (at least one).
        let needed = ((self.xcfg.republish_fraction * k as f64).ceil() as usize).max(1);
        let mut next = self.next_pub;
        let mut bump = || {
            next += 1;
            next
        };
        for c in self.classes.iter_mut().filter(|c| c.len() > 0) {
            let was_born = c.published.born != 0;
            c.published.publish(&mut bump);
            if c.published_version != c.version {
                c.refresh_diverse(k);
                let born = c.published.born;
                let fresh = c.diverse_cached().iter().filter(|&&m| c.shared(m) == 0).count();
                if !was_born || fresh >= needed.min(c.diverse_cached().len()) {
                    for j in 0..c.diverse_cached().len() {
                        let m = c.diverse_cached()[j];
                        if c.shared(m) == 0 {
                            // Birth members travel with the class, except in a class adopted
                            // from a peer (never offered to it as new): those get stamps of their
                            // own, so that ours in it reach that peer as new members.
                            let stamp = if was_born || c.published.born_via.is_some() { bump() } else { born };
                            c.set_shared(m, stamp);
                        }
                    }
                    c.published_version = c.version;
                }
            }
        }
        self.next_pub = next;
    }

    /// The highest stamp of each tier published so far (a peer claiming more is wrong).
    pub(super) fn heads(&self) -> [u64; 4] {
        [self.next_pub, self.next_pub, self.next_pub, self.next_seq]
    }

    pub(super) fn build_offer(&mut self, now: SimTime, req: &OfferRequest) -> Offer {
        self.stats.offers_built += 1;
        let mut chunks = Vec::new();
        if let Some(to) = req.to {
            let me = self.robot;
            let unknowns = &self.unknowns;
            let buffered_after =
                |s: u64| unknowns.iter_after(s).filter(move |u| u.1.origin == me).map(|u| (u.1.id, u.2));
            self.held.confirm(to, &req.after, self.next_seq, buffered_after);
        }
        if req.galleries {
            self.publish();
            self.class_chunks(req, &mut chunks);
        }
        if req.unknowns {
            let base = req.after[Tier::Unknowns.index()];
            let mut after = base;
            let own = self.unknowns.iter_after(base).filter(|u| u.1.origin == self.robot);
            for (x, meta, seq) in own.take(self.xcfg.max_unknowns_per_offer) {
                let item =
                    Item::Unknown(SharedSample { meta: *meta, embedding: Embedding::encode(x, self.xcfg.precision) });
                chunks.push(Chunk { tier: Tier::Unknowns, after, stamp: seq, item });
                after = seq;
            }
        }
        Offer { from: self.robot, created_at: now, epoch: 0, chunks }
    }

    /// The class tiers of an offer for a peer holding our stamps through `req.after`: classes
    /// it lacks (whole), then changed headers, then new members of the classes it has; nothing
    /// it gave us or holds already.
    fn class_chunks(&mut self, req: &OfferRequest, chunks: &mut Vec<Chunk>) {
        let to = req.to;
        let mut new = Vec::new();
        let mut headers = Vec::new();
        let mut members: Vec<(u64, usize, usize)> = Vec::new();
        for (i, c) in self.classes.iter().enumerate().filter(|(_, c)| c.len() > 0 && c.published.born > 0) {
            let (lacks_class, lacks_header) = c.published.lacks(to, &req.after);
            if lacks_class {
                new.push((c.published.born, i));
                continue;
            }
            if lacks_header {
                headers.push((c.published.summary, i));
            }
            let after = req.after[Tier::Members.index()];
            if c.max_shared() <= after {
                continue; // (no member is newer: skip the scan of every member of every class)
            }
            for m in 0..c.len() {
                let stamp = c.shared(m);
                // Later members: our own observations only. A member another robot observed
                // reaches the peer from its origin (or with a class it lacks); forwarded, it
                // was a duplicate there 7 times in 10 (8 robots, 50 people, 10 m).
                let meta = &c.metas()[m];
                if stamp > after
                    && stamp > c.published.born
                    && meta.origin == self.robot
                    && !to.is_some_and(|p| self.held.holds(p, meta.id))
                {
                    members.push((stamp, i, m));
                }
            }
        }
        let max = self.xcfg.max_classes_per_offer;
        new.sort_unstable();
        headers.sort_unstable();
        members.sort_unstable();
        let mut after = req.after[Tier::NewClass.index()];
        for &(stamp, i) in new.iter().take(max) {
            let c = &self.classes[i];
            // Members the peer holds (it observed them, or the digest proves it has them from
            // us) are named, not sent: it places the class with its own copies of their rows.
            let me = self.robot;
            let (mut sent, mut held, mut own) = (Vec::new(), Vec::new(), Vec::new());
            for &m in c.diverse_cached() {
                let meta = c.metas()[m];
                let holds = to.is_some_and(|p| meta.origin == p || (meta.origin == me && self.held.holds(p, meta.id)));
                if holds {
                    held.push((meta.origin, meta.id));
                } else {
                    sent.push(m);
                }
                if meta.origin == me {
                    own.push(meta.id);
                }
            }
            // The centroid goes only with a class that has no member to send or name: the
            // receiver places a class it lacks by the members' rows and only falls back to the
            // centroid when it has none; sent beside them it was a tenth of the class's bytes,
            // never read.
            let mut summary = self.summary(c, &sent, c.diverse_cached().is_empty());
            summary.held = held;
            if let Some(p) = to {
                self.held.sent_whole(p, summary.key, c.published.born, own);
            }
            chunks.push(Chunk { tier: Tier::NewClass, after, stamp, item: Item::Class(summary) });
            after = stamp;
        }
        let mut after = req.after[Tier::Summary.index()];
        for &(stamp, i) in headers.iter().take(max) {
            let item = Item::Class(self.summary(&self.classes[i], &[], false));
            chunks.push(Chunk { tier: Tier::Summary, after, stamp, item });
            after = stamp;
        }
        // Runs of one class's members (a publication stamps them consecutively) share a chunk.
        let mut after = req.after[Tier::Members.index()];
        let mut groups = 0;
        let mut k = 0;
        while k < members.len() && groups < max {
            let i = members[k].1;
            let mut end = k;
            while end < members.len() && members[end].1 == i {
                end += 1;
            }
            let picked: Vec<usize> = members[k..end].iter().map(|e| e.2).collect();
            let stamp = members[end - 1].0;
            let item = Item::Class(self.summary(&self.classes[i], &picked, false));
            chunks.push(Chunk { tier: Tier::Members, after, stamp, item });
            after = stamp;
            groups += 1;
            k = end;
        }
    }

    pub(super) fn merge_offer(&mut self, offer: &Offer) -> MergeReport {
        let mut report = MergeReport::default();
        if offer.from == self.robot {
            return report;
        }
        // Bounded: at most so many class items (three tiers) and unknowns from one offer.
        let max_classes = self.xcfg.max_classes_per_offer.saturating_mul(3);
        let samples = offer.classes().map(|c| c.members.len()).sum::<usize>() + offer.unknowns().count();
        self.seen.reserve(samples);
        let own = self.rows_named(offer, max_classes);
        let mut classes = 0;
        let mut unknowns = Vec::new();
        for chunk in &offer.chunks {
            match &chunk.item {
                Item::Class(summary) if classes < max_classes => {
                    classes += 1;
                    self.merge_class(offer.from, summary, &own, &mut report);
                }
                Item::Unknown(u) if unknowns.len() < self.xcfg.max_unknowns_per_offer => unknowns.push(u),
                _ => report.truncated += 1,
            }
        }
        let (_, fresh, metas) = self.screen(unknowns.iter().copied(), false, &mut report);
        let mut rows = Vec::with_capacity(fresh.len());
        let mut good = Vec::with_capacity(metas.len());
        for (row, meta) in fresh.chunks_exact(self.dim).zip(metas) {
            if self.cfg.good_joints(meta.joints_visible) {
                rows.extend_from_slice(row);
                good.push(meta);
            } else {
                report.samples_rejected += 1;
            }
        }
        report.samples_taken += good.len() as u32;
        if !good.is_empty() {
            self.buffer_unknown(&rows, &good);
            self.maybe_cluster(ObservationId(u64::MAX));
        }
        self.stats.offers_merged += 1;
        self.stats.merge.add(&report);
        report
    }

    /// Validate remote samples; split them into (all valid rows if `need_all`, fresh rows +
    /// metas). A sample already seen (or our own) is a duplicate; it is only decoded when
    /// `need_all` asks for every row (to place a class not known yet).
    fn screen<'a>(
        &mut self,
        samples: impl ExactSizeIterator<Item = &'a SharedSample>,
        need_all: bool,
        report: &mut MergeReport,
    ) -> (Vec<f32>, Vec<f32>, Vec<SampleMeta>) {
        // Sized once: growing these row by row copied them over and over (a first-contact
        // offer decodes ~500 rows).
        let d = self.dim;
        let n = samples.len();
        let mut all = Vec::with_capacity(if need_all { n * d } else { 0 });
        let mut fresh = Vec::with_capacity(n * d);
        let mut metas = Vec::with_capacity(n);
        for s in samples {
            let key = (s.meta.origin, s.meta.id);
            let duplicate = s.meta.origin == self.robot || self.seen.contains(&key);
            if duplicate && !need_all {
                report.samples_duplicate += 1;
                continue;
            }
            // Decoded straight into `fresh`; moved out again if it proves a duplicate.
            let start = fresh.len();
            if s.meta.joints_visible == 0 || s.decode_onto(&mut fresh, d, self.cfg.joints_total).is_err() {
                report.samples_rejected += 1;
                continue;
            }
            if need_all {
                all.extend_from_slice(&fresh[start..]);
            }
            if duplicate || !self.seen.insert(key) {
                fresh.truncate(start);
                report.samples_duplicate += 1;
                continue;
            }
            metas.push(s.meta);
        }
        (all, fresh, metas)
    }

    /// Our own copies of the rows an offer names as held here (`ClassSummary::held`), wherever
    /// they are: class members, candidates, the unknown buffer. One pass over the gallery, and
    /// only for an offer that names any; only the names [`Self::merge_class`] reads are looked
    /// up (a peer naming millions does not size anything here).
    fn rows_named(&self, offer: &Offer, max_classes: usize) -> NamedRows {
        let mut named = NamedRows::default();
        let cap = self.xcfg.k_share.max(self.cfg.memory_per_class);
        let wanted: HashSet<SampleKey> =
            offer.classes().take(max_classes).flat_map(|c| c.held.iter().take(cap).copied()).collect();
        if wanted.is_empty() {
            return named;
        }
        let mut take = |meta: &SampleMeta, row: &[f32]| {
            let key = (meta.origin, meta.id);
            if wanted.contains(&key) && !named.index.contains_key(&key) {
                named.index.insert(key, named.rows.len() / self.dim);
                named.rows.extend_from_slice(row);
            }
        };
        let stored = self.classes.iter().chain(self.candidates.iter().map(|c| &c.class));
        for c in stored {
            for (m, meta) in c.metas().iter().enumerate() {
                take(meta, c.member(m));
            }
        }
        for (row, meta, _) in self.unknowns.iter() {
            take(meta, row);
        }
        named
    }

    fn merge_class(&mut self, from: RobotId, summary: &ClassSummary, own: &NamedRows, report: &mut MergeReport) {
        let cap = self.xcfg.k_share.max(self.cfg.memory_per_class);
        let sent = summary.members.len().min(cap);
        let named = summary.held.len().min(cap - sent);
        report.truncated += (summary.members.len() + summary.held.len() - sent - named) as u32;
        let members = &summary.members[..sent];
        let held = &summary.held[..named];
        report.samples_referenced += named as u32;
        let known = self.by_key.get(&summary.key).or_else(|| self.aliases.get(&summary.key)).copied();
        if known.is_none() && members.is_empty() && held.is_empty() && summary.centroid.is_empty() {
            // A header of a class we do not hold (forgotten, or never placed): nothing to place.
            report.headers_orphaned += 1;
            return;
        }
        let (mut all, fresh, metas) = self.screen(members.iter(), known.is_none(), report);
        if known.is_none() {
            // Named members: placed by our own rows (they are duplicates here, never stored
            // again); one we no longer hold is placed without.
            for key in held {
                match own.index.get(key) {
                    Some(&r) => all.extend_from_slice(&own.rows[r * self.dim..(r + 1) * self.dim]),
                    None => report.references_missing += 1,
                }
            }
        }
        let target = match known {
            Some(i) => {
                report.classes_updated += 1;
                Some(i)
            }
            None => {
                let probe = if all.is_empty() {
                    // No member sent or none decoded: place the class by its centroid (its
                    // length checked before it is decoded, as a member's is).
                    let mut c = if summary.centroid.len() == self.dim { summary.centroid.to_f32() } else { Vec::new() };
                    if c.len() != self.dim || c.iter().any(|v| !v.is_finite()) || !kernels::normalize(&mut c) {
                        report.samples_rejected += 1;
                        return;
                    }
                    c
                } else {
                    all
                };
                match self.place_cluster(&probe).0 {
                    Placement::Into(i) => {
                        report.classes_merged += 1;
                        self.aliases.insert(summary.key, i);
                        Some(i)
                    }
                    Placement::New | Placement::NewKey(_) if !metas.is_empty() => {
                        report.classes_added += 1;
                        let i = self.new_class(summary.key, summary.swarm_id);
                        self.classes[i].published.born_via = Some(from);
                        Some(i)
                    }
                    Placement::New | Placement::NewKey(_) => None,
                }
            }
        };
        if let Some(i) = target {
            let class = &mut self.classes[i];
            if summary.swarm_id < class.swarm_id {
                class.swarm_id = summary.swarm_id;
                class.published.touch(Some(from));
            }
            let merged = known.is_some() || self.classes[i].len() > 0;
            let refused = self.extend_class(i, &fresh, &metas, Some(from), merged);
            report.samples_taken += metas.len() as u32 - refused;
            report.samples_not_diverse += refused;
        }
    }

    /// Class `class` with the members `picked` (indices), with its centroid if `centroid`.
    fn summary(&self, class: &Class, picked: &[usize], centroid: bool) -> ClassSummary {
        let q = self.xcfg.precision;
        let members = picked
            .iter()
            .map(|&m| SharedSample { meta: class.metas()[m], embedding: Embedding::encode(class.member(m), q) })
            .collect();
        ClassSummary {
            key: class.key,
            swarm_id: class.swarm_id,
            size: class.len() as u32,
            centroid: if centroid { Embedding::encode(class.centroid(), q) } else { Embedding::F32(Vec::new()) },
            members,
            held: Vec::new(),
        }
    }
}
