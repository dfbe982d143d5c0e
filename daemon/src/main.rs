//! The daemon binary: flags, config, logging, runtime, then [`swarm_reid_daemon::run`].

use anyhow::Context;
use clap::Parser;
use std::path::PathBuf;
use swarm_reid_daemon::config::{DaemonConfig, Layers, LogFormat};
use tokio_util::sync::CancellationToken;

/// One robot's Swarm-ReID daemon (a zenoh peer).
///
/// Configuration layers: --config FILE, then SWARM_REID_* environment variables (sections
/// joined by "__"), then the flags below and --set KEY=VALUE.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// TOML config file (see deploy/robot.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long)]
    robot_id: Option<u32>,
    /// zenoh endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:0.
    #[arg(long)]
    listen: Vec<String>,
    /// zenoh seed peer or router (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// Prometheus endpoint address, e.g. 127.0.0.1:9464 (port 0: any free port).
    #[arg(long)]
    metrics_listen: Option<String>,
    #[arg(long)]
    snapshot_dir: Option<PathBuf>,
    #[arg(long, value_parser = ["plain", "json"])]
    log_format: Option<String>,
    /// Any config key, dotted: --set gallery.dbscan_eps=0.12 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
}

fn quoted(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

fn layers(a: &Args) -> anyhow::Result<Layers> {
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

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    let cfg = match layers(&args).and_then(|l| DaemonConfig::load(&l).map_err(anyhow::Error::from)) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("swarm-reid-daemon: {e:#}");
            return std::process::ExitCode::from(2);
        }
    };
    if args.print_config {
        match toml::to_string(&cfg) {
            Ok(s) => print!("{s}"),
            Err(e) => eprintln!("swarm-reid-daemon: {e}"),
        }
        return std::process::ExitCode::SUCCESS;
    }
    let filter = tracing_subscriber::EnvFilter::new(&cfg.log);
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi);
    match cfg.log_format {
        LogFormat::Plain => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
    // zenoh needs a multi-thread runtime; one worker is enough (zenoh runs its own).
    let rt = match tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("swarm-reid-daemon: cannot start the runtime: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    let result = rt.block_on(async {
        let shutdown = CancellationToken::new();
        let signal = shutdown.clone();
        tokio::spawn(async move {
            wait_for_signal().await;
            signal.cancel();
        });
        swarm_reid_daemon::run(cfg, shutdown, |ready| {
            // One JSON line on stdout: how the harness (or an operator) finds the daemon.
            if let Ok(line) = serde_json::to_string(&serde_json::json!({ "ready": ready })) {
                println!("{line}");
            }
            tracing::info!(robot = ready.robot, metrics = %ready.metrics_url, "ready");
        })
        .await
    });
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("swarm-reid-daemon: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// SIGTERM or Ctrl-C.
async fn wait_for_signal() {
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
