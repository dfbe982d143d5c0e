//! The daemon's command line: the flags and how they map onto config keys, `--print-config`,
//! logging and the shutdown signals. `main.rs` only wires them together.

use crate::config::{DaemonConfig, Layers, LogFormat};
use anyhow::Context;
use clap::Parser;
use std::path::PathBuf;

/// One robot's Swarm-ReID daemon (a zenoh peer).
///
/// Configuration layers: --config FILE, then SWARM_REID_* environment variables (sections
/// joined by "__"), then the flags below and --set KEY=VALUE.
#[derive(Debug, Parser)]
#[command(version, args_conflicts_with_subcommands = false)]
pub struct Args {
    #[command(subcommand)]
    pub command: Option<Command>,
    /// TOML config file (see deploy/robot.toml).
    #[arg(long, global = true)]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub robot_id: Option<u32>,
    /// zenoh endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:0.
    #[arg(long, global = true)]
    pub listen: Vec<String>,
    /// zenoh seed peer or router (repeatable).
    #[arg(long, global = true)]
    pub connect: Vec<String>,
    /// Prometheus endpoint address, e.g. 127.0.0.1:9464 (port 0: any free port).
    #[arg(long)]
    pub metrics_listen: Option<String>,
    #[arg(long)]
    pub snapshot_dir: Option<PathBuf>,
    #[arg(long, value_parser = ["plain", "json"], global = true)]
    pub log_format: Option<String>,
    /// Any config key, dotted: --set gallery.dbscan_eps=0.12 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", global = true)]
    pub set: Vec<String>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Stop (as on SIGTERM) when process PID, the one that started this daemon, dies: the
    /// Linux parent-death signal. A harness passes its own pid, so that no daemon outlives it.
    #[arg(long, value_name = "PID", global = true)]
    pub exit_with_parent: Option<u32>,
}

/// `--exit-with-parent`: SIGTERM when the parent dies; an error if it is already gone (then
/// this process was adopted by another before the request took hold). Nothing without it.
pub fn exit_with_parent(parent: Option<u32>) -> anyhow::Result<()> {
    let Some(parent) = parent else { return Ok(()) };
    rustix::process::set_parent_process_death_signal(Some(rustix::process::Signal::TERM))
        .context("cannot ask for the parent-death signal")?;
    let now = rustix::process::Pid::as_raw(rustix::process::getppid());
    if i64::from(now) != i64::from(parent) {
        anyhow::bail!("--exit-with-parent {parent}: the parent is already gone (parent now {now})");
    }
    Ok(())
}

#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Run a zenoh router instead of a robot: the rendezvous that a swarm's daemons connect to
    /// (`--listen tcp/0.0.0.0:7447`). Only the `[zenoh]` settings apply; multicast scouting
    /// stays off unless set.
    Router,
    /// Run the perception (detector, and the embedder with --embed) on one image and print the
    /// people found, with their joints. Models and thresholds come from [perception].
    Detect {
        /// A JPEG or PNG file.
        #[arg(long)]
        image: PathBuf,
        /// Write the image with boxes and skeletons drawn on it (PNG).
        #[arg(long, value_name = "OUT.png")]
        draw: Option<PathBuf>,
        /// Also embed each person (needs perception.embedder.model) and print the dimension.
        #[arg(long)]
        embed: bool,
        /// One JSON document on stdout instead of text.
        #[arg(long)]
        json: bool,
    },
}

fn quoted(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

/// The config layers the flags name: the file, the environment, then the flags in order.
pub fn layers(a: &Args) -> anyhow::Result<Layers> {
    let mut overrides = Vec::new();
    if let Some(v) = a.robot_id {
        overrides.push(("robot_id".into(), v.to_string()));
    }
    if !a.listen.is_empty() {
        overrides.push(("zenoh.listen".into(), toml::Value::from(a.listen.clone()).to_string()));
    }
    if !a.connect.is_empty() {
        overrides.push(("zenoh.connect".into(), toml::Value::from(a.connect.clone()).to_string()));
    }
    if let Some(v) = &a.metrics_listen {
        overrides.push(("metrics_listen".into(), quoted(v)));
    }
    if let Some(v) = &a.snapshot_dir {
        overrides.push(("snapshot_dir".into(), quoted(&v.display().to_string())));
    }
    if let Some(v) = &a.log_format {
        overrides.push(("log_format".into(), quoted(v)));
    }
    for kv in &a.set {
        let (k, v) = kv.split_once('=').with_context(|| format!("--set {kv}: expected KEY=VALUE"))?;
        overrides.push((k.trim().to_string(), v.trim().to_string()));
    }
    Ok(Layers { file: a.config.clone(), env: std::env::vars().collect(), overrides })
}

/// The effective configuration as TOML. Single-precision settings print as written (`0.1`, not
/// the f64 widening of its f32, `0.10000000149011612`): a float that is exactly an f32 is
/// printed with the f32's shortest representation.
pub fn config_toml(cfg: &DaemonConfig) -> anyhow::Result<String> {
    let mut value = toml::Value::try_from(cfg).context("the configuration does not serialise")?;
    tidy_floats(&mut value);
    toml::to_string(&value).context("the configuration does not serialise")
}

fn tidy_floats(v: &mut toml::Value) {
    match v {
        toml::Value::Float(f) => {
            let narrow = *f as f32;
            if f64::from(narrow) == *f
                && let Ok(shortest) = narrow.to_string().parse::<f64>()
            {
                *f = shortest;
            }
        }
        toml::Value::Array(a) => a.iter_mut().for_each(tidy_floats),
        toml::Value::Table(t) => t.iter_mut().for_each(|(_, v)| tidy_floats(v)),
        _ => {}
    }
}

/// The daemon is up: one JSON line on stdout (`proto::contract::Ready`), which is how the
/// harness (or an operator) finds it, and a log line.
pub fn announce(ready: &crate::Ready) {
    println!("{}", ready.to_line());
    tracing::info!(robot = ready.robot, metrics = %ready.metrics_url, "ready");
}

/// Log to stderr, plain or as JSON lines, at the config's filter; and count the links zenoh
/// refuses, whatever that filter ([`crate::links`]).
pub fn init_logging(cfg: &DaemonConfig) {
    use tracing_subscriber::prelude::*;
    let filter = tracing_subscriber::EnvFilter::new(&cfg.log);
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let refused = crate::links::RefusedLinks.with_filter(crate::links::filter());
    let fmt = tracing_subscriber::fmt::layer().with_writer(std::io::stderr).with_ansi(ansi);
    let registry = tracing_subscriber::registry().with(refused);
    match cfg.log_format {
        LogFormat::Plain => registry.with(fmt.with_filter(filter)).init(),
        LogFormat::Json => registry.with(fmt.json().with_filter(filter)).init(),
    }
}

/// SIGTERM or Ctrl-C.
pub async fn wait_for_signal() {
    let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
        Ok(s) => s,
        Err(e) => {
            tracing::warn!(error = %e, "no SIGTERM handler; Ctrl-C only");
            let _ = tokio::signal::ctrl_c().await;
            return;
        }
    };
    tokio::select! {
        _ = term.recv() => {}
        _ = tokio::signal::ctrl_c() => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floats_print_as_written_and_f64_precision_stays() {
        let mut v: toml::Value = toml::toml! {
            a = 0.10000000149011612
            b = 0.123456789012345
            c = [0.30000001192092896, 2.5]
            [d]
            e = 1e-7
        }
        .into();
        tidy_floats(&mut v);
        let text = toml::to_string(&v).unwrap();
        assert!(text.contains("a = 0.1\n"), "{text}");
        assert!(text.contains("b = 0.123456789012345\n"), "an f64 that is no f32 is kept: {text}");
        assert!(text.contains("c = [0.3, 2.5]"), "{text}");
        let cfg = DaemonConfig::default();
        let printed = config_toml(&cfg).unwrap();
        assert!(!printed.contains("0000000"), "{printed}");
        let back: DaemonConfig = toml::from_str(&printed).unwrap();
        assert_eq!(back, cfg, "what is printed loads back to the same settings");
    }
}
