//! The swarm run: the world steps, every robot's node ingests its frame, beacons and offers cross
//! the radio, and the harness scores every robot's gallery against withheld queries. [`drive`]
//! is the one loop both fleets ([`crate::fleet`]) use.

use crate::fleet::{Fleet, InProcessFleet, MeetingRecord, RobotStep, SocketFleet, SocketOptions};
use crate::parallel::Workers;
use crate::report::{CurvePoint, Initialising, RunReport};
use crate::run_config::RunConfig;
use crate::score::{self, Queries, QueryPlan, Truth};
use crate::world::{Recording, World};
use swarm_reid_core::{Pose, Strategy};

/// Where a run is, for a progress line.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Progress {
    pub fraction: f64,
    pub sim_secs: f64,
    /// Mean classes per robot at the last evaluation (`None` before the first).
    pub classes: Option<f64>,
    /// Meetings ended so far.
    pub meetings: usize,
    /// Offer bytes delivered so far.
    pub bytes: u64,
}

/// Run one experiment. `progress` hears where it is every 50 steps.
#[allow(clippy::disallowed_methods)] // wall-clock timing of the run is reported, never used
pub fn run(cfg: &RunConfig, progress: impl FnMut(&Progress)) -> RunReport {
    run_planned(cfg, &QueryPlan::of(cfg), progress)
}

/// [`run`] on `workers`' threads: the world steps ahead of the robots on a thread of its own and
/// the galleries are ranked side by side (the same report, timing aside).
pub fn run_on(cfg: &RunConfig, workers: &Workers, progress: impl FnMut(&Progress)) -> RunReport {
    run_planned_on(cfg, &QueryPlan::of(cfg), workers, progress)
}

/// [`run`] with the query plan given (the grid counts each world once for all its runs).
pub fn run_planned(cfg: &RunConfig, plan: &QueryPlan, progress: impl FnMut(&Progress)) -> RunReport {
    run_planned_on(cfg, plan, &Workers::one(), progress)
}

#[allow(clippy::disallowed_methods)] // wall-clock timing of the run is reported, never used
fn run_planned_on(
    cfg: &RunConfig,
    plan: &QueryPlan,
    workers: &Workers,
    mut progress: impl FnMut(&Progress),
) -> RunReport {
    let started = std::time::Instant::now();
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = InProcessFleet::new(cfg, poses).releasing();
    let report = drive_planned_on(cfg, plan, &mut world, &mut fleet, workers, &mut progress);
    RunReport { wall_secs: started.elapsed().as_secs_f64(), ..report }
}

/// [`run_planned`] on a world recorded before ([`Recording`]): the same report, without
/// stepping the world again. A recording of another world (config, seed or length) is not
/// used: the run steps its own.
#[allow(clippy::disallowed_methods)] // wall-clock timing of the run is reported, never used
pub fn run_recorded(
    cfg: &RunConfig,
    plan: &QueryPlan,
    recording: &Recording,
    mut progress: impl FnMut(&Progress),
) -> RunReport {
    let steps = score::steps(cfg);
    if !recording.fits(&cfg.world, cfg.seed, steps) {
        return run_planned(cfg, plan, progress);
    }
    let started = std::time::Instant::now();
    let mut fleet = InProcessFleet::new(cfg, recording.poses().to_vec()).releasing();
    let mut frames = recording.replay();
    let mut next = || frames.next();
    let report =
        drive_frames(cfg, plan, steps, recording.start(), &mut next, &mut fleet, &Workers::one(), &mut progress);
    RunReport { wall_secs: started.elapsed().as_secs_f64(), ..report }
}

/// Run one experiment over real daemons (see [`crate::fleet::sockets`]). `started` is called with the
/// daemons' metrics URLs once they all hear each other.
#[allow(clippy::disallowed_methods)] // wall-clock timing of the run is reported, never used
pub fn run_sockets(
    cfg: &RunConfig,
    opts: SocketOptions,
    started: impl FnOnce(&[String]),
    mut progress: impl FnMut(&Progress),
) -> anyhow::Result<RunReport> {
    let t0 = std::time::Instant::now();
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = SocketFleet::start(cfg, &poses, opts)?;
    started(&fleet.metrics_urls());
    let report = drive(cfg, &mut world, &mut fleet, &mut progress);
    let stats = fleet.shutdown();
    Ok(RunReport { wall_secs: t0.elapsed().as_secs_f64(), sockets: Some(stats), ..report })
}

/// Every robot's gallery, labelled and gathered for scoring one robot at a time; the snapshots
/// keep their members (for [`score::swarm_id_agreement`]), not their rows. `solo` for robots
/// that share no sample (no communication); `last` at the end of the run (the fleet may let
/// its robots go, [`Fleet::each_last_snapshot`]).
fn gather(
    fleet: &mut dyn Fleet,
    truth: &Truth,
    solo: bool,
    last: bool,
) -> (Vec<swarm_reid_core::GallerySnapshot>, score::Gathered) {
    let mut snaps = Vec::new();
    let mut gathered = if solo { score::Gathered::solo() } else { score::Gathered::default() };
    let mut take = |mut s| {
        gathered.add_snapshot(&mut s, truth);
        snaps.push(s);
    };
    if last {
        fleet.each_last_snapshot(&mut take);
    } else {
        fleet.each_snapshot(&mut take);
    }
    (snaps, gathered)
}

/// The world loop over any [`Fleet`].
pub fn drive(
    cfg: &RunConfig,
    world: &mut World,
    fleet: &mut dyn Fleet,
    progress: &mut dyn FnMut(&Progress),
) -> RunReport {
    drive_planned(cfg, &QueryPlan::of(cfg), world, fleet, progress)
}

/// [`drive`] with the query plan given; `plan` must be [`QueryPlan::of`] this run's config.
pub fn drive_planned(
    cfg: &RunConfig,
    plan: &QueryPlan,
    world: &mut World,
    fleet: &mut dyn Fleet,
    progress: &mut dyn FnMut(&Progress),
) -> RunReport {
    drive_planned_on(cfg, plan, world, fleet, &Workers::one(), progress)
}

/// How many steps the world may run ahead of the robots on a thread of its own.
const WORLD_AHEAD: usize = 4;

/// [`drive_planned`] on `workers`' threads: with more than one, the world steps ahead of the
/// robots on a thread of its own (it does not depend on them: its robots move by their
/// behaviours, not by what their galleries hold) and the galleries are ranked side by side.
/// The same frames in the same order either way, so the same report.
fn drive_planned_on(
    cfg: &RunConfig,
    plan: &QueryPlan,
    world: &mut World,
    fleet: &mut dyn Fleet,
    workers: &Workers,
    progress: &mut dyn FnMut(&Progress),
) -> RunReport {
    let steps = score::steps(cfg);
    let start = world.now();
    if workers.threads() < 2 {
        let mut next = || {
            let frames = world.step();
            Some((frames, world.now()))
        };
        return drive_frames(cfg, plan, steps, start, &mut next, fleet, workers, progress);
    }
    std::thread::scope(|s| {
        let (tx, rx) = std::sync::mpsc::sync_channel(WORLD_AHEAD);
        s.spawn(move || {
            for _ in 0..steps {
                let frames = world.step();
                if tx.send((frames, world.now())).is_err() {
                    break; // (the loop below stopped early)
                }
            }
        });
        drive_frames(cfg, plan, steps, start, &mut || rx.recv().ok(), fleet, workers, progress)
    })
}

/// The run over `steps` frames from `next` (the world's, in order), from time `start`.
#[allow(clippy::too_many_arguments)]
fn drive_frames(
    cfg: &RunConfig,
    plan: &QueryPlan,
    steps: u64,
    start: swarm_reid_core::SimTime,
    next: &mut dyn FnMut() -> Option<(Vec<crate::world::Frame>, swarm_reid_core::SimTime)>,
    fleet: &mut dyn Fleet,
    workers: &Workers,
    progress: &mut dyn FnMut(&Progress),
) -> RunReport {
    let eval_every = ((cfg.eval_every_secs / cfg.world.dt_secs).round() as u64).max(1);
    // Robots that do not communicate share no sample: each gallery is scored alone.
    let solo = cfg.strategy == Strategy::None;
    let mut draw = plan.draw(cfg.seed);
    let mut truth: Truth = Truth::new();
    let mut queries = Queries::default();
    let mut meetings: Vec<MeetingRecord> = Vec::new();
    let mut curve = Vec::new();
    let mut observations = 0u64;
    let mut classes = None;
    let mut end = start;
    for step in 1..=steps {
        let Some((frames, now)) = next() else { break };
        end = now;
        let mut robot_steps = Vec::with_capacity(frames.len());
        for f in frames {
            let mut obs = Vec::with_capacity(f.detections.len());
            for d in f.detections {
                if d.person >= 0 && draw.is_query() {
                    queries.push(&d.observation.embedding, d.person, now);
                } else {
                    truth.insert((d.observation.meta.origin, d.observation.meta.id), d.person);
                    observations += 1;
                    obs.push(d.observation);
                }
            }
            robot_steps.push(RobotStep { robot: f.robot, pose: f.pose, observations: obs });
        }
        meetings.extend(fleet.step(now, robot_steps));
        if step % eval_every == 0 && step < steps {
            let (snaps, gathered) = gather(fleet, &truth, solo, false);
            let agreement = score::swarm_id_agreement(&snaps, gathered.galleries());
            let s = gathered.score_on(&queries.sample(now, cfg.curve_queries), workers);
            classes = Some(snaps.iter().map(|g| g.classes.len()).sum::<usize>() as f64 / snaps.len().max(1) as f64);
            curve.push(CurvePoint {
                t_secs: now.as_secs_f64(),
                cmc1: s.cmc_at(1),
                map: s.map,
                strict_cmc1: s.strict_cmc1(),
                strict_map: s.strict_map,
                swarm_id_agreement: agreement,
            });
        }
        if step % 50 == 0 {
            progress(&Progress {
                fraction: step as f64 / steps as f64,
                sim_secs: now.as_secs_f64(),
                classes,
                meetings: meetings.len(),
                bytes: fleet.traffic().offer_bytes,
            });
        }
    }
    meetings.extend(fleet.close(end));
    meetings.sort_by(|x, y| x.started.total_cmp(&y.started).then((x.a, x.b).cmp(&(y.a, y.b))));
    // What the report reads from the fleet, before it may let its robots go.
    let traffic = fleet.traffic();
    let ids = score::id_correctness(&fleet.identities(), &truth, cfg.world.robots);
    let (snaps, gathered) = gather(fleet, &truth, solo, true);
    let agreement = score::swarm_id_agreement(&snaps, gathered.galleries());
    let s = gathered.score_on(&queries, workers);
    curve.push(CurvePoint {
        t_secs: end.as_secs_f64(),
        cmc1: s.cmc_at(1),
        map: s.map,
        strict_cmc1: s.strict_cmc1(),
        strict_map: s.strict_map,
        swarm_id_agreement: agreement,
    });
    let quality = &s.quality;
    let n = quality.len().max(1) as f64;
    let mean = |f: &dyn Fn(&swarm_reid_core::eval::Quality) -> f64| quality.iter().map(f).sum::<f64>() / n;
    let duration = end.as_secs_f64().max(1e-9);
    RunReport {
        method: cfg.method.as_str().to_string(),
        comm: cfg.strategy,
        people: cfg.world.people,
        robots: cfg.world.robots,
        obstacles: cfg.world.obstacles,
        behaviour: cfg.world.behaviour.as_str().to_string(),
        radius: cfg.radio.radius_m,
        optimize: cfg.gallery.optimize,
        precision: cfg.exchange.precision,
        loss: cfg.radio.packet_loss,
        capacity: cfg.radio.link_bytes_per_sec,
        partition: cfg.radio.partition,
        seed: cfg.seed,
        duration_secs: duration,
        cmc1: s.cmc_at(1),
        cmc5: s.cmc_at(5),
        cmc10: s.cmc_at(10),
        map: s.map,
        robots_scored: s.robots_scored,
        strict_cmc1: s.strict_cmc1(),
        strict_map: s.strict_map,
        skipped_fraction: s.skipped_fraction,
        classes: mean(&|q| q.classes as f64),
        identities: mean(&|q| q.identities as f64),
        purity: mean(&|q| q.purity),
        fragmentation: mean(&|q| q.fragmentation),
        cmc: s.cmc.clone(),
        strict_cmc: s.strict_cmc.clone(),
        queries: queries.len(),
        min_queries: cfg.min_queries,
        true_detections: plan.true_detections,
        query_set: queries.fingerprint(),
        observations,
        meetings: meetings.len(),
        meetings_per_sec: meetings.len() as f64 / duration,
        mean_meeting_secs: if meetings.is_empty() {
            0.0
        } else {
            meetings.iter().map(|m| m.ended - m.started).sum::<f64>() / meetings.len() as f64
        },
        offers: traffic.offers_delivered,
        bytes_total: traffic.offer_bytes,
        bytes_per_meeting: if meetings.is_empty() { 0.0 } else { traffic.offer_bytes as f64 / meetings.len() as f64 },
        complete_fraction: (traffic.offers_built > 0)
            .then(|| traffic.offers_complete as f64 / traffic.offers_built as f64),
        bytes_dropped: traffic.bytes_dropped,
        bytes_by_tier: traffic.bytes_by_tier,
        swarm_id_agreement: agreement,
        id_decisions: ids.decisions.iter().sum(),
        swarm_id_correct: ids.fraction(),
        swarm_id_correct_by_robot: ids.by_robot(),
        initialising: snaps
            .iter()
            .filter(|g| g.classes.is_empty())
            .map(|g| Initialising { robot: g.robot.0, waiting: g.pending })
            .collect(),
        curve,
        meeting_log: meetings,
        hits: s.hits.clone(),
        wall_secs: 0.0,
        sockets: None,
    }
}
