//! What the daemon hands the robot's own software beyond its zenoh keys (`runtime::people`
//! publishes those): `[output.ros2]`, the people as ROS 2 detections.

pub mod ros2;

use serde::{Deserialize, Serialize};
use swarm_reid_core::config::Checker;

/// `[output]`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OutputConfig {
    /// `[output.ros2]`: publish `vision_msgs/Detection2DArray` (none: off).
    pub ros2: Option<ros2::Ros2Output>,
}

impl OutputConfig {
    pub fn check(&self, c: &mut Checker) {
        if let Some(r) = &self.ros2 {
            c.section("ros2.", |c| r.check(c));
        }
    }
}
