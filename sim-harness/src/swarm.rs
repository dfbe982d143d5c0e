//! The swarm run: the world steps, every robot's node ingests its frame, beacons and offers cross
//! the radio, and the harness scores every robot's gallery against withheld queries.
//!
//! [`Fleet`] is the seam between the world loop and the robots: [`InProcessFleet`] drives N
//! [`Node`]s over in-memory queues through the [`Radio`]; [`crate::socket::SocketFleet`] puts
//! real daemons behind the same trait, so [`drive`] is the one loop both modes use.

use crate::replay::Method;
use crate::world::{World, WorldConfig};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use swarm_reid_core::config::Checker;
use swarm_reid_core::eval::{self, LabelledGallery};
use swarm_reid_core::radio::{Radio, RadioConfig};
use swarm_reid_core::synth::SplitMix64;
use swarm_reid_core::{
    BaselineConfig, ConfigErrors, ExchangeConfig, GalleryConfig, GallerySnapshot, Node, NodeConfig, Observation,
    ObservationId, Outgoing, Pose, RobotId, SimTime, Strategy, Traffic,
};

/// Everything a swarm run needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    pub method: Method,
    pub strategy: Strategy,
    pub duration_secs: f64,
    pub seed: u64,
    /// Share of true detections withheld as queries...
    pub query_fraction: f64,
    /// ...of which at most this many are kept (a deterministic subsample).
    pub max_queries: usize,
    /// Score the galleries every this many seconds for the curves (Figs. 5-6)...
    pub eval_every_secs: f64,
    /// ...against at most this many of the queries observed so far.
    pub curve_queries: usize,
    /// *chosen*: exchange period of a meeting.
    pub exchange_period_secs: f64,
    /// A peer not heard from (no beacon) for this long is out of the meeting.
    pub peer_timeout_secs: f64,
    pub world: WorldConfig,
    pub radio: RadioConfig,
    pub gallery: GalleryConfig,
    pub baseline: BaselineConfig,
    pub exchange: ExchangeConfig,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            method: Method::SwarmReid,
            strategy: Strategy::Both,
            duration_secs: 1200.0,
            seed: 1,
            query_fraction: 0.1,
            max_queries: 5000,
            eval_every_secs: 120.0,
            curve_queries: 300,
            exchange_period_secs: 2.0,
            peer_timeout_secs: 1.0,
            world: WorldConfig::default(),
            radio: RadioConfig::default(),
            gallery: GalleryConfig::default(),
            baseline: BaselineConfig::default(),
            exchange: ExchangeConfig::default(),
        }
    }
}

impl RunConfig {
    /// Read a TOML run config (not yet validated).
    pub fn load(path: &std::path::Path) -> anyhow::Result<RunConfig> {
        let text =
            std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", path.display()))?;
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.message()))
    }

    /// Every bad value, at once.
    pub fn validate(&self) -> Result<(), ConfigErrors> {
        let mut c = Checker::new("");
        c.range_open_low("duration_secs", self.duration_secs, 0.0, 1e7);
        c.range("query_fraction", self.query_fraction, 0.0, 0.9);
        c.at_least("max_queries", self.max_queries, 1);
        c.range_open_low("eval_every_secs", self.eval_every_secs, 0.0, 1e7);
        c.at_least("curve_queries", self.curve_queries, 1);
        c.range_open_low("exchange_period_secs", self.exchange_period_secs, 0.0, 1e6);
        c.range_open_low("peer_timeout_secs", self.peer_timeout_secs, 0.0, 1e6);
        c.section("world.", |c| self.world.check(c));
        c.section("radio.", |c| self.radio.check(c));
        c.section("gallery.", |c| self.gallery.check(c));
        c.section("baseline.", |c| self.baseline.check(c));
        c.section("exchange.", |c| self.exchange.check(c));
        c.finish()
    }
}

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

/// The robots, as the world loop sees them.
pub trait Fleet {
    /// Run one step on every robot; returns meetings that ended during it.
    fn step(&mut self, now: SimTime, steps: Vec<RobotStep>) -> Vec<MeetingRecord>;
    /// Every robot's gallery now, in robot order.
    fn snapshots(&mut self) -> Vec<GallerySnapshot>;
    /// Meetings still open at the end, closed at `now`.
    fn close(&mut self, now: SimTime) -> Vec<MeetingRecord>;
    fn traffic(&self) -> Traffic;
}

/// N nodes in this process: every beacon and offer is handed to its addressee, whose node (with
/// the run's [`Radio`]) decides what gets through, exactly as a daemon's does.
#[derive(Debug)]
pub struct InProcessFleet {
    nodes: Vec<Node>,
    open: BTreeMap<(u32, u32), f64>,
}

/// The node settings of a run (both modes).
pub fn node_config(cfg: &RunConfig) -> NodeConfig {
    NodeConfig {
        strategy: cfg.strategy,
        exchange_period_secs: cfg.exchange_period_secs,
        peer_timeout_secs: cfg.peer_timeout_secs,
    }
}

impl InProcessFleet {
    pub fn new(cfg: &RunConfig, poses: Vec<Pose>) -> InProcessFleet {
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
        InProcessFleet { nodes, open: BTreeMap::new() }
    }
}

impl Fleet for InProcessFleet {
    fn step(&mut self, now: SimTime, steps: Vec<RobotStep>) -> Vec<MeetingRecord> {
        for s in &steps {
            self.nodes[s.robot.0 as usize].set_pose(s.pose);
        }
        // Beacons: every robot's to every other robot; the receivers' radios gate them.
        let beacons: Vec<_> = self.nodes.iter().map(Node::beacon).collect();
        let n = self.nodes.len();
        for (a, beacon) in beacons.into_iter().enumerate() {
            for b in (0..n).filter(|&b| b != a) {
                self.nodes[b].on_peer(now, RobotId(a as u32), Some(beacon.clone()));
            }
        }
        let mut ended = Vec::new();
        let mut offers = Vec::new();
        for s in steps {
            let r = s.robot.0 as usize;
            let (_, out) = self.nodes[r].on_step(now, s.pose, s.observations);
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

    fn close(&mut self, now: SimTime) -> Vec<MeetingRecord> {
        close_meetings(&mut self.open, now)
    }

    fn traffic(&self) -> Traffic {
        let mut t = Traffic::default();
        for n in &self.nodes {
            t.add(&n.stats().traffic);
        }
        t
    }
}

/// A withheld query.
#[derive(Clone, Debug)]
struct Query {
    embedding: Vec<f32>,
    person: i64,
    at: SimTime,
}

/// One point of the accuracy-over-time curves.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    pub t_secs: f64,
    pub cmc1: f64,
    pub map: f64,
    #[serde(default)]
    pub strict_cmc1: f64,
    #[serde(default)]
    pub strict_map: f64,
}

/// The figures of one run. Timing fields aside, a pure function of the config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    pub method: String,
    pub comm: Strategy,
    pub people: usize,
    pub robots: usize,
    pub obstacles: bool,
    pub behaviour: String,
    pub radius: Option<f64>,
    pub optimize: bool,
    /// Offers quantised to f16.
    pub f16: bool,
    /// Packet loss of the radio.
    pub loss: f64,
    /// Link capacity of the radio (bytes/s; `None`: unlimited).
    #[serde(default)]
    pub capacity: Option<f64>,
    pub seed: u64,
    pub duration_secs: f64,
    /// Means over robots.
    pub cmc1: f64,
    pub cmc5: f64,
    pub cmc10: f64,
    pub map: f64,
    pub strict_cmc1: f64,
    /// mAP with the skipped queries counted as AP 0.
    #[serde(default)]
    pub strict_map: f64,
    pub skipped_fraction: f64,
    pub classes: f64,
    pub identities: f64,
    pub purity: f64,
    pub fragmentation: f64,
    /// CMC@1..20, mean over robots.
    pub cmc: Vec<f64>,
    pub queries: usize,
    pub observations: u64,
    pub meetings: usize,
    pub meetings_per_sec: f64,
    pub mean_meeting_secs: f64,
    pub offers: u64,
    pub bytes_total: u64,
    pub bytes_per_meeting: f64,
    /// Offers every chunk of which arrived, of the offers built (`None`: none built).
    #[serde(default)]
    pub complete_fraction: Option<f64>,
    /// Bytes still queued on a link when its meeting ended.
    #[serde(default)]
    pub bytes_dropped: u64,
    /// Of `bytes_total`, per tier: new classes, headers, members, unknowns.
    #[serde(default)]
    pub bytes_by_tier: [u64; 4],
    /// For each person whose classes two robots both hold: the share of such robot pairs whose
    /// classes for that person share a swarm id. `None` when no person is held by two robots.
    pub swarm_id_agreement: Option<f64>,
    pub curve: Vec<CurvePoint>,
    #[serde(skip)]
    pub meeting_log: Vec<MeetingRecord>,
    /// Wall-clock seconds (timing: not deterministic).
    pub wall_secs: f64,
    /// The socket mode's process and timing facts (none in process).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sockets: Option<crate::socket::SocketStats>,
}

type Truth = HashMap<(RobotId, ObservationId), i64>;

fn label(s: &GallerySnapshot, truth: &Truth) -> LabelledGallery {
    eval::label_snapshot(s, |m| truth.get(&(m.origin, m.id)).copied().unwrap_or(-1))
}

/// Mean scores over robots against `queries`.
fn score(galleries: &[LabelledGallery], queries: &[&Query]) -> (eval::Scores, Vec<eval::Quality>) {
    let q: Vec<f32> = queries.iter().flat_map(|q| q.embedding.iter().copied()).collect();
    let labels: Vec<i64> = queries.iter().map(|q| q.person).collect();
    let mut mean = eval::Scores {
        cmc: vec![0.0; 20],
        map: 0.0,
        strict_cmc1: 0.0,
        strict_map: 0.0,
        skipped_fraction: 0.0,
        queries: labels.len(),
        evaluated: 0,
    };
    let mut quality = Vec::new();
    for g in galleries {
        let s = if g.is_empty() {
            eval::Scores {
                cmc: vec![0.0; 20],
                map: 0.0,
                strict_cmc1: 0.0,
                strict_map: 0.0,
                skipped_fraction: 1.0,
                queries: labels.len(),
                evaluated: 0,
            }
        } else {
            eval::evaluate(g, &q, &labels, None, 20)
        };
        for (m, v) in mean.cmc.iter_mut().zip(&s.cmc) {
            *m += v;
        }
        mean.map += s.map;
        mean.strict_cmc1 += s.strict_cmc1;
        mean.strict_map += s.strict_map;
        mean.skipped_fraction += s.skipped_fraction;
        mean.evaluated += s.evaluated;
        quality.push(eval::quality(g));
    }
    let n = galleries.len().max(1) as f64;
    mean.cmc.iter_mut().for_each(|v| *v /= n);
    mean.map /= n;
    mean.strict_cmc1 /= n;
    mean.strict_map /= n;
    mean.skipped_fraction /= n;
    (mean, quality)
}

/// Swarm-id agreement (see [`RunReport::swarm_id_agreement`]).
fn swarm_id_agreement(snapshots: &[GallerySnapshot], galleries: &[LabelledGallery]) -> Option<f64> {
    // person -> robot -> swarm ids of that robot's classes labelled with the person
    let mut by_person: BTreeMap<i64, BTreeMap<usize, BTreeSet<swarm_reid_core::ClassKey>>> = BTreeMap::new();
    for (r, (s, g)) in snapshots.iter().zip(galleries).enumerate() {
        let mut offset = 0;
        for class in &s.classes {
            if let Some(&label) = g.labels.get(offset)
                && label >= 0
            {
                by_person.entry(label).or_default().entry(r).or_default().insert(class.swarm_id);
            }
            offset += class.members.len();
        }
    }
    let (mut pairs, mut agree) = (0u64, 0u64);
    for robots in by_person.values() {
        let sets: Vec<&BTreeSet<_>> = robots.values().collect();
        for i in 0..sets.len() {
            for j in i + 1..sets.len() {
                pairs += 1;
                if !sets[i].is_disjoint(sets[j]) {
                    agree += 1;
                }
            }
        }
    }
    (pairs > 0).then(|| agree as f64 / pairs as f64)
}

/// Run one experiment. `progress` gets the fraction done.
#[allow(clippy::disallowed_methods)] // wall-clock timing of the run is reported, never used
pub fn run(cfg: &RunConfig, mut progress: impl FnMut(f64)) -> RunReport {
    let started = std::time::Instant::now();
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = InProcessFleet::new(cfg, poses);
    let report = drive(cfg, &mut world, &mut fleet, &mut progress);
    RunReport { wall_secs: started.elapsed().as_secs_f64(), ..report }
}

/// Run one experiment over real daemons (see [`crate::socket`]). `started` is called with the
/// daemons' metrics URLs once they all hear each other.
#[allow(clippy::disallowed_methods)] // wall-clock timing of the run is reported, never used
pub fn run_sockets(
    cfg: &RunConfig,
    opts: crate::socket::SocketOptions,
    started: impl FnOnce(&[String]),
    mut progress: impl FnMut(f64),
) -> anyhow::Result<RunReport> {
    let t0 = std::time::Instant::now();
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = crate::socket::SocketFleet::start(cfg, &poses, opts)?;
    started(&fleet.metrics_urls());
    let report = drive(cfg, &mut world, &mut fleet, &mut progress);
    let stats = fleet.shutdown();
    Ok(RunReport { wall_secs: t0.elapsed().as_secs_f64(), sockets: Some(stats), ..report })
}

/// The world loop over any [`Fleet`].
pub fn drive(cfg: &RunConfig, world: &mut World, fleet: &mut dyn Fleet, progress: &mut dyn FnMut(f64)) -> RunReport {
    let steps = (cfg.duration_secs / cfg.world.dt_secs).round() as u64;
    let eval_every = ((cfg.eval_every_secs / cfg.world.dt_secs).round() as u64).max(1);
    let mut split = SplitMix64::new(cfg.seed ^ 0x0009_0E21);
    let mut truth: Truth = HashMap::new();
    let mut queries: Vec<Query> = Vec::new();
    let mut meetings: Vec<MeetingRecord> = Vec::new();
    let mut curve = Vec::new();
    let mut observations = 0u64;
    for step in 1..=steps {
        let frames = world.step();
        let now = world.now();
        let mut robot_steps = Vec::with_capacity(frames.len());
        for f in frames {
            let mut obs = Vec::with_capacity(f.detections.len());
            for d in f.detections {
                if d.person >= 0 && split.next_f64() < cfg.query_fraction {
                    let mut e = d.observation.embedding;
                    swarm_reid_core::kernels::normalize(&mut e);
                    queries.push(Query { embedding: e, person: d.person, at: now });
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
            let snaps = fleet.snapshots();
            let galleries: Vec<_> = snaps.iter().map(|s| label(s, &truth)).collect();
            let seen: Vec<&Query> = queries.iter().filter(|q| q.at <= now).collect();
            let stride = seen.len().div_ceil(cfg.curve_queries).max(1);
            let sub: Vec<&Query> = seen.into_iter().step_by(stride).collect();
            let (s, _) = score(&galleries, &sub);
            curve.push(CurvePoint {
                t_secs: now.as_secs_f64(),
                cmc1: s.cmc_at(1),
                map: s.map,
                strict_cmc1: s.strict_cmc1,
                strict_map: s.strict_map,
            });
        }
        if step % 50 == 0 {
            progress(step as f64 / steps as f64);
        }
    }
    let end = world.now();
    meetings.extend(fleet.close(end));
    meetings.sort_by(|x, y| x.started.total_cmp(&y.started).then((x.a, x.b).cmp(&(y.a, y.b))));
    let stride = queries.len().div_ceil(cfg.max_queries).max(1);
    let final_q: Vec<&Query> = queries.iter().step_by(stride).collect();
    let snaps = fleet.snapshots();
    let galleries: Vec<_> = snaps.iter().map(|s| label(s, &truth)).collect();
    let (s, quality) = score(&galleries, &final_q);
    curve.push(CurvePoint {
        t_secs: end.as_secs_f64(),
        cmc1: s.cmc_at(1),
        map: s.map,
        strict_cmc1: s.strict_cmc1,
        strict_map: s.strict_map,
    });
    let n = quality.len().max(1) as f64;
    let mean = |f: &dyn Fn(&eval::Quality) -> f64| quality.iter().map(f).sum::<f64>() / n;
    let traffic = fleet.traffic();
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
        f16: cfg.exchange.quantize_f16,
        loss: cfg.radio.packet_loss,
        capacity: cfg.radio.link_bytes_per_sec,
        seed: cfg.seed,
        duration_secs: duration,
        cmc1: s.cmc_at(1),
        cmc5: s.cmc_at(5),
        cmc10: s.cmc_at(10),
        map: s.map,
        strict_cmc1: s.strict_cmc1,
        strict_map: s.strict_map,
        skipped_fraction: s.skipped_fraction,
        classes: mean(&|q| q.classes as f64),
        identities: mean(&|q| q.identities as f64),
        purity: mean(&|q| q.purity),
        fragmentation: mean(&|q| q.fragmentation),
        cmc: s.cmc.clone(),
        queries: final_q.len(),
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
        swarm_id_agreement: swarm_id_agreement(&snaps, &galleries),
        curve,
        meeting_log: meetings,
        wall_secs: 0.0,
        sockets: None,
    }
}
