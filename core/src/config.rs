//! Validated configuration of the galleries and of the swarm exchange.
//!
//! Defaults are those of the reference implementation of Casao et al. (`docs/algorithm.md`);
//! fields marked *chosen* are ours. `serde` is used only to read these plain structs from a
//! config file (`deny_unknown_fields`, so a typo is an error, not a silent default);
//! [`GalleryConfig::validate`] and friends report every out-of-range value at once.

use serde::{Deserialize, Serialize};
use std::fmt;

/// Every bad value of a config, each as `field: what is wrong`.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub struct ConfigErrors(pub Vec<String>);

impl fmt::Display for ConfigErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "invalid config: {}", self.0.join("; "))
    }
}

/// Collects range violations so they can be reported together.
#[derive(Debug, Default)]
pub struct Checker {
    errors: Vec<String>,
    prefix: String,
}

impl Checker {
    pub fn new(prefix: &str) -> Checker {
        Checker { errors: Vec::new(), prefix: prefix.to_owned() }
    }
    fn push(&mut self, field: &str, msg: String) {
        self.errors.push(format!("{}{field}: {msg}", self.prefix));
    }
    /// `lo <= v <= hi` and finite.
    pub fn range(&mut self, field: &str, v: f64, lo: f64, hi: f64) {
        if !(v.is_finite() && v >= lo && v <= hi) {
            self.push(field, format!("{v} is not in [{lo}, {hi}]"));
        }
    }
    /// `lo < v <= hi` and finite.
    pub fn range_open_low(&mut self, field: &str, v: f64, lo: f64, hi: f64) {
        if !(v.is_finite() && v > lo && v <= hi) {
            self.push(field, format!("{v} is not in ({lo}, {hi}]"));
        }
    }
    pub fn at_least(&mut self, field: &str, v: usize, min: usize) {
        if v < min {
            self.push(field, format!("{v} is less than {min}"));
        }
    }
    pub fn check(&mut self, ok: bool, field: &str, msg: &str) {
        if !ok {
            self.push(field, msg.to_owned());
        }
    }
    /// Check a nested section, its fields named `prefix` + field.
    pub fn section(&mut self, prefix: &str, check: impl FnOnce(&mut Checker)) {
        let mut inner = Checker::new(&format!("{}{prefix}", self.prefix));
        check(&mut inner);
        self.errors.extend(inner.errors);
    }
    pub fn finish(self) -> Result<(), ConfigErrors> {
        if self.errors.is_empty() { Ok(()) } else { Err(ConfigErrors(self.errors)) }
    }
}

/// Which behaviour of the gallery a config asks for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Profile {
    /// The reference's decisions, plus this project's bounds (time-outs, buffer capacities) and
    /// its bootstrapping gates (README, "Choices and deviations").
    #[default]
    Default,
    /// The reference implementation of Casao et al. decision by decision (checked against its
    /// trace in `sim-harness/tests/data/oracle/`): joint weights `round(j / 18, 2)`, no
    /// initialisation time-out, unbounded unknown pool and candidates, and DBSCAN noise taken as
    /// a cluster when it has `min_class_size` rows, as the reference's `np.unique` over labels
    /// does. The fields that only bound or steer the default profile must keep their defaults.
    Reference,
}

impl Profile {
    pub fn as_str(self) -> &'static str {
        match self {
            Profile::Default => "default",
            Profile::Reference => "reference",
        }
    }
}

/// How offered vectors are encoded (`[exchange] precision`); ordered from the most bytes to the
/// fewest.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Full precision, as the paper's robots send them (4 bytes a value).
    F32,
    /// IEEE half precision (2 bytes a value).
    F16,
    /// *chosen* default: one byte a value, symmetric around zero with one f32 scale per vector
    /// (the vector's largest magnitude maps to 127). A unit vector of 512 values moves by about
    /// 1e-4 in cosine similarity; the measured scores moved by at most 0.001 (README, "The
    /// exchange").
    #[default]
    I8,
    /// Four bits a value after a fixed random rotation, with one f32 scale ([`crate::q4`]):
    /// 264 bytes for 512 values, a cosine of about 0.995 to the sender's vector. Against 8-bit
    /// offers it cost 0.000-0.009 strict CMC@1 on an unlimited link and gained 0.05 on a 25 kB/s
    /// link at R_c = 1.5 m (README, "The exchange"): for thin radios, not the default.
    Q4,
}

impl Precision {
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
            Precision::I8 => "i8",
            Precision::Q4 => "q4",
        }
    }
}

/// Which member the optimisation drops from a class over budget.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EvictionRule {
    /// The reference implementation: argmin of `gamma * H_loo(x) + (1 - gamma) * ln N * D_i(x)`,
    /// `H_loo(x)` the summed entropy of the other members after removing `x` (the reference
    /// writes it in bits with `log2 N`: the same order). With one class both terms vanish and
    /// the oldest member goes.
    #[default]
    Reference,
    /// The paper's Eq. 9 read literally: argmax of `gamma * H(x) * ln(1/N) - (1 - gamma) * D_i(x)`,
    /// `H(x)` the entropy of `x`'s own class probabilities.
    PaperEq9,
}

/// The Swarm-ReID open-world gallery (paper III-B; `docs/algorithm.md`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GalleryConfig {
    /// `default` or `reference` (see [`Profile`]).
    pub profile: Profile,
    /// J, the skeleton's joint count (17 COCO keypoints).
    pub joints_total: u8,
    /// Samples below this visible-joint fraction may be classified but never enter a candidate
    /// class or the unknown buffer.
    pub min_joint_fraction: f32,
    /// Initialisation: join the candidate class whose nearest member is within this distance.
    pub eps_init: f32,
    /// l: a candidate class of this size is promotable; also the minimum size of a DBSCAN
    /// cluster that becomes a candidate new class.
    pub min_class_size: usize,
    /// Initialisation ends when this many candidate classes are promotable...
    pub min_classes: usize,
    /// ...or (*chosen*, default profile) when this much time has passed since the first sample
    /// and at least one candidate is promotable: a robot may never see `min_classes` people.
    /// Two minutes, so a short run has a gallery; without `accept_max_distance` the few
    /// classes of an early end would absorb the newcomers (README, "Choices and deviations").
    pub init_timeout_secs: f64,
    /// nu, the softmax temperature.
    pub nu: f32,
    /// tau, the top-1 / top-2 probability ratio needed to accept a classification.
    pub tau: f32,
    /// *chosen*, default profile: also require the top class's centroid within this cosine
    /// distance (`"none"`: the ratio test alone, as in the paper and the reference). The ratio
    /// test has no absolute bound: a newcomer whose similarity gap between its two nearest
    /// classes reaches `nu ln tau` (0.069) is absorbed by the nearer one, and look-alikes are
    /// absorbed for good. 0.12 sits just above the 99th percentile (0.099) of a stored
    /// member's distance to its own class centroid on the oracle stream: it refuses only
    /// samples outside every class's spread. README, "Choices and deviations", has its
    /// measured effect.
    #[serde(with = "opt_limit")]
    pub accept_max_distance: Option<f64>,
    /// Run DBSCAN on the unknown buffer after this many new unknowns.
    pub cluster_every: usize,
    /// DBSCAN neighbourhood radius (cosine distance).
    pub dbscan_eps: f32,
    /// DBSCAN core-point threshold (the point itself included, as scikit-learn counts).
    pub dbscan_min_samples: usize,
    /// alpha: a new cluster closer than this (Eq. 5) to a class is merged into it.
    pub alpha_merge: f32,
    /// How many candidate classes Eq. 5 is evaluated against (the reference: 3).
    pub merge_candidates: usize,
    /// *chosen*: the unknown buffer's capacity; when full the oldest sample is dropped.
    pub unknown_capacity: usize,
    /// Apply the optimisation (diversity gate and memory budget).
    pub optimize: bool,
    /// Memory budget per class, in samples.
    pub memory_per_class: usize,
    /// gamma, the entropy / diversity balance of the eviction rule.
    pub gamma: f32,
    pub eviction: EvictionRule,
    /// *chosen*: with `optimize = false` a class still keeps at most this many members (oldest
    /// dropped first), so memory stays bounded on long runs.
    pub max_members_unoptimized: usize,
}

impl Default for GalleryConfig {
    fn default() -> Self {
        GalleryConfig {
            profile: Profile::Default,
            joints_total: 17,
            min_joint_fraction: 0.5,
            eps_init: 0.1,
            min_class_size: 20,
            min_classes: 20,
            init_timeout_secs: 120.0,
            nu: 0.1,
            tau: 2.0,
            accept_max_distance: Some(0.12),
            cluster_every: 100,
            dbscan_eps: 0.1,
            dbscan_min_samples: 2,
            alpha_merge: 0.1,
            merge_candidates: 3,
            unknown_capacity: 2000,
            optimize: true,
            memory_per_class: 50,
            gamma: 0.6,
            eviction: EvictionRule::Reference,
            max_members_unoptimized: 1000,
        }
    }
}

impl GalleryConfig {
    /// The most members a class holds: its bound (the memory budget with the optimisation,
    /// `max_members_unoptimized` without), and the one member over it before an eviction.
    pub fn class_bound(&self) -> usize {
        1 + if self.optimize { self.memory_per_class } else { self.max_members_unoptimized }
    }

    pub fn validate(&self) -> Result<(), ConfigErrors> {
        let mut c = Checker::new("gallery.");
        self.check(&mut c);
        c.finish()
    }

    pub fn check(&self, c: &mut Checker) {
        c.check(self.joints_total >= 1, "joints_total", "must be at least 1");
        c.range("min_joint_fraction", f64::from(self.min_joint_fraction), 0.0, 1.0);
        c.range("eps_init", f64::from(self.eps_init), 0.0, 2.0);
        c.at_least("min_class_size", self.min_class_size, 1);
        c.at_least("min_classes", self.min_classes, 1);
        c.range("init_timeout_secs", self.init_timeout_secs, 0.0, 1e9);
        // Below 0.01 exp(cos / nu) leaves the f64 range on the way to the softmax.
        c.range("nu", f64::from(self.nu), 0.01, 100.0);
        c.range("tau", f64::from(self.tau), 1.0, 1e6);
        if let Some(d) = self.accept_max_distance {
            c.range("accept_max_distance", d, 0.0, 2.0);
        }
        c.at_least("cluster_every", self.cluster_every, 1);
        c.range("dbscan_eps", f64::from(self.dbscan_eps), 0.0, 2.0);
        c.at_least("dbscan_min_samples", self.dbscan_min_samples, 1);
        c.range("alpha_merge", f64::from(self.alpha_merge), 0.0, 2.0);
        c.at_least("merge_candidates", self.merge_candidates, 1);
        c.at_least("unknown_capacity", self.unknown_capacity, 1);
        c.at_least("memory_per_class", self.memory_per_class, 2);
        c.range("gamma", f64::from(self.gamma), 0.0, 1.0);
        c.at_least("max_members_unoptimized", self.max_members_unoptimized, 1);
        if self.profile == Profile::Reference {
            // These only bound or steer the default profile: a value other than the default
            // would be silently ignored, so it is an error.
            let d = GalleryConfig::default();
            let only_default = [
                ("init_timeout_secs", self.init_timeout_secs != d.init_timeout_secs),
                ("unknown_capacity", self.unknown_capacity != d.unknown_capacity),
                ("accept_max_distance", self.accept_max_distance != d.accept_max_distance),
            ];
            for (field, set) in only_default {
                c.check(!set, field, "has no effect with profile = \"reference\" (leave it at its default)");
            }
        }
    }

    /// The visible-joint fraction of a sample: `j / J`, or under the reference profile its
    /// `round(j / 18, 2)` of an 18-joint (OpenPose) skeleton.
    pub(crate) fn joint_fraction(&self, joints: u8) -> f32 {
        match self.profile {
            Profile::Default => f32::from(joints) / f32::from(self.joints_total),
            // 100 j / 18 is never a half, so rounding the f64 agrees with Python's round().
            Profile::Reference => ((f64::from(joints) * 100.0 / 18.0).round() / 100.0) as f32,
        }
    }

    /// Whether a sample's joints pass the person filter's quality bar (candidates and the
    /// unknown buffer).
    pub(crate) fn good_joints(&self, joints: u8) -> bool {
        self.joint_fraction(joints) >= self.min_joint_fraction
    }

    /// The initialisation time-out, if this profile has one.
    pub(crate) fn init_timeout(&self) -> Option<f64> {
        (self.profile == Profile::Default).then_some(self.init_timeout_secs)
    }

    /// The absolute acceptance gate, if this profile has one.
    pub(crate) fn accept_gate(&self) -> Option<f64> {
        self.accept_max_distance.filter(|_| self.profile == Profile::Default)
    }

    /// Samples the unknown buffer (and the candidates) may hold, if bounded.
    pub(crate) fn pending_capacity(&self) -> Option<usize> {
        (self.profile == Profile::Default).then_some(self.unknown_capacity)
    }
}

/// The baseline of Kegeleirs et al. (`docs/algorithm.md`, "Baseline").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BaselineConfig {
    pub joints_total: u8,
    /// theta (*chosen*, BoT-SORT's appearance threshold): join the nearest cluster if its
    /// centroid is closer than this cosine distance, on ingestion and on fusion.
    pub theta: f32,
    /// Follow the tracker: a sample of a track already bound to a cluster joins that cluster.
    pub use_tracks: bool,
    /// *chosen*: members kept per cluster for the gallery (oldest dropped first); the centroid
    /// still averages every sample the cluster ever took.
    pub memory_per_cluster: usize,
    /// *chosen*: at most this many live track bindings (oldest forgotten first).
    pub max_tracks: usize,
}

impl Default for BaselineConfig {
    fn default() -> Self {
        BaselineConfig { joints_total: 17, theta: 0.25, use_tracks: true, memory_per_cluster: 100, max_tracks: 4096 }
    }
}

impl BaselineConfig {
    pub fn validate(&self) -> Result<(), ConfigErrors> {
        let mut c = Checker::new("baseline.");
        self.check(&mut c);
        c.finish()
    }
    pub fn check(&self, c: &mut Checker) {
        c.check(self.joints_total >= 1, "joints_total", "must be at least 1");
        c.range("theta", f64::from(self.theta), 0.0, 2.0);
        c.at_least("memory_per_cluster", self.memory_per_cluster, 1);
        c.at_least("max_tracks", self.max_tracks, 1);
    }
}

/// What offers carry and how merges stay bounded (paper III-C; `docs/algorithm.md`, "Exchange"; all *chosen*).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExchangeConfig {
    /// Members shared per class (the most diverse ones).
    pub k_share: usize,
    /// At most this many classes in one offer (the most recently updated first).
    pub max_classes_per_offer: usize,
    /// At most this many unknowns in one offer (the oldest unsent first).
    pub max_unknowns_per_offer: usize,
    /// How offered vectors (members, centroids, unknowns) are encoded; the receiver decodes,
    /// validates and normalises them as it does its own observations.
    pub precision: Precision,
    /// *chosen*: a class's new diverse members are offered once at least this share of its
    /// `k_share` most diverse are new to its peers (a material change, not the churn of one
    /// member in and out); 0: every new diverse member at the next offer.
    pub republish_fraction: f64,
    /// Remote class ids remembered for idempotent re-merges (oldest forgotten first).
    pub max_aliases: usize,
    /// Remote observations remembered so a re-offered sample is not taken twice (oldest
    /// forgotten first).
    pub max_seen: usize,
}

impl Default for ExchangeConfig {
    fn default() -> Self {
        ExchangeConfig {
            k_share: 10,
            max_classes_per_offer: 256,
            max_unknowns_per_offer: 256,
            precision: Precision::I8,
            republish_fraction: 0.5,
            max_aliases: 8192,
            max_seen: 262_144,
        }
    }
}

impl ExchangeConfig {
    pub fn validate(&self) -> Result<(), ConfigErrors> {
        let mut c = Checker::new("exchange.");
        self.check(&mut c);
        c.finish()
    }
    pub fn check(&self, c: &mut Checker) {
        c.at_least("k_share", self.k_share, 1);
        c.at_least("max_classes_per_offer", self.max_classes_per_offer, 1);
        c.range("republish_fraction", self.republish_fraction, 0.0, 1.0);
        c.at_least("max_aliases", self.max_aliases, 1);
        c.at_least("max_seen", self.max_seen, 1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        GalleryConfig::default().validate().unwrap();
        BaselineConfig::default().validate().unwrap();
        ExchangeConfig::default().validate().unwrap();
    }

    #[test]
    fn the_reference_joint_fractions_are_its_table() {
        let cfg = GalleryConfig { profile: Profile::Reference, ..GalleryConfig::default() };
        let table =
            [0.0, 0.06, 0.11, 0.17, 0.22, 0.28, 0.33, 0.39, 0.44, 0.50, 0.56, 0.61, 0.67, 0.72, 0.78, 0.83, 0.89, 0.94];
        for (j, &want) in table.iter().enumerate() {
            assert_eq!(cfg.joint_fraction(j as u8), want as f32, "j = {j}");
        }
        // Both profiles gate at 9 joints (0.5 of 18 after rounding, 8.5 of 17).
        let default = GalleryConfig::default();
        for j in 0..=17u8 {
            assert_eq!(cfg.good_joints(j), j >= 9);
            assert_eq!(default.good_joints(j), j >= 9);
        }
    }

    #[test]
    fn the_reference_profile_refuses_the_default_profiles_bounds() {
        let cfg = GalleryConfig {
            profile: Profile::Reference,
            init_timeout_secs: 60.0,
            unknown_capacity: 10,
            ..GalleryConfig::default()
        };
        let err = cfg.validate().unwrap_err();
        assert_eq!(err.0.len(), 2, "{err}");
        assert!(err.to_string().contains("gallery.init_timeout_secs: has no effect"), "{err}");
        GalleryConfig { profile: Profile::Reference, ..GalleryConfig::default() }.validate().unwrap();
    }

    #[test]
    fn every_bad_value_is_reported_at_once() {
        let cfg = GalleryConfig { nu: 0.0, tau: 0.5, memory_per_class: 1, gamma: f32::NAN, ..Default::default() };
        let err = cfg.validate().unwrap_err();
        assert_eq!(err.0.len(), 4, "{err}");
        for f in ["gallery.nu", "gallery.tau", "gallery.memory_per_class", "gallery.gamma"] {
            assert!(err.to_string().contains(f), "{err} lacks {f}");
        }
    }
}

/// Serde for an optional distance where `None` means "no limit": written as the string
/// `"none"` (TOML has no null, so an omitted key would silently take the default instead).
pub mod opt_limit {
    use serde::{Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
        super::opt_word::serialize(v, s, "none")
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
        super::opt_word::deserialize(d, "none")
    }
}

/// An optional rate: a number, or the word "unlimited" for `None`.
pub mod opt_unlimited {
    use serde::{Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
        super::opt_word::serialize(v, s, "unlimited")
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
        super::opt_word::deserialize(d, "unlimited")
    }
}

/// An optional number written as a number, or as one word for `None`.
mod opt_word {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<f64>, s: S, word: &str) -> Result<S::Ok, S::Error> {
        match v {
            Some(x) => s.serialize_f64(*x),
            None => s.serialize_str(word),
        }
    }

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Raw {
        Number(f64),
        Text(String),
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D, word: &str) -> Result<Option<f64>, D::Error> {
        match Raw::deserialize(d)? {
            Raw::Number(x) => Ok(Some(x)),
            Raw::Text(t) if t == word => Ok(None),
            Raw::Text(t) => Err(serde::de::Error::custom(format!("expected a number or \"{word}\", found {t:?}"))),
        }
    }
}
