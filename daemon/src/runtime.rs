//! The daemon: one owner loop over a closed `Event` enum that drives the core's [`Node`].
//!
//! Producers (one task per zenoh subscriber, the queryable, the liveliness watcher) decode what
//! arrives, count and drop what is bad, and send the rest on one bounded channel; the loop owns
//! the node and everything it decides (dora's daemon, STYLE.md section 3). The loop never waits
//! on anything only it can serve: a lockstep step that waits for its peers is a state
//! (`Current`) the loop returns to on every event, with a deadline.
//!
//! ## The lockstep step (the world is the time master)
//! 1. `Step(t)` from the world: pose and observations. Publish `Beacon(t)`.
//! 2. Wait for `Beacon(t)` from every robot the world lists as live (and zenoh's liveliness
//!    still shows); apply each through the radio gate (`Node::on_peer`).
//! 3. `Node::on_step`: observations into the gallery, meetings, offers. Each offer passes the
//!    gate on send; every live peer gets one `Exchange(t)` message, with the offer or empty, so
//!    that it knows when it has everything.
//! 4. Wait for `Exchange(t)` from every live peer; merge the offers in sender order through the
//!    gate on receive (`Node::on_offer`).
//! 5. `Ack(t)` to the world.
//!
//! This is the order the in-process swarm computes in (all beacons, all steps, all merges), so
//! both give the same galleries; every message carries its step, so arrival order across keys
//! and peers does not matter. Step 0 is a probe: beacons only, no node, repeated by the world
//! until every robot hears every other.
//!
//! ## Free-running (a camera source)
//! No world: the daemon's clock is the wall clock (continuing a resumed snapshot's time). A
//! source fills a drop-oldest frame queue; the perception thread turns each frame into people
//! (`Event::Perceived`), which the loop feeds to `Node::on_step` as one step. Every
//! `source.beacon_every_secs` the loop beacons its pose and runs `Node::on_step` without
//! observations, which sends the offers that are due (`exchange_period_secs`) and ends the
//! meetings of silent peers. Beacons and offers from peers apply as they arrive, through the
//! same radio gate.

use crate::config::DaemonConfig;
use crate::ingest::{self, FrameQueue, Pixels, RawFrame, SourceKind};
use crate::metrics::{Metrics, OutcomeLabel, ReasonLabel, ResultLabel};
use crate::persist;
use anyhow::Context;
use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use swarm_reid_core::radio::Radio;
use swarm_reid_core::{Decision, Node, Outgoing, Pose, RejectReason, RobotId, SimTime};
use swarm_reid_proto::convert;
use swarm_reid_proto::{self as wire, Message, keys};
use tokio::sync::mpsc;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

/// Capacity of the loop's channel; producers wait (and zenoh applies back-pressure) when full.
const EVENT_CAPACITY: usize = 1024;

/// Steps ahead of the current one whose early messages are kept.
const EARLY_STEPS: u64 = 4;

/// Everything the owner loop reacts to.
#[derive(Debug)]
enum Event {
    Step(wire::Step),
    Beacon(wire::Beacon),
    Exchange(wire::Exchange),
    PeerAlive(u32),
    PeerGone(u32),
    SnapshotQuery(zenoh::query::Query),
    /// Free-running: a camera frame's people, from the perception thread.
    Perceived(Box<Perceived>),
    /// Free-running: the robot's pose, from the pose key.
    Pose(Pose),
}

/// A perceived frame.
#[derive(Debug)]
pub struct Perceived {
    pub seq: u64,
    pub people: Vec<crate::perception::Person>,
}

/// A free-running daemon's clock: wall time since start, continuing a resumed snapshot's.
#[derive(Clone, Copy, Debug)]
struct Clock {
    started: Instant,
    base: SimTime,
}

impl Clock {
    fn now(&self) -> SimTime {
        SimTime(self.base.0 + self.started.elapsed().as_micros() as u64)
    }
}

/// Where the daemon can be reached, once it is up.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Ready {
    pub robot: u32,
    pub metrics_url: String,
    pub zenoh_id: String,
    pub resumed_classes: usize,
}

/// Refusals are counted every time and logged once per (kind, reason), so that a flood of bad
/// messages cannot flood the log.
#[derive(Debug, Default)]
struct LogOnce(Mutex<HashSet<(&'static str, &'static str)>>);

impl LogOnce {
    fn first(&self, kind: &'static str, reason: &'static str) -> bool {
        self.0.lock().map(|mut s| s.insert((kind, reason))).unwrap_or(false)
    }
}

/// Decode a sample that arrived on a key that carries `kind`; count and drop what is bad.
fn decode_on(kind: &'static str, key: &str, bytes: &[u8], metrics: &Metrics, once: &LogOnce) -> Option<Message> {
    let refuse = |reason: &'static str, detail: String| {
        metrics.message("in", kind, reason, bytes.len());
        if once.first(kind, reason) {
            tracing::warn!(key, reason, %detail, "refused a message (counted; further ones of this kind only counted)");
        }
        None
    };
    let msg = match wire::decode(bytes) {
        Ok(m) => m,
        Err(e) => return refuse(e.reason(), e.to_string()),
    };
    if msg.kind() != kind {
        return refuse("unexpected_kind", format!("a {} message", msg.kind()));
    }
    let sender_ok = match &msg {
        Message::Beacon(b) => keys::robot_of(key) == Some(b.from),
        Message::Exchange(x) => key.rsplit('/').next().and_then(|s| s.parse().ok()) == Some(x.from),
        _ => true,
    };
    if !sender_ok {
        return refuse("sender_mismatch", "the sender in the message is not the one in the key".into());
    }
    Some(msg)
}

/// The step in progress.
#[derive(Debug)]
struct Current {
    step: u64,
    now: SimTime,
    pose: Pose,
    observations: Vec<swarm_reid_core::Observation>,
    live: Vec<u32>,
    started: Instant,
    deadline: Instant,
    phase: Phase,
    waiting: BTreeSet<u32>,
    meetings: Vec<wire::MeetingEvent>,
    missed: BTreeSet<u32>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Beacons,
    Exchanges,
}

/// Messages of a step, by sender.
#[derive(Debug, Default)]
struct Inbox {
    beacons: BTreeMap<u64, BTreeMap<u32, wire::Beacon>>,
    exchanges: BTreeMap<u64, BTreeMap<u32, wire::Exchange>>,
}

/// The owner of the node.
struct Daemon {
    cfg: DaemonConfig,
    me: u32,
    node: Node,
    metrics: Arc<Metrics>,
    session: zenoh::Session,
    beacon_pub: zenoh::pubsub::Publisher<'static>,
    ack_pub: zenoh::pubsub::Publisher<'static>,
    alive: BTreeSet<u32>,
    current: Option<Current>,
    last_done: u64,
    inbox: Inbox,
    last_now: SimTime,
    dirty: bool,
    tasks: TaskTracker,
    /// Free-running (a camera source): the clock and the robot's pose; `None` in lockstep.
    free: Option<Free>,
}

#[derive(Debug)]
struct Free {
    clock: Clock,
    pose: Pose,
    beacons_sent: u64,
    frames_done: u64,
}

impl std::fmt::Debug for Daemon {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Daemon").field("robot", &self.me).field("last_done", &self.last_done).finish_non_exhaustive()
    }
}

/// Open zenoh with the daemon's settings.
pub async fn open_zenoh(cfg: &crate::config::ZenohSettings) -> anyhow::Result<zenoh::Session> {
    let mut zc = match &cfg.config_file {
        Some(p) => zenoh::Config::from_file(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?,
        None => zenoh::Config::default(),
    };
    for (key, value) in cfg.effective() {
        zc.insert_json5(key, &value).map_err(|e| anyhow::anyhow!("zenoh config {key} = {value}: {e}"))?;
    }
    zenoh::open(zc).await.map_err(|e| anyhow::anyhow!("cannot open the zenoh session: {e}"))
}

/// Run the daemon until `shutdown`; `ready` is called once everything is declared.
pub async fn run(cfg: DaemonConfig, shutdown: CancellationToken, ready: impl FnOnce(&Ready)) -> anyhow::Result<()> {
    let me = cfg.robot_id;
    let metrics = Arc::new(Metrics::new(cfg.method.as_str()));
    let engine = cfg.method.engine(RobotId(me), cfg.dim, &cfg.gallery, &cfg.baseline, &cfg.exchange);
    let free_running = cfg.source.kind != SourceKind::World;
    let start_pose = if free_running { cfg.pose.fixed() } else { Pose::default() };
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
    let perception = if free_running {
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
    let session = open_zenoh(&cfg.zenoh).await?;
    // This incarnation's epoch: from the session's id, random per start, so that peers' digests
    // of an earlier incarnation (whose stamps started again from 0) are not taken for ours.
    let node = node.with_epoch(epoch_of(&session.zid().to_string()));
    let tasks = TaskTracker::new();
    let stop_producers = shutdown.child_token();
    tasks.spawn(crate::metrics::serve(listener, metrics.clone(), stop_producers.clone()));

    let (tx, mut rx) = mpsc::channel::<Event>(EVENT_CAPACITY);
    let once = Arc::new(LogOnce::default());
    let zerr = |what: &str, e: zenoh::Error| anyhow::anyhow!("zenoh: {what}: {e}");

    // Producers: subscribers decode off the loop and forward on the bounded channel.
    let mut subscribed = vec![(keys::BEACON_ALL.to_string(), "beacon"), (keys::exchange_to(me), "exchange")];
    if !free_running {
        subscribed.push((keys::step(me), "step"));
    }
    for (key, kind) in subscribed {
        let sub = session.declare_subscriber(key.clone()).await.map_err(|e| zerr(&key, e))?;
        let (tx, metrics, once, stop) = (tx.clone(), metrics.clone(), once.clone(), stop_producers.clone());
        tasks.spawn(async move {
            loop {
                let sample = tokio::select! {
                    _ = stop.cancelled() => break,
                    s = sub.recv_async() => match s { Ok(s) => s, Err(_) => break },
                };
                let bytes = sample.payload().to_bytes();
                let Some(msg) = decode_on(kind, sample.key_expr().as_str(), &bytes, &metrics, &once) else { continue };
                let event = match msg {
                    Message::Beacon(b) if b.from == me => continue,
                    Message::Beacon(b) => {
                        metrics.message("in", "beacon", "ok", bytes.len());
                        Event::Beacon(b)
                    }
                    Message::Step(s) => {
                        metrics.message("in", "step", "ok", bytes.len());
                        Event::Step(s)
                    }
                    Message::Exchange(x) => {
                        metrics.message("in", "exchange", "ok", bytes.len());
                        Event::Exchange(x)
                    }
                    _ => continue,
                };
                if tx.send(event).await.is_err() {
                    break;
                }
            }
        });
    }
    let queryable = session.declare_queryable(keys::snapshot(me)).await.map_err(|e| zerr("queryable", e))?;
    {
        let (tx, stop) = (tx.clone(), stop_producers.clone());
        tasks.spawn(async move {
            loop {
                let q = tokio::select! {
                    _ = stop.cancelled() => break,
                    q = queryable.recv_async() => match q { Ok(q) => q, Err(_) => break },
                };
                if tx.send(Event::SnapshotQuery(q)).await.is_err() {
                    break;
                }
            }
        });
    }
    let alive_sub = session
        .liveliness()
        .declare_subscriber(keys::ALIVE_ALL)
        .history(true)
        .await
        .map_err(|e| zerr("liveliness subscriber", e))?;
    {
        let (tx, stop) = (tx.clone(), stop_producers.clone());
        tasks.spawn(async move {
            loop {
                let s = tokio::select! {
                    _ = stop.cancelled() => break,
                    s = alive_sub.recv_async() => match s { Ok(s) => s, Err(_) => break },
                };
                let Some(peer) = keys::robot_of(s.key_expr().as_str()) else { continue };
                let event = if s.kind() == SampleKind::Put { Event::PeerAlive(peer) } else { Event::PeerGone(peer) };
                if tx.send(event).await.is_err() {
                    break;
                }
            }
        });
    }
    if let Some(p) = perception {
        start_camera(&cfg, p, &session, &tx, &metrics, &tasks, &stop_producers).await?;
    }
    drop(tx);
    let publisher = |key: String| {
        let session = session.clone();
        async move {
            session
                .declare_publisher(key.clone())
                // Lockstep messages must not be dropped under load: block instead.
                .congestion_control(CongestionControl::Block)
                .await
                .map_err(|e| anyhow::anyhow!("zenoh: publisher {key}: {e}"))
        }
    };
    let beacon_pub = publisher(keys::beacon(me)).await?;
    let ack_pub = publisher(keys::ack(me)).await?;
    // Last: peers that see the token can reach every key above.
    let token = session.liveliness().declare_token(keys::alive(me)).await.map_err(|e| zerr("liveliness token", e))?;

    let mut d = Daemon {
        me,
        node,
        metrics: metrics.clone(),
        session: session.clone(),
        beacon_pub,
        ack_pub,
        alive: BTreeSet::new(),
        current: None,
        // Step numbers belong to one run of the world; a resumed gallery joins the next run.
        last_done: 0,
        inbox: Inbox::default(),
        last_now: SimTime(0),
        dirty: false,
        tasks: tasks.clone(),
        free: free_running.then(|| Free {
            clock: Clock { started: Instant::now(), base: resumed_now },
            pose: start_pose,
            beacons_sent: 0,
            frames_done: 0,
        }),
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
    // Free-running: beacons on the wall clock, and with each one the node's due offers.
    let mut beacon_tick = tokio::time::interval(Duration::from_secs_f64(d.cfg.source.beacon_every_secs));
    beacon_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        let deadline = d.current.as_ref().map(|c| c.deadline);
        tokio::select! {
            _ = shutdown.cancelled() => break,
            _ = beacon_tick.tick(), if d.free.is_some() => d.free_tick().await,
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

#[allow(clippy::disallowed_methods)] // the decode stage's wall-clock time, reported in the metrics
/// Start a camera source: the source feeding the frame queue, the pose follower, and the
/// perception thread that turns queued frames into [`Event::Perceived`].
async fn start_camera(
    cfg: &DaemonConfig,
    mut perception: crate::perception::Perception,
    session: &zenoh::Session,
    tx: &mpsc::Sender<Event>,
    metrics: &Arc<Metrics>,
    tasks: &TaskTracker,
    stop: &CancellationToken,
) -> anyhow::Result<()> {
    let queue = Arc::new(FrameQueue::new(cfg.source.queue));
    let zerr = |what: &str, e: zenoh::Error| anyhow::anyhow!("zenoh: {what}: {e}");
    match cfg.source.kind {
        SourceKind::World => return Ok(()),
        SourceKind::Images => {
            tasks.spawn(ingest::run_folder(cfg.source.clone(), queue.clone(), metrics.clone(), stop.clone()));
        }
        SourceKind::Ros2 => {
            let key = cfg.source.image_key();
            let sub = session.declare_subscriber(key.clone()).await.map_err(|e| zerr(&key, e))?;
            tracing::info!(key, "ROS 2 image source");
            let (queue, metrics, stop) = (queue.clone(), metrics.clone(), stop.clone());
            tasks.spawn(async move {
                let once = LogOnce::default();
                let mut seq = 0;
                loop {
                    let sample = tokio::select! {
                        _ = stop.cancelled() => break,
                        s = sub.recv_async() => match s { Ok(s) => s, Err(_) => break },
                    };
                    match ingest::cdr::decode_image(&sample.payload().to_bytes()) {
                        Ok(img) => {
                            let origin = sample.key_expr().to_string();
                            ingest::offer(&queue, &metrics, RawFrame { seq, origin, pixels: Pixels::Rgb(img.rgb) });
                            seq += 1;
                        }
                        Err(e) => {
                            metrics.frame_dropped(e.reason());
                            if once.first("image", e.reason()) {
                                tracing::warn!(key = %sample.key_expr(), error = %e, "refused an image (counted; further ones only counted)");
                            }
                        }
                    }
                }
            });
        }
        SourceKind::V4l2 => {
            #[cfg(feature = "v4l2")]
            {
                let (src, queue, metrics, stop) = (cfg.source.clone(), queue.clone(), metrics.clone(), stop.clone());
                std::thread::Builder::new()
                    .name("v4l2".into())
                    .spawn(move || ingest::v4l2::run(&src, &queue, &metrics, &stop))
                    .context("cannot start the camera thread")?;
            }
            #[cfg(not(feature = "v4l2"))]
            anyhow::bail!("this build has no V4L2 support (build with --features v4l2)");
        }
    }
    if let Some(key) = cfg.pose.key.clone() {
        let sub = session.declare_subscriber(key.clone()).await.map_err(|e| zerr(&key, e))?;
        let (tx, metrics, stop, format) = (tx.clone(), metrics.clone(), stop.clone(), cfg.pose.format);
        tasks.spawn(async move {
            let once = LogOnce::default();
            loop {
                let sample = tokio::select! {
                    _ = stop.cancelled() => break,
                    s = sub.recv_async() => match s { Ok(s) => s, Err(_) => break },
                };
                let bytes = sample.payload().to_bytes();
                match ingest::decode_pose(format, &bytes) {
                    Ok(p) => {
                        if tx.send(Event::Pose(p)).await.is_err() {
                            break;
                        }
                    }
                    Err(e) => {
                        metrics.message("in", "pose", "malformed", bytes.len());
                        if once.first("pose", "malformed") {
                            tracing::warn!(key = %sample.key_expr(), error = %e, "refused a pose (counted; further ones only counted)");
                        }
                    }
                }
            }
        });
    }
    // The perception thread: blocking ONNX Runtime work, never on the async loop. It ends when
    // the queue closes (at shutdown) or the loop is gone.
    let joints_total = cfg.gallery.joints_total;
    let (tx, thread_metrics, thread_queue) = (tx.clone(), metrics.clone(), queue.clone());
    std::thread::Builder::new()
        .name("perception".into())
        .spawn(move || {
            let once = LogOnce::default();
            while let Some(f) = thread_queue.pop() {
                let mut t = crate::perception::Timings::default();
                let img = match f.pixels {
                    Pixels::Rgb(img) => img,
                    Pixels::Encoded(bytes) => {
                        let start = std::time::Instant::now();
                        match crate::perception::frame::Rgb::decode(&bytes) {
                            Ok(img) => {
                                t.decode = start.elapsed();
                                img
                            }
                            Err(e) => {
                                thread_metrics.frame_dropped(e.reason());
                                if once.first("frame", e.reason()) {
                                    tracing::warn!(frame = %f.origin, error = %e, "refused a frame (counted; further ones only counted)");
                                }
                                continue;
                            }
                        }
                    }
                };
                match perception.perceive(&img, joints_total, t) {
                    Ok(out) => {
                        for (stage, d) in out.timings.by_stage() {
                            thread_metrics.stage(stage, d);
                        }
                        thread_metrics.detections.inc_by((out.people.len() + out.bad_embeddings) as u64);
                        if out.bad_embeddings > 0 {
                            thread_metrics
                                .frames_dropped
                                .get_or_create(&ReasonLabel { reason: "bad_embedding" })
                                .inc_by(out.bad_embeddings as u64);
                        }
                        let done = Perceived { seq: f.seq, people: out.people };
                        if tx.blocking_send(Event::Perceived(Box::new(done))).is_err() {
                            break;
                        }
                    }
                    Err(e) => {
                        thread_metrics.frame_dropped("perception_error");
                        if once.first("frame", "perception_error") {
                            tracing::error!(frame = %f.origin, error = %e, "perception failed on a frame (counted)");
                        }
                    }
                }
            }
        })
        .context("cannot start the perception thread")?;
    let stop = stop.clone();
    tasks.spawn(async move {
        stop.cancelled().await;
        queue.close();
    });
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

async fn sleep_until(deadline: Option<Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

impl Daemon {
    async fn handle(&mut self, ev: Event) {
        if self.free.is_some() {
            return self.handle_free(ev).await;
        }
        match ev {
            Event::Step(s) => self.on_step(s).await,
            Event::Beacon(b) => {
                let fresh = b.step > self.last_done && b.step <= self.last_done + EARLY_STEPS;
                let probe = b.step == 0 && self.last_done == 0;
                if fresh || probe {
                    self.inbox.beacons.entry(b.step).or_default().insert(b.from, b);
                }
                self.advance().await;
            }
            Event::Exchange(x) => {
                if x.to != self.me {
                    self.metrics.message("in", "exchange", "misaddressed", 0);
                } else if x.step > self.last_done && x.step <= self.last_done + EARLY_STEPS {
                    self.inbox.exchanges.entry(x.step).or_default().insert(x.from, x);
                }
                self.advance().await;
            }
            Event::PeerAlive(p) => {
                if p != self.me {
                    self.alive.insert(p);
                }
            }
            Event::PeerGone(p) => {
                self.alive.remove(&p);
                if let Some(c) = self.current.as_mut()
                    && c.waiting.remove(&p)
                {
                    c.missed.insert(p);
                }
                let out = self.node.on_peer(self.last_now, RobotId(p), None);
                self.record_meetings(out);
                self.advance().await;
            }
            Event::SnapshotQuery(q) => self.reply_snapshot(q),
            Event::Perceived(_) | Event::Pose(_) => {}
        }
    }

    /// A free-running daemon: every event applies at once, on the wall clock.
    async fn handle_free(&mut self, ev: Event) {
        let Some(free) = self.free.as_mut() else { return };
        let now = free.clock.now();
        match ev {
            Event::Perceived(f) => self.on_perceived(now, *f).await,
            Event::Pose(p) => {
                free.pose = p;
                self.node.set_pose(p);
            }
            Event::Beacon(b) => self.apply_beacon(now, b),
            Event::Exchange(x) => {
                if x.to != self.me {
                    self.metrics.message("in", "exchange", "misaddressed", 0);
                } else if let Some(offer) = x.offer {
                    self.merge(now, offer);
                    self.dirty = true;
                    self.update_gauges();
                }
            }
            Event::PeerAlive(p) => {
                if p != self.me {
                    self.alive.insert(p);
                }
            }
            Event::PeerGone(p) => {
                self.alive.remove(&p);
                let out = self.node.on_peer(now, RobotId(p), None);
                self.record_meetings(out);
            }
            Event::SnapshotQuery(q) => self.reply_snapshot(q),
            Event::Step(_) => {}
        }
    }

    /// A frame's people into the gallery; then the offers that are due.
    async fn on_perceived(&mut self, now: SimTime, f: Perceived) {
        let Some(free) = self.free.as_mut() else { return };
        free.frames_done += 1;
        let pose = free.pose;
        self.metrics.frames.inc();
        // Unique across restarts (the clock goes on from the snapshot's time) and within a
        // frame (at most MAX_DETECTIONS people).
        let observations: Vec<swarm_reid_core::Observation> = f
            .people
            .into_iter()
            .enumerate()
            .map(|(i, p)| swarm_reid_core::Observation {
                embedding: p.embedding,
                meta: swarm_reid_core::SampleMeta {
                    id: swarm_reid_core::ObservationId(now.0 * crate::perception::MAX_DETECTIONS as u64 + i as u64),
                    origin: RobotId(self.me),
                    joints_visible: p.joints_visible,
                    observed_at: now,
                    track: None,
                },
            })
            .collect();
        tracing::debug!(frame = f.seq, people = observations.len(), "frame");
        self.step_free(now, pose, observations).await;
    }

    /// The beacon, and the node's step without observations (due offers, silent peers).
    async fn free_tick(&mut self) {
        let Some(free) = self.free.as_mut() else { return };
        let now = free.clock.now();
        let pose = free.pose;
        free.beacons_sent += 1;
        let step = free.beacons_sent;
        self.node.set_pose(pose);
        let digest = convert::digest_to_wire(&self.node.beacon().digest);
        let beacon = Message::Beacon(wire::Beacon {
            from: self.me,
            step,
            now_us: now.0,
            pose: convert::pose_to_wire(pose),
            digest,
        });
        self.publish_beacon(&beacon).await;
        self.step_free(now, pose, Vec::new()).await;
    }

    async fn step_free(&mut self, now: SimTime, pose: Pose, observations: Vec<swarm_reid_core::Observation>) {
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
                    let step = self.free.as_ref().map_or(0, |f| f.frames_done);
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
        self.update_gauges();
    }

    async fn on_step(&mut self, s: wire::Step) {
        if s.step == 0 && self.last_done > 0 {
            // A probe after steps: the world started a new run (this daemon outlived the last
            // one, or was restarted into a new one). Its step numbers start again.
            tracing::info!(after = self.last_done, "a new run of the world begins");
            self.last_done = 0;
            self.current = None;
            self.inbox = Inbox::default();
            self.node.reset_peers();
        }
        let probe = s.step == 0 && self.last_done == 0;
        if !probe && s.step <= self.last_done {
            return; // a repeat of a step already done
        }
        if let Some(c) = &self.current {
            if c.step == s.step && !probe {
                return;
            }
            // A new step while one is open: the world gave up on this one; go on with the new.
            tracing::warn!(open = c.step, new = s.step, "a step arrived before the open one finished");
        }
        self.metrics.frames.inc();
        let now = SimTime(s.now_us);
        self.last_now = now;
        // The digest as it stands before this step: what the in-process swarm's beacons carry.
        let digest = convert::digest_to_wire(&self.node.beacon().digest);
        let beacon =
            Message::Beacon(wire::Beacon { from: self.me, step: s.step, now_us: s.now_us, pose: s.pose, digest });
        self.publish_beacon(&beacon).await;
        let waiting: BTreeSet<u32> =
            s.live.iter().copied().filter(|&p| p != self.me && self.alive.contains(&p)).collect();
        let missed: BTreeSet<u32> =
            s.live.iter().copied().filter(|&p| p != self.me && !self.alive.contains(&p)).collect();
        let started = Instant::now();
        let wait = if probe { Duration::from_millis(300) } else { Duration::from_secs_f64(self.cfg.step_wait_secs) };
        self.current = Some(Current {
            step: s.step,
            now,
            pose: convert::pose_from_wire(s.pose),
            observations: s.observations.into_iter().map(convert::observation_from_wire).collect(),
            live: s.live,
            started,
            deadline: started + wait,
            phase: Phase::Beacons,
            waiting,
            meetings: Vec::new(),
            missed,
        });
        // A probe's beacons that arrived before this step did count: any beacon from a peer
        // proves the link (the previous round's were consumed when it finished).
        self.advance().await;
    }

    async fn publish_beacon(&self, msg: &Message) {
        publish(&self.beacon_pub, msg, &self.metrics).await;
    }

    /// Move the open step forward as far as what has arrived allows.
    async fn advance(&mut self) {
        loop {
            let Some(c) = self.current.as_mut() else { return };
            let have: Vec<u32> = match c.phase {
                Phase::Beacons => self.inbox.beacons.get(&c.step).map(|m| m.keys().copied().collect()),
                Phase::Exchanges => self.inbox.exchanges.get(&c.step).map(|m| m.keys().copied().collect()),
            }
            .unwrap_or_default();
            for p in have {
                c.waiting.remove(&p);
            }
            if !c.waiting.is_empty() {
                return;
            }
            match c.phase {
                Phase::Beacons => self.finish_beacons().await,
                Phase::Exchanges => {
                    self.finish_exchanges().await;
                    return;
                }
            }
        }
    }

    /// The wait of the open step expired: go on without the peers still missing.
    async fn on_deadline(&mut self) {
        if let Some(c) = self.current.as_mut() {
            let late = std::mem::take(&mut c.waiting);
            if c.step > 0 {
                tracing::warn!(step = c.step, peers = ?late, "step went on without peers");
            }
            self.metrics.peers_missed.inc_by(late.len() as u64);
            c.missed.extend(late);
        }
        self.advance().await;
    }

    async fn finish_beacons(&mut self) {
        let Some(c) = self.current.as_mut() else { return };
        let (step, now, pose) = (c.step, c.now, c.pose);
        let observations = std::mem::take(&mut c.observations);
        let beacons = self.inbox.beacons.remove(&step).unwrap_or_default();
        if step == 0 {
            // The probe: no node, just who was heard.
            let missed: Vec<u32> = c.missed.iter().copied().collect();
            let heard: BTreeSet<u32> = beacons.keys().copied().collect();
            let missed =
                missed.into_iter().chain(c.live.iter().copied().filter(|p| *p != self.me && !heard.contains(p)));
            let missed: BTreeSet<u32> = missed.collect();
            self.current = None;
            self.send_ack(0, Vec::new(), missed.into_iter().collect()).await;
            return;
        }
        // Every robot's pose first, then its peers' beacons gated against it (in sender order).
        self.node.set_pose(pose);
        for (_, b) in beacons {
            self.apply_beacon(now, b);
        }
        self.metrics.observations.inc_by(observations.len() as u64);
        let (decisions, out) = self.node.on_step(now, pose, observations);
        self.dirty = true;
        self.count_decisions(&decisions);
        let mut offers: BTreeMap<u32, swarm_reid_core::Offer> = BTreeMap::new();
        let mut rest = Vec::new();
        for o in out {
            match o {
                Outgoing::Offer { to, offer } => {
                    offers.insert(to.0, offer);
                }
                other => rest.push(other),
            }
        }
        self.record_meetings(rest);
        // One exchange message to every live peer, carrying the offer or telling it none comes.
        let Some(c) = self.current.as_mut() else { return };
        let peers: Vec<u32> = c.live.iter().copied().filter(|&p| p != self.me && self.alive.contains(&p)).collect();
        c.phase = Phase::Exchanges;
        c.waiting = peers.iter().copied().collect();
        for p in c.missed.iter() {
            c.waiting.remove(p);
        }
        c.deadline = Instant::now() + Duration::from_secs_f64(self.cfg.step_wait_secs);
        for to in peers {
            let offer = offers.remove(&to).map(|o| convert::offer_to_wire(&o));
            let kind = if offer.is_some() { "offer" } else { "exchange" };
            let msg = Message::Exchange(wire::Exchange { from: self.me, to, step, offer });
            self.put_exchange(to, &msg, kind).await;
        }
    }

    async fn put_exchange(&self, to: u32, msg: &Message, kind: &'static str) {
        let bytes = wire::encode(msg);
        let n = bytes.len();
        let res =
            self.session.put(keys::exchange(to, self.me), bytes).congestion_control(CongestionControl::Block).await;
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
            ] {
                self.metrics.merged_samples.get_or_create(&ResultLabel { result }).inc_by(n.into());
            }
        }
    }

    async fn finish_exchanges(&mut self) {
        let Some(c) = self.current.take() else { return };
        let exchanges = self.inbox.exchanges.remove(&c.step).unwrap_or_default();
        // Sender order: the order the in-process swarm merges in.
        for x in exchanges.into_values() {
            if let Some(offer) = x.offer {
                self.merge(c.now, offer);
            }
        }
        // Drop what is older than the next step.
        self.inbox.beacons.retain(|&s, _| s > c.step);
        self.inbox.exchanges.retain(|&s, _| s > c.step);
        self.last_done = c.step;
        self.update_gauges();
        self.metrics.step_latency.observe(c.started.elapsed().as_secs_f64());
        let missed: Vec<u32> = c.missed.into_iter().collect();
        self.send_ack(c.step, c.meetings, missed).await;
    }

    async fn send_ack(&mut self, step: u64, meetings: Vec<wire::MeetingEvent>, peers_missed: Vec<u32>) {
        let traffic = self.node.stats().traffic;
        let msg = Message::Ack(wire::Ack { robot: self.me, step, meetings, traffic, peers_missed });
        publish(&self.ack_pub, &msg, &self.metrics).await;
    }

    fn record_meetings(&mut self, out: Vec<Outgoing>) {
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
            if let Some(c) = self.current.as_mut() {
                c.meetings.push(ev);
            }
        }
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

    /// The encoded snapshot, written straight from the gallery's storage (a full gallery is
    /// megabytes: no intermediate copy).
    fn snapshot_bytes(&self) -> Vec<u8> {
        let engine = self.node.engine();
        let views = engine.class_views();
        wire::encode_snapshot(&convert::engine_snapshot_ref(engine, &views, self.last_done, self.last_now))
    }

    fn reply_snapshot(&self, q: zenoh::query::Query) {
        let bytes = self.snapshot_bytes();
        let metrics = self.metrics.clone();
        self.tasks.spawn(async move {
            let n = bytes.len();
            match q.reply(q.key_expr().clone(), bytes).await {
                Ok(()) => metrics.message("out", "snapshot", "ok", n),
                Err(e) => {
                    metrics.message("out", "snapshot", "error", n);
                    tracing::warn!(error = %e, "snapshot reply failed");
                }
            }
        });
    }

    /// Stream the snapshot into a temporary file now; return the durable part (fsync, rename)
    /// to run off the loop. `None` without a snapshot directory (or when the write failed,
    /// which is counted and logged: the previous snapshot stays).
    fn write_snapshot(&mut self) -> Option<impl FnOnce() + Send + 'static> {
        let dir = self.cfg.snapshot_dir.clone()?;
        let path = persist::path_of(&dir, self.me);
        let engine = self.node.engine();
        let views = engine.class_views();
        let snap = convert::engine_snapshot_ref(engine, &views, self.last_done, self.last_now);
        let metrics = self.metrics.clone();
        self.dirty = false;
        let failed = |e: persist::PersistError| {
            metrics.snapshot_writes.get_or_create(&ResultLabel { result: "error" }).inc();
            tracing::error!(error = %e, "snapshot not written; the previous one stays");
        };
        let pending = match persist::begin(&path, |w| wire::encode_snapshot_to(&snap, w)) {
            Ok(p) => p,
            Err(e) => {
                failed(e);
                return None;
            }
        };
        let metrics = self.metrics.clone();
        Some(move || match pending.commit() {
            Ok(()) => {
                metrics.snapshot_writes.get_or_create(&ResultLabel { result: "ok" }).inc();
            }
            Err(e) => {
                metrics.snapshot_writes.get_or_create(&ResultLabel { result: "error" }).inc();
                tracing::error!(error = %e, "snapshot not committed; the previous one stays");
            }
        })
    }
}

/// A 64-bit epoch from a session id (FNV-1a: stable, and any bit of the id changes it).
fn epoch_of(zid: &str) -> u64 {
    zid.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}
