//! The asynchronous world (`source.kind = "world-async"`): the simulated world publishes each
//! robot's observations and pose on its own clock, K times faster than the wall clock, and
//! nothing waits for anyone. The daemon runs free on a clock of the same rate
//! (`source.time_scale`), anchored at the world's time when its first step arrives: every step
//! is taken when it arrives, beacons go out on a timer of `beacon_every_secs` simulated seconds,
//! offers when the node says, peers' beacons and offers apply on arrival. This is the swarm a
//! real one is: messages arrive late and out of order, and a slow daemon falls behind the world.
//!
//! Each step is acknowledged (meetings, traffic) for the world's report; the world does not wait
//! for the acknowledgements. Step 0 is the world's probe, answered with the peers whose
//! liveliness this daemon does not see.

use super::forward::Event;
use super::people::Seen;
use super::{Daemon, Mode, clock::Clock};
use std::collections::BTreeSet;
use swarm_reid_core::{Pose, RobotId, SimTime};
use swarm_reid_proto::{self as wire, convert};

/// The state of the asynchronous world mode.
#[derive(Debug)]
pub struct Free {
    /// Simulated seconds per wall second.
    scale: f64,
    /// Set by the first step (the world's time then); reads 0 before it.
    clock: Option<Clock>,
    pose: Pose,
    /// Peers whose liveliness token is up (for the probe).
    alive: BTreeSet<u32>,
    beacons_sent: u64,
    last_step: u64,
}

impl Free {
    pub fn new(scale: f64) -> Free {
        Free { scale, clock: None, pose: Pose::default(), alive: BTreeSet::new(), beacons_sent: 0, last_step: 0 }
    }

    fn now(&self) -> SimTime {
        self.clock.map_or(SimTime(0), |c| c.now())
    }

    pub fn peer_alive(&mut self, peer: u32) {
        self.alive.insert(peer);
    }

    /// The last step taken.
    pub fn last_step(&self) -> u64 {
        self.last_step
    }

    /// Whether beacons go out yet (from the first step on: before it, the pose is unknown).
    pub fn started(&self) -> bool {
        self.clock.is_some()
    }
}

impl Daemon {
    fn free(&mut self) -> Option<&mut Free> {
        match &mut self.mode {
            Mode::Free(f) => Some(f),
            _ => None,
        }
    }

    /// An event of the asynchronous world mode: applied at once, on the scaled clock.
    pub(super) async fn on_free_event(&mut self, ev: Event) {
        let me = self.me;
        let Some(free) = self.free() else { return };
        let now = free.now();
        match ev {
            Event::Step(s) if s.step == 0 => {
                // A probe after steps: a new run of the world, on a clock of its own.
                let new_run = free.last_step > 0;
                if new_run {
                    tracing::info!(after = free.last_step, "a new run of the world begins");
                    (free.clock, free.last_step) = (None, 0);
                }
                let missed = s.live.iter().copied().filter(|p| *p != me && !free.alive.contains(p)).collect();
                if new_run {
                    self.node.reset_peers();
                    self.meetings.clear();
                }
                self.send_ack(0, Vec::new(), missed).await;
            }
            Event::Step(s) => self.free_world_step(s).await,
            Event::Beacon(b) => self.apply_beacon(now, b),
            Event::Exchange(x) if x.to != me => self.metrics.message("in", "exchange", "misaddressed", 0),
            Event::Exchange(x) => {
                if let Some(offer) = x.offer {
                    self.merge(now, offer);
                    self.dirty = true;
                    self.update_gauges();
                }
            }
            Event::PeerGone(p) => {
                free.alive.remove(&p);
                let out = self.node.on_peer(now, RobotId(p), None);
                self.record_meetings(out);
            }
            other => self.wrong_mode(&other),
        }
    }

    /// One of the world's steps, taken now: the pose, the observations, the offers due; the
    /// people frame, then the acknowledgement with the meetings since the last one.
    async fn free_world_step(&mut self, s: wire::Step) {
        let Some(free) = self.free() else { return };
        let scale = free.scale;
        let clock = *free.clock.get_or_insert_with(|| Clock::starting_at(SimTime(s.now_us), scale));
        let now = clock.now();
        let pose = convert::pose_from_wire(s.pose);
        free.pose = pose;
        free.last_step = free.last_step.max(s.step);
        self.node.set_pose(pose);
        let seen: Vec<Seen> = s
            .observations
            .iter()
            .map(|o| Seen {
                observation: o.meta.id,
                joints_visible: o.meta.joints_visible,
                track: o.meta.track,
                ..Seen::default()
            })
            .collect();
        let observations = s.observations.into_iter().map(convert::observation_from_wire).collect();
        self.metrics.frames.inc();
        let decisions = self.free_step(now, pose, observations, s.step).await;
        let published = decisions.iter().map(convert::decision_to_wire).collect();
        self.people.frame(now.0, s.pose, seen, published, None);
        self.update_gauges();
        let meetings = std::mem::take(&mut self.meetings);
        self.send_ack(s.step, meetings, Vec::new()).await;
    }

    /// The beacon timer: a beacon and the node's step without observations.
    pub(super) async fn free_tick(&mut self) {
        let Some(free) = self.free() else { return };
        if !free.started() {
            return;
        }
        let (now, pose) = (free.now(), free.pose);
        free.beacons_sent += 1;
        let (beacon, step) = (free.beacons_sent, free.last_step);
        self.beacon_and_tick(now, pose, beacon, step).await;
    }
}
