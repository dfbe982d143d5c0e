//! Where a robot's frames and pose come from, outside the simulated world: an image folder, a
//! V4L2 camera (cargo feature `v4l2`), or ROS 2 `sensor_msgs/Image` over zenoh (`rmw_zenoh`).
//!
//! Every source pushes into one bounded [`FrameQueue`] that drops the oldest frame when the
//! perception thread falls behind (a robot wants the newest view, not a backlog), counting
//! each drop. Bad frames are refused and counted at the source.

pub mod cdr;
#[cfg(feature = "v4l2")]
pub mod v4l2;

use crate::metrics::Metrics;
use crate::perception::frame::Rgb;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use swarm_reid_core::Pose;
use swarm_reid_core::config::Checker;
use tokio_util::sync::CancellationToken;

/// Which source drives the daemon.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SourceKind {
    /// The simulated world's lockstep steps (the harness).
    #[default]
    World,
    /// The simulated world's steps on its own clock, nothing waiting (`swarm-sim run --async`).
    WorldAsync,
    /// Image files of a folder, in name order.
    Images,
    /// `sensor_msgs/Image` over zenoh.
    Ros2,
    /// A V4L2 camera (`--features v4l2`).
    V4l2,
}

/// `[source]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SourceConfig {
    pub kind: SourceKind,
    /// `images`: the folder (`.jpg`, `.jpeg`, `.png`).
    pub folder: Option<PathBuf>,
    /// `images`: frames per second.
    pub rate_hz: f64,
    /// `images`: start again after the last file (else the source ends, the daemon stays up).
    pub repeat: bool,
    /// `ros2`: the ROS domain id and topic, giving the `rmw_zenoh` key...
    pub ros_domain: u32,
    pub topic: String,
    /// ...unless this key expression is set (other bridges use other keys).
    pub key: Option<String>,
    /// `ros2`: `raw` (`sensor_msgs/Image`), `compressed` (`sensor_msgs/CompressedImage`, jpeg or
    /// png, on `<topic>/compressed` as image_transport names it), or `auto`: compressed when
    /// the topic ends in `/compressed`.
    pub transport: Transport,
    /// `v4l2`: the device and the size asked for.
    pub device: PathBuf,
    pub width: u32,
    pub height: u32,
    /// Frames waiting for perception; when full, the oldest is dropped (and counted).
    pub queue: usize,
    /// Period of the beacons in a free-running daemon, in seconds of its clock.
    pub beacon_every_secs: f64,
    /// `world-async`: the clock's rate, simulated seconds per wall second (the world's K).
    pub time_scale: f64,
}

impl Default for SourceConfig {
    fn default() -> Self {
        SourceConfig {
            kind: SourceKind::World,
            folder: None,
            rate_hz: 2.0,
            repeat: false,
            ros_domain: 0,
            topic: "/camera/image_raw".into(),
            key: None,
            transport: Transport::Auto,
            device: "/dev/video0".into(),
            width: 640,
            height: 480,
            queue: 2,
            beacon_every_secs: 1.0,
            time_scale: 1.0,
        }
    }
}

impl SourceKind {
    /// Driven by the simulated world (no camera, no perception).
    pub fn is_world(self) -> bool {
        matches!(self, SourceKind::World | SourceKind::WorldAsync)
    }
}

impl SourceConfig {
    pub fn check(&self, c: &mut Checker) {
        c.range_open_low("rate_hz", self.rate_hz, 0.0, 1000.0);
        c.range("queue", self.queue as f64, 1.0, 1024.0);
        c.range_open_low("beacon_every_secs", self.beacon_every_secs, 0.0, 3600.0);
        c.range_open_low("time_scale", self.time_scale, 0.0, 10_000.0);
        c.check(
            self.time_scale == 1.0 || self.kind == SourceKind::WorldAsync,
            "time_scale",
            "only kind = \"world-async\" runs on a scaled clock (a camera's is the wall clock)",
        );
        c.range("width", f64::from(self.width), 1.0, 16_384.0);
        c.range("height", f64::from(self.height), 1.0, 16_384.0);
        c.check(self.kind != SourceKind::Images || self.folder.is_some(), "folder", "kind = \"images\" needs a folder");
        c.check(!self.topic.trim_matches('/').is_empty() || self.key.is_some(), "topic", "empty topic");
        #[cfg(not(feature = "v4l2"))]
        c.check(self.kind != SourceKind::V4l2, "kind", "this build has no V4L2 support (build with --features v4l2)");
    }

    /// Whether the ROS 2 source takes `sensor_msgs/CompressedImage`.
    pub fn compressed(&self) -> bool {
        match self.transport {
            Transport::Raw => false,
            Transport::Compressed => true,
            Transport::Auto => self.topic.trim_end_matches('/').ends_with("/compressed"),
        }
    }

    /// The zenoh key expression of the image topic.
    pub fn image_key(&self) -> String {
        if let Some(k) = &self.key {
            return k.clone();
        }
        let base = self.topic.trim_end_matches('/');
        if self.compressed() {
            let topic = if base.ends_with("/compressed") { base.to_string() } else { format!("{base}/compressed") };
            cdr::rmw_zenoh_key(self.ros_domain, &topic, cdr::COMPRESSED_IMAGE_TYPE)
        } else {
            cdr::rmw_zenoh_key(self.ros_domain, base, cdr::IMAGE_TYPE)
        }
    }
}

/// Which ROS 2 image message the `ros2` source takes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Transport {
    #[default]
    Auto,
    Raw,
    Compressed,
}

/// How the pose message is encoded.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PoseFormat {
    /// `geometry_msgs/msg/PoseStamped` in CDR (`rmw_zenoh`).
    #[default]
    Ros2PoseStamped,
    /// `{"x_m": .., "y_m": .., "heading_rad": ..}`.
    Json,
}

/// `[pose]`: the robot's pose, fixed or followed on a zenoh key (camera sources only; the
/// world sends it with each step).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseConfig {
    pub x_m: f64,
    pub y_m: f64,
    pub heading_rad: f64,
    /// Follow this key (the fixed values hold until the first message).
    pub key: Option<String>,
    pub format: PoseFormat,
}

impl Default for PoseConfig {
    fn default() -> Self {
        PoseConfig { x_m: 0.0, y_m: 0.0, heading_rad: 0.0, key: None, format: PoseFormat::Ros2PoseStamped }
    }
}

impl PoseConfig {
    pub fn check(&self, c: &mut Checker) {
        for (f, v) in [("x_m", self.x_m), ("y_m", self.y_m), ("heading_rad", self.heading_rad)] {
            c.range(f, v, -1e9, 1e9);
        }
    }

    pub fn fixed(&self) -> Pose {
        Pose { x_m: self.x_m, y_m: self.y_m, heading_rad: self.heading_rad }
    }
}

/// A pose message's bytes as a pose.
pub fn decode_pose(format: PoseFormat, bytes: &[u8]) -> Result<Pose, String> {
    match format {
        PoseFormat::Ros2PoseStamped => cdr::decode_pose_stamped(bytes)
            .map(|(x_m, y_m, heading_rad)| Pose { x_m, y_m, heading_rad })
            .map_err(|e| e.to_string()),
        PoseFormat::Json => {
            #[derive(Deserialize)]
            #[serde(deny_unknown_fields)]
            struct P {
                x_m: f64,
                y_m: f64,
                #[serde(default)]
                heading_rad: f64,
            }
            let p: P = serde_json::from_slice(bytes).map_err(|e| e.to_string())?;
            if ![p.x_m, p.y_m, p.heading_rad].iter().all(|v| v.is_finite()) {
                return Err("pose not finite".into());
            }
            Ok(Pose { x_m: p.x_m, y_m: p.y_m, heading_rad: p.heading_rad })
        }
    }
}

/// A frame as a source delivers it: encoded (a file, an MJPEG camera frame) or already RGB.
#[derive(Debug)]
pub enum Pixels {
    Encoded(Vec<u8>),
    Rgb(Rgb),
}

#[derive(Debug)]
pub struct RawFrame {
    /// Per source, from 0.
    pub seq: u64,
    /// Where it came from (a file name, a topic), for the logs.
    pub origin: String,
    pub pixels: Pixels,
    /// The source's own stamp (nanoseconds since the epoch) and frame, when it has them (a ROS 2
    /// image's header): what the ROS 2 output's header repeats.
    pub stamp: Option<(i64, String)>,
}

/// A bounded queue that drops the oldest frame when full.
#[derive(Debug)]
pub struct FrameQueue {
    state: Mutex<(VecDeque<RawFrame>, bool)>,
    ready: Condvar,
    capacity: usize,
}

impl FrameQueue {
    pub fn new(capacity: usize) -> FrameQueue {
        FrameQueue { state: Mutex::new((VecDeque::new(), false)), ready: Condvar::new(), capacity: capacity.max(1) }
    }

    /// Add a frame; returns the frame dropped to make room, if any.
    pub fn push(&self, f: RawFrame) -> Option<RawFrame> {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        let dropped = if s.0.len() >= self.capacity { s.0.pop_front() } else { None };
        s.0.push_back(f);
        drop(s);
        self.ready.notify_one();
        dropped
    }

    /// The oldest frame, waiting for one; `None` once closed and empty.
    pub fn pop(&self) -> Option<RawFrame> {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        loop {
            if let Some(f) = s.0.pop_front() {
                return Some(f);
            }
            if s.1 {
                return None;
            }
            s = self.ready.wait(s).unwrap_or_else(PoisonError::into_inner);
        }
    }

    /// No more frames: `pop` returns what is left, then `None`.
    pub fn close(&self) {
        self.state.lock().unwrap_or_else(PoisonError::into_inner).1 = true;
        self.ready.notify_all();
    }
}

/// Push, counting a drop.
pub fn offer(queue: &FrameQueue, metrics: &Metrics, f: RawFrame) {
    if queue.push(f).is_some() {
        metrics.frame_dropped("queue_full");
    }
}

/// The image files of `folder`, sorted by name.
pub fn list_images(folder: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(folder)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png"))
        })
        .collect();
    files.sort();
    Ok(files)
}

/// The image-folder source: one file every `1 / rate_hz` seconds into the queue.
pub async fn run_folder(cfg: SourceConfig, queue: Arc<FrameQueue>, metrics: Arc<Metrics>, stop: CancellationToken) {
    let Some(folder) = cfg.folder.clone() else { return };
    let files = match list_images(&folder) {
        Ok(f) => f,
        Err(e) => {
            metrics.frame_dropped("read_error");
            tracing::error!(folder = %folder.display(), error = %e, "cannot read the image folder");
            return;
        }
    };
    if files.is_empty() {
        tracing::warn!(folder = %folder.display(), "no .jpg, .jpeg or .png files in the image folder");
        return;
    }
    tracing::info!(folder = %folder.display(), files = files.len(), rate_hz = cfg.rate_hz, "image folder source");
    let mut tick = tokio::time::interval(std::time::Duration::from_secs_f64(1.0 / cfg.rate_hz));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut seq = 0u64;
    loop {
        for path in &files {
            tokio::select! {
                _ = stop.cancelled() => return,
                _ = tick.tick() => {}
            }
            match tokio::fs::read(path).await {
                Ok(bytes) => {
                    let origin = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                    offer(&queue, &metrics, RawFrame { seq, origin, pixels: Pixels::Encoded(bytes), stamp: None });
                    seq += 1;
                }
                Err(e) => {
                    metrics.frame_dropped("read_error");
                    tracing::warn!(file = %path.display(), error = %e, "cannot read an image");
                }
            }
        }
        if !cfg.repeat {
            tracing::info!(frames = seq, "image folder done");
            return;
        }
    }
}

/// YUYV 4:2:2 (BT.601, studio range) to RGB.
pub fn yuyv_to_rgb(data: &[u8], width: usize, height: usize) -> Result<Rgb, &'static str> {
    if !width.is_multiple_of(2) || data.len() < width * height * 2 {
        return Err("short_data");
    }
    let mut out = Vec::with_capacity(width * height * 3);
    let px = |y: u8, u: u8, v: u8| {
        let (c, d, e) = (f32::from(y) - 16.0, f32::from(u) - 128.0, f32::from(v) - 128.0);
        let clamp = |x: f32| x.round().clamp(0.0, 255.0) as u8;
        [clamp(1.164 * c + 1.596 * e), clamp(1.164 * c - 0.392 * d - 0.813 * e), clamp(1.164 * c + 2.017 * d)]
    };
    for q in data[..width * height * 2].chunks_exact(4) {
        out.extend(px(q[0], q[1], q[3]));
        out.extend(px(q[2], q[1], q[3]));
    }
    Rgb::new(width, height, out).map_err(|e| e.reason())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(seq: u64) -> RawFrame {
        RawFrame { seq, origin: String::new(), pixels: Pixels::Encoded(Vec::new()), stamp: None }
    }

    #[test]
    fn a_full_queue_drops_the_oldest_frame() {
        let q = FrameQueue::new(2);
        assert!(q.push(frame(0)).is_none());
        assert!(q.push(frame(1)).is_none());
        assert_eq!(q.push(frame(2)).map(|f| f.seq), Some(0));
        q.close();
        assert_eq!(q.pop().map(|f| f.seq), Some(1));
        assert_eq!(q.pop().map(|f| f.seq), Some(2));
        assert!(q.pop().is_none(), "closed and empty");
    }

    #[test]
    fn pop_waits_for_a_frame_from_another_thread() {
        let q = Arc::new(FrameQueue::new(4));
        let q2 = q.clone();
        let t = std::thread::spawn(move || q2.pop().map(|f| f.seq));
        std::thread::sleep(std::time::Duration::from_millis(20));
        q.push(frame(7));
        assert_eq!(t.join().unwrap(), Some(7));
    }

    #[test]
    fn poses_decode_from_json_and_bad_ones_are_refused() {
        let p = decode_pose(PoseFormat::Json, br#"{"x_m": 1.5, "y_m": -2, "heading_rad": 0.5}"#).unwrap();
        assert_eq!((p.x_m, p.y_m, p.heading_rad), (1.5, -2.0, 0.5));
        assert!(decode_pose(PoseFormat::Json, br#"{"x_m": 1}"#).is_err());
        assert!(decode_pose(PoseFormat::Json, b"garbage").is_err());
        assert!(decode_pose(PoseFormat::Ros2PoseStamped, b"\x00\x01\x00\x00").is_err());
    }

    #[test]
    fn yuyv_black_and_white_convert() {
        let img = yuyv_to_rgb(&[16, 128, 235, 128], 2, 1).unwrap();
        assert_eq!(img.data, vec![0, 0, 0, 255, 255, 255]);
        assert!(yuyv_to_rgb(&[0; 3], 2, 1).is_err());
        assert!(yuyv_to_rgb(&[0; 6], 3, 1).is_err(), "odd width");
    }

    #[test]
    fn compressed_images_take_image_transports_key() {
        let raw = SourceConfig { topic: "/robot3/camera/image_raw".into(), ..SourceConfig::default() };
        assert!(!raw.compressed());
        let auto = SourceConfig { topic: "/robot3/camera/image_raw/compressed".into(), ..raw.clone() };
        let forced = SourceConfig { transport: Transport::Compressed, ..raw.clone() };
        for c in [&auto, &forced] {
            assert!(c.compressed());
            assert_eq!(
                c.image_key(),
                "0/robot3/camera/image_raw/compressed/sensor_msgs::msg::dds_::CompressedImage_/*"
            );
        }
        let not = SourceConfig { transport: Transport::Raw, ..auto.clone() };
        assert_eq!(not.image_key(), "0/robot3/camera/image_raw/compressed/sensor_msgs::msg::dds_::Image_/*");
    }

    #[test]
    fn the_image_key_is_built_or_given() {
        let mut c = SourceConfig::default();
        assert_eq!(c.image_key(), "0/camera/image_raw/sensor_msgs::msg::dds_::Image_/*");
        c.key = Some("bridge/camera".into());
        assert_eq!(c.image_key(), "bridge/camera");
    }
}
