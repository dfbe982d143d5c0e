//! Identities out to the robot's software: one [`PeopleFrame`] per processed frame on
//! `swarm/<r>/people` (postcard) and `swarm/<r>/people/json`, and the
//! `swarm/<r>/identity/<swarm id>` queryable that says where this robot last saw an identity.
//!
//! The owner loop never waits on a subscriber: frames go through a bounded queue to a publisher
//! task, and a frame that finds the queue full is dropped and counted
//! (`swarmreid_people_frames_total{result="dropped"}`). The task puts with congestion control
//! `Drop` at low priority, so a slow subscriber cannot stall the lockstep's own messages either
//! (what zenoh drops on a congested link it does not report; the frames' `seq` shows the gaps).

use crate::metrics::{Metrics, ResultLabel};
use crate::output::ros2::{self, Ros2Output};
use std::collections::BTreeMap;
use std::sync::Arc;
use swarm_reid_core::Engine;
use swarm_reid_proto::convert;
use swarm_reid_proto::{self as wire, ClassKey, Message, PeopleFrame, PersonDecision, Sighting, keys};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use zenoh::qos::{CongestionControl, Priority};

/// Frames waiting for the publisher task.
const QUEUE: usize = 64;

/// A frame for the publisher task, with the source's stamp for the ROS 2 header.
type Queued = (PeopleFrame, Option<(i64, String)>);

/// What a frame's people carry besides the decision (the world's observations have no image).
#[derive(Clone, Debug, Default)]
pub struct Seen {
    pub observation: u64,
    pub bbox: Option<[f32; 4]>,
    pub keypoints: Vec<[f32; 3]>,
    pub joints_visible: u8,
    pub track: Option<u64>,
}

/// The last accepted sighting of one swarm id.
#[derive(Clone, Debug)]
struct Last {
    class: ClassKey,
    at_us: u64,
    pose: wire::Pose,
    bbox: Option<[f32; 4]>,
    confidence: f32,
    count: u64,
}

/// The people output of one daemon.
#[derive(Debug)]
pub struct People {
    robot: u32,
    seq: u64,
    tx: mpsc::Sender<Queued>,
    last: BTreeMap<ClassKey, Last>,
    metrics: Arc<Metrics>,
}

impl People {
    /// Declare the publishers (and the ROS 2 one when `ros2` is set) and start the publisher
    /// task.
    pub async fn start(
        session: &zenoh::Session,
        robot: u32,
        ros2: Option<&Ros2Output>,
        metrics: Arc<Metrics>,
        tasks: &TaskTracker,
        stop: &CancellationToken,
    ) -> anyhow::Result<People> {
        let declare = |key: String| {
            let session = session.clone();
            async move {
                session
                    .declare_publisher(key.clone())
                    .congestion_control(CongestionControl::Drop)
                    .priority(Priority::DataLow)
                    .await
                    .map_err(|e| anyhow::anyhow!("zenoh: publisher {key}: {e}"))
            }
        };
        let postcard_pub = declare(keys::people(robot)).await?;
        let json_pub = declare(keys::people_json(robot)).await?;
        let ros2 = match ros2 {
            Some(o) => {
                let key = o.key();
                tracing::info!(key, "ROS 2 output: vision_msgs/Detection2DArray");
                let gid = ros2::gid(robot, &session.zid().to_string());
                Some((declare(key).await?, o.frame_id.clone(), gid))
            }
            None => None,
        };
        let (tx, mut rx) = mpsc::channel::<Queued>(QUEUE);
        let (task_metrics, stop) = (metrics.clone(), stop.clone());
        tasks.spawn(async move {
            let mut ros_seq = 0i64;
            loop {
                let (frame, stamp) = tokio::select! {
                    _ = stop.cancelled() => break,
                    f = rx.recv() => match f { Some(f) => f, None => break },
                };
                if let Some((publisher, frame_id, gid)) = &ros2 {
                    ros_seq += 1;
                    let now = wall_ns();
                    let (ns, frame_id) = stamp.clone().unwrap_or_else(|| (now, frame_id.clone()));
                    let bytes = ros2::detections(&frame, &ros2::Stamp { ns, frame_id });
                    let n = bytes.len();
                    let sent = publisher.put(bytes).attachment(ros2::attachment(ros_seq, now, gid)).await.is_ok();
                    task_metrics.message("out", "ros2_detections", if sent { "ok" } else { "error" }, n);
                }
                let json = serde_json::to_vec(&frame);
                let msg = Message::People(frame);
                let bytes = wire::encode(&msg);
                let n = bytes.len();
                let mut ok = postcard_pub.put(bytes).await.is_ok();
                match json {
                    Ok(j) => ok &= json_pub.put(j).await.is_ok(),
                    Err(_) => ok = false,
                }
                task_metrics
                    .people_frames
                    .get_or_create(&ResultLabel { result: if ok { "published" } else { "error" } })
                    .inc();
                task_metrics.message("out", "people", if ok { "ok" } else { "error" }, n);
            }
        });
        Ok(People { robot, seq: 0, tx, last: BTreeMap::new(), metrics })
    }

    /// Publish one frame: `seen[i]` and `decisions[i]` are one person; `stamp`: the source's.
    pub fn frame(
        &mut self,
        now_us: u64,
        pose: wire::Pose,
        seen: Vec<Seen>,
        decisions: Vec<PersonDecision>,
        stamp: Option<(i64, String)>,
    ) {
        self.seq += 1;
        let people: Vec<wire::Person> = seen
            .into_iter()
            .zip(decisions)
            .map(|(s, decision)| wire::Person {
                observation: s.observation,
                bbox: s.bbox,
                keypoints: s.keypoints,
                joints_visible: s.joints_visible,
                track: s.track,
                decision,
            })
            .collect();
        for p in &people {
            if let PersonDecision::Accepted { class, swarm_id, confidence, .. } = p.decision {
                let count = self.last.get(&swarm_id).map_or(0, |l| l.count) + 1;
                self.last.insert(swarm_id, Last { class, at_us: now_us, pose, bbox: p.bbox, confidence, count });
            }
        }
        let frame = PeopleFrame { robot: self.robot, seq: self.seq, now_us, pose, people };
        if self.tx.try_send((frame, stamp)).is_err() {
            self.metrics.people_frames.get_or_create(&ResultLabel { result: "dropped" }).inc();
        }
    }

    /// The answer to `swarm/<r>/identity/<id>`: `None` for an identity never published here.
    pub fn sighting(&self, swarm_id: ClassKey, engine: &dyn Engine) -> Option<Sighting> {
        let last = self.last.get(&swarm_id)?;
        let class_size: usize = engine
            .class_views()
            .iter()
            .filter(|c| convert::key_to_wire(c.swarm_id) == swarm_id)
            .map(|c| c.members.len())
            .sum();
        Some(Sighting {
            robot: self.robot,
            swarm_id,
            class: last.class,
            seen_at_us: last.at_us,
            pose: last.pose,
            bbox: last.bbox,
            confidence: last.confidence,
            sightings: last.count,
            class_size: class_size as u64,
        })
    }

    /// Answer an identity query off the loop: a postcard [`Message::Sighting`], or JSON when the
    /// selector asks (`?format=json`); no reply for an identity never seen; an error reply for a
    /// key that names no swarm id. Each counted by result.
    pub fn reply(&self, q: zenoh::query::Query, engine: &dyn Engine, tasks: &TaskTracker) {
        let count = |result: &'static str| self.metrics.identity_queries.get_or_create(&ResultLabel { result }).inc();
        let key = q.key_expr().as_str().to_string();
        let Some(id) = key.rsplit('/').next().and_then(ClassKey::parse) else {
            count("malformed");
            tasks.spawn(async move {
                let _ = q.reply_err(format!("{key}: the last segment is not a swarm id (r<robot>c<counter>)")).await;
            });
            return;
        };
        let Some(s) = self.sighting(id, engine) else {
            count("unknown_id");
            return; // dropping the query ends it with no reply
        };
        count("answered");
        let json = q.parameters().get("format") == Some("json");
        let bytes = if json { serde_json::to_vec(&s).unwrap_or_default() } else { wire::encode(&Message::Sighting(s)) };
        tasks.spawn(async move {
            let _ = q.reply(q.key_expr().clone(), bytes).await;
        });
    }
}

/// Nanoseconds since the epoch now: the ROS 2 attachment's source timestamp.
#[allow(clippy::disallowed_methods)] // a timestamp for the robot's software, never a decision
fn wall_ns() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as i64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A subscriber (here: a publisher task) that does not keep up never blocks the loop: the
    /// frames that find the queue full are dropped and counted.
    #[test]
    fn a_full_queue_drops_frames_and_counts_them() {
        let metrics = Arc::new(Metrics::new("swarm-reid"));
        let (tx, _rx) = mpsc::channel::<Queued>(2);
        let mut people = People { robot: 1, seq: 0, tx, last: BTreeMap::new(), metrics: metrics.clone() };
        for _ in 0..5 {
            people.frame(0, wire::Pose::default(), Vec::new(), Vec::new(), None);
        }
        let dropped = metrics.people_frames.get_or_create(&ResultLabel { result: "dropped" }).get();
        assert_eq!((people.seq, dropped), (5, 3));
    }

    #[test]
    fn a_sighting_is_the_last_accepted_one_and_unknown_ids_have_none() {
        let metrics = Arc::new(Metrics::new("swarm-reid"));
        let (tx, _rx) = mpsc::channel::<Queued>(8);
        let mut people = People { robot: 1, seq: 0, tx, last: BTreeMap::new(), metrics };
        let id = ClassKey { origin: 1, counter: 0 };
        let accepted = |c: f32| PersonDecision::Accepted { class: id, swarm_id: id, confidence: c, stored: true };
        let seen = |o: u64| Seen { observation: o, bbox: Some([o as f32, 0.0, 10.0, 10.0]), ..Seen::default() };
        people.frame(
            5,
            wire::Pose::default(),
            vec![seen(1), seen(2)],
            vec![accepted(0.6), PersonDecision::Filtered],
            None,
        );
        people.frame(9, wire::Pose { x_m: 2.0, ..wire::Pose::default() }, vec![seen(3)], vec![accepted(0.9)], None);
        let engine = swarm_reid_core::Method::SwarmReid.engine(
            swarm_reid_core::RobotId(1),
            4,
            &Default::default(),
            &Default::default(),
            &Default::default(),
        );
        let s = people.sighting(id, engine.as_ref()).unwrap();
        assert_eq!(
            (s.seen_at_us, s.pose.x_m, s.confidence, s.sightings, s.bbox),
            (9, 2.0, 0.9, 2, Some([3.0, 0.0, 10.0, 10.0]))
        );
        assert_eq!(s.class_size, 0, "the engine holds no such class (yet)");
        assert!(people.sighting(ClassKey { origin: 9, counter: 9 }, engine.as_ref()).is_none());
    }
}
