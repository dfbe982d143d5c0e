//! The settings of one swarm run: the world, the radio, the robots' gallery and exchange, and how
//! the harness withholds and scores queries. Both fleets read it.

use crate::replay::Method;
use crate::world::WorldConfig;
use serde::{Deserialize, Serialize};
use swarm_reid_core::config::Checker;
use swarm_reid_core::radio::RadioConfig;
use swarm_reid_core::{BaselineConfig, ConfigErrors, ExchangeConfig, GalleryConfig, NodeConfig, Strategy};

/// Everything a swarm run needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    pub method: Method,
    pub strategy: Strategy,
    pub duration_secs: f64,
    pub seed: u64,
    /// Share of the run's true detections withheld as queries...
    pub query_fraction: f64,
    /// ...but at least this many (the protocol's minimum; at most 90% of them)...
    pub min_queries: usize,
    /// ...and at most this many.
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
            min_queries: 1000,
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
        c.check(self.min_queries <= self.max_queries, "min_queries", "must not exceed max_queries");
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

/// The node settings of a run (both modes).
pub fn node_config(cfg: &RunConfig) -> NodeConfig {
    NodeConfig {
        strategy: cfg.strategy,
        exchange_period_secs: cfg.exchange_period_secs,
        peer_timeout_secs: cfg.peer_timeout_secs,
    }
}
