//! The radio gate between robots: a hard disc of radius R_c, or a log-distance path-loss model
//! with seeded log-normal shadowing whose median range is R_c; then independent packet loss.
//! `radius_m = None` is a radio without range limit.

use serde::{Deserialize, Serialize};
use swarm_reid_core::Pose;
use swarm_reid_core::config::Checker;
use swarm_reid_core::synth::SplitMix64;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RadioConfig {
    /// R_c (m); `None`: no range limit.
    pub radius_m: Option<f64>,
    /// Use the log-distance RSSI model instead of the hard disc.
    pub rssi: bool,
    /// Path-loss exponent n (2 free space, 2.5-4 indoors).
    pub path_loss_exponent: f64,
    /// Standard deviation of the log-normal shadowing (dB).
    pub shadowing_db: f64,
    /// Independent loss probability of every message (beacons and offers).
    pub packet_loss: f64,
}

impl Default for RadioConfig {
    fn default() -> Self {
        RadioConfig { radius_m: Some(10.0), rssi: false, path_loss_exponent: 3.0, shadowing_db: 4.0, packet_loss: 0.0 }
    }
}

impl RadioConfig {
    pub fn check(&self, c: &mut Checker) {
        if let Some(r) = self.radius_m {
            c.range("radius_m", r, 0.0, 1e6);
        }
        c.range("path_loss_exponent", self.path_loss_exponent, 1.0, 10.0);
        c.range("shadowing_db", self.shadowing_db, 0.0, 40.0);
        c.range("packet_loss", self.packet_loss, 0.0, 1.0);
    }
}

/// The radio of a run, with its own random stream.
#[derive(Clone, Debug)]
pub struct Radio {
    cfg: RadioConfig,
    rng: SplitMix64,
}

impl Radio {
    pub fn new(cfg: RadioConfig, seed: u64) -> Radio {
        Radio { cfg, rng: SplitMix64::new(seed ^ 0x0AD1_0000) }
    }

    /// Does a message sent at `from` reach `to`?
    pub fn delivers(&mut self, from: &Pose, to: &Pose) -> bool {
        let d = from.distance_m(to);
        let in_range = match self.cfg.radius_m {
            None => true,
            Some(r) if !self.cfg.rssi => d <= r,
            Some(r) => {
                // Received power relative to the power at the median range R_c:
                // -10 n log10(d / R_c) + N(0, sigma); delivered when it is non-negative.
                let margin_db = -10.0 * self.cfg.path_loss_exponent * (d.max(0.1) / r.max(0.1)).log10();
                margin_db + self.cfg.shadowing_db * self.rng.normal() >= 0.0
            }
        };
        in_range && !(self.cfg.packet_loss > 0.0 && self.rng.next_f64() < self.cfg.packet_loss)
    }
}
