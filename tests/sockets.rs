//! The swarm over real sockets: N `swarm-reid-daemon` processes and the world on loopback.

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test

use swarm_reid_core::Pose;
use swarm_reid_e2e::{options, short};
use swarm_reid_sim::socket::SocketFleet;
use swarm_reid_sim::swarm::{self, Fleet, InProcessFleet};
use swarm_reid_sim::world::World;

/// Four daemons compute exactly what the in-process swarm computes: the same galleries, the
/// same meetings, the same bytes, the same figures.
#[test]
fn four_daemons_equal_the_in_process_swarm() {
    let cfg = short(4, 240.0);
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = SocketFleet::start(&cfg, &poses, options("equal")).unwrap();
    let mut over_sockets = swarm::drive(&cfg, &mut world, &mut fleet, &mut |_| {});
    let socket_galleries = fleet.snapshots();
    let stats = fleet.shutdown();
    assert!(stats.dead.is_empty(), "{stats:?}");

    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let mut local = InProcessFleet::new(&cfg, poses);
    let mut in_process = swarm::drive(&cfg, &mut world, &mut local, &mut |_| {});
    let local_galleries = local.snapshots();

    assert!(in_process.meetings > 0 && in_process.offers > 0, "{in_process:?}");
    assert!(local_galleries.iter().all(|g| !g.classes.is_empty()));
    assert_eq!(socket_galleries, local_galleries);
    assert_eq!(over_sockets.meeting_log, in_process.meeting_log);
    over_sockets.wall_secs = 0.0;
    in_process.wall_secs = 0.0;
    assert_eq!(over_sockets, in_process);
}
