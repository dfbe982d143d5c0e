//! The daemon's configuration: a TOML file, then `SWARM_REID_*` environment variables, then
//! command-line flags, each layer overriding the one before; then one validation that reports
//! every bad value at once (ripgrep's low/high args, linkerd's config).
//!
//! Layering works on a TOML table: the file is parsed into a table, environment variables and
//! `--set` flags are written into it by dotted key (`SWARM_REID_GALLERY__DBSCAN_EPS=0.2` is
//! `gallery.dbscan_eps = 0.2`), and only then is the table turned into [`DaemonConfig`], field
//! by field, so a type error in one section does not hide the errors of the others. zenoh's own
//! settings stay in zenoh's JSON5 format (`zenoh.config_file`), not re-modelled here.

use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::PathBuf;
use swarm_reid_core::config::Checker;
use swarm_reid_core::radio::RadioConfig;
use swarm_reid_core::{BaselineConfig, ExchangeConfig, GalleryConfig, Method, NodeConfig};
use swarm_reid_proto::contract::ZENOH_AUTOCONNECT;

use crate::ingest::{PoseConfig, SourceConfig};
use crate::perception::PerceptionConfig;

/// Environment variables with this prefix are config keys.
pub const ENV_PREFIX: &str = "SWARM_REID_";

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LogFormat {
    #[default]
    Plain,
    Json,
}

/// zenoh settings the daemon sets itself. Without `config_file`, unset fields take the safe
/// defaults of [`ZenohSettings::effective`]; with it, the endpoints and gossip set here override
/// the file and the unset ones are the file's. Multicast scouting is always ours: off, on `lo`,
/// unless set here, whatever the file says (zenoh's own default, interface "auto", sends
/// scouting packets out of every network card, and a file written for TLS or access control
/// rarely thinks of it).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohSettings {
    /// zenoh's own JSON5 config (TLS, access control, ...), read first.
    pub config_file: Option<PathBuf>,
    /// `peer` (the default: robots link to each other directly), or `client` (everything goes
    /// through the router it connects to: a swarm of many robots on one router).
    pub mode: Option<ZenohMode>,
    /// Endpoints to listen on (default: `tcp/127.0.0.1:0`; a robot sets its radio interface).
    pub listen: Option<Vec<String>>,
    /// Seed peers or a router (default: none).
    pub connect: Option<Vec<String>>,
    /// Multicast scouting (default: off), and its interface (default `lo`: never zenoh's
    /// "auto", which sends scouting packets out of every network card).
    pub multicast: Option<bool>,
    pub multicast_interface: Option<String>,
    /// Peers tell each other about peers (default: on): with multicast off this builds the full
    /// mesh from one seed (zenoh peers do not forward for each other).
    pub gossip: Option<bool>,
}

/// The zenoh mode of a daemon.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ZenohMode {
    #[default]
    Peer,
    Client,
}

impl ZenohSettings {
    /// `(key, JSON5 value)` pairs to write into zenoh's config.
    pub fn effective(&self) -> Vec<(&'static str, String)> {
        // Strings and lists of strings always serialise.
        fn js<T: Serialize>(v: &T) -> String {
            serde_json::to_string(v).unwrap_or_default()
        }
        let file = self.config_file.is_some();
        let mut out = vec![("mode", js(&self.mode.unwrap_or_default()))];
        let mut put = |key: &'static str, v: Option<String>, default: String| match (v, file) {
            (Some(v), _) => out.push((key, v)),
            (None, false) => out.push((key, default)),
            (None, true) => {}
        };
        put("listen/endpoints", self.listen.as_ref().map(js), js(&["tcp/127.0.0.1:0"]));
        put("connect/endpoints", self.connect.as_ref().map(js), "[]".into());
        put("scouting/gossip/enabled", self.gossip.map(|v| js(&v)), "true".into());
        out.push(("scouting/multicast/enabled", self.multicast.map_or("false".into(), |v| js(&v))));
        out.push(("scouting/multicast/interface", self.multicast_interface.as_ref().map_or(js(&"lo"), js)));
        // Only the peer with the greater id dials a peer it learns of, by gossip or multicast:
        // two peers that dial each other at once under user/password auth can end up
        // unconnected for good in zenoh 1.10 (eclipse-zenoh/zenoh#2577). Always set, file or
        // not, since a file written for TLS or auth rarely thinks of it.
        for key in ["scouting/gossip/autoconnect_strategy", "scouting/multicast/autoconnect_strategy"] {
            out.push((key, ZENOH_AUTOCONNECT.into()));
        }
        out
    }
}

/// The radio gate and its seed (the seed of the run, so that every daemon and the in-process
/// swarm drop the same messages).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[derive(Default)]
pub struct GateSettings {
    /// Off on a real robot, where the real radio is the gate.
    pub enabled: bool,
    pub seed: u64,
    /// `[gate.radio]`: the disc or RSSI model of the run.
    pub radio: RadioConfig,
}

/// Everything the daemon needs, validated by [`DaemonConfig::validate`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DaemonConfig {
    pub robot_id: u32,
    pub method: Method,
    /// Embedding dimension.
    pub dim: usize,
    pub log_format: LogFormat,
    /// `tracing` filter (`RUST_LOG` syntax), e.g. `info` or `swarm_reid_daemon=debug`.
    pub log: String,
    /// Prometheus endpoint (`/metrics`); port 0 picks a free port (printed at start).
    pub metrics_listen: SocketAddr,
    /// Where the gallery snapshot is kept; none: no persistence.
    pub snapshot_dir: Option<PathBuf>,
    /// Wall-clock period of the snapshot writes (one more is written at shutdown).
    pub snapshot_every_secs: f64,
    /// How long a lockstep step waits for a peer's beacon or exchange before going on without it.
    pub step_wait_secs: f64,
    pub node: NodeConfig,
    pub gate: GateSettings,
    pub zenoh: ZenohSettings,
    pub gallery: GalleryConfig,
    pub baseline: BaselineConfig,
    pub exchange: ExchangeConfig,
    /// `[source]`: the world (default) or a camera source, which makes the daemon free-running.
    pub source: SourceConfig,
    /// `[pose]`: the robot's pose for camera sources.
    pub pose: PoseConfig,
    /// `[perception]`: the models for camera sources.
    pub perception: PerceptionConfig,
    /// `[output]`: the people to the robot's software beyond zenoh (ROS 2).
    pub output: crate::output::OutputConfig,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        DaemonConfig {
            robot_id: 0,
            method: Method::SwarmReid,
            dim: 512,
            log_format: LogFormat::Plain,
            log: "info".into(),
            metrics_listen: SocketAddr::from(([127, 0, 0, 1], 9464)),
            snapshot_dir: None,
            snapshot_every_secs: 5.0,
            step_wait_secs: 5.0,
            // The radio gate (when on) decides who is in range; the node trusts it.
            node: NodeConfig::default(),
            gate: GateSettings::default(),
            zenoh: ZenohSettings::default(),
            gallery: GalleryConfig::default(),
            baseline: BaselineConfig::default(),
            exchange: ExchangeConfig::default(),
            source: SourceConfig::default(),
            pose: PoseConfig::default(),
            perception: PerceptionConfig::default(),
            output: crate::output::OutputConfig::default(),
        }
    }
}

/// Every problem with a configuration, one per line.
#[derive(Debug, thiserror::Error)]
#[error("invalid configuration:\n  {}", .0.join("\n  "))]
pub struct ConfigError(pub Vec<String>);

/// The layers, lowest first.
#[derive(Clone, Debug, Default)]
pub struct Layers {
    /// `--config FILE`.
    pub file: Option<PathBuf>,
    /// `(name, value)` of the environment, unfiltered (the prefix is applied here).
    pub env: Vec<(String, String)>,
    /// `--set key=value` and the dedicated flags, in order.
    pub overrides: Vec<(String, String)>,
}

impl DaemonConfig {
    /// Build from the layers and validate; every problem at once.
    pub fn load(layers: &Layers) -> Result<DaemonConfig, ConfigError> {
        let mut errors = Vec::new();
        let mut table = match &layers.file {
            None => toml::Table::new(),
            Some(path) => match std::fs::read_to_string(path) {
                Err(e) => return Err(ConfigError(vec![format!("{}: cannot read: {e}", path.display())])),
                Ok(text) => match text.parse::<toml::Table>() {
                    Ok(t) => t,
                    Err(e) => return Err(ConfigError(vec![format!("{}: {}", path.display(), e.message())])),
                },
            },
        };
        let mut env: Vec<&(String, String)> = layers.env.iter().filter(|(k, _)| k.starts_with(ENV_PREFIX)).collect();
        env.sort();
        for (name, value) in env {
            let key = name[ENV_PREFIX.len()..].to_ascii_lowercase().replace("__", ".");
            set_dotted(&mut table, &key, value, &format!("${name}"), &mut errors);
        }
        for (key, value) in &layers.overrides {
            set_dotted(&mut table, key, value, &format!("--set {key}"), &mut errors);
        }
        let cfg = from_table(table, &mut errors);
        if let Err(e) = cfg.validate() {
            errors.extend(e.0);
        }
        if errors.is_empty() { Ok(cfg) } else { Err(ConfigError(errors)) }
    }

    /// Range and consistency checks, every one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let mut c = Checker::new("");
        c.range("dim", self.dim as f64, 1.0, 65_536.0);
        c.range_open_low("snapshot_every_secs", self.snapshot_every_secs, 0.0, 86_400.0);
        c.range_open_low("step_wait_secs", self.step_wait_secs, 0.0, 3_600.0);
        c.section("node.", |c| self.node.check(c));
        c.section("gate.", |c| self.gate.radio.check(c));
        c.section("gallery.", |c| self.gallery.check(c));
        c.section("baseline.", |c| self.baseline.check(c));
        c.section("exchange.", |c| self.exchange.check(c));
        c.section("source.", |c| self.source.check(c));
        c.section("pose.", |c| self.pose.check(c));
        c.section("perception.", |c| self.perception.check(c));
        c.section("output.", |c| self.output.check(c));
        let mut errors: Vec<String> = match c.finish() {
            Ok(()) => Vec::new(),
            Err(e) => e.0.iter().map(ToString::to_string).collect(),
        };
        if let Err(e) = tracing_subscriber::EnvFilter::try_new(&self.log) {
            errors.push(format!("log: {e}"));
        }
        if self.zenoh.config_file.is_none()
            && self.zenoh.listen.as_ref().is_some_and(Vec::is_empty)
            && self.zenoh.connect.as_ref().is_none_or(Vec::is_empty)
            && self.zenoh.multicast != Some(true)
        {
            errors.push("zenoh: no listen, no connect and no multicast: this daemon could never meet a peer".into());
        }
        if errors.is_empty() { Ok(()) } else { Err(ConfigError(errors)) }
    }
}

/// `a.b.c = value`, the value read as TOML when it parses as such (numbers, booleans, arrays),
/// else as a string.
fn set_dotted(table: &mut toml::Table, key: &str, value: &str, origin: &str, errors: &mut Vec<String>) {
    let parsed = format!("v = {value}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    let mut parts: Vec<&str> = key.split('.').collect();
    let Some(last) = parts.pop().filter(|l| !l.is_empty()) else {
        errors.push(format!("{origin}: empty key"));
        return;
    };
    let mut t = table;
    for p in parts {
        let entry = t.entry(p.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        match entry {
            toml::Value::Table(inner) => t = inner,
            _ => {
                errors.push(format!("{origin}: {p} is not a section"));
                return;
            }
        }
    }
    t.insert(last.to_string(), parsed);
}

/// Field by field, so that one bad section does not hide the others.
fn from_table(mut table: toml::Table, errors: &mut Vec<String>) -> DaemonConfig {
    fn take<T: serde::de::DeserializeOwned>(
        table: &mut toml::Table,
        key: &str,
        into: &mut T,
        errors: &mut Vec<String>,
    ) {
        if let Some(v) = table.remove(key) {
            match v.try_into::<T>() {
                Ok(x) => *into = x,
                Err(e) => errors.push(format!("{key}: {}", e.message())),
            }
        }
    }
    let mut c = DaemonConfig::default();
    take(&mut table, "robot_id", &mut c.robot_id, errors);
    take(&mut table, "method", &mut c.method, errors);
    take(&mut table, "dim", &mut c.dim, errors);
    take(&mut table, "log_format", &mut c.log_format, errors);
    take(&mut table, "log", &mut c.log, errors);
    take(&mut table, "metrics_listen", &mut c.metrics_listen, errors);
    take(&mut table, "snapshot_dir", &mut c.snapshot_dir, errors);
    take(&mut table, "snapshot_every_secs", &mut c.snapshot_every_secs, errors);
    take(&mut table, "step_wait_secs", &mut c.step_wait_secs, errors);
    take(&mut table, "node", &mut c.node, errors);
    take(&mut table, "gate", &mut c.gate, errors);
    take(&mut table, "zenoh", &mut c.zenoh, errors);
    take(&mut table, "gallery", &mut c.gallery, errors);
    take(&mut table, "baseline", &mut c.baseline, errors);
    take(&mut table, "exchange", &mut c.exchange, errors);
    take(&mut table, "source", &mut c.source, errors);
    take(&mut table, "pose", &mut c.pose, errors);
    take(&mut table, "perception", &mut c.perception, errors);
    take(&mut table, "output", &mut c.output, errors);
    let mut unknown: Vec<&String> = table.keys().collect();
    unknown.sort();
    errors.extend(unknown.into_iter().map(|k| format!("{k}: unknown setting")));
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layers(overrides: &[(&str, &str)]) -> Layers {
        Layers {
            overrides: overrides.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
            ..Layers::default()
        }
    }

    #[test]
    fn the_example_config_in_deploy_parses() {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy/robot.toml");
        let cfg = DaemonConfig::load(&Layers { file: Some(path), ..Layers::default() }).unwrap();
        assert_eq!(cfg.robot_id, 1);
        assert!(cfg.snapshot_dir.is_some());
        assert_eq!(cfg.exchange.precision, swarm_reid_core::Precision::I8);
        // The 4-bit offers a thin radio wants, by `--set` as by the file.
        let q4 = DaemonConfig::load(&layers(&[("exchange.precision", "\"q4\"")])).unwrap();
        assert_eq!(q4.exchange.precision, swarm_reid_core::Precision::Q4);
        let k8s = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy/k8s/robot.toml");
        DaemonConfig::load(&Layers { file: Some(k8s), ..Layers::default() }).unwrap();
        let camera = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy/robot-camera.toml");
        let cam = DaemonConfig::load(&Layers { file: Some(camera), ..Layers::default() }).unwrap();
        assert_eq!(cam.source.kind, crate::ingest::SourceKind::Ros2);
        assert_eq!(cam.source.image_key(), "0/camera/image_raw/sensor_msgs::msg::dds_::Image_/*");
        assert!(cam.pose.key.is_some());
    }

    #[test]
    fn camera_settings_out_of_range_are_reported() {
        let err = DaemonConfig::load(&layers(&[
            ("source.kind", "\"images\""),
            ("source.rate_hz", "0"),
            ("perception.detector.input_size", "100"),
            ("perception.detector.score_threshold", "1.5"),
            ("perception.embedder.batch", "0"),
        ]))
        .unwrap_err();
        let text = err.to_string();
        for needle in [
            "source.folder",
            "source.rate_hz",
            "perception.detector.input_size",
            "perception.detector.score_threshold",
            "perception.embedder.batch",
        ] {
            assert!(text.contains(needle), "{needle} missing from:\n{text}");
        }
    }

    #[test]
    fn environment_overrides_file_and_flags_override_environment() {
        let dir = std::env::temp_dir().join(format!("swarm-reid-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("c.toml");
        std::fs::write(&file, "robot_id = 1\ndim = 64\n[gallery]\ndbscan_eps = 0.2\n").unwrap();
        let l = Layers {
            file: Some(file),
            env: vec![
                ("SWARM_REID_ROBOT_ID".into(), "2".into()),
                ("SWARM_REID_GALLERY__DBSCAN_EPS".into(), "0.25".into()),
                ("HOME".into(), "/root".into()),
            ],
            overrides: vec![("robot_id".into(), "3".into())],
        };
        let cfg = DaemonConfig::load(&l).unwrap();
        assert_eq!((cfg.robot_id, cfg.dim, cfg.gallery.dbscan_eps), (3, 64, 0.25));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn every_bad_value_is_reported_at_once() {
        let err = DaemonConfig::load(&layers(&[
            ("robot_id", "minus one"),
            ("gallery.dbscan_eps", "7"),
            ("snapshot_every_secs", "0"),
            ("no_such_thing", "1"),
            ("log", "[[["),
        ]))
        .unwrap_err();
        let text = err.to_string();
        for needle in ["robot_id", "gallery.dbscan_eps", "snapshot_every_secs", "no_such_thing", "log:"] {
            assert!(text.contains(needle), "{needle} missing from:\n{text}");
        }
        assert_eq!(err.0.len(), 5, "{text}");
    }

    #[test]
    fn defaults_stay_on_loopback() {
        let cfg = DaemonConfig::default();
        let z: std::collections::BTreeMap<_, _> = cfg.zenoh.effective().into_iter().collect();
        assert_eq!(z["listen/endpoints"], r#"["tcp/127.0.0.1:0"]"#);
        assert_eq!(z["scouting/multicast/enabled"], "false");
        assert_eq!(z["scouting/multicast/interface"], r#""lo""#);
        assert_eq!(z["scouting/gossip/enabled"], "true");
        assert!(cfg.metrics_listen.ip().is_loopback());
        // With zenoh's own file, only what is set here overrides it, but multicast scouting
        // stays off (on lo) unless set here.
        let with_file = ZenohSettings {
            config_file: Some("z.json5".into()),
            connect: Some(vec!["tls/127.0.0.1:7447".into()]),
            ..ZenohSettings::default()
        };
        let pairs = |v: &[(&'static str, &str)]| v.iter().map(|(k, v)| (*k, v.to_string())).collect::<Vec<_>>();
        assert_eq!(
            with_file.effective(),
            pairs(&[
                ("mode", r#""peer""#),
                ("connect/endpoints", r#"["tls/127.0.0.1:7447"]"#),
                ("scouting/multicast/enabled", "false"),
                ("scouting/multicast/interface", r#""lo""#),
                ("scouting/gossip/autoconnect_strategy", ZENOH_AUTOCONNECT),
                ("scouting/multicast/autoconnect_strategy", ZENOH_AUTOCONNECT),
            ])
        );
        let on = ZenohSettings { multicast: Some(true), multicast_interface: Some("wlan0".into()), ..with_file };
        let z: std::collections::BTreeMap<_, _> = on.effective().into_iter().collect();
        assert_eq!(
            (z["scouting/multicast/enabled"].as_str(), z["scouting/multicast/interface"].as_str()),
            ("true", r#""wlan0""#)
        );
    }
}
