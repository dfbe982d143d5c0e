//! The sans-IO robot node (the quinn-proto pattern): one robot's gallery, its view of its peers,
//! its radio and its exchange schedule, driven by events with the time as an argument.
//!
//! Drivers (the in-process simulator, the zenoh daemon) deliver every message and carry out
//! what the node returns; neither makes a decision of its own, so both compute the same
//! galleries by construction:
//! - [`Node::set_pose`]: the robot's pose for this instant (before its peers' beacons);
//! - [`Node::on_peer`]: a peer's beacon (pose and digest) or its departure;
//! - [`Node::on_step`]: this step's observations; returns the meetings that started or ended
//!   and the offer messages the links carry now;
//! - [`Node::on_offer`]: a peer's offer message, gated and merged;
//! - [`Node::beacon`]: the digest this robot's beacon carries;
//! - [`Node::poll_timeout`]: when the node next has something to send.
//!
//! **The radio** (when simulated; [`Radio`]) gates beacons on receipt, offers on send and on
//! receipt, from the poses the beacons carry: a peer is in a meeting while its beacons arrive.
//! A link of limited capacity (`link_bytes_per_sec`) accrues a byte budget while the meeting
//! lasts; an offer waits in the link's queue as chunks in priority order and a chunk goes once
//! the budget covers it; what is still queued when the meeting ends is lost (counted).
//!
//! **Anti-entropy.** Every beacon carries a [`Digest`]: per sender, the stamp through which
//! this robot holds each tier of that sender's offers. At each exchange a node offers what the
//! peer's latest digest lacks, so a lost message is re-sent because the digest still lacks it,
//! and nothing the peer holds is sent again. A digest claiming more than was published (a lie,
//! garbage, or an earlier incarnation of ours) is not believed: the peer gets everything.

use crate::engine::{Decision, Engine};
use crate::ids::{RobotId, SimTime};
use crate::offer::{Chunk, Digest, DigestEntry, MergeReport, Offer, OfferRequest};
use crate::radio::{Kind, Link, Radio};
use crate::sample::Observation;
use std::collections::{BTreeMap, VecDeque};

/// Entries a digest carries, and senders a node keeps track of, at most.
pub const MAX_DIGEST_ENTRIES: usize = 256;

/// A robot's pose in the world frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose {
    pub x_m: f64,
    pub y_m: f64,
    pub heading_rad: f64,
}

impl Pose {
    pub fn distance_m(&self, other: &Pose) -> f64 {
        (self.x_m - other.x_m).hypot(self.y_m - other.y_m)
    }
}

/// What robots exchange (paper Table IV).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Strategy {
    None,
    Galleries,
    Unknowns,
    #[default]
    Both,
}

impl Strategy {
    pub fn galleries(self) -> bool {
        matches!(self, Strategy::Galleries | Strategy::Both)
    }
    pub fn unknowns(self) -> bool {
        matches!(self, Strategy::Unknowns | Strategy::Both)
    }
}

/// The exchange schedule.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NodeConfig {
    pub strategy: Strategy,
    /// *chosen*: while a meeting lasts, offer what the peer lacks this often (and at its start).
    pub exchange_period_secs: f64,
    /// *chosen*: a peer not heard from for this long is treated as gone.
    pub peer_timeout_secs: f64,
}

impl Default for NodeConfig {
    fn default() -> Self {
        NodeConfig { strategy: Strategy::Both, exchange_period_secs: 2.0, peer_timeout_secs: 5.0 }
    }
}

impl NodeConfig {
    pub fn check(&self, c: &mut crate::config::Checker) {
        c.range_open_low("exchange_period_secs", self.exchange_period_secs, 0.0, 1e9);
        c.range_open_low("peer_timeout_secs", self.peer_timeout_secs, 0.0, 1e9);
    }
}

/// What a beacon carries.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Beacon {
    pub pose: Pose,
    pub digest: Digest,
}

/// One direction of a link: the queue of chunks and the byte budget.
#[derive(Clone, Debug, Default)]
struct LinkQueue {
    chunks: VecDeque<Chunk>,
    budget: f64,
    accrued_at: SimTime,
    /// The offer in the queue lost no message so far.
    intact: bool,
}

#[derive(Clone, Debug, Default)]
struct PeerView {
    /// The pose its last beacon carried (heard or not: the simulated radio needs it).
    pose: Option<Pose>,
    /// When a beacon of it last got through.
    heard_at: Option<SimTime>,
    meeting_since: Option<SimTime>,
    next_exchange: SimTime,
    /// Per tier, the stamp through which it holds ours (its last digest, believed).
    has: [u64; 4],
    link: LinkQueue,
}

/// What the driver must carry out.
#[derive(Clone, Debug, PartialEq)]
pub enum Outgoing {
    Offer { to: RobotId, offer: Offer },
    MeetingStarted { peer: RobotId, at: SimTime },
    MeetingEnded { peer: RobotId, started_at: SimTime, at: SimTime },
}

/// What crossed (or failed to cross) one robot's radio: sends counted by the sender, receipts
/// by the receiver. On the wire in the lockstep `Ack` (field order is its wire format).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Traffic {
    /// Offer messages received through the gate and merged...
    pub offers_delivered: u64,
    /// ...and their payload bytes.
    pub offer_bytes: u64,
    /// Offer messages the radio dropped on send.
    pub offers_lost: u64,
    pub beacons_delivered: u64,
    pub beacons_lost: u64,
    /// Offers built (each a queue of chunks)...
    pub offers_built: u64,
    /// ...of which every chunk went out and no message was lost.
    pub offers_complete: u64,
    /// Chunks still queued when their meeting ended, and their bytes.
    pub chunks_dropped: u64,
    pub bytes_dropped: u64,
    /// Digests about us not believed (claimed more than we published, or another epoch).
    pub digests_refused: u64,
    /// Of `offer_bytes`, per tier (new classes, headers, members, unknowns).
    pub bytes_by_tier: [u64; 4],
}

impl Traffic {
    pub fn add(&mut self, o: &Traffic) {
        self.offers_delivered += o.offers_delivered;
        self.offer_bytes += o.offer_bytes;
        self.offers_lost += o.offers_lost;
        self.beacons_delivered += o.beacons_delivered;
        self.beacons_lost += o.beacons_lost;
        self.offers_built += o.offers_built;
        self.offers_complete += o.offers_complete;
        self.chunks_dropped += o.chunks_dropped;
        self.bytes_dropped += o.bytes_dropped;
        self.digests_refused += o.digests_refused;
        for (a, b) in self.bytes_by_tier.iter_mut().zip(&o.bytes_by_tier) {
            *a += b;
        }
    }
}

/// Counters of the node's own decisions (the engine has its own [`crate::Stats`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct NodeStats {
    pub offers_sent: u64,
    pub offers_received: u64,
    /// Offers from a peer outside the gate (or never heard): dropped.
    pub offers_out_of_range: u64,
    /// Offers received while the strategy is `none`: dropped.
    pub offers_ignored: u64,
    pub meetings: u64,
    pub traffic: Traffic,
}

/// One robot.
pub struct Node {
    robot: RobotId,
    cfg: NodeConfig,
    engine: Box<dyn Engine>,
    radio: Option<Radio>,
    /// This incarnation's stamp space: digests of another epoch say nothing about us.
    epoch: u64,
    pose: Pose,
    peers: BTreeMap<RobotId, PeerView>,
    /// What we hold of each sender's offers.
    received: BTreeMap<RobotId, DigestEntry>,
    stats: NodeStats,
}

impl std::fmt::Debug for Node {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Node").field("robot", &self.robot).field("peers", &self.peers.len()).finish_non_exhaustive()
    }
}

impl Node {
    /// A node; `radio` is the simulated radio (`None`: a real robot, whose real radio is the
    /// gate: everything delivered is in range, at unlimited capacity).
    pub fn new(cfg: NodeConfig, engine: Box<dyn Engine>, pose: Pose, radio: Option<Radio>) -> Node {
        Node {
            robot: engine.robot(),
            cfg,
            engine,
            radio,
            epoch: 0,
            pose,
            peers: BTreeMap::new(),
            received: BTreeMap::new(),
            stats: NodeStats::default(),
        }
    }

    /// Set this incarnation's epoch (a daemon: its start time), so that peers' digests of an
    /// earlier incarnation are not taken for this one's.
    pub fn with_epoch(mut self, epoch: u64) -> Node {
        self.epoch = epoch;
        self
    }

    pub fn robot(&self) -> RobotId {
        self.robot
    }

    pub fn engine(&self) -> &dyn Engine {
        self.engine.as_ref()
    }

    /// The engine, to drive it directly (tests, tools); offers built this way bypass the
    /// node's digests and links.
    pub fn engine_mut(&mut self) -> &mut dyn Engine {
        self.engine.as_mut()
    }

    pub fn stats(&self) -> NodeStats {
        self.stats
    }

    /// Resume the engine from a persisted state (see [`Engine::restore`]).
    pub fn restore(&mut self, now: SimTime, state: &crate::engine::GalleryState) -> Result<(), crate::RestoreError> {
        self.engine.restore(now, state)
    }

    /// Forget every peer without ending meetings: the clock is starting again (a new run of a
    /// simulated world), so the peers' times no longer compare with the new ones.
    pub fn reset_peers(&mut self) {
        self.peers.clear();
        self.received.clear();
    }

    /// Peers known (heard within the time-out) and peers in a meeting now.
    pub fn peer_counts(&self) -> (usize, usize) {
        let known = self.peers.values().filter(|v| v.heard_at.is_some()).count();
        (known, self.peers.values().filter(|v| v.meeting_since.is_some()).count())
    }

    /// The robot's pose now (the radio gates what arrives from here on against it).
    pub fn set_pose(&mut self, pose: Pose) {
        self.pose = pose;
    }

    /// What this robot's beacon carries: what it holds of every sender it heard from.
    pub fn beacon(&self) -> Beacon {
        Beacon { pose: self.pose, digest: Digest { entries: self.received.values().copied().collect() } }
    }

    /// Whether [`Node::on_step`] at `now` certainly sends `peer` nothing, whatever beacons
    /// arrive before it: no communication at all, or a meeting under way whose next offer is
    /// not due by `now` and whose link has nothing queued. (A beacon never moves a meeting's
    /// next offer nor queues anything; a new or renewed meeting offers at once, and a queue may
    /// send whenever its budget covers the next chunk, so those are never certain.) The lockstep
    /// tells such a peer in its beacon, and the peer does not wait for this step's exchange.
    pub fn sends_nothing_to(&self, now: SimTime, peer: RobotId) -> bool {
        if self.cfg.strategy == Strategy::None {
            return true;
        }
        self.peers
            .get(&peer)
            .is_some_and(|v| v.meeting_since.is_some() && now < v.next_exchange && v.link.chunks.is_empty())
    }

    /// Does the simulated radio carry this message?
    fn gate(&self, kind: Kind, from: RobotId, to: RobotId, at: SimTime, from_pose: &Pose, to_pose: &Pose) -> bool {
        self.radio.as_ref().is_none_or(|r| r.delivers(Link { kind, from, to, at }, from_pose, to_pose))
    }

    /// A peer's beacon (`Some`) or its departure (`None`).
    pub fn on_peer(&mut self, now: SimTime, peer: RobotId, beacon: Option<Beacon>) -> Vec<Outgoing> {
        if peer == self.robot {
            return Vec::new();
        }
        let Some(b) = beacon else { return self.forget(now, peer).into_iter().collect() };
        let heard = self.gate(Kind::Beacon, peer, self.robot, now, &b.pose, &self.pose);
        let view = self.peers.entry(peer).or_default();
        view.pose = Some(b.pose);
        if !heard {
            self.stats.traffic.beacons_lost += 1;
            return Vec::new();
        }
        self.stats.traffic.beacons_delivered += 1;
        view.heard_at = Some(now);
        // What it holds of ours, if believable: our epoch, and nothing we never published.
        let heads = self.engine.tier_heads();
        view.has = match b.digest.entries.iter().take(MAX_DIGEST_ENTRIES).find(|e| e.robot == self.robot) {
            None => [0; 4],
            Some(e) if e.epoch == self.epoch && e.through.iter().zip(&heads).all(|(t, h)| t <= h) => e.through,
            Some(_) => {
                self.stats.traffic.digests_refused += 1;
                [0; 4]
            }
        };
        Vec::new()
    }

    fn forget(&mut self, now: SimTime, peer: RobotId) -> Option<Outgoing> {
        let mut view = self.peers.remove(&peer)?;
        self.drop_queue(&mut view.link);
        view.meeting_since.map(|started_at| Outgoing::MeetingEnded { peer, started_at, at: now })
    }

    /// The meeting ended: what is still queued is lost.
    fn drop_queue(&mut self, link: &mut LinkQueue) {
        let t = &mut self.stats.traffic;
        t.chunks_dropped += link.chunks.len() as u64;
        t.bytes_dropped += link.chunks.iter().map(|c| c.cost_bytes() as u64).sum::<u64>();
        *link = LinkQueue::default();
    }

    /// The robot's step: its pose, then its observations, then the meetings and offers due.
    pub fn on_step(
        &mut self,
        now: SimTime,
        pose: Pose,
        observations: Vec<Observation>,
    ) -> (Vec<Decision>, Vec<Outgoing>) {
        self.pose = pose;
        let decisions = observations.into_iter().map(|o| self.engine.observe(now, o)).collect();
        let mut out = Vec::new();
        let timeout = self.cfg.peer_timeout_secs;
        let silent: Vec<RobotId> = self
            .peers
            .iter()
            .filter(|(_, v)| v.heard_at.is_none_or(|h| now.saturating_since(h) > timeout))
            .map(|(&p, _)| p)
            .collect();
        for p in silent {
            out.extend(self.forget(now, p));
        }
        let ids: Vec<RobotId> = self.peers.keys().copied().collect();
        for peer in ids {
            let Some(mut view) = self.peers.remove(&peer) else { continue };
            if view.meeting_since.is_none() {
                view.meeting_since = Some(now);
                view.next_exchange = now;
                view.link = LinkQueue { accrued_at: now, ..LinkQueue::default() };
                self.stats.meetings += 1;
                out.push(Outgoing::MeetingStarted { peer, at: now });
            }
            self.exchange(now, peer, &mut view, &mut out);
            self.peers.insert(peer, view);
        }
        (decisions, out)
    }

    /// One meeting's link at `now`: accrue the budget, queue a new offer when one is due and the
    /// queue is empty, send what the budget covers.
    fn exchange(&mut self, now: SimTime, peer: RobotId, view: &mut PeerView, out: &mut Vec<Outgoing>) {
        if self.cfg.strategy == Strategy::None {
            return;
        }
        let rate = self.radio.as_ref().and_then(|r| r.config().link_bytes_per_sec);
        let due = now >= view.next_exchange;
        if due {
            view.next_exchange = SimTime(now.0 + SimTime::from_secs_f64(self.cfg.exchange_period_secs).0);
        }
        let link = &mut view.link;
        link.budget += rate.map_or(f64::INFINITY, |r| r * now.saturating_since(link.accrued_at));
        link.accrued_at = now;
        // A new offer only once the last one has gone: what the peer lacks then.
        if due && link.chunks.is_empty() {
            let req = OfferRequest {
                to: Some(peer),
                after: view.has,
                galleries: self.cfg.strategy.galleries(),
                unknowns: self.cfg.strategy.unknowns(),
            };
            let offer = self.engine.offer(now, &req);
            if !offer.is_empty() {
                self.stats.traffic.offers_built += 1;
                link.chunks.extend(offer.chunks);
                link.intact = true;
            }
        }
        let mut chunks = Vec::new();
        while let Some(c) = link.chunks.front() {
            let cost = c.cost_bytes() as f64;
            if cost > link.budget {
                break;
            }
            link.budget -= cost;
            chunks.extend(link.chunks.pop_front());
        }
        if link.chunks.is_empty() {
            // Air time not used now cannot be used later.
            link.budget = 0.0;
        }
        if chunks.is_empty() {
            return;
        }
        let to_pose = view.pose.unwrap_or_default();
        let delivered = self.gate(Kind::Offer, self.robot, peer, now, &self.pose, &to_pose);
        let link = &mut view.link;
        if delivered {
            self.stats.offers_sent += 1;
            if link.chunks.is_empty() && link.intact {
                self.stats.traffic.offers_complete += 1;
            }
            let offer = Offer { from: self.robot, created_at: now, epoch: self.epoch, chunks };
            out.push(Outgoing::Offer { to: peer, offer });
        } else {
            self.stats.traffic.offers_lost += 1;
            link.intact = false;
        }
    }

    /// A peer's offer message: dropped (and counted) when the peer is outside the gate, else
    /// merged, and what it completes of the sender's tiers recorded for our digest.
    pub fn on_offer(&mut self, now: SimTime, offer: &Offer) -> Option<MergeReport> {
        self.stats.offers_received += 1;
        if self.cfg.strategy == Strategy::None {
            self.stats.offers_ignored += 1;
            return None;
        }
        let from_pose = self.peers.get(&offer.from).and_then(|v| v.heard_at.and(v.pose));
        let Some(from_pose) = from_pose else {
            self.stats.offers_out_of_range += 1;
            return None;
        };
        if !self.gate(Kind::Offer, offer.from, self.robot, now, &from_pose, &self.pose) {
            self.stats.offers_out_of_range += 1;
            return None;
        }
        let report = self.engine.merge(now, offer);
        self.stats.traffic.offers_delivered += 1;
        self.stats.traffic.offer_bytes += offer.payload_bytes() as u64;
        for c in &offer.chunks {
            self.stats.traffic.bytes_by_tier[c.tier.index()] += c.cost_bytes() as u64;
        }
        self.note_received(offer);
        Some(report)
    }

    /// Advance our record of `offer.from`'s tiers over the chunks that continue it.
    fn note_received(&mut self, offer: &Offer) {
        if !self.received.contains_key(&offer.from) && self.received.len() >= MAX_DIGEST_ENTRIES {
            return; // it will send again what we do not record
        }
        let e = self.received.entry(offer.from).or_insert(DigestEntry {
            robot: offer.from,
            epoch: offer.epoch,
            through: [0; 4],
        });
        if e.epoch != offer.epoch {
            *e = DigestEntry { robot: offer.from, epoch: offer.epoch, through: [0; 4] };
        }
        for c in &offer.chunks {
            let t = &mut e.through[c.tier.index()];
            if *t >= c.after && c.stamp > *t {
                *t = c.stamp;
            }
        }
    }

    /// When the node next wants to send something, if a meeting is on: the next exchange, or
    /// when the budget will cover the next queued chunk.
    pub fn poll_timeout(&self) -> Option<SimTime> {
        if self.cfg.strategy == Strategy::None {
            return None;
        }
        let rate = self.radio.as_ref().and_then(|r| r.config().link_bytes_per_sec);
        self.peers
            .values()
            .filter(|v| v.meeting_since.is_some())
            .map(|v| match (v.link.chunks.front(), rate) {
                (Some(c), Some(r)) => {
                    let wait = (c.cost_bytes() as f64 - v.link.budget).max(0.0) / r;
                    SimTime(v.link.accrued_at.0 + SimTime::from_secs_f64(wait).0).min(v.next_exchange)
                }
                _ => v.next_exchange,
            })
            .min()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ExchangeConfig, GalleryConfig};
    use crate::gallery::SwarmReidGallery;
    use crate::ids::ObservationId;
    use crate::offer::Tier;
    use crate::radio::RadioConfig;
    use crate::sample::SampleMeta;
    use crate::synth::SplitMix64;

    const D: usize = 16;

    fn node(robot: u32, strategy: Strategy, x: f64) -> Node {
        let cfg = GalleryConfig { min_class_size: 3, min_classes: 2, cluster_every: 5, ..GalleryConfig::default() };
        let g = SwarmReidGallery::new(RobotId(robot), D, cfg, ExchangeConfig::default());
        let radio = RadioConfig { radius_m: Some(5.0), link_bytes_per_sec: None, ..RadioConfig::default() };
        Node::new(NodeConfig { strategy, ..NodeConfig::default() }, Box::new(g), pose(x), Some(Radio::new(radio, 1)))
    }

    fn pose(x: f64) -> Pose {
        Pose { x_m: x, y_m: 0.0, heading_rad: 0.0 }
    }

    /// Observations of person `p` (axis p of the space) by `robot`.
    fn seen(rng: &mut SplitMix64, robot: u32, p: usize, n: usize, id: &mut u64) -> Vec<Observation> {
        (0..n)
            .map(|_| {
                let mut v: Vec<f32> = (0..D).map(|j| if j == p { 1.0 } else { 0.01 * rng.normal() as f32 }).collect();
                crate::kernels::normalize(&mut v);
                *id += 1;
                let meta = SampleMeta {
                    id: ObservationId(*id),
                    origin: RobotId(robot),
                    joints_visible: 17,
                    observed_at: SimTime(*id),
                    track: None,
                };
                Observation { embedding: v, meta }
            })
            .collect()
    }

    /// Step both nodes at `t` and deliver their offers to each other.
    fn step(
        a: &mut Node,
        b: &mut Node,
        t: f64,
        xa: f64,
        xb: f64,
        obs: (Vec<Observation>, Vec<Observation>),
    ) -> Vec<Outgoing> {
        let now = SimTime::from_secs_f64(t);
        a.set_pose(pose(xa));
        b.set_pose(pose(xb));
        let (ba, bb) = (a.beacon(), b.beacon());
        a.on_peer(now, b.robot(), Some(bb));
        b.on_peer(now, a.robot(), Some(ba));
        let (_, oa) = a.on_step(now, pose(xa), obs.0);
        let (_, ob) = b.on_step(now, pose(xb), obs.1);
        for o in oa.iter().chain(&ob) {
            if let Outgoing::Offer { to, offer } = o {
                if *to == b.robot() {
                    b.on_offer(now, offer)
                } else {
                    a.on_offer(now, offer)
                };
            }
        }
        oa.into_iter().chain(ob).collect()
    }

    #[test]
    fn robots_in_range_exchange_and_agree_on_swarm_ids() {
        let mut rng = SplitMix64::new(5);
        let (mut a, mut b) = (node(1, Strategy::Both, 0.0), node(2, Strategy::Both, 20.0));
        let mut id = 0;
        // Apart: A sees people 0 and 1, B sees people 1 and 2. No meeting, no offers.
        for k in 0..6 {
            let oa = [seen(&mut rng, 1, 0, 2, &mut id), seen(&mut rng, 1, 1, 2, &mut id)].concat();
            let ob = [seen(&mut rng, 2, 1, 2, &mut id), seen(&mut rng, 2, 2, 2, &mut id)].concat();
            let out = step(&mut a, &mut b, k as f64, 0.0, 20.0, (oa, ob));
            assert!(out.is_empty(), "{out:?}");
        }
        assert_eq!(a.engine().class_count(), 2);
        assert_eq!(b.engine().class_count(), 2);
        // Together: a meeting starts and both offer at once.
        let out = step(&mut a, &mut b, 6.0, 0.0, 3.0, (vec![], vec![]));
        assert_eq!(out.iter().filter(|o| matches!(o, Outgoing::MeetingStarted { .. })).count(), 2);
        assert_eq!(out.iter().filter(|o| matches!(o, Outgoing::Offer { .. })).count(), 2);
        // Both now know all three people; person 1 carries one swarm id on both robots.
        assert_eq!(a.engine().class_count(), 3);
        assert_eq!(b.engine().class_count(), 3);
        let ids = |n: &Node| {
            let mut v: Vec<_> = n.engine().snapshot().classes.iter().map(|c| c.swarm_id).collect();
            v.sort();
            v
        };
        assert_eq!(ids(&a), ids(&b));
        // The next exchange falls due one period after the meeting's first.
        assert_eq!(a.poll_timeout(), Some(SimTime::from_secs_f64(8.0)));
        // Within the exchange period nothing is offered again; after it, only news (none).
        let out = step(&mut a, &mut b, 7.0, 0.0, 3.0, (vec![], vec![]));
        assert!(out.iter().all(|o| !matches!(o, Outgoing::Offer { .. })));
        let out = step(&mut a, &mut b, 8.5, 0.0, 3.0, (vec![], vec![]));
        assert!(out.iter().all(|o| !matches!(o, Outgoing::Offer { .. })), "{out:?}");
        // Apart again: no beacon gets through, and once the peers time out (5 s after the last
        // beacon heard) the meeting ends on both sides.
        let out = step(&mut a, &mut b, 9.0, 0.0, 30.0, (vec![], vec![]));
        assert!(out.is_empty(), "{out:?}");
        let out = step(&mut a, &mut b, 13.6, 0.0, 30.0, (vec![], vec![]));
        assert_eq!(out.iter().filter(|o| matches!(o, Outgoing::MeetingEnded { .. })).count(), 2);
    }

    /// A class that B adopts from A in the same instant as B's offer to C reaches C at B's next
    /// exchange (A and C are out of each other's range).
    #[test]
    fn gossip_forwards_what_arrived_in_the_same_instant() {
        let mut rng = SplitMix64::new(8);
        let mut nodes =
            [node(1, Strategy::Galleries, 0.0), node(2, Strategy::Galleries, 4.0), node(3, Strategy::Galleries, 8.0)];
        let xs = [0.0, 4.0, 8.0];
        let mut id = 0;
        // Each robot knows its own two people: axes 0-1 (A), 2-3 (B), 4-5 (C).
        for t in 0..6 {
            for (r, n) in nodes.iter_mut().enumerate() {
                let obs = [
                    seen(&mut rng, r as u32 + 1, 2 * r, 2, &mut id),
                    seen(&mut rng, r as u32 + 1, 2 * r + 1, 2, &mut id),
                ]
                .concat();
                n.on_step(SimTime::from_secs_f64(t as f64), pose(xs[r]), obs);
            }
        }
        for t in [6.0, 8.0, 10.0] {
            let now = SimTime::from_secs_f64(t);
            // Every beacon is delivered; the radio (a disc of 5 m) keeps A and C apart.
            let beacons: Vec<Beacon> = nodes.iter().map(Node::beacon).collect();
            for a in 0..3 {
                for b in 0..3 {
                    if a != b {
                        let from = nodes[a].robot();
                        nodes[b].on_peer(now, from, Some(beacons[a].clone()));
                    }
                }
            }
            let mut offers = Vec::new();
            for (r, n) in nodes.iter_mut().enumerate() {
                let (_, out) = n.on_step(now, pose(xs[r]), vec![]);
                offers.extend(out.into_iter().filter_map(|o| match o {
                    Outgoing::Offer { to, offer } => Some((to, offer)),
                    _ => None,
                }));
            }
            for (to, offer) in offers {
                nodes[to.0 as usize - 1].on_offer(now, &offer);
            }
        }
        assert_eq!(nodes[1].engine().class_count(), 6, "B knows everyone");
        assert_eq!(nodes[2].engine().class_count(), 6, "C learnt A's people through B");
    }

    #[test]
    fn offers_from_out_of_range_peers_are_dropped() {
        let mut rng = SplitMix64::new(6);
        let mut a = node(1, Strategy::Both, 0.0);
        let mut b = node(2, Strategy::Both, 0.0);
        let mut id = 0;
        for k in 0..6 {
            step(&mut a, &mut b, k as f64, 0.0, 50.0, (seen(&mut rng, 1, 0, 3, &mut id), vec![]));
        }
        let offer = a.engine.offer(SimTime(9), &OfferRequest::all(true, false));
        assert!(b.on_offer(SimTime(10), &offer).is_none());
        assert_eq!(b.stats().offers_out_of_range, 1);
        assert_eq!(b.engine().class_count(), 0);
    }

    #[test]
    fn without_communication_a_node_is_a_lone_robot() {
        let mut rng = SplitMix64::new(7);
        let mut id = 0;
        let streams: Vec<Vec<Observation>> = (0..8).map(|k| seen(&mut rng, 1, k % 3, 3, &mut id)).collect();
        let mut lone = node(1, Strategy::None, 0.0);
        for (k, obs) in streams.iter().enumerate() {
            lone.on_step(SimTime::from_secs_f64(k as f64), pose(0.0), obs.clone());
        }
        let (mut a, mut b) = (node(1, Strategy::None, 0.0), node(2, Strategy::None, 1.0));
        for (k, obs) in streams.iter().enumerate() {
            let other = seen(&mut rng, 2, 3 + k % 2, 3, &mut id);
            let out = step(&mut a, &mut b, k as f64, 0.0, 1.0, (obs.clone(), other));
            assert!(out.iter().all(|o| !matches!(o, Outgoing::Offer { .. })));
        }
        assert_eq!(a.engine().snapshot(), lone.engine().snapshot());
    }

    fn node_with(robot: u32, strategy: Strategy, x: f64, radio: RadioConfig) -> Node {
        let cfg = GalleryConfig { min_class_size: 3, min_classes: 2, cluster_every: 5, ..GalleryConfig::default() };
        let g = SwarmReidGallery::new(RobotId(robot), D, cfg, ExchangeConfig::default());
        Node::new(NodeConfig { strategy, ..NodeConfig::default() }, Box::new(g), pose(x), Some(Radio::new(radio, 1)))
    }

    /// `step`, with the driver choosing which offers reach their peer (a real network's loss).
    fn step_keeping(
        a: &mut Node,
        b: &mut Node,
        t: f64,
        obs: (Vec<Observation>, Vec<Observation>),
        keep: &mut dyn FnMut(&Offer) -> bool,
    ) -> Vec<Offer> {
        let now = SimTime::from_secs_f64(t);
        let (ba, bb) = (a.beacon(), b.beacon());
        a.on_peer(now, b.robot(), Some(bb));
        b.on_peer(now, a.robot(), Some(ba));
        let (_, oa) = a.on_step(now, pose(0.0), obs.0);
        let (_, ob) = b.on_step(now, pose(1.0), obs.1);
        let mut sent = Vec::new();
        for o in oa.into_iter().chain(ob) {
            if let Outgoing::Offer { to, offer } = o {
                if keep(&offer) {
                    if to == b.robot() {
                        b.on_offer(now, &offer)
                    } else {
                        a.on_offer(now, &offer)
                    };
                }
                sent.push(offer);
            }
        }
        sent
    }

    /// Robot 1 knowing people 0 and 1, robot 2 knowing nobody yet.
    fn one_knows_two(rng: &mut SplitMix64, radio: RadioConfig) -> (Node, Node, u64) {
        let mut a = node_with(1, Strategy::Both, 0.0, radio.clone());
        let b = node_with(2, Strategy::Both, 1.0, radio);
        let mut id = 0;
        for k in 0..6 {
            let obs = [seen(rng, 1, 0, 2, &mut id), seen(rng, 1, 1, 2, &mut id)].concat();
            a.on_step(SimTime::from_secs_f64(k as f64), pose(0.0), obs);
        }
        (a, b, id)
    }

    fn open_radio() -> RadioConfig {
        RadioConfig { radius_m: Some(5.0), link_bytes_per_sec: None, ..RadioConfig::default() }
    }

    /// What the lockstep tells a peer in its beacon (nothing comes this step) holds: over
    /// meetings that begin, last, break off and begin again, on an open link and on one of
    /// little capacity, with new people seen as they go, a node never sends a peer anything in
    /// a step it said it would not; and it says so in most steps of a meeting.
    #[test]
    fn a_peer_told_that_nothing_comes_gets_nothing() {
        for capacity in [None, Some(300.0)] {
            let mut rng = SplitMix64::new(16);
            let radio = RadioConfig { link_bytes_per_sec: capacity, ..open_radio() };
            let (mut a, mut b, mut id) = one_knows_two(&mut rng, radio);
            let (mut quiet, mut steps) = (0, 0);
            for k in 0..300 {
                let t = 10.0 + 0.2 * k as f64;
                let now = SimTime::from_secs_f64(t);
                // Together, apart for 12 s (past the peer time-out), together again.
                let xb = if (100..160).contains(&k) { 50.0 } else { 1.0 };
                let said = [a.sends_nothing_to(now, b.robot()), b.sends_nothing_to(now, a.robot())];
                let obs = if k % 7 == 0 { seen(&mut rng, 2, 2 + k % 5, 2, &mut id) } else { Vec::new() };
                let sent = step(&mut a, &mut b, t, 0.0, xb, (Vec::new(), obs));
                for (i, from) in [RobotId(1), RobotId(2)].into_iter().enumerate() {
                    let offered = sent.iter().any(|o| matches!(o, Outgoing::Offer { offer, .. } if offer.from == from));
                    assert!(!(said[i] && offered), "robot {from:?} said nothing comes at {t} s, then offered");
                    steps += 1;
                    quiet += usize::from(said[i]);
                }
            }
            assert!(quiet * 10 >= steps * 6, "{capacity:?}: {quiet} quiet of {steps}");
        }
        // Without communication nothing is ever sent.
        let lone = node(1, Strategy::None, 0.0);
        assert!(lone.sends_nothing_to(SimTime::ZERO, RobotId(2)));
    }

    #[test]
    fn a_lost_offer_is_sent_again_because_the_digest_still_lacks_it() {
        let mut rng = SplitMix64::new(11);
        let (mut a, mut b, _) = one_knows_two(&mut rng, open_radio());
        // The first exchange is lost on the way (the driver drops it).
        let first = step_keeping(&mut a, &mut b, 10.0, (vec![], vec![]), &mut |o| o.from != RobotId(1));
        let lost: Vec<_> = first.iter().filter(|o| o.from == RobotId(1)).collect();
        assert_eq!(lost.len(), 1);
        assert_eq!(b.engine().class_count(), 0);
        // Within the period nothing goes; at the next exchange the same content goes again.
        assert!(step_keeping(&mut a, &mut b, 11.0, (vec![], vec![]), &mut |_| true).is_empty());
        let again = step_keeping(&mut a, &mut b, 12.0, (vec![], vec![]), &mut |_| true);
        let again: Vec<_> = again.iter().filter(|o| o.from == RobotId(1)).collect();
        assert_eq!(again.len(), 1);
        assert_eq!(again[0].chunks, lost[0].chunks);
        assert_eq!(b.engine().class_count(), 2);
        // Once it arrived, b's digest holds it: nothing more is sent.
        let later = step_keeping(&mut a, &mut b, 14.0, (vec![], vec![]), &mut |_| true);
        assert!(later.iter().all(|o| o.from != RobotId(1)), "{later:?}");
    }

    #[test]
    fn nothing_is_sent_twice() {
        let mut rng = SplitMix64::new(12);
        let (mut a, mut b, mut id) = one_knows_two(&mut rng, open_radio());
        let mut delivered = std::collections::HashSet::new();
        for k in 0..20 {
            // Both keep seeing people (a: 0 and 1; b: 1 and 2), so classes keep changing.
            let oa = seen(&mut rng, 1, k % 2, 2, &mut id);
            let ob = [seen(&mut rng, 2, 1, 2, &mut id), seen(&mut rng, 2, 2, 2, &mut id)].concat();
            for o in step_keeping(&mut a, &mut b, 10.0 + k as f64, (oa, ob), &mut |_| true) {
                for c in &o.chunks {
                    assert!(delivered.insert((o.from, c.tier, c.stamp)), "sent twice: {:?} {:?}", o.from, c.tier);
                }
            }
        }
        assert!(delivered.len() > 4, "{}", delivered.len());
    }

    #[test]
    fn a_digest_claiming_more_than_was_published_is_not_believed() {
        let mut rng = SplitMix64::new(13);
        let (mut a, _, _) = one_knows_two(&mut rng, open_radio());
        let now = SimTime::from_secs_f64(10.0);
        let liar = |epoch: u64, through: [u64; 4]| Beacon {
            pose: pose(1.0),
            digest: Digest { entries: vec![DigestEntry { robot: RobotId(1), epoch, through }] },
        };
        // Claims everything a will ever publish: not believed, counted, a sends all it has.
        a.on_peer(now, RobotId(2), Some(liar(0, [u64::MAX; 4])));
        let (_, out) = a.on_step(now, pose(0.0), vec![]);
        let offer = out.iter().find_map(|o| if let Outgoing::Offer { offer, .. } = o { Some(offer) } else { None });
        assert_eq!(offer.expect("an offer").classes().count(), 2);
        assert_eq!(a.stats().traffic.digests_refused, 1);
        // Another epoch (an earlier incarnation of robot 1) says nothing about this one.
        a.on_peer(SimTime::from_secs_f64(11.0), RobotId(2), Some(liar(7, [1, 0, 0, 0])));
        assert_eq!(a.stats().traffic.digests_refused, 2);
        // A believable claim withholds only what was published so far: a new class still goes.
        let heads = a.engine().tier_heads();
        a.on_peer(SimTime::from_secs_f64(12.0), RobotId(2), Some(liar(0, heads)));
        let mut id = 1000;
        let new_person = seen(&mut rng, 1, 5, 4, &mut id);
        let (_, _) = a.on_step(SimTime::from_secs_f64(12.0), pose(0.0), new_person.clone());
        a.on_peer(SimTime::from_secs_f64(13.0), RobotId(2), Some(liar(0, heads)));
        let mut offered = 0;
        for t in [13.0, 14.0, 15.0, 16.0] {
            let now = SimTime::from_secs_f64(t);
            a.on_peer(now, RobotId(2), Some(liar(0, heads)));
            let more = seen(&mut rng, 1, 5, 4, &mut id);
            let (_, out) = a.on_step(now, pose(0.0), more);
            for o in out {
                if let Outgoing::Offer { offer, .. } = o {
                    offered += offer.chunks.len();
                }
            }
        }
        assert!(offered > 0, "new content is offered despite the claim");
        // A digest of garbage (far too many entries) is read only so far, and costs nothing.
        let junk = Digest {
            entries: (0..100_000u32)
                .map(|r| DigestEntry { robot: RobotId(r + 10), epoch: 3, through: [9; 4] })
                .collect(),
        };
        a.on_peer(SimTime::from_secs_f64(17.0), RobotId(2), Some(Beacon { pose: pose(1.0), digest: junk }));
        assert!(a.beacon().digest.entries.len() <= MAX_DIGEST_ENTRIES);
    }

    #[test]
    fn chunks_cross_a_link_of_limited_capacity_in_priority_order() {
        let mut rng = SplitMix64::new(14);
        let radio = RadioConfig { link_bytes_per_sec: Some(2_000.0), ..open_radio() };
        let (mut a, mut b, mut id) = one_knows_two(&mut rng, radio);
        // An unknown of a's own: halfway between its two people.
        let mut half: Vec<f32> = (0..D).map(|j| if j < 2 { 1.0 } else { 0.0 }).collect();
        crate::kernels::normalize(&mut half);
        id += 1;
        let meta = SampleMeta {
            id: ObservationId(id),
            origin: RobotId(1),
            joints_visible: 17,
            observed_at: SimTime(id),
            track: None,
        };
        a.on_step(SimTime::from_secs_f64(9.0), pose(0.0), vec![Observation { embedding: half, meta }]);
        let mut arrived: Vec<(Tier, usize)> = Vec::new();
        let mut t = 10.0;
        let start = SimTime::from_secs_f64(t);
        while t < 30.0 {
            for o in step_keeping(&mut a, &mut b, t, (vec![], vec![]), &mut |_| true) {
                if o.from == RobotId(1) {
                    let bytes: usize = o.chunks.iter().map(Chunk::cost_bytes).sum();
                    // Never more than the budget accrued since the meeting began.
                    let budget = 2_000.0 * SimTime::from_secs_f64(t).saturating_since(start);
                    let sent: usize = arrived.iter().map(|e| e.1).sum::<usize>() + bytes;
                    assert!(sent as f64 <= budget + 1e-6, "{sent} > {budget}");
                    arrived.extend(o.chunks.iter().map(|c| (c.tier, c.cost_bytes())));
                }
            }
            t += 0.2;
        }
        assert!(arrived.len() >= 3, "{arrived:?}");
        assert!(arrived.windows(2).all(|w| w[0].0 <= w[1].0), "priority order: {arrived:?}");
        assert_eq!(arrived.first().map(|e| e.0), Some(Tier::NewClass));
        assert_eq!(arrived.last().map(|e| e.0), Some(Tier::Unknowns));
        assert_eq!(b.engine().class_count(), 2);
        assert_eq!(a.stats().traffic.offers_complete, 1);
        assert_eq!(a.stats().traffic.chunks_dropped, 0);
    }

    #[test]
    fn what_is_queued_when_a_meeting_ends_is_lost_and_counted() {
        let mut rng = SplitMix64::new(15);
        let radio = RadioConfig { link_bytes_per_sec: Some(120.0), ..open_radio() };
        let (mut a, mut b, _) = one_knows_two(&mut rng, radio);
        // Together for 1 s: 120 B accrue, the offer waits (and what goes out after
        // the peer left is lost on the air).
        for k in 0..5 {
            step_keeping(&mut a, &mut b, 10.0 + 0.2 * k as f64, (vec![], vec![]), &mut |_| true);
        }
        // Apart: no beacon arrives, the peer times out, the queue is dropped.
        let far = pose(50.0);
        for k in 0..40 {
            let now = SimTime::from_secs_f64(11.0 + 0.2 * k as f64);
            let beacon = Beacon { pose: far, digest: b.beacon().digest };
            a.on_peer(now, RobotId(2), Some(beacon));
            a.on_step(now, pose(0.0), vec![]);
        }
        let t = a.stats().traffic;
        assert!(t.chunks_dropped > 0 && t.bytes_dropped > 0, "{t:?}");
        assert!(t.offers_lost > 0, "{t:?}");
        assert_eq!(t.offers_complete, 0);
        assert_eq!(t.offers_built, 1);
        assert_eq!(a.peer_counts(), (0, 0));
    }
}
