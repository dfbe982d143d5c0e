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
use super::{Daemon, Mode, clock::Clock};
use crate::config::DaemonConfig;
use crate::ingest::{self, FrameQueue, Pixels, RawFrame, SourceKind};
use crate::metrics::{Metrics, ReasonLabel};
use anyhow::Context;
use std::collections::HashMap;
use std::sync::Arc;
use swarm_reid_core::{Decision, Observation, ObservationId, Pose, RobotId, SampleMeta, SimTime};
use swarm_reid_proto::{self as wire, convert};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

/// The state of camera mode.
#[derive(Debug)]
pub struct Camera {
    clock: Clock,
    pose: Pose,
    beacons_sent: u64,
    frames_done: u64,
    /// `perception.sample_every_secs`, in microseconds.
    sample_every_us: u64,
    /// The last sample of each live track.
    tracks: HashMap<u64, LastSample>,
}

/// What a track's last sample looked like, and the identity it got.
#[derive(Clone, Copy, Debug)]
struct LastSample {
    at: SimTime,
    aspect: f32,
    joints: u8,
    swarm_id: Option<wire::ClassKey>,
}

/// A track not seen for this long is forgotten (its next box is a sample again).
const TRACK_MEMORY_US: u64 = 60_000_000;

impl Camera {
    pub fn new(resumed_at: SimTime, pose: Pose, sample_every_secs: f64) -> Camera {
        Camera {
            // The wall clock since start, continuing a resumed snapshot's time.
            clock: Clock::starting_at(resumed_at, 1.0),
            pose,
            beacons_sent: 0,
            frames_done: 0,
            sample_every_us: (sample_every_secs * 1e6) as u64,
            tracks: HashMap::new(),
        }
    }

    /// Whether a box of track `track` becomes a sample now: the track's first, one after the
    /// interval, or one whose view changed (joints by 3 or more, aspect ratio by a quarter).
    fn wants_sample(&self, now: SimTime, track: Option<u64>, aspect: f32, joints: u8) -> bool {
        let Some(last) = track.and_then(|t| self.tracks.get(&t)) else { return true };
        let due = now.0.saturating_sub(last.at.0) >= self.sample_every_us;
        let view = joints.abs_diff(last.joints) >= 3 || (aspect / last.aspect.max(1e-6) - 1.0).abs() > 0.25;
        due || view
    }
}

impl Daemon {
    fn camera(&mut self) -> Option<&mut Camera> {
        match &mut self.mode {
            Mode::Camera(c) => Some(c),
            _ => None,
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

    /// A frame's people: the tracks' new samples into the gallery; every person published with
    /// its decision (or its track's identity); then the offers that are due.
    async fn on_perceived(&mut self, now: SimTime, f: Perceived) {
        let me = self.me;
        let Some(cam) = self.camera() else { return };
        cam.frames_done += 1;
        cam.tracks.retain(|_, l| now.0.saturating_sub(l.at.0) < TRACK_MEMORY_US);
        let pose = cam.pose;
        let mut seen = Vec::with_capacity(f.people.len());
        let mut observations = Vec::new();
        // Per person: the index of its observation, or the identity its track already has.
        let mut sampled: Vec<Result<usize, Option<wire::ClassKey>>> = Vec::with_capacity(f.people.len());
        for (i, (p, track)) in f.people.into_iter().zip(f.tracks).enumerate() {
            // Ids unique across restarts (the clock goes on from the snapshot's time) and within
            // a frame (at most MAX_DETECTIONS people).
            let id = now.0 * crate::perception::MAX_DETECTIONS as u64 + i as u64;
            let b = p.detection.bbox;
            let aspect = (b.x2 - b.x1) / (b.y2 - b.y1).max(1e-6);
            seen.push(Seen {
                observation: id,
                bbox: Some([b.x1, b.y1, b.x2, b.y2]),
                keypoints: p.detection.keypoints.iter().map(|k| [k.x, k.y, k.visibility]).collect(),
                joints_visible: p.joints_visible,
                track,
            });
            if !cam.wants_sample(now, track, aspect, p.joints_visible) {
                sampled.push(Err(track.and_then(|t| cam.tracks.get(&t)).and_then(|l| l.swarm_id)));
                continue;
            }
            if let Some(t) = track {
                let swarm_id = cam.tracks.get(&t).and_then(|l| l.swarm_id);
                cam.tracks.insert(t, LastSample { at: now, aspect, joints: p.joints_visible, swarm_id });
            }
            sampled.push(Ok(observations.len()));
            observations.push(Observation {
                embedding: p.embedding,
                meta: SampleMeta {
                    id: ObservationId(id),
                    origin: RobotId(me),
                    joints_visible: p.joints_visible,
                    observed_at: now,
                    track: track.map(swarm_reid_core::TrackId),
                },
            });
        }
        self.metrics.frames.inc();
        tracing::debug!(frame = f.seq, people = seen.len(), samples = observations.len(), "frame");
        let decisions = self.camera_step(now, pose, observations).await;
        let Some(cam) = self.camera() else { return };
        let mut published = Vec::with_capacity(sampled.len());
        for (s, person) in sampled.iter().zip(&seen) {
            published.push(match s {
                Ok(k) => {
                    let d = convert::decision_to_wire(&decisions[*k]);
                    if let (wire::PersonDecision::Accepted { swarm_id, .. }, Some(t)) = (&d, person.track)
                        && let Some(last) = cam.tracks.get_mut(&t)
                    {
                        last.swarm_id = Some(*swarm_id);
                    }
                    d
                }
                Err(swarm_id) => wire::PersonDecision::Tracked { swarm_id: *swarm_id },
            });
        }
        self.people.frame(now.0, convert::pose_to_wire(pose), seen, published, f.stamp);
        self.update_gauges();
    }

    /// The beacon, and the node's step without observations (due offers, silent peers).
    pub(super) async fn camera_tick(&mut self) {
        let Some(cam) = self.camera() else { return };
        let now = cam.clock.now();
        let pose = cam.pose;
        cam.beacons_sent += 1;
        let (beacon, frames) = (cam.beacons_sent, cam.frames_done);
        self.beacon_and_tick(now, pose, beacon, frames).await;
    }

    /// The node's step on the wall clock: observations in, due offers out; its decisions.
    async fn camera_step(&mut self, now: SimTime, pose: Pose, observations: Vec<Observation>) -> Vec<Decision> {
        let step = self.camera().map_or(0, |c| c.frames_done);
        self.free_step(now, pose, observations, step).await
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
        SourceKind::World | SourceKind::WorldAsync => return Ok(()),
        SourceKind::Images => {
            tasks.spawn(ingest::run_folder(cfg.source.clone(), queue.clone(), metrics.clone(), stop.clone()));
        }
        SourceKind::Ros2 => {
            let key = cfg.source.image_key();
            let compressed = cfg.source.compressed();
            let sub = session.declare_subscriber(key.clone()).await.map_err(|e| zerr(&key, e))?;
            tracing::info!(key, compressed, "ROS 2 image source");
            let (queue, metrics) = (queue.clone(), metrics.clone());
            let (once, mut seq) = (LogOnce::default(), 0);
            forward::spawn(tasks, stop, tx, sub, move |sample: zenoh::sample::Sample| {
                let bytes = sample.payload().to_bytes();
                let decoded = if compressed {
                    ingest::cdr::decode_compressed_image(&bytes)
                        .map(|c| (Pixels::Encoded(c.data), (c.stamp_ns, c.frame_id)))
                } else {
                    ingest::cdr::decode_image(&bytes).map(|img| (Pixels::Rgb(img.rgb), (img.stamp_ns, img.frame_id)))
                };
                match decoded {
                    Ok((pixels, stamp)) => {
                        let origin = sample.key_expr().to_string();
                        ingest::offer(&queue, &metrics, RawFrame { seq, origin, pixels, stamp: Some(stamp) });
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
    // The perception thread: blocking ONNX Runtime work, never on the async loop, and the
    // tracker. It ends when the queue closes (at shutdown) or the loop is gone.
    let joints_total = cfg.gallery.joints_total;
    let mut tracker = crate::perception::track::Tracker::new(cfg.perception.tracker.clone());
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
                        let boxes: Vec<_> = out.people.iter().map(|p| (p.detection.bbox, p.detection.score)).collect();
                        let tracks = tracker.update(&boxes);
                        let done = Perceived { seq: f.seq, people: out.people, tracks, stamp: f.stamp };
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_track_is_sampled_once_per_interval_unless_its_view_changes() {
        let mut cam = Camera::new(SimTime(0), Pose::default(), 1.0);
        let s = |t: f64| SimTime((t * 1e6) as u64);
        // Untracked boxes and a track's first box are always samples.
        assert!(cam.wants_sample(s(0.0), None, 0.4, 17));
        assert!(cam.wants_sample(s(0.0), Some(7), 0.4, 17));
        cam.tracks.insert(7, LastSample { at: s(0.0), aspect: 0.4, joints: 17, swarm_id: None });
        assert!(!cam.wants_sample(s(0.5), Some(7), 0.45, 15), "within the interval, same view");
        assert!(cam.wants_sample(s(0.5), Some(7), 0.4, 14), "three joints fewer: a new view");
        assert!(cam.wants_sample(s(0.5), Some(7), 0.55, 17), "turned sideways: a new view");
        assert!(cam.wants_sample(s(1.0), Some(7), 0.4, 17), "the interval is over");
        assert!(cam.wants_sample(s(0.1), Some(8), 0.4, 17), "another track");
        // 0 s: every box is a sample.
        let mut every = Camera::new(SimTime(0), Pose::default(), 0.0);
        every.tracks.insert(7, LastSample { at: s(0.0), aspect: 0.4, joints: 17, swarm_id: None });
        assert!(every.wants_sample(s(0.0), Some(7), 0.4, 17));
    }
}
