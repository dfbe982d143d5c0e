//! N [`Node`]s in this process, over in-memory queues.

use super::{Fleet, Identified, MeetingRecord, RobotStep, close_meetings, identified};
use crate::run_config::{RunConfig, node_config};
use std::collections::BTreeMap;
use swarm_reid_core::radio::Radio;
use swarm_reid_core::{GallerySnapshot, Node, Outgoing, Pose, RobotId, SimTime, Traffic};

/// N nodes in this process: every beacon and offer is handed to its addressee, whose node (with
/// the run's [`Radio`]) decides what gets through, exactly as a daemon's does.
#[derive(Debug)]
pub struct InProcessFleet {
    nodes: Vec<Node>,
    /// The run's [`super::reach_m`]: beacons go only to robots this close.
    reach: Option<f64>,
    open: BTreeMap<(u32, u32), f64>,
    identities: Vec<Identified>,
    /// Let the nodes go at the end of the run ([`InProcessFleet::releasing`]).
    release: bool,
    /// The traffic of the nodes let go.
    retired: Traffic,
}

impl InProcessFleet {
    pub fn new(cfg: &RunConfig, poses: Vec<Pose>) -> InProcessFleet {
        InProcessFleet::with_reach(cfg, poses, super::reach_m(cfg))
    }

    /// With another reach than the run's (`None`: every beacon to every robot).
    pub fn with_reach(cfg: &RunConfig, poses: Vec<Pose>, reach: Option<f64>) -> InProcessFleet {
        let nodes = (0..poses.len())
            .map(|r| {
                Node::new(
                    node_config(cfg),
                    cfg.method.engine(RobotId(r as u32), cfg.world.dim, &cfg.gallery, &cfg.baseline, &cfg.exchange),
                    poses[r],
                    Some(Radio::new(cfg.radio.clone(), cfg.seed)),
                )
            })
            .collect();
        InProcessFleet {
            nodes,
            reach,
            open: BTreeMap::new(),
            identities: Vec::new(),
            release: false,
            retired: Traffic::default(),
        }
    }

    /// A fleet that lets each robot go once its final snapshot is taken
    /// ([`Fleet::each_last_snapshot`]), for a run that drops the fleet afterwards: the final
    /// scoring's block of distinct rows and its rankers then reuse the galleries' memory
    /// instead of adding to it (8 x 50: a peak RSS 4-5% lower). [`Fleet::snapshots`] is empty
    /// after it; the traffic stays counted.
    pub fn releasing(self) -> InProcessFleet {
        InProcessFleet { release: true, ..self }
    }
}

impl Fleet for InProcessFleet {
    fn step(&mut self, now: SimTime, steps: Vec<RobotStep>) -> Vec<MeetingRecord> {
        for s in &steps {
            self.nodes[s.robot.0 as usize].set_pose(s.pose);
        }
        // Beacons: every robot's to every robot in reach; the receivers' radios gate them.
        let beacons: Vec<_> = self.nodes.iter().map(Node::beacon).collect();
        let poses: Vec<Pose> = beacons.iter().map(|b| b.pose).collect();
        let near = super::neighbours(&poses, self.reach);
        for (a, beacon) in beacons.into_iter().enumerate() {
            for &b in &near[a] {
                self.nodes[b as usize].on_peer(now, RobotId(a as u32), Some(beacon.clone()));
            }
        }
        let mut ended = Vec::new();
        let mut offers = Vec::new();
        for s in steps {
            let r = s.robot.0 as usize;
            let ids: Vec<u64> = s.observations.iter().map(|o| o.meta.id.0).collect();
            let (decisions, out) = self.nodes[r].on_step(now, s.pose, s.observations);
            self.identities.extend(identified(r as u32, &ids, &decisions));
            for o in out {
                match o {
                    Outgoing::Offer { to, offer } => offers.push((to, offer)),
                    Outgoing::MeetingStarted { peer, at } if (r as u32) < peer.0 => {
                        self.open.insert((r as u32, peer.0), at.as_secs_f64());
                    }
                    Outgoing::MeetingEnded { peer, at, .. } if (r as u32) < peer.0 => {
                        if let Some(started) = self.open.remove(&(r as u32, peer.0)) {
                            ended.push(MeetingRecord { a: r as u32, b: peer.0, started, ended: at.as_secs_f64() });
                        }
                    }
                    _ => {}
                }
            }
        }
        // Sender order, as the daemons merge them.
        for (to, offer) in offers {
            self.nodes[to.0 as usize].on_offer(now, &offer);
        }
        ended
    }

    fn snapshots(&mut self) -> Vec<GallerySnapshot> {
        self.nodes.iter().map(|n| n.engine().snapshot()).collect()
    }

    fn each_snapshot(&mut self, f: &mut dyn FnMut(GallerySnapshot)) {
        for n in &self.nodes {
            f(n.engine().snapshot());
        }
    }

    fn each_last_snapshot(&mut self, f: &mut dyn FnMut(GallerySnapshot)) {
        if !self.release {
            self.each_snapshot(f);
            return;
        }
        for n in std::mem::take(&mut self.nodes) {
            self.retired.add(&n.stats().traffic);
            let s = n.engine().snapshot();
            drop(n);
            f(s);
        }
    }

    fn close(&mut self, now: SimTime) -> Vec<MeetingRecord> {
        close_meetings(&mut self.open, now)
    }

    fn identities(&mut self) -> Vec<Identified> {
        let mut v = std::mem::take(&mut self.identities);
        v.sort_unstable();
        v
    }

    fn traffic(&self) -> Traffic {
        let mut t = self.retired;
        for n in &self.nodes {
            t.add(&n.stats().traffic);
        }
        t
    }
}
