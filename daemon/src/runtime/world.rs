//! Lockstep mode: the [`Lockstep`] machine's actions carried out on the node and zenoh.

use super::forward::Event;
use super::lockstep::{Action, Lockstep};
use super::people::Seen;
use super::{Daemon, Mode, publish};
use std::collections::BTreeMap;
use swarm_reid_core::{Outgoing, RobotId, SimTime};
use swarm_reid_proto::{self as wire, Message, convert};
use tokio::time::Instant;

impl Daemon {
    fn machine(&mut self) -> Option<&mut Lockstep> {
        match &mut self.mode {
            Mode::Lockstep(m) => Some(m),
            _ => None,
        }
    }

    /// Lockstep mode: feed the event to the machine, then do what it says.
    pub(super) async fn on_lockstep_event(&mut self, ev: Event) {
        let (me, now) = (self.me, Instant::now());
        let actions = match ev {
            Event::Exchange(x) if x.to != me => {
                self.metrics.message("in", "exchange", "misaddressed", 0);
                return;
            }
            Event::PeerGone(p) => {
                // Its meeting ends (inside the open step, whose ack reports it), then the step
                // stops waiting for it.
                let out = self.node.on_peer(self.last_now, RobotId(p), None);
                self.record_meetings(out);
                self.machine().map(|m| m.peer_gone(p, now))
            }
            Event::Step(s) => self.machine().map(|m| m.step(s, now)),
            Event::Beacon(b) => self.machine().map(|m| m.beacon(b, now)),
            Event::Exchange(x) => self.machine().map(|m| m.exchange(x, now)),
            other => {
                self.wrong_mode(&other);
                return;
            }
        };
        self.perform(actions.unwrap_or_default()).await;
    }

    /// The open step's wait expired.
    pub(super) async fn on_deadline(&mut self) {
        let Some(m) = self.machine() else { return };
        let actions = m.expire(Instant::now());
        self.perform(actions).await;
    }

    async fn perform(&mut self, actions: Vec<Action>) {
        for a in actions {
            match a {
                Action::NewRun => {
                    self.node.reset_peers();
                    self.meetings.clear();
                }
                Action::Beacon { step, now_us, pose, to } => {
                    self.metrics.frames.inc();
                    self.last_now = SimTime(now_us);
                    // The digest as it stands before this step: what the in-process swarm's
                    // beacons carry.
                    let digest = convert::digest_to_wire(&self.node.beacon().digest);
                    // Each peer hears whether an exchange message follows: none does when no
                    // offer to it can be due in this step, and it need not wait for one.
                    let (quiet, rest): (Vec<u32>, Vec<u32>) =
                        to.iter().partition(|&&p| self.node.sends_nothing_to(SimTime(now_us), RobotId(p)));
                    for (peers, no_exchange) in [(&rest, false), (&quiet, true)] {
                        if !peers.is_empty() {
                            let b =
                                wire::Beacon { from: self.me, step, now_us, pose, digest: digest.clone(), no_exchange };
                            self.send_beacon(&Message::Beacon(b), peers).await;
                        }
                    }
                    self.told_no_exchange = (step, quiet);
                }
                Action::Late { step, peers } => {
                    if step > 0 {
                        tracing::warn!(step, ?peers, "step went on without peers");
                    }
                    self.metrics.peers_missed.inc_by(peers.len() as u64);
                }
                Action::ProbeDone { missed } => self.send_ack(0, Vec::new(), missed).await,
                Action::Run { step, now_us, pose, observations, beacons, peers } => {
                    self.run_step(step, SimTime(now_us), pose, observations, beacons, peers).await;
                }
                Action::Finish { step, now_us, exchanges, missed, started } => {
                    // Sender order: the order the in-process swarm merges in.
                    for x in exchanges {
                        if let Some(offer) = x.offer {
                            self.merge(SimTime(now_us), offer);
                        }
                    }
                    self.update_gauges();
                    self.metrics.step_latency.observe(started.elapsed().as_secs_f64());
                    let meetings = std::mem::take(&mut self.meetings);
                    self.send_ack(step, meetings, missed).await;
                }
            }
        }
    }

    /// Every robot's pose first, then its peers' beacons gated against it (in sender order),
    /// the observations, and one exchange message to every live peer, carrying the offer or
    /// telling it none comes.
    async fn run_step(
        &mut self,
        step: u64,
        now: SimTime,
        pose: wire::Pose,
        observations: Vec<wire::Observation>,
        beacons: Vec<wire::Beacon>,
        peers: Vec<u32>,
    ) {
        let pose = convert::pose_from_wire(pose);
        self.node.set_pose(pose);
        for b in beacons {
            self.apply_beacon(now, b);
        }
        self.metrics.observations.inc_by(observations.len() as u64);
        let seen: Vec<Seen> = observations
            .iter()
            .map(|o| Seen {
                observation: o.meta.id,
                joints_visible: o.meta.joints_visible,
                track: o.meta.track,
                ..Seen::default()
            })
            .collect();
        let observations = observations.into_iter().map(convert::observation_from_wire).collect();
        let (decisions, out) = self.node.on_step(now, pose, observations);
        self.dirty = true;
        self.count_decisions(&decisions);
        let published = decisions.iter().map(convert::decision_to_wire).collect();
        self.people.frame(now.0, convert::pose_to_wire(pose), seen, published, None);
        let mut offers: BTreeMap<u32, swarm_reid_core::Offer> = BTreeMap::new();
        let mut rest = Vec::new();
        for o in out {
            match o {
                Outgoing::Offer { to, offer } => {
                    offers.insert(to.0, offer);
                }
                other => rest.push(other),
            }
        }
        self.record_meetings(rest);
        let (told_step, told) = std::mem::take(&mut self.told_no_exchange);
        for to in peers {
            if told_step == step && told.contains(&to) {
                // Told that nothing comes, so nothing goes: the node cannot have an offer for it
                // (`sends_nothing_to`, tested); were one there, the digests would still lack it
                // and a later offer carry it.
                if offers.remove(&to).is_some() {
                    tracing::error!(to, step, "an offer to a peer told that none comes: left for a later one");
                }
                continue;
            }
            let offer = offers.remove(&to).map(|o| convert::offer_to_wire(&o));
            let kind = if offer.is_some() { "offer" } else { "exchange" };
            let msg = Message::Exchange(wire::Exchange { from: self.me, to, step, offer });
            self.put_exchange(to, &msg, kind).await;
        }
    }

    /// A lockstep beacon, to each peer in reach alone (one message each, not one to every
    /// robot of the swarm): counted once per copy sent.
    async fn send_beacon(&mut self, msg: &Message, to: &[u32]) {
        let bytes = wire::encode(msg);
        for &peer in to {
            let res = self.to_peer.put(super::publishers::PeerKey::Beacon, peer, bytes.clone()).await;
            match res {
                Ok(()) => self.metrics.message("out", "beacon", "ok", bytes.len()),
                Err(e) => {
                    self.metrics.message("out", "beacon", "error", bytes.len());
                    tracing::warn!(to = peer, error = %e, "beacon not sent");
                }
            }
        }
    }

    pub(super) async fn send_ack(&mut self, step: u64, meetings: Vec<wire::MeetingEvent>, peers_missed: Vec<u32>) {
        let traffic = self.node.stats().traffic;
        let msg = Message::Ack(wire::Ack { robot: self.me, step, meetings, traffic, peers_missed });
        publish(&self.ack_pub, &msg, &self.metrics).await;
    }
}
