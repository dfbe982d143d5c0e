//! The robots, as the world loop sees them: [`Fleet`] is the seam between the world loop
//! ([`crate::swarm::drive`]) and the robots. [`InProcessFleet`] drives N nodes in this process;
//! [`SocketFleet`] puts real daemons, each its own zenoh peer, behind the same trait.

pub mod cleanup;
mod in_process;
pub mod sockets;
pub mod zenoh_threads;

pub use in_process::InProcessFleet;
pub use sockets::{Mesh, SocketFleet, SocketOptions, SocketStats};

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use swarm_reid_core::{ClassKey, Decision, GallerySnapshot, Observation, Pose, RobotId, SimTime, Traffic};

/// One robot's input for one step.
#[derive(Clone, Debug)]
pub struct RobotStep {
    pub robot: RobotId,
    pub pose: Pose,
    pub observations: Vec<Observation>,
}

/// A meeting between two robots (`a < b`), from `started` to `ended` (seconds).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeetingRecord {
    pub a: u32,
    pub b: u32,
    pub started: f64,
    pub ended: f64,
}

/// The meetings still open (by robot pair, start in seconds), closed at `now`.
pub fn close_meetings(open: &mut BTreeMap<(u32, u32), f64>, now: SimTime) -> Vec<MeetingRecord> {
    std::mem::take(open)
        .into_iter()
        .map(|((a, b), started)| MeetingRecord { a, b, started, ended: now.as_secs_f64() })
        .collect()
}

/// One accepted decision a robot published (in process: returned by its node): the swarm id it
/// gave its own observation `observation`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Identified {
    pub robot: u32,
    pub observation: u64,
    pub swarm_id: ClassKey,
}

/// The accepted decisions among `decisions`, of robot `robot`'s observations with ids `ids`.
pub fn identified(robot: u32, ids: &[u64], decisions: &[Decision]) -> impl Iterator<Item = Identified> {
    ids.iter().zip(decisions).filter_map(move |(&observation, d)| match *d {
        Decision::Accepted { swarm_id, .. } => Some(Identified { robot, observation, swarm_id }),
        _ => None,
    })
}

/// How far any message can travel in this run: the world's physical layer. Beacons and
/// exchanges pass only between robots this close, and each node's radio decides among them, so
/// the traffic of a step grows with the robots in reach, not with the swarm.
///
/// A disc of R_c reaches R_c plus what a pair can close within a peer time-out and two steps
/// (both robots at twice their speed, and a metre): a peer that a node still holds in a meeting
/// is never one whose beacons stopped coming, so the node decides exactly as if everything were
/// delivered (`reach_changes_no_decision`, sim-harness tests). The RSSI model and an unlimited
/// radio have no reach.
pub fn reach_m(cfg: &crate::run_config::RunConfig) -> Option<f64> {
    let r = cfg.radio.radius_m?;
    if cfg.radio.rssi {
        return None;
    }
    let closing = 2.0 * (2.0 * cfg.world.robot_speed_mps) * (cfg.peer_timeout_secs + 2.0 * cfg.world.dt_secs);
    Some(r + closing + 1.0)
}

/// For each robot, the others within `reach` of it (every other without a reach).
pub fn neighbours(poses: &[Pose], reach: Option<f64>) -> Vec<Vec<u32>> {
    let n = poses.len() as u32;
    (0..n)
        .map(|a| {
            (0..n)
                .filter(|&b| b != a && reach.is_none_or(|m| poses[a as usize].distance_m(&poses[b as usize]) <= m))
                .collect()
        })
        .collect()
}

/// The robots, as the world loop sees them.
pub trait Fleet {
    /// Run one step on every robot; returns meetings that ended during it.
    fn step(&mut self, now: SimTime, steps: Vec<RobotStep>) -> Vec<MeetingRecord>;
    /// Every robot's gallery now, in robot order.
    fn snapshots(&mut self) -> Vec<GallerySnapshot>;
    /// [`Fleet::snapshots`] handed over one at a time, in robot order: a fleet that holds its
    /// galleries (in this process) copies one robot's at a time, so scoring never holds a
    /// copy of every robot's.
    fn each_snapshot(&mut self, f: &mut dyn FnMut(GallerySnapshot)) {
        for s in self.snapshots() {
            f(s);
        }
    }
    /// The galleries at the end of the run, as [`Fleet::each_snapshot`] hands them over; a fleet
    /// that holds its galleries may let each robot go once its snapshot is taken
    /// ([`InProcessFleet::releasing`]), so the final scoring holds the block of distinct rows
    /// beside what is left of the swarm, not beside all of it.
    fn each_last_snapshot(&mut self, f: &mut dyn FnMut(GallerySnapshot)) {
        self.each_snapshot(f);
    }
    /// Meetings still open at the end, closed at `now`.
    fn close(&mut self, now: SimTime) -> Vec<MeetingRecord>;
    fn traffic(&self) -> Traffic;
    /// Every accepted decision published since the last call, sorted (a socket fleet waits for
    /// the daemons' people frames of every step it ran, within a bounded time).
    fn identities(&mut self) -> Vec<Identified>;
}
