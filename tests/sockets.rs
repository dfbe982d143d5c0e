//! The swarm over real sockets: N `swarm-reid-daemon` processes and the world on loopback.

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test

use swarm_reid_core::Pose;
use swarm_reid_e2e::{options, short};
use swarm_reid_sim::fleet::SocketFleet;
use swarm_reid_sim::fleet::{Fleet, InProcessFleet};
use swarm_reid_sim::run_config::RunConfig;
use swarm_reid_sim::swarm;
use swarm_reid_sim::world::World;

/// Four daemons compute exactly what the in-process swarm computes: the same galleries, the
/// same meetings, the same bytes, the same figures (here with the default radio: a link of
/// 250 kB/s).
#[test]
fn four_daemons_equal_the_in_process_swarm() {
    let cfg = short(4, 240.0);
    let (sockets, local) = both_modes(&cfg, "equal");
    assert!(local.meetings > 0 && local.offers > 0, "{local:?}");
    // The daemons' published decisions (their people frames) score exactly as the nodes'.
    assert!(local.id_decisions > 0 && local.swarm_id_correct.is_some_and(|c| c > 0.5), "{local:?}");
    assert_eq!(sockets, local);
}

/// The same under packet loss, a slow link and a partition, where offers are lost, split over
/// steps and cut off by the end of a meeting, and the swarm is split in two for a minute: the
/// node's radio makes the same decisions in both modes.
#[test]
fn daemons_equal_the_in_process_swarm_under_loss_and_a_slow_link() {
    let mut cfg = short(4, 240.0);
    cfg.radio.packet_loss = 0.2;
    cfg.radio.link_bytes_per_sec = Some(3e3);
    cfg.radio.partition = Some(swarm_reid_core::radio::Partition { from_secs: 60.0, until_secs: 120.0, split: 2 });
    let (sockets, local) = both_modes(&cfg, "lossy");
    assert!(local.offers > 0 && local.bytes_dropped > 0, "{local:?}");
    assert!(local.complete_fraction.is_some_and(|f| f < 1.0), "{local:?}");
    assert_eq!(sockets, local);
}

/// The harness's own router (`--topology router`, the default beyond 16 robots): the daemons
/// are zenoh clients of a `swarm-reid-daemon router` the harness starts, and compute what the
/// in-process swarm computes; the router is stopped with them.
#[test]
fn behind_the_harness_router_daemons_equal_the_in_process_swarm() {
    let cfg = short(4, 180.0);
    let opts = swarm_reid_sim::fleet::SocketOptions { router: true, ..options("router-run") };
    let run_dir = opts.run_dir.clone();
    let (sockets, local) = both_modes_with(&cfg, opts);
    assert!(local.meetings > 0 && local.offers > 0, "{local:?}");
    assert_eq!(sockets, local);
    let log = std::fs::read_to_string(run_dir.join("router.log")).unwrap();
    assert!(log.contains("router ready") && log.contains("router shutting down"), "{log}");
}

/// One run over daemons and one in process; their reports (timing aside), after checking that
/// the galleries and meeting logs are equal.
fn both_modes(cfg: &RunConfig, tag: &str) -> (swarm_reid_sim::report::RunReport, swarm_reid_sim::report::RunReport) {
    both_modes_with(cfg, options(tag))
}

fn both_modes_with(
    cfg: &RunConfig,
    opts: swarm_reid_sim::fleet::SocketOptions,
) -> (swarm_reid_sim::report::RunReport, swarm_reid_sim::report::RunReport) {
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = SocketFleet::start(cfg, &poses, opts).unwrap();
    let mut over_sockets = swarm::drive(cfg, &mut world, &mut fleet, &mut |_| {});
    let socket_galleries = fleet.snapshots();
    let stats = fleet.shutdown();
    assert!(stats.dead.is_empty(), "{stats:?}");
    assert_eq!((stats.people_frames_missing, stats.people_frames_malformed), (0, 0), "{stats:?}");

    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let mut local = InProcessFleet::new(cfg, poses);
    let mut in_process = swarm::drive(cfg, &mut world, &mut local, &mut |_| {});
    let local_galleries = local.snapshots();

    assert!(local_galleries.iter().all(|g| !g.classes.is_empty()));
    assert_eq!(socket_galleries, local_galleries);
    assert_eq!(over_sockets.meeting_log, in_process.meeting_log);
    over_sockets.wall_secs = 0.0;
    in_process.wall_secs = 0.0;
    over_sockets.sockets = None;
    (over_sockets, in_process)
}

/// Daemons started as a compose swarm starts them, one per robot of `cfg`, for a world to
/// attach to: robot 0 listens on a free loopback port and the others dial it. Every one stops
/// with this test's thread, however the test ends (--exit-with-parent). The daemons and robot
/// 0's endpoint.
fn attachable_daemons(
    cfg: &RunConfig,
    dir: &std::path::Path,
    opts: &swarm_reid_sim::fleet::SocketOptions,
) -> (Vec<std::process::Child>, String) {
    use swarm_reid_sim::fleet::sockets::{Mesh, daemon_config};
    let me = std::process::id().to_string();
    let start = |r: u32, seed: &str| {
        let file = dir.join(format!("robot-{r}.toml"));
        let text = daemon_config(cfg, r, seed, &Mesh::gossip("tcp"), &dir.join("snapshots"), opts).unwrap();
        std::fs::write(&file, text).unwrap();
        let mut cmd = std::process::Command::new(swarm_reid_e2e::daemon());
        cmd.arg("--config").arg(&file).args(["--exit-with-parent", &me]).stderr(std::process::Stdio::null());
        if r == 0 {
            cmd.args(["--listen", seed]);
        }
        swarm_reid_e2e::spawn_ready(&mut cmd, "ready").map(|(child, _)| child)
    };
    let (first, seed) = swarm_reid_e2e::on_free_port(|seed| start(0, seed).map(|c| (c, seed.to_string())));
    let mut children = vec![first];
    for r in 1..cfg.world.robots as u32 {
        children.push(start(r, &seed).unwrap_or_else(|line| panic!("robot {r}: {line}")));
    }
    (children, seed)
}

/// `--attach`: the world drives daemons it did not start (as in a compose or Kubernetes swarm)
/// through a zenoh endpoint, and computes what the in-process swarm computes.
#[test]
fn the_world_attaches_to_daemons_it_did_not_start() {
    let cfg = short(2, 120.0);
    let dir = swarm_reid_e2e::scratch("attach");
    let (children, seed) = attachable_daemons(&cfg, &dir, &options("attach-opts"));
    let opts =
        swarm_reid_sim::fleet::sockets::SocketOptions { attach: Some(vec![seed.clone()]), ..options("attach-world") };
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = SocketFleet::start(&cfg, &poses, opts).unwrap();
    let mut attached = swarm::drive(&cfg, &mut world, &mut fleet, &mut |_| {});
    let galleries = fleet.snapshots();
    assert!(fleet.shutdown().dead.is_empty());
    drop(fleet);
    // A second run of a world against the same daemons: their step numbers start again (the
    // probe tells them), and the run completes with every robot alive.
    let opts =
        swarm_reid_sim::fleet::sockets::SocketOptions { attach: Some(vec![seed.clone()]), ..options("attach-again") };
    let mut world2 = World::new(cfg.world.clone(), cfg.seed + 1);
    let mut fleet = SocketFleet::start(&cfg, &poses, opts).unwrap();
    let again = swarm::drive(&RunConfig { duration_secs: 30.0, ..cfg.clone() }, &mut world2, &mut fleet, &mut |_| {});
    assert!(fleet.shutdown().dead.is_empty(), "a daemon that outlived a run takes part in the next");
    assert!(again.observations > 0);
    drop(fleet);
    for mut c in children {
        let _ = c.kill();
        let _ = c.wait();
    }
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let mut local = InProcessFleet::new(&cfg, poses);
    let mut in_process = swarm::drive(&cfg, &mut world, &mut local, &mut |_| {});
    assert_eq!(galleries, local.snapshots());
    attached.wall_secs = 0.0;
    in_process.wall_secs = 0.0;
    assert_eq!(attached, in_process);
}

/// The compose and Kubernetes shape: a `swarm-reid-daemon router`, four daemons that know only
/// the router and find each other by gossip, all under user/password authentication, where two
/// peers dialling each other at once could end up unconnected (eclipse-zenoh/zenoh#2577) unless
/// only the greater id dials. The world attaches to the router; the swarm computes what the
/// in-process swarm computes.
#[test]
fn a_router_swarm_under_auth_equals_the_in_process_swarm() {
    use std::process::{Command, Stdio};
    use swarm_reid_sim::fleet::sockets::{Mesh, SocketOptions, daemon_config};
    let cfg = short(4, 120.0);
    let dir = swarm_reid_e2e::scratch("router");
    let users = dir.join("users.txt");
    std::fs::write(&users, "robot:s3cret\n").unwrap();
    let zconf = dir.join("zenoh.json5");
    let auth = format!(
        r#"{{ transport: {{ auth: {{ usrpwd: {{ user: "robot", password: "s3cret", dictionary_file: "{}" }} }} }} }}"#,
        users.display()
    );
    std::fs::write(&zconf, auth).unwrap();
    let me = std::process::id().to_string();
    // Every child stops with this test's thread, however the test ends (--exit-with-parent).
    let (router, router_at) = swarm_reid_e2e::on_free_port(|at| {
        let mut cmd = Command::new(swarm_reid_e2e::daemon());
        cmd.args(["router", "--listen", at, "--exit-with-parent", &me, "--set"])
            .arg(format!("zenoh.config_file = {:?}", zconf.display().to_string()))
            .stderr(Stdio::null());
        swarm_reid_e2e::spawn_ready(&mut cmd, "\"router\"").map(|(child, _)| (child, at.to_string()))
    });
    let mut children = vec![router];
    let secured = SocketOptions { zenoh_config: Some(zconf.clone()), ..options("router-opts") };
    for r in 0..4u32 {
        let file = dir.join(format!("robot-{r}.toml"));
        let text = daemon_config(&cfg, r, &router_at, &Mesh::gossip("tcp"), &dir.join("snapshots"), &secured).unwrap();
        std::fs::write(&file, text).unwrap();
        let mut cmd = Command::new(swarm_reid_e2e::daemon());
        cmd.arg("--config").arg(&file).args(["--exit-with-parent", &me]).stderr(Stdio::null());
        let started = swarm_reid_e2e::spawn_ready(&mut cmd, "ready");
        children.push(started.unwrap_or_else(|line| panic!("robot {r}: {line}")).0);
    }
    let opts = SocketOptions { attach: Some(vec![router_at]), ..secured };
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = SocketFleet::start(&cfg, &poses, opts).unwrap();
    let mut routed = swarm::drive(&cfg, &mut world, &mut fleet, &mut |_| {});
    let galleries = fleet.snapshots();
    assert!(fleet.shutdown().dead.is_empty());
    drop(fleet);
    for mut c in children {
        let _ = c.kill();
        let _ = c.wait();
    }
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let mut local = InProcessFleet::new(&cfg, poses);
    let mut in_process = swarm::drive(&cfg, &mut world, &mut local, &mut |_| {});
    assert!(in_process.meetings > 0, "{in_process:?}");
    assert_eq!(galleries, local.snapshots());
    routed.wall_secs = 0.0;
    in_process.wall_secs = 0.0;
    routed.sockets = None;
    assert_eq!(routed, in_process);
}

/// The asynchronous swarm (`--async`): the world publishes on a clock 20 times the wall clock
/// and waits for no one, the daemons run free on their own clocks of that rate. Their galleries
/// are not the lockstep ones (messages arrive when they arrive), but they take every step, meet,
/// exchange, and score near the lockstep swarm (the in-process one, equal to it by the test
/// above) on the same world and queries.
#[test]
fn an_asynchronous_swarm_runs_free_and_scores_near_the_lockstep_one() {
    let cfg = short(4, 240.0);
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let opts = swarm_reid_sim::fleet::sockets::SocketOptions { time_scale: Some(20.0), ..options("async") };
    let mut fleet = SocketFleet::start(&cfg, &poses, opts).unwrap();
    let free = swarm::drive(&cfg, &mut world, &mut fleet, &mut |_| {});
    let stats = fleet.shutdown();
    assert!(stats.dead.is_empty() && stats.unfinished.is_empty(), "{stats:?}");
    assert_eq!(stats.time_scale, Some(20.0));
    assert!(stats.ack_lag_p50_ms > 0.0, "{stats:?}");
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let mut local = InProcessFleet::new(&cfg, poses);
    let lockstep = swarm::drive(&cfg, &mut world, &mut local, &mut |_| {});
    assert_eq!(free.query_set, lockstep.query_set, "the same world and queries");
    assert_eq!(free.observations, lockstep.observations);
    assert!(free.meetings > 0 && free.offers > 0 && free.id_decisions > 0, "{free:?}");
    assert!(free.swarm_id_agreement.is_some(), "{free:?}");
    let gap = (free.strict_cmc1 - lockstep.strict_cmc1).abs();
    eprintln!(
        "async strict CMC@1 {:.3} / mAP {:.3}, lockstep {:.3} / {:.3}; meetings {} / {}; offers {} / {}",
        free.strict_cmc1,
        free.strict_map,
        lockstep.strict_cmc1,
        lockstep.strict_map,
        free.meetings,
        lockstep.meetings,
        free.offers,
        lockstep.offers
    );
    assert!(gap < 0.15, "async {} against lockstep {}", free.strict_cmc1, lockstep.strict_cmc1);
}

/// Asynchronous daemons that outlive a run (attached, as in a compose swarm) take the next run
/// of a world on its own clock: the probe after steps starts them again, so the second run's
/// meetings lie within its own time.
#[test]
fn asynchronous_daemons_take_a_second_run_on_its_own_clock() {
    use swarm_reid_sim::fleet::sockets::SocketOptions;
    let cfg = short(3, 90.0);
    let dir = swarm_reid_e2e::scratch("async-attach");
    let free = SocketOptions { time_scale: Some(20.0), ..options("async-attach-opts") };
    let (children, seed) = attachable_daemons(&cfg, &dir, &free);
    for run in 0..2u64 {
        let opts = SocketOptions { attach: Some(vec![seed.clone()]), ..free.clone() };
        let mut world = World::new(cfg.world.clone(), cfg.seed + run);
        let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
        let mut fleet = SocketFleet::start(&cfg, &poses, opts).unwrap();
        let report = swarm::drive(&cfg, &mut world, &mut fleet, &mut |_| {});
        let stats = fleet.shutdown();
        assert!(stats.dead.is_empty() && stats.unfinished.is_empty(), "run {run}: {stats:?}");
        assert!(report.meetings > 0, "run {run}: {report:?}");
        for m in &report.meeting_log {
            assert!(m.started <= m.ended && m.ended <= cfg.duration_secs + 1.0, "run {run}: {m:?}");
        }
    }
    for mut c in children {
        let _ = c.kill();
        let _ = c.wait();
    }
}
