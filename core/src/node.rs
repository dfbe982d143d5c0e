//! The sans-IO robot node (the quinn-proto pattern): one robot's gallery, its view of its peers
//! and its exchange schedule, driven by events with the time as an argument.
//!
//! Drivers (the in-process simulator, the zenoh daemon) feed it events and carry out what it
//! returns; neither makes a re-id decision of its own, so both compute the same galleries:
//! - [`Node::on_peer`]: a peer's beacon (its pose) or its departure;
//! - [`Node::on_step`]: the robot's own pose and this step's observations; returns the offers
//!   due to in-range peers and the meetings that started or ended;
//! - [`Node::on_offer`]: a peer's offer, gated and merged;
//! - [`Node::poll_timeout`]: when the next exchange falls due.
//!
//! The radio gate here is the hard disc of `radius_m` between the last known poses, applied on
//! send and on receive; richer radio models (RSSI, loss) live in the driver, which simply does
//! not deliver what they drop.

use crate::engine::{Decision, Engine};
use crate::ids::{RobotId, SimTime};
use crate::offer::{MergeReport, Offer, OfferRequest};
use crate::sample::Observation;
use std::collections::BTreeMap;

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

/// The exchange schedule and the gate.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NodeConfig {
    pub strategy: Strategy,
    /// Communication radius R_c; `None` ("none"; the default): every known peer is in range,
    /// the driver's radio being the gate.
    #[serde(with = "crate::config::opt_limit")]
    pub radius_m: Option<f64>,
    /// *chosen*: while a meeting lasts, offer again this often (and at its start).
    pub exchange_period_secs: f64,
    /// *chosen*: a peer not heard from for this long is treated as gone.
    pub peer_timeout_secs: f64,
}

impl Default for NodeConfig {
    fn default() -> Self {
        NodeConfig { strategy: Strategy::Both, radius_m: None, exchange_period_secs: 2.0, peer_timeout_secs: 5.0 }
    }
}

impl NodeConfig {
    pub fn check(&self, c: &mut crate::config::Checker) {
        if let Some(r) = self.radius_m {
            c.range("radius_m", r, 0.0, 1e9);
        }
        c.range_open_low("exchange_period_secs", self.exchange_period_secs, 0.0, 1e9);
        c.range_open_low("peer_timeout_secs", self.peer_timeout_secs, 0.0, 1e9);
    }
}

#[derive(Clone, Debug, Default)]
struct PeerView {
    pose: Option<Pose>,
    heard_at: SimTime,
    meeting_since: Option<SimTime>,
    next_exchange: SimTime,
    /// Classes updated at or after this time are news to the peer.
    classes_since: SimTime,
    unknowns_after: u64,
}

/// What the driver must carry out.
#[derive(Clone, Debug, PartialEq)]
pub enum Outgoing {
    Offer { to: RobotId, offer: Offer },
    MeetingStarted { peer: RobotId, at: SimTime },
    MeetingEnded { peer: RobotId, started_at: SimTime, at: SimTime },
}

/// Counters of the node's own decisions (the engine has its own [`crate::Stats`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct NodeStats {
    pub offers_sent: u64,
    pub offers_received: u64,
    /// Offers from a peer outside the gate (or of unknown pose): dropped.
    pub offers_out_of_range: u64,
    /// Offers received while the strategy is `none`: dropped.
    pub offers_ignored: u64,
    pub meetings: u64,
}

/// One robot.
pub struct Node {
    robot: RobotId,
    cfg: NodeConfig,
    engine: Box<dyn Engine>,
    pose: Pose,
    peers: BTreeMap<RobotId, PeerView>,
    stats: NodeStats,
}

impl std::fmt::Debug for Node {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Node").field("robot", &self.robot).field("peers", &self.peers.len()).finish_non_exhaustive()
    }
}

impl Node {
    pub fn new(cfg: NodeConfig, engine: Box<dyn Engine>, pose: Pose) -> Node {
        Node { robot: engine.robot(), cfg, engine, pose, peers: BTreeMap::new(), stats: NodeStats::default() }
    }

    pub fn robot(&self) -> RobotId {
        self.robot
    }

    pub fn engine(&self) -> &dyn Engine {
        self.engine.as_ref()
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
    }

    /// Peers known (heard within the time-out) and peers in a meeting now.
    pub fn peer_counts(&self) -> (usize, usize) {
        (self.peers.len(), self.peers.values().filter(|v| v.meeting_since.is_some()).count())
    }

    fn in_range(&self, peer: &PeerView) -> bool {
        match (self.cfg.radius_m, peer.pose) {
            (None, _) => true,
            (Some(r), Some(p)) => self.pose.distance_m(&p) <= r,
            (Some(_), None) => false,
        }
    }

    /// A peer's beacon (`Some(pose)`) or its departure (`None`).
    pub fn on_peer(&mut self, now: SimTime, peer: RobotId, pose: Option<Pose>) -> Vec<Outgoing> {
        if peer == self.robot {
            return Vec::new();
        }
        match pose {
            Some(p) => {
                let view = self.peers.entry(peer).or_default();
                view.pose = Some(p);
                view.heard_at = now;
                Vec::new()
            }
            None => self.forget(now, peer).into_iter().collect(),
        }
    }

    fn forget(&mut self, now: SimTime, peer: RobotId) -> Option<Outgoing> {
        let view = self.peers.remove(&peer)?;
        view.meeting_since.map(|started_at| Outgoing::MeetingEnded { peer, started_at, at: now })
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
        let silent: Vec<RobotId> =
            self.peers.iter().filter(|(_, v)| now.saturating_since(v.heard_at) > timeout).map(|(&p, _)| p).collect();
        for p in silent {
            out.extend(self.forget(now, p));
        }
        let period = SimTime::from_secs_f64(self.cfg.exchange_period_secs);
        let ids: Vec<RobotId> = self.peers.keys().copied().collect();
        for peer in ids {
            let in_range = self.peers.get(&peer).is_some_and(|v| self.in_range(v));
            let Some(view) = self.peers.get_mut(&peer) else { continue };
            match (view.meeting_since, in_range) {
                (None, true) => {
                    view.meeting_since = Some(now);
                    view.next_exchange = now;
                    self.stats.meetings += 1;
                    out.push(Outgoing::MeetingStarted { peer, at: now });
                }
                (Some(started_at), false) => {
                    view.meeting_since = None;
                    out.push(Outgoing::MeetingEnded { peer, started_at, at: now });
                    continue;
                }
                (None, false) => continue,
                (Some(_), true) => {}
            }
            if self.cfg.strategy == Strategy::None || now < view.next_exchange {
                continue;
            }
            view.next_exchange = SimTime(now.0 + period.0);
            let req = OfferRequest {
                to: Some(peer),
                classes_since: self.cfg.strategy.galleries().then_some(view.classes_since),
                unknowns_after: self.cfg.strategy.unknowns().then_some(view.unknowns_after),
            };
            let (classes_since, unknowns_after) = (req.classes_since, req.unknowns_after);
            let offer = self.engine.offer(now, &req);
            let view = self.peers.get_mut(&peer).expect("peer present: looked up above");
            if classes_since.is_some() {
                // Next time, what changed from now on: changes stamped `now` that come after
                // this offer (a merge later in the same instant) must not be skipped; those
                // stamped `now` that it already holds are sent again, which merges ignore.
                view.classes_since = now;
            }
            if unknowns_after.is_some() {
                view.unknowns_after = offer.unknowns_high_water;
            }
            if !offer.is_empty() {
                self.stats.offers_sent += 1;
                out.push(Outgoing::Offer { to: peer, offer });
            }
        }
        (decisions, out)
    }

    /// A peer's offer: dropped (and counted) when the peer is outside the gate, else merged.
    pub fn on_offer(&mut self, now: SimTime, offer: &Offer) -> Option<MergeReport> {
        self.stats.offers_received += 1;
        if self.cfg.strategy == Strategy::None {
            self.stats.offers_ignored += 1;
            return None;
        }
        if !self.peers.get(&offer.from).is_some_and(|v| self.in_range(v)) {
            self.stats.offers_out_of_range += 1;
            return None;
        }
        Some(self.engine.merge(now, offer))
    }

    /// When the node next wants to offer something, if a meeting is on.
    pub fn poll_timeout(&self) -> Option<SimTime> {
        if self.cfg.strategy == Strategy::None {
            return None;
        }
        self.peers.values().filter(|v| v.meeting_since.is_some()).map(|v| v.next_exchange).min()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ExchangeConfig, GalleryConfig};
    use crate::gallery::SwarmReidGallery;
    use crate::ids::ObservationId;
    use crate::sample::SampleMeta;
    use crate::synth::SplitMix64;

    const D: usize = 16;

    fn node(robot: u32, strategy: Strategy, x: f64) -> Node {
        let cfg = GalleryConfig { min_class_size: 3, min_classes: 2, cluster_every: 5, ..GalleryConfig::default() };
        let g = SwarmReidGallery::new(RobotId(robot), D, cfg, ExchangeConfig::default());
        Node::new(NodeConfig { strategy, radius_m: Some(5.0), ..NodeConfig::default() }, Box::new(g), pose(x))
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
        a.on_peer(now, b.robot(), Some(pose(xb)));
        b.on_peer(now, a.robot(), Some(pose(xa)));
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
        // Apart again: the meeting ends on both sides.
        let out = step(&mut a, &mut b, 9.0, 0.0, 30.0, (vec![], vec![]));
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
            for a in 0..3 {
                for b in 0..3 {
                    if a != b && (xs[a] - xs[b]).abs() <= 5.0 {
                        let from = nodes[a].robot();
                        nodes[b].on_peer(now, from, Some(pose(xs[a])));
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
        let offer = a
            .engine
            .offer(SimTime(9), &OfferRequest { to: None, classes_since: Some(SimTime::ZERO), unknowns_after: None });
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
}
