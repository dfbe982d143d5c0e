//! The daemon: one owner loop over a closed [`Event`] enum that drives the core's [`Node`].
//!
//! Producers ([`forward`]: one task per zenoh subscriber or queryable, the liveliness watcher,
//! the perception thread) decode what arrives, count and drop what is bad, and send the rest on
//! one bounded channel; the loop owns the node and everything it decides (dora's daemon,
//! STYLE.md section 3). The loop never waits on anything only it can serve, nor on a subscriber.
//!
//! A daemon runs in one of three modes, fixed at start by its source:
//! - **lockstep** (`source.kind = "world"`): the world is the time master; [`lockstep`] is the
//!   step protocol as a state machine with no I/O, [`world`] carries out what it decides;
//! - **asynchronous world** (`"world-async"`): the world's steps taken as they come, on a clock
//!   K times the wall clock, beacons on a timer, nothing waits for anyone ([`free`]);
//! - **camera**: free-running on the wall clock, frames from a camera source ([`camera`]).
//!
//! Both publish every processed frame's people and decisions, and answer identity queries
//! ([`people`]); both answer snapshot queries and persist snapshots ([`snapshots`]).

mod camera;
mod clock;
pub mod forward;
mod free;
pub mod lockstep;
mod people;
mod publishers;
mod snapshots;
mod world;

use crate::config::DaemonConfig;
use crate::ingest::SourceKind;
use crate::metrics::{Metrics, OutcomeLabel, ReasonLabel, ResultLabel};
use crate::persist;
use anyhow::Context;
use camera::Camera;
use forward::{Event, LogOnce};
use lockstep::Lockstep;
use people::People;
use std::sync::Arc;
use std::time::Duration;
use swarm_reid_core::radio::Radio;
use swarm_reid_core::{Decision, Node, Observation, Outgoing, Pose, RejectReason, RobotId, SimTime};
use swarm_reid_proto::convert;
use swarm_reid_proto::{self as wire, Message, keys};
use tokio::sync::mpsc;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

pub use swarm_reid_proto::contract::Ready;

/// The daemon's mode, fixed at start.
#[derive(Debug)]
enum Mode {
    // Boxed only to keep the enum small (clippy); one per daemon.
    Lockstep(Box<Lockstep>),
    Free(free::Free),
    Camera(Camera),
}

/// The owner of the node.
struct Daemon {
    cfg: DaemonConfig,
    me: u32,
    node: Node,
    mode: Mode,
    metrics: Arc<Metrics>,
    beacon_pub: zenoh::pubsub::Publisher<'static>,
    /// Lockstep beacons and exchange messages, one publisher per peer.
    to_peer: publishers::PeerPublishers,
    ack_pub: zenoh::pubsub::Publisher<'static>,
    people: People,
    /// Meetings since the last acknowledgement (lockstep and asynchronous world).
    meetings: Vec<wire::MeetingEvent>,
    last_now: SimTime,
    /// Lockstep: the step whose beacons told these peers that no exchange message follows.
    told_no_exchange: (u64, Vec<u32>),
    dirty: bool,
    tasks: TaskTracker,
    once: Arc<LogOnce>,
}

impl std::fmt::Debug for Daemon {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Daemon").field("robot", &self.me).field("mode", &self.mode).finish_non_exhaustive()
    }
}

/// Open zenoh with the daemon's settings; `mode` overrides theirs (`router`).
pub async fn open_zenoh(cfg: &crate::config::ZenohSettings, mode: Option<&str>) -> anyhow::Result<zenoh::Session> {
    let mut zc = match &cfg.config_file {
        Some(p) => zenoh::Config::from_file(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?,
        None => zenoh::Config::default(),
    };
    for (key, value) in cfg.effective() {
        zc.insert_json5(key, &value).map_err(|e| anyhow::anyhow!("zenoh config {key} = {value}: {e}"))?;
    }
    if let Some(mode) = mode {
        zc.insert_json5("mode", &serde_json::to_string(mode)?)
            .map_err(|e| anyhow::anyhow!("zenoh mode {mode}: {e}"))?;
    }
    // zenoh 1.10.2's tls/ link reads and writes one rustls connection from two tasks without a
    // lock (eclipse-zenoh/zenoh#2557): a data race that killed daemons here within a minute.
    for key in ["listen/endpoints", "connect/endpoints"] {
        if zc.get_json(key).is_ok_and(|v| v.contains("\"tls/")) {
            tracing::warn!(
                key,
                "tls/ links are unsound in zenoh 1.10.2 (eclipse-zenoh/zenoh#2557) and crash daemons: use quic/ \
                 endpoints, which take the same transport.link.tls settings"
            );
        }
    }
    zenoh::open(zc).await.map_err(|e| anyhow::anyhow!("cannot open the zenoh session: {e}"))
}

/// Run the daemon until `shutdown`; `ready` is called once everything is declared.
pub async fn run(cfg: DaemonConfig, shutdown: CancellationToken, ready: impl FnOnce(&Ready)) -> anyhow::Result<()> {
    let me = cfg.robot_id;
    let metrics = Arc::new(Metrics::new(cfg.method.as_str()));
    let engine = cfg.method.engine(RobotId(me), cfg.dim, &cfg.gallery, &cfg.baseline, &cfg.exchange);
    let camera_source = !cfg.source.kind.is_world();
    let start_pose = if camera_source { cfg.pose.fixed() } else { Pose::default() };
    // The simulated radio (when on) lives in the node; on a real robot the real radio is the
    // gate.
    let radio = cfg.gate.enabled.then(|| Radio::new(cfg.gate.radio.clone(), cfg.gate.seed));
    let mut node = Node::new(cfg.node.clone(), engine, start_pose, radio);
    let mut resumed_now = SimTime(0);
    // Resume before anything else: a refused snapshot stops the daemon here.
    if let Some(dir) = &cfg.snapshot_dir
        && let Some(snap) = persist::load(dir, me)?
    {
        let saved_at_step = snap.step;
        let now = SimTime(snap.now_us);
        resumed_now = now;
        let state = convert::state_from_wire(snap);
        node.restore(now, &state).with_context(|| format!("{}", persist::path_of(dir, me).display()))?;
        tracing::info!(classes = node.engine().class_count(), step = saved_at_step, "resumed from the snapshot");
    }
    let resumed_classes = node.engine().class_count();
    // A camera source needs its models: loaded and checked now, one clear error otherwise.
    let perception = if camera_source {
        let (pc, dim) = (cfg.perception.clone(), cfg.dim);
        let opened = tokio::task::spawn_blocking(move || crate::perception::Perception::open(&pc, dim))
            .await
            .context("the model loader stopped")?;
        let p = opened.context("perception")?;
        tracing::info!(detector = ?p.detector, embedder = ?p.embedder, "perception ready");
        if let crate::perception::detect::Layout::Pose { keypoints } = p.detector.shape().layout
            && keypoints != usize::from(cfg.gallery.joints_total)
        {
            tracing::warn!(
                keypoints,
                joints_total = cfg.gallery.joints_total,
                "the detector's keypoints are not gallery.joints_total: visible-joint fractions will be off"
            );
        }
        Some(p)
    } else {
        None
    };
    let (listener, metrics_addr) =
        crate::metrics::bind(cfg.metrics_listen).await.with_context(|| format!("metrics on {}", cfg.metrics_listen))?;
    let session = open_zenoh(&cfg.zenoh, None).await?;
    // This incarnation's epoch: from the session's id, random per start, so that peers' digests
    // of an earlier incarnation (whose stamps started again from 0) are not taken for ours.
    let node = node.with_epoch(epoch_of(&session.zid().to_string()));
    let tasks = TaskTracker::new();
    let stop_producers = shutdown.child_token();
    tasks.spawn(crate::metrics::serve(listener, metrics.clone(), stop_producers.clone()));

    let (tx, mut rx) = mpsc::channel::<Event>(forward::EVENT_CAPACITY);
    let once = Arc::new(LogOnce::default());
    let zerr = |what: &str, e: zenoh::Error| anyhow::anyhow!("zenoh: {what}: {e}");

    // Producers: subscribers decode off the loop and forward on the bounded channel.
    let mut subscribed = vec![(keys::BEACON_ALL.to_string(), "beacon"), (keys::exchange_to(me), "exchange")];
    if !camera_source {
        subscribed.push((keys::step(me), "step"));
    }
    if cfg.source.kind == SourceKind::World {
        // Lockstep beacons come to this robot alone (the world names who is in reach).
        subscribed.push((keys::beacons_to(me), "beacon"));
    }
    for (key, kind) in subscribed {
        // Remote publications only: our own beacons would come back through zenoh's local
        // delivery, which runs inside our own `put` and waits when this subscriber's queue is
        // full, while the queue waits for the loop that is in that `put` (a daemon deadlocked
        // so at 40 world steps per wall second).
        let sub = session
            .declare_subscriber(key.clone())
            .allowed_origin(zenoh::sample::Locality::Remote)
            .await
            .map_err(|e| zerr(&key, e))?;
        let on = forward::protocol(me, kind, metrics.clone(), once.clone());
        forward::spawn(&tasks, &stop_producers, &tx, sub, on);
    }
    let snapshots = session.declare_queryable(keys::snapshot(me)).await.map_err(|e| zerr("queryable", e))?;
    forward::spawn(&tasks, &stop_producers, &tx, snapshots, |q| Some(Event::SnapshotQuery(q)));
    let identities =
        session.declare_queryable(keys::identity_all(me)).await.map_err(|e| zerr("identity queryable", e))?;
    forward::spawn(&tasks, &stop_producers, &tx, identities, |q| Some(Event::IdentityQuery(q)));
    let alive_sub = session
        .liveliness()
        .declare_subscriber(keys::ALIVE_ALL)
        .history(true)
        .await
        .map_err(|e| zerr("liveliness subscriber", e))?;
    forward::spawn(&tasks, &stop_producers, &tx, alive_sub, |s: zenoh::sample::Sample| {
        let peer = keys::robot_of(s.key_expr().as_str())?;
        Some(if s.kind() == SampleKind::Put { Event::PeerAlive(peer) } else { Event::PeerGone(peer) })
    });
    if let Some(p) = perception {
        camera::start(&cfg, p, &session, &tx, &metrics, &tasks, &stop_producers).await?;
    }
    drop(tx);
    let publisher = |key: String, congestion: CongestionControl| {
        let session = session.clone();
        async move {
            session
                .declare_publisher(key.clone())
                .congestion_control(congestion)
                .await
                .map_err(|e| anyhow::anyhow!("zenoh: publisher {key}: {e}"))
        }
    };
    let beacon_pub = publisher(keys::beacon(me), congestion_of(cfg.source.kind)).await?;
    // The world takes acknowledgements as they come and never waits on a daemon: blocking on
    // it cannot deadlock, and none is lost.
    let ack_pub = publisher(keys::ack(me), CongestionControl::Block).await?;
    let people =
        People::start(&session, me, cfg.output.ros2.as_ref(), metrics.clone(), &tasks, &stop_producers).await?;
    // Last: peers that see the token can reach every key above.
    let token = session.liveliness().declare_token(keys::alive(me)).await.map_err(|e| zerr("liveliness token", e))?;

    let mode = match cfg.source.kind {
        // Step numbers belong to one run of the world; a resumed gallery joins the next run.
        SourceKind::World => Mode::Lockstep(Box::new(Lockstep::new(me, Duration::from_secs_f64(cfg.step_wait_secs)))),
        SourceKind::WorldAsync => Mode::Free(free::Free::new(cfg.source.time_scale)),
        _ => Mode::Camera(Camera::new(resumed_now, start_pose, cfg.perception.sample_every_secs)),
    };
    let mut d = Daemon {
        me,
        node,
        mode,
        metrics: metrics.clone(),
        beacon_pub,
        to_peer: publishers::PeerPublishers::new(session.clone(), me, congestion_of(cfg.source.kind)),
        ack_pub,
        people,
        meetings: Vec::new(),
        last_now: SimTime(0),
        told_no_exchange: (0, Vec::new()),
        dirty: false,
        tasks: tasks.clone(),
        once,
        cfg,
    };
    d.update_gauges();
    ready(&Ready {
        robot: me,
        metrics_url: format!("http://{metrics_addr}/metrics"),
        zenoh_id: session.zid().to_string(),
        resumed_classes,
    });

    let mut snapshot_tick = tokio::time::interval(Duration::from_secs_f64(d.cfg.snapshot_every_secs));
    snapshot_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut write_in_flight: Option<tokio::task::JoinHandle<()>> = None;
    // Free-running modes: beacons on the (scaled) clock, and with each one the node's due offers.
    let beacon_wall_secs = match d.mode {
        Mode::Free(_) => d.cfg.source.beacon_every_secs / d.cfg.source.time_scale,
        _ => d.cfg.source.beacon_every_secs,
    };
    let mut beacon_tick = tokio::time::interval(Duration::from_secs_f64(beacon_wall_secs));
    beacon_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        let (deadline, ticking) = match &d.mode {
            Mode::Lockstep(m) => (m.deadline(), false),
            Mode::Free(_) | Mode::Camera(_) => (None, true),
        };
        tokio::select! {
            _ = shutdown.cancelled() => break,
            _ = beacon_tick.tick(), if ticking => match d.mode {
                Mode::Free(_) => d.free_tick().await,
                _ => d.camera_tick().await,
            },
            ev = rx.recv() => match ev {
                Some(ev) => d.handle(ev).await,
                None => break,
            },
            _ = sleep_until(deadline) => d.on_deadline().await,
            _ = snapshot_tick.tick() => {
                if d.dirty && write_in_flight.as_ref().is_none_or(|h| h.is_finished()) {
                    write_in_flight = d.write_snapshot().map(tokio::task::spawn_blocking);
                }
            }
        }
    }
    // Shutdown: stop taking input, flush the snapshot, leave zenoh cleanly.
    tracing::info!("shutting down");
    stop_producers.cancel();
    if let Some(h) = write_in_flight {
        let _ = h.await;
    }
    if let Some(job) = d.write_snapshot() {
        let _ = tokio::task::spawn_blocking(job).await;
    }
    drop(token);
    tasks.close();
    // Producers end at the cancellation; a grace period bounds a stuck one.
    let _ = tokio::time::timeout(Duration::from_secs(5), tasks.wait()).await;
    drop(d);
    session.close().await.map_err(|e| anyhow::anyhow!("zenoh close: {e}"))?;
    Ok(())
}

/// Encode and put `msg`, counting it (bytes, ok or error) under its kind; a failure is logged
/// (the step goes on: a peer that misses it is waited for, then counted missed).
async fn publish(publisher: &zenoh::pubsub::Publisher<'static>, msg: &Message, metrics: &Metrics) {
    let bytes = wire::encode(msg);
    let n = bytes.len();
    match publisher.put(bytes).await {
        Ok(()) => metrics.message("out", msg.kind(), "ok", n),
        Err(e) => {
            metrics.message("out", msg.kind(), "error", n);
            tracing::warn!(kind = msg.kind(), error = %e, "not sent");
        }
    }
}

/// How the daemon's puts behave when a link is congested. Lockstep messages must not be dropped
/// (a step waits for each): they block. A free-running daemon drops instead, as a radio drops
/// under load: blocked puts between two overloaded daemons could wait on each other for good.
fn congestion_of(kind: SourceKind) -> CongestionControl {
    if kind == SourceKind::World { CongestionControl::Block } else { CongestionControl::Drop }
}

async fn sleep_until(deadline: Option<Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

impl Daemon {
    /// One event: what both modes share here, the rest to the mode's own handler.
    async fn handle(&mut self, ev: Event) {
        match ev {
            Event::SnapshotQuery(q) => self.reply_snapshot(q),
            Event::IdentityQuery(q) => self.people.reply(q, self.node.engine(), &self.tasks),
            Event::PeerAlive(p) => match &mut self.mode {
                Mode::Lockstep(m) => m.peer_alive(p),
                Mode::Free(f) => f.peer_alive(p),
                Mode::Camera(_) => {}
            },
            ev => match self.mode {
                Mode::Lockstep(_) => self.on_lockstep_event(ev).await,
                Mode::Free(_) => self.on_free_event(ev).await,
                Mode::Camera(_) => self.on_camera_event(ev).await,
            },
        }
    }

    /// An event the mode never subscribes to (a bug if it happens): counted and logged once.
    fn wrong_mode(&self, ev: &Event) {
        self.metrics.message("in", ev.kind(), "wrong_mode", 0);
        if self.once.first(ev.kind(), "wrong_mode") {
            tracing::warn!(kind = ev.kind(), mode = ?std::mem::discriminant(&self.mode), "an event this mode does not take (counted)");
        }
    }

    /// The last world step done (0 in camera mode): what a snapshot records.
    fn last_step(&self) -> u64 {
        match &self.mode {
            Mode::Lockstep(m) => m.last_done(),
            Mode::Free(f) => f.last_step(),
            Mode::Camera(_) => 0,
        }
    }

    async fn publish_beacon(&self, msg: &Message) {
        publish(&self.beacon_pub, msg, &self.metrics).await;
    }

    async fn put_exchange(&mut self, to: u32, msg: &Message, kind: &'static str) {
        let bytes = wire::encode(msg);
        let n = bytes.len();
        let res = self.to_peer.put(publishers::PeerKey::Exchange, to, bytes).await;
        match res {
            Ok(()) => self.metrics.message("out", kind, "ok", n),
            Err(e) => {
                self.metrics.message("out", kind, "error", n);
                tracing::warn!(to, error = %e, "exchange not sent");
            }
        }
    }

    fn count_decisions(&self, decisions: &[Decision]) {
        for d in decisions {
            self.metrics.decisions.get_or_create(&OutcomeLabel { outcome: d.outcome() }).inc();
            if let Decision::Rejected(r) = d {
                self.metrics.rejected.get_or_create(&ReasonLabel { reason: RejectReason::as_str(*r) }).inc();
            }
        }
    }

    /// A peer's beacon into the node (which gates it).
    fn apply_beacon(&mut self, now: SimTime, b: wire::Beacon) {
        let lost = self.node.stats().traffic.beacons_lost;
        let from = b.from;
        let out = self.node.on_peer(now, RobotId(from), Some(convert::beacon_from_wire(b)));
        if self.node.stats().traffic.beacons_lost > lost {
            self.metrics.message("in", "beacon", "out_of_range", 0);
        }
        self.record_meetings(out);
    }

    /// A peer's offer into the node (which gates it on receipt).
    fn merge(&mut self, now: SimTime, offer: wire::Offer) {
        let Some(offer) = convert::offer_from_wire(offer) else {
            self.metrics.message("in", "offer", "malformed", 0);
            return;
        };
        let out_of_range = self.node.stats().offers_out_of_range;
        let merged = self.node.on_offer(now, &offer);
        if self.node.stats().offers_out_of_range > out_of_range {
            self.metrics.message("in", "offer", "out_of_range", 0);
        }
        if let Some(r) = merged {
            for (result, n) in [
                ("taken", r.samples_taken),
                ("duplicate", r.samples_duplicate),
                ("rejected", r.samples_rejected),
                ("not_diverse", r.samples_not_diverse),
                ("named", r.samples_referenced),
                ("named_missing", r.references_missing),
            ] {
                self.metrics.merged_samples.get_or_create(&ResultLabel { result }).inc_by(n.into());
            }
        }
    }

    /// Count meetings; with a world, keep them for the next acknowledgement (a meeting that ends
    /// between steps, when a peer's liveliness goes, is reported with the next step).
    ///
    /// Not "while a step is open": the machine runs ahead of the actions it returns. When every
    /// peer's exchange came before the last beacon, one event yields `Run` and `Finish` together
    /// and the step is already closed while `Run` records its meetings (seen under load as
    /// meetings missing from the socket swarm's log).
    fn record_meetings(&mut self, out: Vec<Outgoing>) {
        let keep = matches!(&self.mode, Mode::Lockstep(_) | Mode::Free(_));
        for o in out {
            let ev = match o {
                Outgoing::MeetingStarted { peer, at } => {
                    self.metrics.meetings.inc();
                    wire::MeetingEvent::Started { peer: peer.0, at_us: at.0 }
                }
                Outgoing::MeetingEnded { peer, started_at, at } => {
                    self.metrics.meeting_duration.observe(at.saturating_since(started_at));
                    wire::MeetingEvent::Ended { peer: peer.0, started_us: started_at.0, at_us: at.0 }
                }
                Outgoing::Offer { .. } => continue,
            };
            if keep {
                self.meetings.push(ev);
            }
        }
    }

    /// A free-running daemon's beacon (with the digest as it stands), then the node's step
    /// without observations: due offers out, silent peers timed out.
    async fn beacon_and_tick(&mut self, now: SimTime, pose: Pose, beacon_no: u64, step: u64) {
        self.node.set_pose(pose);
        let digest = convert::digest_to_wire(&self.node.beacon().digest);
        let beacon = Message::Beacon(wire::Beacon {
            from: self.me,
            step: beacon_no,
            now_us: now.0,
            pose: convert::pose_to_wire(pose),
            digest,
            no_exchange: false,
        });
        self.publish_beacon(&beacon).await;
        self.free_step(now, pose, Vec::new(), step).await;
        self.update_gauges();
    }

    /// A free-running node step (camera or asynchronous world): observations in, the offers due
    /// sent at once (exchange messages numbered `step`), meetings recorded; its decisions.
    async fn free_step(
        &mut self,
        now: SimTime,
        pose: Pose,
        observations: Vec<Observation>,
        step: u64,
    ) -> Vec<Decision> {
        self.last_now = now;
        let had = !observations.is_empty();
        self.metrics.observations.inc_by(observations.len() as u64);
        let start = Instant::now();
        let (decisions, out) = self.node.on_step(now, pose, observations);
        if had {
            self.metrics.stage("gallery", start.elapsed());
            self.dirty = true;
        }
        self.count_decisions(&decisions);
        let mut rest = Vec::new();
        for o in out {
            match o {
                Outgoing::Offer { to, offer } => {
                    let msg = Message::Exchange(wire::Exchange {
                        from: self.me,
                        to: to.0,
                        step,
                        offer: Some(convert::offer_to_wire(&offer)),
                    });
                    self.put_exchange(to.0, &msg, "offer").await;
                }
                other => rest.push(other),
            }
        }
        self.record_meetings(rest);
        decisions
    }

    fn update_gauges(&self) {
        let e = self.node.engine();
        self.metrics.classes.set(e.class_count() as i64);
        self.metrics.samples.set(e.sample_count() as i64);
        self.metrics.unknowns.set(e.pending_count() as i64);
        let (known, in_range) = self.node.peer_counts();
        self.metrics.peers_known.set(known as i64);
        self.metrics.peers_in_range.set(in_range as i64);
    }
}

/// A 64-bit hash of a session id (FNV-1a: stable, and any bit of the id changes it): this
/// incarnation's epoch, and part of its ROS 2 publisher gid.
pub(crate) fn epoch_of(zid: &str) -> u64 {
    zid.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}
