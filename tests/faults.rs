//! Faults over real sockets: a daemon killed mid-run (and restarted from its snapshot), bad
//! messages injected on the swarm keys, a corrupt snapshot, and the metrics page under a real
//! Prometheus parser.

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test
#![allow(clippy::disallowed_methods)] // fault tests bound their waits in wall time

use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use swarm_reid_core::Pose;
use swarm_reid_e2e::{daemon, http_get, metric, options, promtool_check, scratch, short};
use swarm_reid_proto::{self as wire, Message, keys};
use swarm_reid_sim::fleet::SocketFleet;
use swarm_reid_sim::fleet::{Fleet, InProcessFleet};
use swarm_reid_sim::run_config::RunConfig;
use swarm_reid_sim::swarm;
use swarm_reid_sim::world::World;

fn sigterm(pid: u32) {
    let pid = rustix::process::Pid::from_raw(pid as i32).unwrap();
    rustix::process::kill_process(pid, rustix::process::Signal::TERM).unwrap();
}

/// Start a daemon on `config` and read its ready line.
fn start(config: &std::path::Path) -> (std::process::Child, serde_json::Value) {
    let mut child = Command::new(daemon())
        .arg("--config")
        .arg(config)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    (child, serde_json::from_str(&line).unwrap_or(serde_json::Value::Null))
}

fn wait_exit(child: &mut std::process::Child, within: Duration) -> Option<std::process::ExitStatus> {
    let t0 = Instant::now();
    while t0.elapsed() < within {
        if let Some(s) = child.try_wait().unwrap() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    None
}

#[test]
fn a_killed_daemon_is_reported_the_run_finishes_and_it_resumes_from_its_snapshot() {
    let cfg = short(4, 480.0);
    let opts = options("kill");
    let run_dir = opts.run_dir.clone();
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = SocketFleet::start(&cfg, &poses, opts).unwrap();
    let victim = fleet.pid(2);
    let t0 = Instant::now();
    let mut killed = false;
    let report = swarm::drive(&cfg, &mut world, &mut fleet, &mut |f| {
        if f.fraction >= 0.5 && !killed {
            // Past at least two snapshot periods (1 s each) of wall time.
            if let Some(wait) = Duration::from_millis(2500).checked_sub(t0.elapsed()) {
                std::thread::sleep(wait);
            }
            let pid = rustix::process::Pid::from_raw(victim as i32).unwrap();
            rustix::process::kill_process(pid, rustix::process::Signal::KILL).unwrap();
            killed = true;
        }
    });
    let galleries = fleet.snapshots();
    let stats = fleet.shutdown();
    assert!(killed);
    assert_eq!(stats.dead, vec![2], "{stats:?}");
    assert!((report.duration_secs - cfg.duration_secs).abs() < 1e-6, "the run finished");
    for (r, g) in galleries.iter().enumerate() {
        assert!(!g.classes.is_empty(), "robot {r} has a gallery (robot 2's from its snapshot file)");
    }
    drop(fleet);

    // Restarted with the same robot id, it resumes from its snapshot.
    let file = swarm_reid_proto::decode(&std::fs::read(run_dir.join("snapshots/robot-2.snapshot")).unwrap()).unwrap();
    let Message::Snapshot(saved) = file else { panic!("not a snapshot") };
    assert!(!saved.classes.is_empty());
    let (mut child, ready) = start(&run_dir.join("robot-2.toml"));
    assert_eq!(ready["ready"]["robot"], 2, "{ready}");
    assert_eq!(ready["ready"]["resumed_classes"], saved.classes.len(), "{ready}");
    let page = http_get(ready["ready"]["metrics_url"].as_str().unwrap()).unwrap();
    assert_eq!(metric(&page, "swarmreid_gallery_classes", ""), saved.classes.len() as f64);
    // SIGTERM: the snapshot is flushed and the daemon exits 0.
    sigterm(child.id());
    let status = wait_exit(&mut child, Duration::from_secs(15)).expect("exits after SIGTERM");
    assert!(status.success(), "{status:?}");
    let after = swarm_reid_proto::decode(&std::fs::read(run_dir.join("snapshots/robot-2.snapshot")).unwrap()).unwrap();
    let Message::Snapshot(after) = after else { panic!("not a snapshot") };
    assert_eq!(after.classes, saved.classes, "the flushed snapshot holds what was resumed");
}

/// A baseline daemon resumes too: its absorbed mass, aliases (with the fused sizes) and seen set
/// come back from the file, and a shutdown right after writes the same gallery again.
#[test]
fn a_baseline_daemon_resumes_from_its_snapshot() {
    let cfg = RunConfig { method: swarm_reid_core::Method::Baseline, ..short(3, 240.0) };
    let opts = options("baseline-resume");
    let run_dir = opts.run_dir.clone();
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = SocketFleet::start(&cfg, &poses, opts).unwrap();
    swarm::drive(&cfg, &mut world, &mut fleet, &mut |_| {});
    let stats = fleet.shutdown();
    assert!(stats.dead.is_empty(), "{stats:?}");
    drop(fleet);
    let read = |path: &std::path::Path| {
        let Message::Snapshot(s) = wire::decode(&std::fs::read(path).unwrap()).unwrap() else {
            panic!("not a snapshot")
        };
        s
    };
    let file = run_dir.join("snapshots/robot-1.snapshot");
    let saved = read(&file);
    assert!(!saved.classes.is_empty() && saved.masses.len() >= saved.classes.len(), "{} masses", saved.masses.len());
    assert!(!saved.aliases.is_empty() && !saved.seen.is_empty(), "robot 1 fused its peers' clusters");
    let (mut child, ready) = start(&run_dir.join("robot-1.toml"));
    assert_eq!(ready["ready"]["robot"], 1, "{ready}");
    assert_eq!(ready["ready"]["resumed_classes"], saved.masses.len(), "{ready}");
    sigterm(child.id());
    let status = wait_exit(&mut child, Duration::from_secs(15)).expect("exits after SIGTERM");
    assert!(status.success(), "{status:?}");
    let after = read(&file);
    assert_eq!(
        (after.classes, after.masses, after.aliases, after.seen, after.next_counter),
        (saved.classes, saved.masses, saved.aliases, saved.seen, saved.next_counter)
    );
}

/// A robot marked dead that comes back within the run (restarted from its snapshot) is
/// re-admitted, counted, and acks every step from then on: it is alive at the end and its
/// gallery comes from the daemon.
#[test]
fn a_dead_robot_that_comes_back_is_readmitted() {
    let cfg = short(4, 480.0);
    let opts = options("readmit");
    let run_dir = opts.run_dir.clone();
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = SocketFleet::start(&cfg, &poses, opts).unwrap();
    let victim = fleet.pid(2);
    let t0 = Instant::now();
    let mut back: Option<std::process::Child> = None;
    let mut killed_at = None;
    swarm::drive(&cfg, &mut world, &mut fleet, &mut |f| {
        if f.fraction >= 0.3 && killed_at.is_none() {
            if let Some(wait) = Duration::from_millis(2500).checked_sub(t0.elapsed()) {
                std::thread::sleep(wait); // a snapshot on disk first
            }
            rustix::process::kill_process(
                rustix::process::Pid::from_raw(victim as i32).unwrap(),
                rustix::process::Signal::KILL,
            )
            .unwrap();
            killed_at = Some(f.fraction);
        }
        // Some steps later (the world marks it dead at its next step), it comes back.
        if killed_at.is_some_and(|k| f.fraction >= k + 0.2) && back.is_none() {
            back = Some(start(&run_dir.join("robot-2.toml")).0);
        }
    });
    let galleries = fleet.snapshots();
    let stats = fleet.shutdown();
    let mut back = back.expect("restarted");
    sigterm(back.id());
    let _ = wait_exit(&mut back, Duration::from_secs(15));
    assert_eq!(stats.readmitted, vec![2], "{stats:?}");
    assert!(stats.dead.is_empty(), "alive at the end: {stats:?}");
    assert!(!galleries[2].classes.is_empty(), "robot 2's gallery, from the daemon");
}

#[test]
fn a_corrupt_snapshot_is_refused_and_left_alone() {
    let dir = scratch("corrupt");
    let snapshots = dir.join("snapshots");
    std::fs::create_dir_all(&snapshots).unwrap();
    let path = snapshots.join("robot-5.snapshot");
    let mut bytes = wire::encode(&Message::Snapshot(wire::Snapshot {
        robot: 5,
        dim: 64,
        step: 1,
        now_us: 0,
        classes: vec![],
        pending: vec![],
        next_counter: 0,
        aliases: vec![],
        masses: vec![],
        seen: vec![],
    }));
    bytes.truncate(bytes.len() - 1);
    std::fs::write(&path, &bytes).unwrap();
    let config = dir.join("robot.toml");
    std::fs::write(
        &config,
        format!(
            "robot_id = 5\ndim = 64\nmetrics_listen = \"127.0.0.1:0\"\nsnapshot_dir = {:?}\n",
            snapshots.display().to_string()
        ),
    )
    .unwrap();
    let out = Command::new(daemon()).arg("--config").arg(&config).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("robot-5.snapshot") && err.contains("not a gallery snapshot"), "{err}");
    assert_eq!(std::fs::read(&path).unwrap(), bytes, "the file is not touched");
}

/// Malformed, oversized, wrong-version, trailing, wrong-kind and spoofed messages on the swarm
/// keys: every one counted, none of them changes a gallery (the run still equals the
/// in-process one), and the metrics page passes promtool with the names operators rely on.
#[test]
fn bad_messages_are_counted_and_change_nothing() {
    let cfg = short(2, 240.0);
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = SocketFleet::start(&cfg, &poses, options("inject")).unwrap();
    let url = fleet.metrics_urls()[0].clone();

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let good = wire::encode(&Message::Beacon(wire::Beacon {
        from: 1,
        step: 99_999,
        now_us: 0,
        pose: wire::Pose::default(),
        digest: vec![],
        no_exchange: false,
    }));
    let mut wrong_version = good.clone();
    wrong_version[0] = wrong_version[0].wrapping_add(1);
    let mut trailing = good.clone();
    trailing.push(7);
    let ack = wire::encode(&Message::Ack(wire::Ack {
        robot: 0,
        step: 1,
        meetings: vec![],
        traffic: wire::Traffic::default(),
        peers_missed: vec![],
    }));
    let injections: Vec<(String, Vec<u8>, &str)> = vec![
        (keys::step(0), vec![0xff; 40], "malformed"),
        (keys::exchange(0, 1), vec![wire::WIRE_VERSION as u8, 3, 0xff], "malformed"),
        (keys::step(0), vec![0u8; wire::MAX_MESSAGE_BYTES + 1], "oversized"),
        (keys::beacon(1), wrong_version, "wrong_version"),
        (keys::beacon(1), trailing, "trailing"),
        (keys::step(0), ack, "unexpected_kind"),
        // A beacon claiming to be robot 1 on robot 3's key.
        (keys::beacon(3), good, "sender_mismatch"),
    ];
    // The injector dials the world and every daemon directly (the harness's mesh has no gossip).
    let mut dial = vec![fleet.locator().to_string()];
    dial.extend(fleet.endpoints().iter().cloned());
    let dial = serde_json::to_string(&dial).unwrap();
    rt.block_on(async {
        let mut zc = zenoh::Config::default();
        zc.insert_json5("mode", r#""peer""#).unwrap();
        zc.insert_json5("listen/endpoints", r#"["tcp/127.0.0.1:0"]"#).unwrap();
        zc.insert_json5("connect/endpoints", &dial).unwrap();
        zc.insert_json5("scouting/multicast/enabled", "false").unwrap();
        let s = zenoh::open(zc).await.unwrap();
        // Wait until the injector's session sees robot 0's subscriptions (its queryable answers).
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(10) {
            let replies = s.get(keys::snapshot(0)).timeout(Duration::from_secs(1)).await.unwrap();
            if replies.recv_async().await.is_ok() {
                break;
            }
        }
        for (key, bytes, _) in &injections {
            s.put(key, bytes.clone()).congestion_control(zenoh::qos::CongestionControl::Block).await.unwrap();
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        s.close().await.unwrap();
    });
    let mut over_sockets = swarm::drive(&cfg, &mut world, &mut fleet, &mut |_| {});
    let page = http_get(&url).unwrap();
    let socket_galleries = fleet.snapshots();
    let stats = fleet.shutdown();
    assert!(stats.dead.is_empty(), "no daemon stopped: {stats:?}");

    for reason in ["malformed", "oversized", "wrong_version", "trailing", "unexpected_kind", "sender_mismatch"] {
        let want = injections.iter().filter(|(_, _, r)| *r == reason).count() as f64;
        let got = metric(&page, "swarmreid_exchange_messages_total", &format!("result=\"{reason}\""));
        assert_eq!(got, want, "{reason}:\n{page}");
    }
    promtool_check(&page).unwrap();
    for name in [
        "swarmreid_frames_ingested_total",
        "swarmreid_observations_ingested_total",
        "swarmreid_samples_rejected_total",
        "swarmreid_match_decisions_total",
        "swarmreid_gallery_classes",
        "swarmreid_gallery_samples",
        "swarmreid_gallery_unknowns",
        "swarmreid_peers_known",
        "swarmreid_peers_in_range",
        "swarmreid_meetings_total",
        "swarmreid_meeting_duration_seconds_bucket",
        "swarmreid_exchange_bytes_total",
        "swarmreid_exchange_messages_total",
        "swarmreid_step_latency_seconds_bucket",
        "swarmreid_build_info",
    ] {
        assert!(page.contains(&format!("\n{name}")), "{name} missing from the page");
    }
    assert!(metric(&page, "swarmreid_frames_ingested_total", "") > 1000.0);
    assert!(metric(&page, "swarmreid_gallery_classes", "") > 0.0);

    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let mut local = InProcessFleet::new(&cfg, poses);
    let mut in_process = swarm::drive(&cfg, &mut world, &mut local, &mut |_| {});
    assert_eq!(socket_galleries, local.snapshots(), "the bad messages changed nothing");
    over_sockets.wall_secs = 0.0;
    in_process.wall_secs = 0.0;
    assert_eq!(over_sockets, in_process);
}
