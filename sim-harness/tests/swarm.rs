//! The in-process swarm: determinism, the no-communication invariant, config errors, and
//! sanity of the world.

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test

use std::process::Command;
use swarm_reid_core::{Engine, Strategy, SwarmReidGallery};
use swarm_reid_sim::run_config::RunConfig;
use swarm_reid_sim::swarm;
use swarm_reid_sim::world::World;

fn short(strategy: Strategy) -> RunConfig {
    // A short run has few detections: the protocol's 1,000-query minimum would withhold most.
    let mut cfg = RunConfig { strategy, duration_secs: 240.0, seed: 11, min_queries: 50, ..RunConfig::default() };
    cfg.world.dim = 64;
    cfg.world.people = 15;
    cfg.world.robots = 3;
    cfg.gallery.min_classes = 5;
    cfg.gallery.min_class_size = 10;
    cfg
}

#[test]
fn the_same_seed_gives_the_same_report() {
    let cfg = short(Strategy::Both);
    let mut a = swarm::run(&cfg, |_| {});
    let mut b = swarm::run(&cfg, |_| {});
    a.wall_secs = 0.0;
    b.wall_secs = 0.0;
    assert_eq!(a, b);
    assert!(a.observations > 500, "{a:?}");
    assert!(a.meetings > 0 && a.offers > 0, "{a:?}");
    let other = swarm::run(&RunConfig { seed: 12, ..cfg.clone() }, |_| {});
    assert_ne!(a.cmc, other.cmc);
    // On three threads (robots stepped and galleries ranked side by side): the same report,
    // with and without communication (the latter scores each gallery alone).
    for cfg in [cfg.clone(), short(Strategy::None)] {
        let workers = swarm_reid_sim::parallel::Workers::new(3);
        let mut one = swarm::run(&cfg, |_| {});
        let mut three = swarm::run_on(&cfg, &workers, |_| {});
        one.wall_secs = 0.0;
        three.wall_secs = 0.0;
        assert_eq!(one, three, "{:?}", cfg.strategy);
    }
}

/// With communication off, every robot's gallery is exactly what a lone robot builds from the
/// same observations.
#[test]
fn without_communication_every_robot_is_a_lone_robot() {
    let cfg = short(Strategy::None);
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = swarm_reid_sim::fleet::InProcessFleet::new(&cfg, poses);
    let mut lone: Vec<SwarmReidGallery> = (0..cfg.world.robots)
        .map(|r| {
            SwarmReidGallery::new(
                swarm_reid_core::RobotId(r as u32),
                cfg.world.dim,
                cfg.gallery.clone(),
                cfg.exchange.clone(),
            )
        })
        .collect();
    use swarm_reid_sim::fleet::{Fleet, RobotStep};
    for _ in 0..1000 {
        let frames = world.step();
        let now = world.now();
        let steps: Vec<RobotStep> = frames
            .into_iter()
            .map(|f| {
                let observations: Vec<_> = f.detections.into_iter().map(|d| d.observation).collect();
                for o in &observations {
                    lone[f.robot.0 as usize].observe(now, o.clone());
                }
                RobotStep { robot: f.robot, pose: f.pose, observations }
            })
            .collect();
        fleet.step(now, steps);
    }
    let snaps = fleet.snapshots();
    for (r, s) in snaps.iter().enumerate() {
        assert_eq!(*s, lone[r].snapshot(), "robot {r}");
        assert!(s.samples() > 0);
    }
    assert_eq!(fleet.traffic().offers_delivered, 0);
}

#[test]
fn a_world_keeps_everyone_inside_and_sees_people() {
    let cfg = short(Strategy::None);
    let mut world = World::new(swarm_reid_sim::world::WorldConfig { obstacles: true, ..cfg.world.clone() }, 3);
    assert!(!world.obstacles.is_empty());
    let mut seen = 0;
    for _ in 0..2000 {
        for f in world.step() {
            assert!(world.free(f.pose.x_m, f.pose.y_m, 0.0), "robot {} left the free space: {:?}", f.robot.0, f.pose);
            seen += f.detections.len();
            for d in &f.detections {
                assert!(d.observation.meta.joints_visible <= 17);
            }
        }
    }
    assert!(seen > 100, "{seen}");
}

#[test]
fn bad_run_values_are_all_named() {
    let o = Command::new(env!("CARGO_BIN_EXE_swarm-sim"))
        .args(["run", "--inprocess", "--radius", "-3", "--robots", "0", "--duration", "0", "--loss", "2"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    for f in ["radio.radius_m", "world.robots", "duration_secs", "radio.packet_loss"] {
        assert!(e.contains(f), "{f} not named in {e}");
    }
    let o = Command::new(env!("CARGO_BIN_EXE_swarm-sim"))
        .args(["run", "--inprocess", "--behaviour", "moonwalk"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("moonwalk"));
    // A precision that does not exist, by flag or in a config (and the old f16 switch, which
    // `precision` replaced), gets one line naming what does.
    let o = Command::new(env!("CARGO_BIN_EXE_swarm-sim"))
        .args(["run", "--inprocess", "--precision", "i4"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("f32, f16, i8 or q4"));
    let dir = tempfile::tempdir().unwrap();
    for (text, named) in
        [("[exchange]\nprecision = \"i4\"\n", "`i8`"), ("[exchange]\nquantize_f16 = true\n", "`precision`")]
    {
        let p = dir.path().join("run.toml");
        std::fs::write(&p, text).unwrap();
        let o = Command::new(env!("CARGO_BIN_EXE_swarm-sim"))
            .args(["run", "--inprocess", "--config"])
            .arg(&p)
            .output()
            .unwrap();
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains(named) && e.trim().lines().count() == 1, "{e}");
    }
}

#[test]
fn run_json_has_the_promised_fields() {
    let o = Command::new(env!("CARGO_BIN_EXE_swarm-sim"))
        .args(["run", "--inprocess", "--json", "--duration", "60", "--people", "10", "--robots", "2"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in [
        "cmc1",
        "cmc5",
        "cmc10",
        "map",
        "strict_cmc1",
        "skipped_fraction",
        "meetings_per_sec",
        "classes",
        "identities",
        "purity",
        "queries",
        "wall_secs",
    ] {
        assert!(v.get(k).is_some(), "missing {k}");
    }
    assert_eq!(v["precision"], "i8", "offers are 8-bit by default");
}

#[test]
fn experiment_outputs_are_complete_and_rows_repeat() {
    use swarm_reid_sim::experiment;
    let mut a = short(Strategy::Both);
    a.gallery.optimize = false;
    // The paper's radio and offers (the grids' runs): no capacity limit, f32.
    a.radio.link_bytes_per_sec = None;
    a.exchange.precision = swarm_reid_core::Precision::F32;
    let b = RunConfig { method: swarm_reid_sim::replay::Method::Baseline, ..a.clone() };
    // And one of the bandwidth grid: a slow link.
    let mut slow = a.clone();
    slow.radio.link_bytes_per_sec = Some(25e3);
    let none = RunConfig { strategy: Strategy::None, ..a.clone() };
    // And 4-bit offers (the bandwidth grid's smallest).
    let mut four_bit = a.clone();
    four_bit.exchange.precision = swarm_reid_core::Precision::Q4;
    let cfgs = vec![a.clone(), b, slow, none, four_bit];
    let reports = experiment::run_all(&cfgs, 2, |_| {});
    assert_eq!(reports.len(), 5);
    // 32 + 8 + 48 bytes a sample of 64 values against 256 + 48 (the same world, the same
    // meetings; 3.45x).
    assert_eq!(reports[4].meetings, reports[0].meetings);
    assert!(reports[4].bytes_total > 0 && reports[4].bytes_total * 3 < reports[0].bytes_total);
    // A link carries at most its capacity while the meeting lasts, in each direction.
    let met: f64 = reports[2].meeting_log.iter().map(|m| m.ended - m.started).sum();
    assert!(reports[2].bytes_total > 0 && reports[2].bytes_total as f64 <= 2.0 * 25e3 * met, "{met}");
    assert!(reports[2].complete_fraction.is_some_and(|f| f > 0.0 && f <= 1.0));
    let again = experiment::run_all(&cfgs[..1], 1, |_| {});
    let rows = experiment::csv(&reports);
    let row_again = experiment::csv(&again);
    assert_eq!(rows.lines().nth(1), row_again.lines().nth(1), "same seed, same row");
    let header = rows.lines().next().unwrap();
    for col in [
        "method",
        "people",
        "robots",
        "obstacles",
        "behaviour",
        "comm",
        "radius",
        "optimize",
        "seed",
        "cmc1",
        "map",
        "meetings_per_sec",
        "capacity",
        "complete_fraction",
    ] {
        assert!(header.split(',').any(|c| c == col), "missing column {col}");
    }
    let dir = tempfile::tempdir().unwrap();
    experiment::write_outputs(dir.path(), &reports).unwrap();
    for f in [
        "runs.csv",
        "tables.md",
        "fig5_cmc1_over_time.svg",
        "fig6_map_over_time.svg",
        "cmc_curve.svg",
        "fig4_graph_10m.svg",
        "fig4_timeline_10m.svg",
        "fig_capacity_strict_cmc1.svg",
    ] {
        let text = std::fs::read_to_string(dir.path().join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(!text.is_empty());
    }
    let tables = std::fs::read_to_string(dir.path().join("tables.md")).unwrap();
    assert!(tables.contains("Table II") && tables.contains("0.859 / 0.784"));
    assert!(tables.contains("Link capacity") && tables.contains("| 25 kB/s |"), "{tables}");
    assert!(tables.contains("| unlimited |"), "the unlimited runs are the last row:\n{tables}");
    // The four runs share a world: the paired comparisons pair them.
    assert!(tables.contains("## Paired comparisons"), "{tables}");
    assert!(tables.contains("| Swarm-ReID - baseline, comm 10 m | F1 | 1 |"), "{tables}");
    assert!(!tables.contains("comm 10 m - comm 5 m"), "no 5 m run, no row:\n{tables}");
    assert!(!tables.contains("different query sets"), "every pair has one query set:\n{tables}");
}

/// The protocol's query draw: at least `min_queries` (while 90% of the detections allow it),
/// `query_fraction` of them otherwise, and the same queries whatever the robots exchange.
#[test]
fn queries_meet_the_minimum_and_do_not_depend_on_the_exchange() {
    use swarm_reid_sim::score::QueryPlan;
    let mut cfg = short(Strategy::Both);
    cfg.min_queries = 200;
    let plan = QueryPlan::of(&cfg);
    assert!(plan.true_detections > 500 && plan.true_detections < 2000, "{plan:?}");
    assert_eq!(plan.queries, 200, "10% is fewer than the minimum: {plan:?}");
    let both = swarm::run(&cfg, |_| {});
    assert_eq!(both.queries, 200);
    assert_eq!(both.true_detections, plan.true_detections);
    assert!(both.observations + both.queries as u64 >= plan.true_detections);
    let none = swarm::run(&RunConfig { strategy: Strategy::None, ..cfg.clone() }, |_| {});
    let baseline = swarm::run(&RunConfig { method: swarm_reid_sim::replay::Method::Baseline, ..cfg.clone() }, |_| {});
    assert_eq!(both.query_set, none.query_set);
    assert_eq!(both.query_set, baseline.query_set);
    assert_eq!(both.hits.len(), 3);
    // Above the minimum: the fraction.
    cfg.min_queries = 10;
    assert_eq!(QueryPlan::of(&cfg).queries, (plan.true_detections as f64 * 0.1).round() as u64);
    // A minimum beyond what the world holds: 90% of it.
    cfg.min_queries = 5000;
    assert_eq!(QueryPlan::of(&cfg).queries, plan.true_detections * 9 / 10);
    // Another seed, another world, other queries.
    let other = swarm::run(&RunConfig { seed: 12, ..cfg }, |_| {});
    assert_ne!(other.query_set, both.query_set);
}

/// `experiment --shard I/N` slices, joined by `experiment merge` from several folders, write
/// exactly what one unsharded run writes (timing aside); a missing or repeated slice is refused.
#[test]
fn merged_shards_equal_the_unsharded_grid() {
    let exe = env!("CARGO_BIN_EXE_swarm-sim");
    let dir = tempfile::tempdir().unwrap();
    let run = |extra: &[&str]| {
        let out = Command::new(exe)
            .args(["experiment", "--grid", "quick", "--duration", "40", "--jobs", "2"])
            .args(extra)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    };
    let whole = dir.path().join("whole");
    run(&["--out", whole.to_str().unwrap()]);
    let parts: Vec<_> = (1..=3).map(|i| dir.path().join(format!("part{i}"))).collect();
    for (i, p) in parts.iter().enumerate() {
        run(&["--shard", &format!("{}/3", i + 1), "--out", p.to_str().unwrap()]);
    }
    let merged = dir.path().join("merged");
    let merge = |dirs: &[&std::path::PathBuf]| {
        Command::new(exe)
            .arg("experiment")
            .arg("merge")
            .args(dirs.iter().map(|d| d.as_os_str()))
            .arg("--out")
            .arg(&merged)
            .output()
            .unwrap()
    };
    let out = merge(&[&parts[0], &parts[1], &parts[2]]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mut names: Vec<_> = std::fs::read_dir(&whole).unwrap().map(|e| e.unwrap().file_name()).collect();
    names.sort();
    assert!(names.len() > 5, "{names:?}");
    for name in names {
        if name == "timing.csv" {
            continue;
        }
        let a = std::fs::read(whole.join(&name)).unwrap();
        let b = std::fs::read(merged.join(&name)).unwrap();
        assert!(a == b, "{name:?} differs between the whole grid and the merged slices");
    }
    let missing = merge(&[&parts[0], &parts[2]]);
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("slices missing: [2] of 3"));
    let twice = merge(&[&parts[0], &parts[0], &parts[1], &parts[2]]);
    assert!(String::from_utf8_lossy(&twice.stderr).contains("appears twice"));
}

/// A run that ends before a robot leaves initialisation says so, robot by robot, instead of
/// a silent score of 0; the progress callback hears the simulated time, meetings and bytes.
#[test]
fn robots_still_initialising_are_reported_and_progress_is_told() {
    let mut cfg = short(Strategy::None);
    cfg.duration_secs = 60.0;
    // 15 people and a minute: 12 classes of 10 samples are out of reach.
    cfg.gallery.min_classes = 12;
    let mut seen = Vec::new();
    let r = swarm::run(&cfg, |p| seen.push(*p));
    assert_eq!(r.initialising.len(), 3, "{:?}", r.initialising);
    assert!(r.initialising.iter().all(|i| i.waiting > 0), "{:?}", r.initialising);
    assert_eq!(r.strict_cmc1, 0.0);
    assert!(
        !seen.is_empty() && seen.windows(2).all(|w| w[0].fraction < w[1].fraction && w[0].sim_secs < w[1].sim_secs)
    );
    // With the run's own defaults, every robot is out of initialisation by the end.
    let done = swarm::run(&RunConfig { duration_secs: 240.0, ..short(Strategy::Both) }, |_| {});
    assert!(done.initialising.is_empty(), "{:?}", done.initialising);
    assert!(done.id_decisions > 0 && done.swarm_id_correct.is_some());
}

/// A partition over the whole run: no meeting, beacon or offer crosses between the halves;
/// within each half robots still meet.
#[test]
fn a_partition_keeps_the_halves_apart_for_its_window() {
    let mut cfg = short(Strategy::Both);
    cfg.world.robots = 4;
    cfg.radio.partition = Some(swarm_reid_core::radio::Partition { from_secs: 0.0, until_secs: 1e6, split: 2 });
    let r = swarm::run(&cfg, |_| {});
    let across = r.meeting_log.iter().filter(|m| (m.a < 2) != (m.b < 2)).count();
    assert_eq!(across, 0, "{:?}", r.meeting_log);
    let open = swarm::run(
        &RunConfig {
            radio: swarm_reid_core::radio::RadioConfig { partition: None, ..cfg.radio.clone() },
            ..cfg.clone()
        },
        |_| {},
    );
    assert!(
        open.meeting_log.iter().any(|m| (m.a < 2) != (m.b < 2)),
        "without it the halves meet: {:?}",
        open.meeting_log
    );
    assert!(r.curve.iter().all(|p| p.swarm_id_agreement.is_none_or(|a| (0.0..=1.0).contains(&a))));
}

/// The published decisions agree with the galleries: every sample a robot published as
/// accepted under a swarm id and still holds at the end sits in a class whose swarm id is that
/// one or a smaller one (ids only ever move to the smaller key when classes fuse).
#[test]
fn published_swarm_ids_agree_with_the_final_galleries() {
    use swarm_reid_sim::fleet::{Fleet, InProcessFleet, RobotStep};
    let cfg = short(Strategy::Both);
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = InProcessFleet::new(&cfg, poses);
    let steps = (cfg.duration_secs / cfg.world.dt_secs).round() as usize;
    for _ in 0..steps {
        let frames = world.step();
        let now = world.now();
        let robot_steps = frames
            .into_iter()
            .map(|f| RobotStep {
                robot: f.robot,
                pose: f.pose,
                observations: f.detections.into_iter().map(|d| d.observation).collect(),
            })
            .collect();
        fleet.step(now, robot_steps);
    }
    let published = fleet.identities();
    let snaps = fleet.snapshots();
    let (mut checked, mut lowered) = (0, 0);
    for id in &published {
        let held = snaps[id.robot as usize]
            .classes
            .iter()
            .find(|c| c.members.iter().any(|m| m.id.0 == id.observation && m.origin.0 == id.robot));
        if let Some(class) = held {
            checked += 1;
            assert!(class.swarm_id <= id.swarm_id, "{id:?} is held by {:?} under {:?}", class.key, class.swarm_id);
            lowered += usize::from(class.swarm_id < id.swarm_id);
        }
    }
    assert!(published.len() > 100 && checked > 50, "{} published, {checked} still held", published.len());
    // Most keep the id they were published with.
    assert!(lowered * 2 < checked, "{lowered} of {checked} lowered since");
}

/// A fleet that lets its robots go at the end (the run's own, `swarm::run`) reports the same
/// run, field for field, and keeps its traffic; one that does not still has its galleries.
#[test]
fn letting_the_robots_go_at_the_end_changes_no_report() {
    use swarm_reid_core::Pose;
    use swarm_reid_sim::fleet::{Fleet, InProcessFleet};
    let cfg = short(Strategy::Both);
    let run = |release: bool| {
        let mut world = World::new(cfg.world.clone(), cfg.seed);
        let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
        let fleet = InProcessFleet::new(&cfg, poses);
        let mut fleet = if release { fleet.releasing() } else { fleet };
        let mut report = swarm::drive(&cfg, &mut world, &mut fleet, &mut |_| {});
        report.wall_secs = 0.0;
        (report, fleet.snapshots(), fleet.traffic())
    };
    let (kept, kept_galleries, kept_traffic) = run(false);
    let (let_go, let_go_galleries, let_go_traffic) = run(true);
    assert!(kept.offers > 10 && kept_galleries.iter().all(|g| !g.classes.is_empty()), "{kept:?}");
    assert!(let_go_galleries.is_empty());
    assert_eq!(kept, let_go);
    assert_eq!(kept_traffic, let_go_traffic);
}

/// The world's reach (beacons and exchanges only between robots within R_c and a margin)
/// changes no decision: with it and with every beacon delivered to every robot, the galleries,
/// meetings and offers are the same, on a wide arena where most pairs are out of reach most of
/// the time, under loss and a slow link. Only the count of beacons lost falls: those of robots
/// out of reach are never sent.
#[test]
fn reach_changes_no_decision() {
    use swarm_reid_core::Pose;
    use swarm_reid_sim::fleet::{Fleet, InProcessFleet, reach_m};
    let mut cfg = short(Strategy::Both);
    cfg.world.robots = 10;
    cfg.world.arena_w_m = 40.0;
    cfg.world.arena_h_m = 30.0;
    cfg.duration_secs = 600.0;
    cfg.radio.radius_m = Some(6.0);
    cfg.radio.packet_loss = 0.1;
    cfg.radio.link_bytes_per_sec = Some(20e3);
    let reach = reach_m(&cfg);
    assert!(reach.is_some_and(|m| m < 60.0), "{reach:?}");
    let run = |reach: Option<f64>| {
        let mut world = World::new(cfg.world.clone(), cfg.seed);
        let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
        let mut fleet = InProcessFleet::with_reach(&cfg, poses, reach);
        let mut report = swarm::drive(&cfg, &mut world, &mut fleet, &mut |_| {});
        report.wall_secs = 0.0;
        (report, fleet.snapshots(), fleet.traffic())
    };
    let (near, near_galleries, near_traffic) = run(reach);
    let (all, all_galleries, all_traffic) = run(None);
    eprintln!("{} meetings, {} offers", all.meetings, all.offers);
    assert!(all.meetings > 30 && all.offers > 100, "{all:?}");
    assert_eq!(near_galleries, all_galleries);
    assert_eq!(near.meeting_log, all.meeting_log);
    assert_eq!(near, all);
    assert_eq!(near_traffic.beacons_delivered, all_traffic.beacons_delivered);
    assert!(near_traffic.beacons_lost < all_traffic.beacons_lost / 2, "{near_traffic:?} against {all_traffic:?}");
    assert_eq!(
        (near_traffic.offer_bytes, near_traffic.bytes_dropped),
        (all_traffic.offer_bytes, all_traffic.bytes_dropped)
    );
}
