//! The baseline of Kegeleirs et al. (`docs/algorithm.md`, "Baseline"): distance-threshold clustering on
//! ingestion, helped by the tracker's track ids, and the same threshold rule to fuse a peer's
//! cluster database on a meeting. No unknown manager, no optimisation.

use crate::config::{BaselineConfig, ExchangeConfig};
use crate::engine::{
    Alias, ClassMass, ClassView, Decision, Engine, GallerySnapshot, GalleryState, PeerMass, RestoreError,
    SnapshotClass, Stats,
};
use crate::ids::{ClassKey, ObservationId, RobotId, SimTime, TrackId};
use crate::kernels;
use crate::offer::{
    BoundedMap, BoundedSet, Chunk, ClassSummary, Embedding, Item, MergeReport, Offer, OfferRequest, Published,
    SharedSample, Tier,
};
use crate::sample::{Observation, Sample, SampleMeta};
use std::collections::{HashMap, VecDeque};

#[derive(Clone, Debug)]
struct Cluster {
    key: ClassKey,
    swarm_id: ClassKey,
    /// Sum of every absorbed embedding (f64); the centroid is its direction.
    sum: Vec<f64>,
    absorbed: u64,
    centroid: Vec<f32>,
    members: VecDeque<Member>,
    published: Published,
    /// Mass fused from each peer's centroids (sum, count): what an offer to that peer leaves
    /// out, so that it never re-absorbs its own mass (the echo).
    from_peers: Vec<(RobotId, Vec<f64>, u64)>,
}

#[derive(Clone, Debug)]
struct Member {
    x: Vec<f32>,
    meta: SampleMeta,
    /// Publication stamp of its first offer (0: never offered), and the peer it came from.
    shared: u64,
    via: Option<RobotId>,
}

impl Cluster {
    /// The centroid and size without what was fused from `peer`, or `None` if nothing else is
    /// left.
    fn without(&self, peer: Option<RobotId>) -> Option<(Vec<f32>, u64)> {
        let Some((_, sum, n)) = peer.and_then(|p| self.from_peers.iter().find(|e| e.0 == p)) else {
            return Some((self.centroid.clone(), self.absorbed));
        };
        let rest = self.absorbed.saturating_sub(*n);
        let diff: Vec<f64> = self.sum.iter().zip(sum).map(|(a, b)| a - b).collect();
        let norm = diff.iter().map(|v| v * v).sum::<f64>().sqrt();
        (rest > 0 && norm > 1e-9).then(|| (diff.iter().map(|v| (v / norm) as f32).collect(), rest))
    }

    /// Remember `weight` x `x` as fused from `peer`.
    fn note_fused(&mut self, peer: RobotId, x: &[f32], weight: u64) {
        let i = match self.from_peers.iter().position(|e| e.0 == peer) {
            Some(i) => i,
            None => {
                self.from_peers.push((peer, vec![0.0; x.len()], 0));
                self.from_peers.len() - 1
            }
        };
        let e = &mut self.from_peers[i];
        for (s, &v) in e.1.iter_mut().zip(x) {
            *s += weight as f64 * f64::from(v);
        }
        e.2 += weight;
    }

    fn absorb(&mut self, x: &[f32], weight: f64) {
        for (s, &v) in self.sum.iter_mut().zip(x) {
            *s += weight * f64::from(v);
        }
        let norm = self.sum.iter().map(|s| s * s).sum::<f64>().sqrt();
        if norm > 1e-12 {
            for (c, s) in self.centroid.iter_mut().zip(&self.sum) {
                *c = (s / norm) as f32;
            }
        }
    }
}

/// One robot's baseline gallery.
#[derive(Clone, Debug)]
pub struct BaselineGallery {
    cfg: BaselineConfig,
    xcfg: ExchangeConfig,
    robot: RobotId,
    dim: usize,
    clusters: Vec<Cluster>,
    centroids: Vec<f32>,
    by_key: HashMap<ClassKey, usize>,
    /// Remote cluster key -> (local index, remote size already absorbed).
    aliases: BoundedMap<ClassKey, (usize, u32)>,
    seen: BoundedSet<(RobotId, ObservationId)>,
    tracks: BoundedMap<(RobotId, TrackId), usize>,
    next_counter: u32,
    /// The last publication stamp (see [`crate::offer::Tier`]).
    next_pub: u64,
    stats: Stats,
}

impl BaselineGallery {
    pub fn new(robot: RobotId, dim: usize, cfg: BaselineConfig, xcfg: ExchangeConfig) -> BaselineGallery {
        BaselineGallery {
            aliases: BoundedMap::new(xcfg.max_aliases),
            seen: BoundedSet::new(xcfg.max_seen),
            tracks: BoundedMap::new(cfg.max_tracks),
            cfg,
            xcfg,
            robot,
            dim,
            clusters: Vec::new(),
            centroids: Vec::new(),
            by_key: HashMap::new(),
            next_counter: 0,
            next_pub: 0,
            stats: Stats::default(),
        }
    }

    /// The nearest cluster to `x` if its centroid distance is below theta.
    /// The nearest cluster within `theta`, with its cosine similarity.
    fn nearest(&self, x: &[f32]) -> Option<(usize, f32)> {
        if self.clusters.is_empty() {
            return None;
        }
        let mut sims = vec![0.0f32; self.clusters.len()];
        kernels::dots_rows(&self.centroids, x, &mut sims);
        let best = kernels::argmax(&sims);
        (1.0 - sims[best] < self.cfg.theta).then_some((best, sims[best]))
    }

    fn new_cluster(&mut self, key: ClassKey, swarm_id: ClassKey) -> usize {
        let i = self.clusters.len();
        self.clusters.push(Cluster {
            key,
            swarm_id,
            sum: vec![0.0; self.dim],
            absorbed: 0,
            centroid: vec![0.0; self.dim],
            members: VecDeque::new(),
            published: Published::default(),
            from_peers: Vec::new(),
        });
        self.centroids.resize(self.centroids.len() + self.dim, 0.0);
        self.by_key.insert(key, i);
        i
    }

    fn own_cluster(&mut self) -> usize {
        let key = ClassKey { origin: self.robot, counter: self.next_counter };
        self.next_counter += 1;
        self.stats.classes_created += 1;
        self.new_cluster(key, key)
    }

    /// Store a member (bounded, oldest out) and optionally fold it into the centroid.
    fn add_member(&mut self, i: usize, x: Vec<f32>, meta: SampleMeta, absorb: bool, source: Option<RobotId>) {
        let c = &mut self.clusters[i];
        if absorb {
            c.absorb(&x, 1.0);
            c.absorbed += 1;
        }
        c.members.push_back(Member { x, meta, shared: 0, via: source });
        while c.members.len() > self.cfg.memory_per_cluster {
            c.members.pop_front();
            self.stats.evictions += 1;
        }
        c.published.touch(source);
        let d = self.dim;
        self.centroids[i * d..(i + 1) * d].copy_from_slice(&self.clusters[i].centroid);
    }

    /// Stamp what changed since the last offer: a cluster offered for the first time is born,
    /// any later change (fused mass, members, swarm id) is a header change; members not offered
    /// yet take the stamp of their cluster's publication.
    fn publish(&mut self) {
        let mut next = self.next_pub;
        let mut bump = || {
            next += 1;
            next
        };
        for c in &mut self.clusters {
            if c.published.publish(&mut bump) {
                let stamp = c.published.summary.max(c.published.born);
                for m in c.members.iter_mut().filter(|m| m.shared == 0) {
                    m.shared = stamp;
                }
            }
        }
        self.next_pub = next;
    }

    fn refresh_centroid_row(&mut self, i: usize) {
        let d = self.dim;
        self.centroids[i * d..(i + 1) * d].copy_from_slice(&self.clusters[i].centroid);
    }

    fn merge_cluster(&mut self, from: RobotId, summary: &ClassSummary, report: &mut MergeReport) {
        // (The length checked before decoding: a 4-bit vector's claimed length sizes it.)
        let mut centroid = if summary.centroid.len() == self.dim { summary.centroid.to_f32() } else { Vec::new() };
        if centroid.len() != self.dim || centroid.iter().any(|v| !v.is_finite()) || !kernels::normalize(&mut centroid) {
            report.samples_rejected += 1;
            return;
        }
        // Aliases (remote keys, adopted ones included) carry how much of the remote cluster was
        // already fused; our own keys echoed back are never fused again.
        let known =
            self.aliases.get(&summary.key).copied().or_else(|| self.by_key.get(&summary.key).map(|&i| (i, u32::MAX)));
        let (i, absorbed_before) = match known {
            Some(k) => {
                report.classes_updated += 1;
                k
            }
            None => match self.nearest(&centroid) {
                Some((i, _)) => {
                    report.classes_merged += 1;
                    (i, 0)
                }
                None => {
                    report.classes_added += 1;
                    let i = self.new_cluster(summary.key, summary.swarm_id);
                    self.clusters[i].published.born_via = Some(from);
                    (i, 0)
                }
            },
        };
        // Fuse the remote centroid, weighted by the samples it summarises that were not yet
        // absorbed here: a repeated offer adds nothing.
        if absorbed_before != u32::MAX {
            let new = summary.size.saturating_sub(absorbed_before);
            if new > 0 {
                let c = &mut self.clusters[i];
                c.absorb(&centroid, f64::from(new));
                c.absorbed += u64::from(new);
                c.note_fused(from, &centroid, u64::from(new));
                c.published.touch(Some(from));
                self.refresh_centroid_row(i);
            }
            self.aliases.insert(summary.key, (i, absorbed_before.max(summary.size)));
        }
        if summary.swarm_id < self.clusters[i].swarm_id {
            self.clusters[i].swarm_id = summary.swarm_id;
            self.clusters[i].published.touch(Some(from));
        }
        let cap = self.xcfg.k_share.max(self.cfg.memory_per_cluster);
        report.truncated += summary.members.len().saturating_sub(cap) as u32;
        for s in summary.members.iter().take(cap) {
            match s.to_sample(self.dim, self.cfg.joints_total) {
                Ok(x) if x.meta.joints_visible > 0 => {
                    let key = (x.meta.origin, x.meta.id);
                    if x.meta.origin == self.robot || !self.seen.insert(key) {
                        report.samples_duplicate += 1;
                        continue;
                    }
                    report.samples_taken += 1;
                    let (v, meta) = x.into_parts();
                    // Already counted in the fused centroid.
                    self.add_member(i, v, meta, false, Some(from));
                }
                _ => report.samples_rejected += 1,
            }
        }
    }
}

impl Engine for BaselineGallery {
    fn robot(&self) -> RobotId {
        self.robot
    }

    fn dim(&self) -> usize {
        self.dim
    }

    fn observe(&mut self, _now: SimTime, obs: Observation) -> Decision {
        let decision = match Sample::from_observation(obs, self.dim, self.cfg.joints_total) {
            Err(e) => Decision::Rejected(e.reason()),
            Ok(s) if s.meta.joints_visible == 0 => Decision::Filtered,
            Ok(s) => {
                let track = s.meta.track.filter(|_| self.cfg.use_tracks).map(|t| (s.meta.origin, t));
                let bound = track.and_then(|t| self.tracks.get(&t).copied()).map(|i| {
                    let d = self.dim;
                    (i, kernels::dot(&self.centroids[i * d..(i + 1) * d], s.embedding()))
                });
                let (i, sim) = match bound.or_else(|| self.nearest(s.embedding())) {
                    Some(found) => found,
                    None => (self.own_cluster(), 1.0),
                };
                if let Some(t) = track {
                    self.tracks.insert(t, i);
                }
                let (class, swarm_id) = (self.clusters[i].key, self.clusters[i].swarm_id);
                let (v, meta) = s.into_parts();
                self.add_member(i, v, meta, true, None);
                Decision::Accepted { class, swarm_id, confidence: sim.clamp(0.0, 1.0), stored: true }
            }
        };
        self.stats.count(&decision);
        decision
    }

    fn offer(&mut self, now: SimTime, req: &OfferRequest) -> Offer {
        self.stats.offers_built += 1;
        let mut chunks = Vec::new();
        if req.galleries {
            self.publish();
            let q = self.xcfg.precision;
            let to = req.to;
            let mut picked: Vec<(Tier, u64, usize)> = Vec::new();
            for (i, c) in self.clusters.iter().enumerate().filter(|(_, c)| c.published.born > 0) {
                match c.published.lacks(to, &req.after) {
                    (true, _) => picked.push((Tier::NewClass, c.published.born, i)),
                    (false, true) => picked.push((Tier::Summary, c.published.summary, i)),
                    (false, false) => {}
                }
            }
            picked.sort_unstable();
            let mut after = req.after;
            let mut per_tier = [0usize; 4];
            for (tier, stamp, i) in picked {
                if per_tier[tier.index()] >= self.xcfg.max_classes_per_offer {
                    continue;
                }
                let c = &self.clusters[i];
                // A new class: its most recent members, none of the peer's own. A change: our
                // own new members only (another robot's reach the peer from their origin).
                let since = if tier == Tier::NewClass { 0 } else { req.after[Tier::Summary.index()] };
                let me = self.robot;
                let members: Vec<SharedSample> = c
                    .members
                    .iter()
                    .rev()
                    .filter(|m| {
                        let wanted = if tier == Tier::NewClass {
                            !to.is_some_and(|p| m.meta.origin == p || m.via == Some(p))
                        } else {
                            m.meta.origin == me
                        };
                        m.shared > since && wanted
                    })
                    .take(self.xcfg.k_share)
                    .map(|m| SharedSample { meta: m.meta, embedding: Embedding::encode(&m.x, q) })
                    .collect();
                let Some((centroid, size)) = c.without(to) else { continue };
                per_tier[tier.index()] += 1;
                let item = Item::Class(ClassSummary {
                    key: c.key,
                    swarm_id: c.swarm_id,
                    size: size.min(u64::from(u32::MAX)) as u32,
                    centroid: Embedding::encode(&centroid, q),
                    members,
                    held: Vec::new(),
                });
                chunks.push(Chunk { tier, after: after[tier.index()], stamp, item });
                after[tier.index()] = stamp;
            }
        }
        Offer { from: self.robot, created_at: now, epoch: 0, chunks }
    }

    fn tier_heads(&self) -> [u64; 4] {
        [self.next_pub, self.next_pub, 0, 0]
    }

    fn merge(&mut self, _now: SimTime, offer: &Offer) -> MergeReport {
        let mut report = MergeReport::default();
        if offer.from == self.robot {
            return report;
        }
        let mut classes = 0;
        for chunk in &offer.chunks {
            match &chunk.item {
                Item::Class(summary) if classes < self.xcfg.max_classes_per_offer.saturating_mul(2) => {
                    classes += 1;
                    self.merge_cluster(offer.from, summary, &mut report);
                }
                // No unknown manager here: unknowns are not the baseline's to take.
                _ => report.truncated += 1,
            }
        }
        self.stats.offers_merged += 1;
        self.stats.merge.add(&report);
        report
    }

    fn snapshot(&self) -> GallerySnapshot {
        let mut classes: Vec<SnapshotClass> = self
            .clusters
            .iter()
            .filter(|c| !c.members.is_empty())
            .map(|c| SnapshotClass {
                key: c.key,
                swarm_id: c.swarm_id,
                members: c.members.iter().map(|m| m.meta).collect(),
                embeddings: c.members.iter().flat_map(|m| m.x.iter().copied()).collect(),
            })
            .collect();
        classes.sort_by_key(|c| c.key);
        GallerySnapshot { robot: self.robot, dim: self.dim, classes, pending: 0 }
    }

    fn stats(&self) -> &Stats {
        &self.stats
    }

    fn class_count(&self) -> usize {
        self.clusters.len()
    }

    fn sample_count(&self) -> usize {
        self.clusters.iter().map(|c| c.members.len()).sum()
    }

    fn pending_count(&self) -> usize {
        0
    }

    fn export(&self) -> GalleryState {
        GalleryState {
            snapshot: self.snapshot(),
            pending: Vec::new(),
            next_counter: self.next_counter,
            aliases: self.aliases(),
            masses: self.masses(),
            seen: self.seen(),
        }
    }

    fn class_views(&self) -> Vec<ClassView<'_>> {
        // Members are not stored contiguously here: the views own copies.
        self.snapshot()
            .classes
            .into_iter()
            .map(|c| ClassView {
                key: c.key,
                swarm_id: c.swarm_id,
                members: std::borrow::Cow::Owned(c.members),
                embeddings: std::borrow::Cow::Owned(c.embeddings),
            })
            .collect()
    }

    fn pending_and_counter(&self) -> (Vec<Observation>, u32) {
        (Vec::new(), self.next_counter)
    }

    fn aliases(&self) -> Vec<Alias> {
        self.aliases
            .iter()
            .filter_map(|(&remote, &(i, fused))| self.clusters.get(i).map(|c| Alias { remote, local: c.key, fused }))
            .collect()
    }

    fn seen(&self) -> Vec<(RobotId, ObservationId)> {
        self.seen.iter().copied().collect()
    }

    fn masses(&self) -> Vec<ClassMass> {
        self.clusters
            .iter()
            .map(|c| ClassMass {
                key: c.key,
                swarm_id: c.swarm_id,
                sum: c.sum.clone(),
                absorbed: c.absorbed,
                from_peers: c
                    .from_peers
                    .iter()
                    .map(|(peer, sum, absorbed)| PeerMass { peer: *peer, sum: sum.clone(), absorbed: *absorbed })
                    .collect(),
            })
            .collect()
    }

    /// Every cluster comes back with its absorbed mass (so its centroid and the echo rule are as
    /// they were) and swarm id, its members, the alias table with the remote sizes already fused,
    /// and the seen set. Not kept: the track table (a restarted tracker numbers tracks
    /// anew) and the publication stamps (a new incarnation offers everything again).
    fn restore(&mut self, _now: SimTime, state: &GalleryState) -> Result<(), RestoreError> {
        let snap = &state.snapshot;
        state.check_owner(self.robot, self.dim)?;
        if !self.clusters.is_empty() {
            return Err(RestoreError::NotEmpty);
        }
        if !state.pending.is_empty() || (state.masses.is_empty() && !snap.classes.is_empty()) {
            return Err(RestoreError::WrongMethod("the baseline"));
        }
        // Check everything before taking anything: a bad state is refused whole.
        let d = self.dim;
        let finite = |v: &[f64]| v.len() == d && v.iter().all(|x| x.is_finite());
        let mut clusters = Vec::with_capacity(state.masses.len());
        let mut index = HashMap::with_capacity(state.masses.len());
        for m in &state.masses {
            let bad = |reason: &str| RestoreError::BadClass { class: format!("{:?}", m.key), reason: reason.into() };
            if index.insert(m.key, clusters.len()).is_some() {
                return Err(bad("listed twice"));
            }
            let norm = m.sum.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !finite(&m.sum) || m.absorbed == 0 || norm <= 1e-12 {
                return Err(bad("no usable absorbed mass"));
            }
            let mut from_peers = Vec::with_capacity(m.from_peers.len());
            for p in &m.from_peers {
                if !finite(&p.sum) || p.absorbed > m.absorbed || from_peers.iter().any(|(q, _, _)| *q == p.peer) {
                    return Err(bad("a peer's fused mass does not fit the class"));
                }
                from_peers.push((p.peer, p.sum.clone(), p.absorbed));
            }
            clusters.push(Cluster {
                key: m.key,
                swarm_id: m.swarm_id,
                sum: m.sum.clone(),
                absorbed: m.absorbed,
                centroid: m.sum.iter().map(|v| (v / norm) as f32).collect(),
                members: VecDeque::new(),
                published: Published::default(),
                from_peers,
            });
        }
        let mut evicted = 0;
        let mut listed = std::collections::HashSet::with_capacity(snap.classes.len());
        for c in &snap.classes {
            let bad = |reason: String| RestoreError::BadClass { class: format!("{:?}", c.key), reason };
            let Some(&i) = index.get(&c.key) else { return Err(bad("members without absorbed mass".into())) };
            if !listed.insert(c.key) {
                return Err(bad("listed twice".into()));
            }
            if c.embeddings.len() != c.members.len() * d {
                return Err(bad(format!("{} members but {} values", c.members.len(), c.embeddings.len())));
            }
            for (row, meta) in c.embeddings.chunks_exact(d).zip(&c.members) {
                let s = Sample::restored(row.to_vec(), *meta, d, self.cfg.joints_total)
                    .map_err(|e| bad(format!("member {:?}: {e}", meta.id)))?;
                let (x, meta) = s.into_parts();
                // The relaying peer is not kept: its origin is the best guess of who has it.
                let via = (meta.origin != self.robot).then_some(meta.origin);
                let members = &mut clusters[i].members;
                members.push_back(Member { x, meta, shared: 0, via });
                // Written under a larger memory_per_cluster: the newest stay, as on ingestion.
                if members.len() > self.cfg.memory_per_cluster {
                    members.pop_front();
                    evicted += 1;
                }
            }
        }
        let own_max = clusters.iter().filter(|c| c.key.origin == self.robot).map(|c| c.key.counter + 1).max();
        self.next_counter = state.next_counter.max(own_max.unwrap_or(0));
        self.stats.evictions += evicted;
        for key in &state.seen {
            self.seen.insert(*key);
        }
        for c in &clusters {
            for m in c.members.iter().filter(|m| m.meta.origin != self.robot) {
                self.seen.insert((m.meta.origin, m.meta.id));
            }
            self.centroids.extend_from_slice(&c.centroid);
        }
        self.by_key = index;
        self.clusters = clusters;
        // Aliases of clusters the state holds; others are dropped.
        for a in &state.aliases {
            if let Some(&i) = self.by_key.get(&a.local) {
                self.aliases.insert(a.remote, (i, a.fused));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ids::ObservationId;

    fn obs(v: &[f32], id: u64, track: Option<u64>) -> Observation {
        Observation {
            embedding: v.to_vec(),
            meta: SampleMeta {
                id: ObservationId(id),
                origin: RobotId(1),
                joints_visible: 17,
                observed_at: SimTime(id),
                track: track.map(TrackId),
            },
        }
    }

    #[test]
    fn threshold_clustering_and_tracks() {
        let mut g = BaselineGallery::new(RobotId(1), 2, BaselineConfig::default(), ExchangeConfig::default());
        g.observe(SimTime(0), obs(&[1.0, 0.0], 0, None));
        g.observe(SimTime(1), obs(&[1.0, 0.1], 1, None));
        assert_eq!(g.class_count(), 1);
        g.observe(SimTime(2), obs(&[0.0, 1.0], 2, Some(7)));
        assert_eq!(g.class_count(), 2);
        // Far from cluster 1's centroid, but its track is bound to it.
        g.observe(SimTime(3), obs(&[1.0, 0.2], 3, Some(7)));
        assert_eq!(g.class_count(), 2);
        assert_eq!(g.snapshot().classes[1].members.len(), 2);
    }

    #[test]
    fn fusion_is_idempotent() {
        let x = ExchangeConfig::default();
        let mut a = BaselineGallery::new(RobotId(1), 2, BaselineConfig::default(), x.clone());
        let mut b = BaselineGallery::new(RobotId(2), 2, BaselineConfig::default(), x);
        a.observe(SimTime(0), obs(&[1.0, 0.0], 0, None));
        let mut o = obs(&[0.0, 1.0], 1, None);
        o.meta.origin = RobotId(2);
        b.observe(SimTime(0), o);
        let offer = a.offer(SimTime(1), &OfferRequest::all(true, false));
        b.merge(SimTime(1), &offer);
        let once = b.snapshot();
        let r = b.merge(SimTime(2), &offer);
        assert!(!r.changed());
        assert_eq!(b.snapshot(), once);
        assert_eq!(b.class_count(), 2);
    }

    fn at(axis: usize, tilt: f32) -> Vec<f32> {
        let mut v = vec![0.05 * tilt; 4];
        v[axis] = 1.0;
        v
    }

    /// Robot 2 with two clusters of its own (members evicted past a memory of 3) and robot 1's
    /// clusters: one fused into one of them, one added.
    fn worked() -> (BaselineGallery, BaselineGallery) {
        let cfg = BaselineConfig { memory_per_cluster: 3, ..BaselineConfig::default() };
        let x = ExchangeConfig::default();
        // Robot 1 keeps every member, so it re-sends members robot 2 has since evicted.
        let mut a = BaselineGallery::new(RobotId(1), 4, BaselineConfig::default(), x.clone());
        let mut b = BaselineGallery::new(RobotId(2), 4, cfg, x);
        for i in 0..5u64 {
            a.observe(SimTime(i), obs(&at(0, i as f32), i, None));
            a.observe(SimTime(i), obs(&at(2, i as f32), 10 + i, None));
            for axis in [0, 1] {
                let mut o = obs(&at(axis, -(i as f32)), 100 + 2 * i + axis as u64, None);
                o.meta.origin = RobotId(2);
                b.observe(SimTime(i), o);
            }
        }
        let offer = a.offer(SimTime(5), &OfferRequest::all(true, false));
        let r = b.merge(SimTime(5), &offer);
        assert_eq!((r.classes_merged, r.classes_added), (1, 1), "{r:?}");
        (a, b)
    }

    #[test]
    fn a_restored_baseline_decides_and_offers_as_before() {
        let (mut a, mut b) = worked();
        let state = b.export();
        assert_eq!(state.masses.len(), 3);
        assert_eq!(state.aliases.len(), 2);
        assert!(state.aliases.iter().all(|al| al.remote.origin == RobotId(1) && al.fused == 5), "{:?}", state.aliases);
        let mut back = BaselineGallery::new(RobotId(2), 4, b.cfg.clone(), b.xcfg.clone());
        back.restore(SimTime(6), &state).unwrap();
        assert_eq!(back.export(), state);
        // The echo rule survived: to robot 1, the fused cluster leaves robot 1's mass out, and
        // the cluster adopted from robot 1 has nothing else to send.
        let to_a = OfferRequest { to: Some(RobotId(1)), ..OfferRequest::all(true, false) };
        let sizes = |g: &mut BaselineGallery| {
            let mut v: Vec<(ClassKey, u32)> = g
                .offer(SimTime(7), &to_a)
                .chunks
                .into_iter()
                .filter_map(|c| match c.item {
                    Item::Class(s) => Some((s.key, s.size)),
                    _ => None,
                })
                .collect();
            v.sort();
            v
        };
        let (before, after) = (sizes(&mut b), sizes(&mut back));
        assert_eq!(
            after,
            vec![(ClassKey { origin: RobotId(2), counter: 0 }, 5), (ClassKey { origin: RobotId(2), counter: 1 }, 5)]
        );
        assert_eq!(before, after);
        // From here on both decide the same: new samples, and robot 1's grown clusters (only
        // what grew is fused: the aliases kept their sizes).
        for i in 5..8u64 {
            a.observe(SimTime(i), obs(&at(0, i as f32), i, None));
            let mut o = obs(&at(1, 0.5), 200 + i, None);
            o.meta.origin = RobotId(2);
            assert_eq!(b.observe(SimTime(i), o.clone()), back.observe(SimTime(i), o));
        }
        let offer = a.offer(SimTime(9), &OfferRequest::all(true, false));
        assert_eq!(b.merge(SimTime(9), &offer), back.merge(SimTime(9), &offer));
        assert_eq!(b.snapshot(), back.snapshot());
        assert_eq!(b.masses(), back.masses());
        // A repeated offer adds nothing to the restored gallery either.
        assert!(!back.merge(SimTime(10), &offer).changed());
    }

    #[test]
    fn a_state_of_another_method_or_a_bad_mass_is_refused_whole() {
        let (_, b) = worked();
        let state = b.export();
        let fresh = || BaselineGallery::new(RobotId(2), 4, BaselineConfig::default(), ExchangeConfig::default());
        // Swarm-ReID's state: members but no mass.
        let mut g = fresh();
        let members_only = GalleryState { masses: Vec::new(), ..state.clone() };
        assert_eq!(g.restore(SimTime(0), &members_only), Err(RestoreError::WrongMethod("the baseline")));
        // And the baseline's state into Swarm-ReID.
        let mut s = crate::gallery::SwarmReidGallery::new(
            RobotId(2),
            4,
            crate::config::GalleryConfig::default(),
            ExchangeConfig::default(),
        );
        assert_eq!(s.restore(SimTime(0), &state), Err(RestoreError::WrongMethod("swarm-reid")));
        for (what, broken) in [
            ("nan", {
                let mut t = state.clone();
                t.masses[1].sum[0] = f64::NAN;
                t
            }),
            ("short", {
                let mut t = state.clone();
                t.masses[0].sum.pop();
                t
            }),
            ("peer over", {
                let mut t = state.clone();
                let m = t.masses.iter_mut().find(|m| !m.from_peers.is_empty()).unwrap();
                m.from_peers[0].absorbed = m.absorbed + 1;
                t
            }),
            ("twice", {
                let mut t = state.clone();
                let again = t.masses[0].clone();
                t.masses.push(again);
                t
            }),
            ("members twice", {
                let mut t = state.clone();
                let again = t.snapshot.classes[0].clone();
                t.snapshot.classes.push(again);
                t
            }),
            ("orphan members", {
                let mut t = state.clone();
                t.masses.remove(0);
                t
            }),
        ] {
            let mut g = fresh();
            assert!(matches!(g.restore(SimTime(0), &broken), Err(RestoreError::BadClass { .. })), "{what}");
            assert_eq!((g.class_count(), g.sample_count(), g.masses().len()), (0, 0, 0), "{what}");
            assert!(g.aliases().is_empty() && g.seen().is_empty() && g.stats().evictions == 0, "{what}");
        }
        // Restored under a smaller memory: the newest members stay.
        let mut small = BaselineGallery::new(
            RobotId(2),
            4,
            BaselineConfig { memory_per_cluster: 1, ..BaselineConfig::default() },
            ExchangeConfig::default(),
        );
        small.restore(SimTime(0), &state).unwrap();
        let kept = small.snapshot();
        for (c, full) in kept.classes.iter().zip(&state.snapshot.classes) {
            assert_eq!(c.members.as_slice(), &full.members[full.members.len() - 1..]);
        }
    }
}
