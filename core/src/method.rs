//! Which re-id method a robot runs, and how to build its engine. Apart from [`crate::engine`] so
//! that the trait does not import its implementations.

use crate::baseline::BaselineGallery;
use crate::config::{BaselineConfig, ExchangeConfig, GalleryConfig};
use crate::engine::Engine;
use crate::gallery::SwarmReidGallery;
use crate::ids::RobotId;

/// Which re-id method to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    SwarmReid,
    Baseline,
}

impl Method {
    pub fn as_str(self) -> &'static str {
        match self {
            Method::SwarmReid => "swarm-reid",
            Method::Baseline => "baseline",
        }
    }

    /// One robot's engine of this method (the other method's config is unused).
    pub fn engine(
        self,
        robot: RobotId,
        dim: usize,
        gallery: &GalleryConfig,
        baseline: &BaselineConfig,
        exchange: &ExchangeConfig,
    ) -> Box<dyn Engine> {
        match self {
            Method::SwarmReid => Box::new(SwarmReidGallery::new(robot, dim, gallery.clone(), exchange.clone())),
            Method::Baseline => Box::new(BaselineGallery::new(robot, dim, baseline.clone(), exchange.clone())),
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Method, String> {
        match s {
            "swarm-reid" => Ok(Method::SwarmReid),
            "baseline" => Ok(Method::Baseline),
            _ => Err(format!("unknown method {s:?} (swarm-reid or baseline)")),
        }
    }
}
