//! The radio gate between robots: a hard disc of radius R_c, or a log-distance path-loss model
//! with seeded log-normal shadowing whose median range is R_c; then independent packet loss.
//! `radius_m = None` is a radio without range limit.
//!
//! Every decision is a pure function of (seed, message kind, sender, receiver, time, poses): the
//! random draws come from a hash of those, not from a stream. So the in-process swarm and N
//! daemons, which see the messages in different orders, drop exactly the same messages, and the
//! sender and the receiver of a message, who both apply the gate, always agree.

use crate::config::Checker;
use crate::ids::{RobotId, SimTime};
use crate::node::Pose;
use crate::synth::SplitMix64;
use serde::{Deserialize, Serialize};

/// *chosen*: 250 kB/s (2 Mbit/s) per link: what one pair of robots can expect from a shared
/// 802.11 channel at the edge of range, with several robots and their video on the same air
/// (README, "The radio"). The paper's grid runs `unlimited`.
pub const DEFAULT_LINK_BYTES_PER_SEC: f64 = 250_000.0;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RadioConfig {
    /// R_c (m); `None`: no range limit.
    #[serde(with = "crate::config::opt_limit")]
    pub radius_m: Option<f64>,
    /// Use the log-distance RSSI model instead of the hard disc.
    pub rssi: bool,
    /// Path-loss exponent n (2 free space, 2.5-4 indoors).
    pub path_loss_exponent: f64,
    /// Standard deviation of the log-normal shadowing (dB).
    pub shadowing_db: f64,
    /// Independent loss probability of every message (beacons and offers).
    pub packet_loss: f64,
    /// Per-link capacity for offers (bytes/s, each direction), accrued while a meeting lasts;
    /// `None` ("unlimited"): an offer crosses in the instant it is made.
    #[serde(with = "crate::config::opt_unlimited")]
    pub link_bytes_per_sec: Option<f64>,
    /// `[radio.partition]`: for a while, the swarm is split in two halves that cannot hear each
    /// other (a wall, a tunnel, a relay down); none by default.
    pub partition: Option<Partition>,
}

/// A split of the swarm: from `from_secs` until `until_secs`, no message crosses between the
/// robots with ids below `split` and the others.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Partition {
    pub from_secs: f64,
    pub until_secs: f64,
    pub split: u32,
}

impl Partition {
    /// Whether the partition stands between `a` and `b` at `at`.
    pub fn separates(&self, a: RobotId, b: RobotId, at: SimTime) -> bool {
        let t = at.as_secs_f64();
        t >= self.from_secs && t < self.until_secs && (a.0 < self.split) != (b.0 < self.split)
    }
}

impl Default for RadioConfig {
    fn default() -> Self {
        RadioConfig {
            radius_m: Some(10.0),
            rssi: false,
            path_loss_exponent: 3.0,
            shadowing_db: 4.0,
            packet_loss: 0.0,
            link_bytes_per_sec: Some(DEFAULT_LINK_BYTES_PER_SEC),
            partition: None,
        }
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
        if let Some(p) = &self.partition {
            c.range("partition.from_secs", p.from_secs, 0.0, 1e9);
            c.range("partition.until_secs", p.until_secs, 0.0, 1e9);
            c.check(p.from_secs < p.until_secs, "partition.until_secs", "must come after from_secs");
            c.check(p.split > 0, "partition.split", "must leave a robot on each side (at least 1)");
        }
        if let Some(r) = self.link_bytes_per_sec {
            c.range_open_low("link_bytes_per_sec", r, 0.0, 1e12);
        }
    }

    /// A radio that delivers everything (what a daemon on a real robot runs: the real radio
    /// is the gate there).
    pub fn open() -> RadioConfig {
        RadioConfig { radius_m: None, link_bytes_per_sec: None, ..RadioConfig::default() }
    }
}

/// What kind of message crosses the radio (each kind draws its own fate).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Beacon = 1,
    Offer = 2,
}

/// One message: who sends to whom, when, and what.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Link {
    pub kind: Kind,
    pub from: RobotId,
    pub to: RobotId,
    pub at: SimTime,
}

/// The radio of a run.
#[derive(Clone, Debug)]
pub struct Radio {
    cfg: RadioConfig,
    seed: u64,
}

impl Radio {
    pub fn new(cfg: RadioConfig, seed: u64) -> Radio {
        Radio { cfg, seed: seed ^ 0x0AD1_0000 }
    }

    pub fn config(&self) -> &RadioConfig {
        &self.cfg
    }

    /// Does the message `link`, sent at `from`, reach `to`?
    pub fn delivers(&self, link: Link, from: &Pose, to: &Pose) -> bool {
        let mut rng = SplitMix64::new(
            self.seed
                ^ (link.kind as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                ^ u64::from(link.from.0).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
                ^ u64::from(link.to.0).wrapping_mul(0x1656_67B1_9E37_79F9)
                ^ link.at.0.wrapping_mul(0x27D4_EB2F_1656_67C5),
        );
        if self.cfg.partition.is_some_and(|p| p.separates(link.from, link.to, link.at)) {
            return false;
        }
        let d = from.distance_m(to);
        let in_range = match self.cfg.radius_m {
            None => true,
            Some(r) if !self.cfg.rssi => d <= r,
            Some(r) => {
                // Received power relative to the power at the median range R_c:
                // -10 n log10(d / R_c) + N(0, sigma); delivered when it is non-negative.
                let margin_db = -10.0 * self.cfg.path_loss_exponent * (d.max(0.1) / r.max(0.1)).log10();
                margin_db + self.cfg.shadowing_db * rng.normal() >= 0.0
            }
        };
        in_range && !(self.cfg.packet_loss > 0.0 && rng.next_f64() < self.cfg.packet_loss)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(x: f64) -> Pose {
        Pose { x_m: x, y_m: 0.0, heading_rad: 0.0 }
    }

    #[test]
    fn a_decision_depends_on_the_message_not_on_the_order_of_calls() {
        let cfg = RadioConfig { rssi: true, packet_loss: 0.3, ..RadioConfig::default() };
        let radio = Radio::new(cfg, 7);
        let links: Vec<Link> = (0..200)
            .map(|t| Link { kind: Kind::Offer, from: RobotId(t % 3), to: RobotId(3), at: SimTime(t as u64 * 200_000) })
            .collect();
        let forward: Vec<bool> = links.iter().map(|&l| radio.delivers(l, &at(0.0), &at(9.0))).collect();
        let backward: Vec<bool> = links.iter().rev().map(|&l| radio.delivers(l, &at(0.0), &at(9.0))).collect();
        assert_eq!(forward, backward.into_iter().rev().collect::<Vec<_>>());
        // Near the median range with 30 % loss, some but not all get through.
        let through = forward.iter().filter(|&&d| d).count();
        assert!((30..170).contains(&through), "{through}");
    }

    #[test]
    fn a_partition_cuts_the_swarm_in_two_for_its_window_only() {
        let p = Partition { from_secs: 10.0, until_secs: 20.0, split: 2 };
        let cfg = RadioConfig { radius_m: None, partition: Some(p), ..RadioConfig::default() };
        let radio = Radio::new(cfg, 1);
        let link = |from: u32, to: u32, t: f64| Link {
            kind: Kind::Beacon,
            from: RobotId(from),
            to: RobotId(to),
            at: SimTime((t * 1e6) as u64),
        };
        let here = at(0.0);
        assert!(radio.delivers(link(0, 3, 9.9), &here, &here), "before");
        assert!(!radio.delivers(link(0, 3, 10.0), &here, &here), "across, during");
        assert!(!radio.delivers(link(3, 1, 15.0), &here, &here), "across, the other way");
        assert!(radio.delivers(link(0, 1, 15.0), &here, &here), "within a half");
        assert!(radio.delivers(link(2, 3, 15.0), &here, &here), "within the other half");
        assert!(radio.delivers(link(0, 3, 20.0), &here, &here), "healed");
        let text = toml::to_string(&radio.config().clone()).unwrap();
        assert_eq!(toml::from_str::<RadioConfig>(&text).unwrap().partition, Some(p), "{text}");
        let mut c = Checker::new("");
        RadioConfig {
            partition: Some(Partition { from_secs: 5.0, until_secs: 5.0, split: 0 }),
            ..RadioConfig::default()
        }
        .check(&mut c);
        assert_eq!(c.finish().map_err(|e| e.0.len()), Err(2));
    }

    #[test]
    fn no_limit_survives_a_config_file() {
        let cfg = RadioConfig { radius_m: None, ..RadioConfig::default() };
        let text = toml::to_string(&cfg).unwrap();
        assert!(text.contains("radius_m = \"none\""), "{text}");
        assert_eq!(toml::from_str::<RadioConfig>(&text).unwrap(), cfg);
        assert_eq!(toml::from_str::<RadioConfig>("radius_m = 4.5").unwrap().radius_m, Some(4.5));
        assert!(toml::from_str::<RadioConfig>("radius_m = \"far\"").is_err());
    }

    #[test]
    fn unlimited_capacity_survives_a_config_file() {
        let cfg = RadioConfig { link_bytes_per_sec: None, ..RadioConfig::default() };
        let text = toml::to_string(&cfg).unwrap();
        assert!(text.contains("link_bytes_per_sec = \"unlimited\""), "{text}");
        assert_eq!(toml::from_str::<RadioConfig>(&text).unwrap(), cfg);
        assert_eq!(toml::from_str::<RadioConfig>("link_bytes_per_sec = 25000").unwrap().link_bytes_per_sec, Some(25e3));
        let zero = RadioConfig { link_bytes_per_sec: Some(0.0), ..RadioConfig::default() };
        let mut c = Checker::new("radio.");
        zero.check(&mut c);
        assert!(c.finish().unwrap_err().to_string().contains("link_bytes_per_sec"));
    }

    #[test]
    fn the_disc_is_a_hard_edge() {
        let radio = Radio::new(RadioConfig::default(), 1);
        let l = Link { kind: Kind::Beacon, from: RobotId(0), to: RobotId(1), at: SimTime(0) };
        assert!(radio.delivers(l, &at(0.0), &at(10.0)));
        assert!(!radio.delivers(l, &at(0.0), &at(10.01)));
    }
}
