//! The swarm exchange (paper III-C): the offer a robot builds for a peer (class summaries with
//! their most diverse members, own unknowns after a sequence number), and the merge of a peer's
//! offer. A remote class is placed like a new cluster (Eq. 5 against the local classes): into
//! the matching local class, whose key is then an alias of it, or as a class of its own; a later
//! offer of the same class updates rather than duplicates. Remote samples are validated like
//! local ones and taken at most once (the seen set); remote unknowns join the unknown buffer.

use super::class::Class;
use super::{Placement, SwarmReidGallery};
use crate::ids::{ObservationId, RobotId, SimTime};
use crate::kernels;
use crate::offer::{ClassSummary, Embedding, MergeReport, Offer, OfferRequest, SharedSample};
use crate::sample::SampleMeta;

impl SwarmReidGallery {
    pub(super) fn build_offer(&mut self, now: SimTime, req: &OfferRequest) -> Offer {
        self.stats.offers_built += 1;
        let mut classes = Vec::new();
        if let Some(since) = req.classes_since {
            let mut picked: Vec<usize> =
                (0..self.classes.len()).filter(|&i| self.classes[i].fresh.news_for(req.to, since)).collect();
            let c = &self.classes;
            picked.sort_by(|&a, &b| c[b].fresh.latest().cmp(&c[a].fresh.latest()).then(c[a].key.cmp(&c[b].key)));
            picked.truncate(self.xcfg.max_classes_per_offer);
            picked.sort_by_key(|&i| self.classes[i].key);
            let k = self.xcfg.k_share;
            for &i in &picked {
                self.classes[i].refresh_diverse(k);
            }
            classes = picked.into_iter().map(|i| self.summary(&self.classes[i])).collect();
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

    pub(super) fn merge_offer(&mut self, now: SimTime, offer: &Offer) -> MergeReport {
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
            self.maybe_cluster(now, ObservationId(u64::MAX));
        }
        self.stats.offers_merged += 1;
        self.stats.merge.add(&report);
        report
    }

    /// Validate remote samples; split them into (all valid rows if `need_all`, fresh rows +
    /// metas). A sample already seen (or our own) is a duplicate; it is only decoded when
    /// `need_all` asks for every row (to place a class not known yet).
    fn screen(
        &mut self,
        samples: &[SharedSample],
        need_all: bool,
        report: &mut MergeReport,
    ) -> (Vec<f32>, Vec<f32>, Vec<SampleMeta>) {
        // Sized once: growing these row by row copied them over and over (a first-contact
        // offer decodes ~500 rows).
        let d = self.dim;
        let mut all = Vec::with_capacity(if need_all { samples.len() * d } else { 0 });
        let mut fresh = Vec::with_capacity(samples.len() * d);
        let mut metas = Vec::with_capacity(samples.len());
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
                match self.place_cluster(&probe).0 {
                    Placement::Into(i) => {
                        report.classes_merged += 1;
                        self.aliases.insert(summary.key, i);
                        Some(i)
                    }
                    Placement::New | Placement::NewKey(_) if !metas.is_empty() => {
                        report.classes_added += 1;
                        Some(self.new_class(summary.key, summary.swarm_id))
                    }
                    Placement::New | Placement::NewKey(_) => None,
                }
            }
        };
        if let Some(i) = target {
            let class = &mut self.classes[i];
            if summary.swarm_id < class.swarm_id {
                class.swarm_id = summary.swarm_id;
                class.fresh.touch(Some(from), now);
            }
            let merged = known.is_some() || self.classes[i].len() > 0;
            self.extend_class(i, &fresh, &metas, Some(from), now, merged);
        }
    }

    fn summary(&self, class: &Class) -> ClassSummary {
        let q = self.xcfg.quantize_f16;
        let members = class
            .diverse_cached()
            .iter()
            .map(|&m| SharedSample { meta: class.metas()[m], embedding: Embedding::encode(class.member(m), q) })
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
