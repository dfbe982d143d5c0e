//! The people of each frame as a ROS 2 `vision_msgs/msg/Detection2DArray` (vision_msgs 4, ROS 2
//! Jazzy), in CDR on the `rmw_zenoh` key of `[output.ros2] topic`, with the attachment
//! `rmw_zenoh` puts on every sample, so that a ROS 2 node subscribed to the topic through
//! `rmw_zenoh` receives it.
//!
//! Per person one `Detection2D`: its box (centre and size in pixels; zeros without an image),
//! `id` the swarm id (`r<robot>c<counter>`, empty while unrecognised), and one hypothesis of
//! class `person` whose score is the re-identification confidence (0 unless accepted). The
//! header's stamp is the source image's when it had one (a ROS 2 image), else the wall clock
//! at publication; its frame is the image's, else `frame_id`.
//!
//! `rmw_zenoh` also announces publishers with liveliness tokens for the ROS graph
//! (`ros2 topic list`); data reaches subscribers without them, and none is declared here.

use crate::ingest::cdr::Writer;
use serde::{Deserialize, Serialize};
use swarm_reid_core::config::Checker;
use swarm_reid_proto::{PeopleFrame, PersonDecision};

/// `[output.ros2]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Ros2Output {
    /// The ROS 2 topic, e.g. `/people` (a namespace goes in it: `/robot3/people`).
    pub topic: String,
    /// The ROS domain id (`ROS_DOMAIN_ID`).
    pub domain: u32,
    /// The header's frame when the source gave none.
    pub frame_id: String,
}

impl Default for Ros2Output {
    fn default() -> Self {
        Ros2Output { topic: "/people".into(), domain: 0, frame_id: "camera".into() }
    }
}

impl Ros2Output {
    pub fn check(&self, c: &mut Checker) {
        let t = self.topic.trim_matches('/');
        c.check(!t.is_empty() && !t.contains(['*', '$', '?', '#', ' ']), "topic", "a ROS 2 topic name such as /people");
        c.range("domain", f64::from(self.domain), 0.0, 232.0);
    }

    /// The key a ROS 2 Jazzy subscriber of the topic listens on.
    pub fn key(&self) -> String {
        format!("{}/{}/{DETECTION_2D_ARRAY_TYPE}/{DETECTION_2D_ARRAY_HASH}", self.domain, self.topic.trim_matches('/'))
    }
}

pub const DETECTION_2D_ARRAY_TYPE: &str = "vision_msgs::msg::dds_::Detection2DArray_";

/// The type hash (REP 2011, `RIHS01`) of `vision_msgs/msg/Detection2DArray` in vision_msgs 4:
/// `rmw_zenoh` puts it in the key. Computed by the `rosbags` package from the message
/// definitions in `tests/ros2/vision_msgs/` (the ROS 2 test checks it).
pub const DETECTION_2D_ARRAY_HASH: &str = "RIHS01_214274120007f4a683866481336b70310268cfa107aebe9d594a6acf75bda968";

/// Where the frame came from, for the header.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Stamp {
    /// Nanoseconds since the epoch.
    pub ns: i64,
    pub frame_id: String,
}

fn header(w: &mut Writer, stamp: &Stamp) {
    // builtin_interfaces/Time: int32 sec, uint32 nanosec.
    w.i32(stamp.ns.div_euclid(1_000_000_000).clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32);
    w.u32(stamp.ns.rem_euclid(1_000_000_000) as u32);
    w.string(&stamp.frame_id);
}

/// The `Detection2DArray` of one frame, in little-endian CDR.
pub fn detections(frame: &PeopleFrame, stamp: &Stamp) -> Vec<u8> {
    let mut w = Writer::new(true);
    header(&mut w, stamp);
    w.u32(frame.people.len() as u32);
    for p in &frame.people {
        header(&mut w, stamp);
        let (id, score) = match p.decision {
            PersonDecision::Accepted { swarm_id, confidence, .. } => (swarm_id.to_string(), f64::from(confidence)),
            PersonDecision::Tracked { swarm_id: Some(swarm_id) } => (swarm_id.to_string(), 0.0),
            _ => (String::new(), 0.0),
        };
        // results: one ObjectHypothesisWithPose.
        w.u32(1);
        w.string("person");
        w.f64(score);
        // geometry_msgs/PoseWithCovariance: position, orientation (the identity), covariance.
        for v in [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0] {
            w.f64(v);
        }
        for _ in 0..36 {
            w.f64(0.0);
        }
        // BoundingBox2D: centre (Pose2D: position x, y, theta), size_x, size_y.
        let [x1, y1, x2, y2] = p.bbox.unwrap_or([0.0; 4]).map(f64::from);
        for v in [(x1 + x2) / 2.0, (y1 + y2) / 2.0, 0.0, x2 - x1, y2 - y1] {
            w.f64(v);
        }
        w.string(&id);
    }
    w.finish()
}

/// The attachment `rmw_zenoh` (Jazzy) reads from every sample, as zenoh-cpp's
/// `ext::Serializer` writes it: the sequence number and the source timestamp (`int64`, little
/// endian), then the 16-byte publisher gid as a length-prefixed sequence.
pub fn attachment(sequence: i64, timestamp_ns: i64, gid: &[u8; 16]) -> Vec<u8> {
    let mut a = Vec::with_capacity(33);
    a.extend(sequence.to_le_bytes());
    a.extend(timestamp_ns.to_le_bytes());
    a.push(16); // the length, LEB128
    a.extend(gid);
    a
}

/// A publisher gid: 16 bytes, stable for a daemon (robot id and session), distinct across
/// robots.
pub fn gid(robot: u32, zid: &str) -> [u8; 16] {
    let mut g = [0u8; 16];
    g[..4].copy_from_slice(&robot.to_le_bytes());
    g[4..12].copy_from_slice(&crate::runtime::epoch_of(zid).to_le_bytes());
    g
}

#[cfg(test)]
mod tests {
    use super::*;
    use swarm_reid_proto::{ClassKey, Person, Pose};

    #[test]
    fn the_key_and_the_attachment_are_rmw_zenohs() {
        let o = Ros2Output { topic: "/robot3/people".into(), domain: 7, ..Ros2Output::default() };
        assert_eq!(
            o.key(),
            "7/robot3/people/vision_msgs::msg::dds_::Detection2DArray_/RIHS01_214274120007f4a683866481336b70310268cfa107aebe9d594a6acf75bda968"
        );
        let a = attachment(3, 1_000, &[9; 16]);
        let mut want = vec![3, 0, 0, 0, 0, 0, 0, 0, 0xe8, 3, 0, 0, 0, 0, 0, 0, 16];
        want.extend([9; 16]);
        assert_eq!(a, want);
        assert_ne!(gid(1, "ab"), gid(2, "ab"));
        assert_ne!(gid(1, "ab"), gid(1, "ac"));
        let mut c = Checker::new("");
        Ros2Output::default().check(&mut c);
        assert!(c.finish().is_ok());
        let mut c = Checker::new("");
        Ros2Output { topic: "/".into(), ..Ros2Output::default() }.check(&mut c);
        Ros2Output { topic: "/a/*".into(), domain: 300, ..Ros2Output::default() }.check(&mut c);
        assert_eq!(c.finish().map_err(|e| e.0.len()), Err(3));
    }

    #[test]
    fn an_empty_frame_is_a_header_and_an_empty_sequence() {
        let frame = PeopleFrame { robot: 1, seq: 1, now_us: 0, pose: Pose::default(), people: vec![] };
        let bytes = detections(&frame, &Stamp { ns: 1_500_000_000, frame_id: "cam".into() });
        assert_eq!(
            bytes,
            [0, 1, 0, 0, 1, 0, 0, 0, 0x00, 0x65, 0xcd, 0x1d, 4, 0, 0, 0, b'c', b'a', b'm', 0, 0, 0, 0, 0]
        );
        let one = Person {
            observation: 1,
            bbox: Some([10.0, 20.0, 30.0, 60.0]),
            keypoints: vec![],
            joints_visible: 17,
            track: None,
            decision: PersonDecision::Accepted {
                class: ClassKey { origin: 1, counter: 2 },
                swarm_id: ClassKey { origin: 0, counter: 5 },
                confidence: 0.75,
                stored: true,
            },
        };
        let bytes = detections(&PeopleFrame { people: vec![one], ..frame }, &Stamp::default());
        // The id is the swarm id, last in the detection.
        assert!(bytes.ends_with(&[5, 0, 0, 0, b'r', b'0', b'c', b'5', 0]), "{bytes:?}");
    }
}
