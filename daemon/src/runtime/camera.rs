//! Camera mode: a daemon that runs free, with no world.
//!
//! The daemon's clock is the wall clock (continuing a resumed snapshot's time). A source fills a
//! drop-oldest frame queue; the perception thread turns each frame into people
//! ([`Event::Perceived`]), which the loop feeds to `Node::on_step` as one step. Every
//! `source.beacon_every_secs` the loop beacons its pose and runs `Node::on_step` without
//! observations, which sends the offers that are due (`exchange_period_secs`) and ends the
//! meetings of silent peers. Beacons and offers from peers apply as they arrive, through the
//! node's radio gate.

use super::forward::{self, Event, LogOnce, Perceived};
use super::people::Seen;
use super::{Daemon, Mode};
use crate::config::DaemonConfig;
use crate::ingest::{self, FrameQueue, Pixels, RawFrame, SourceKind};
use crate::metrics::{Metrics, ReasonLabel};
use anyhow::Context;
use std::sync::Arc;
use swarm_reid_core::{Observation, ObservationId, Outgoing, Pose, RobotId, SampleMeta, SimTime};
use swarm_reid_proto::{self as wire, Message, convert};
use tokio::sync::mpsc;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

/// The state of camera mode.
#[derive(Debug)]
pub struct Camera {
    clock: Clock,
    pose: Pose,
    beacons_sent: u64,
    frames_done: u64,
}

impl Camera {
    pub fn new(resumed_at: SimTime, pose: Pose) -> Camera {
        Camera { clock: Clock { started: Instant::now(), base: resumed_at }, pose, beacons_sent: 0, frames_done: 0 }
    }
}

/// The wall clock since start, continuing a resumed snapshot's time.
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

impl Daemon {
    fn camera(&mut self) -> Option<&mut Camera> {
        match &mut self.mode {
            Mode::Camera(c) => Some(c),
            Mode::Lockstep(_) => None,
        }
    }

    /// Camera mode: every event applies at once, on the wall clock.
    pub(super) async fn on_camera_event(&mut self, ev: Event) {
        let Some(cam) = self.camera() else { return };
        let now = cam.clock.now();
        match ev {
            Event::Perceived(f) => self.on_perceived(now, *f).await,
            Event::Pose(p) => {
                cam.pose = p;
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
            Event::PeerGone(p) => {
                let out = self.node.on_peer(now, RobotId(p), None);
                self.record_meetings(out);
            }
            // Camera mode subscribes to no step key; liveliness and queries are the loop's.
            other => self.wrong_mode(&other),
        }
    }

    /// A frame's people into the gallery, published with their decisions; then the offers that
    /// are due.
    async fn on_perceived(&mut self, now: SimTime, f: Perceived) {
        let Some(cam) = self.camera() else { return };
        cam.frames_done += 1;
        let pose = cam.pose;
        self.metrics.frames.inc();
        let me = self.me;
        let mut seen = Vec::with_capacity(f.people.len());
        // Ids unique across restarts (the clock goes on from the snapshot's time) and within a
        // frame (at most MAX_DETECTIONS people).
        let observations: Vec<Observation> = f
            .people
            .into_iter()
            .enumerate()
            .map(|(i, p)| {
                let id = now.0 * crate::perception::MAX_DETECTIONS as u64 + i as u64;
                let b = p.detection.bbox;
                seen.push(Seen {
                    observation: id,
                    bbox: Some([b.x1, b.y1, b.x2, b.y2]),
                    keypoints: p.detection.keypoints.iter().map(|k| [k.x, k.y, k.visibility]).collect(),
                    joints_visible: p.joints_visible,
                    track: None,
                });
                Observation {
                    embedding: p.embedding,
                    meta: SampleMeta {
                        id: ObservationId(id),
                        origin: RobotId(me),
                        joints_visible: p.joints_visible,
                        observed_at: now,
                        track: None,
                    },
                }
            })
            .collect();
        tracing::debug!(frame = f.seq, people = observations.len(), "frame");
        self.camera_step(now, pose, observations, Some(seen)).await;
    }

    /// The beacon, and the node's step without observations (due offers, silent peers).
    pub(super) async fn camera_tick(&mut self) {
        let Some(cam) = self.camera() else { return };
        let now = cam.clock.now();
        let pose = cam.pose;
        cam.beacons_sent += 1;
        let step = cam.beacons_sent;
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
        self.camera_step(now, pose, Vec::new(), None).await;
    }

    async fn camera_step(&mut self, now: SimTime, pose: Pose, observations: Vec<Observation>, seen: Option<Vec<Seen>>) {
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
        if let Some(seen) = seen {
            self.people.frame(now.0, convert::pose_to_wire(pose), seen, &decisions);
        }
        let step = self.camera().map_or(0, |c| c.frames_done);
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
        self.update_gauges();
    }
}

#[allow(clippy::disallowed_methods)] // the decode stage's wall-clock time, reported in the metrics
/// Start a camera source: the source feeding the frame queue, the pose follower, and the
/// perception thread that turns queued frames into [`Event::Perceived`].
pub async fn start(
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
            let (queue, metrics) = (queue.clone(), metrics.clone());
            let (once, mut seq) = (LogOnce::default(), 0);
            forward::spawn(tasks, stop, tx, sub, move |sample: zenoh::sample::Sample| {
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
                None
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
        let (metrics, format, once) = (metrics.clone(), cfg.pose.format, LogOnce::default());
        forward::spawn(tasks, stop, tx, sub, move |sample: zenoh::sample::Sample| {
            let bytes = sample.payload().to_bytes();
            match ingest::decode_pose(format, &bytes) {
                Ok(p) => Some(Event::Pose(p)),
                Err(e) => {
                    metrics.message("in", "pose", "malformed", bytes.len());
                    if once.first("pose", "malformed") {
                        tracing::warn!(key = %sample.key_expr(), error = %e, "refused a pose (counted; further ones only counted)");
                    }
                    None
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
