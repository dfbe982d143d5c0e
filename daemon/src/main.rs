//! The daemon binary: flags, config, logging, runtime, then [`swarm_reid_daemon::run`].

use anyhow::Context;
use clap::Parser;
use std::path::{Path, PathBuf};
use swarm_reid_daemon::config::{DaemonConfig, Layers, LogFormat};
use tokio_util::sync::CancellationToken;

/// One robot's Swarm-ReID daemon (a zenoh peer).
///
/// Configuration layers: --config FILE, then SWARM_REID_* environment variables (sections
/// joined by "__"), then the flags below and --set KEY=VALUE.
#[derive(Debug, Parser)]
#[command(version, args_conflicts_with_subcommands = false)]
struct Args {
    #[command(subcommand)]
    command: Option<Command>,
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

#[derive(Debug, clap::Subcommand)]
enum Command {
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
    if let Some(Command::Detect { image, draw, embed, json }) = &args.command {
        return match detect(&cfg, image, draw.as_deref(), *embed, *json) {
            Ok(()) => std::process::ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("swarm-reid-daemon detect: {e:#}");
                std::process::ExitCode::FAILURE
            }
        };
    }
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

/// `swarm-reid-daemon detect`.
#[allow(clippy::disallowed_methods)] // the decode stage's wall-clock time, printed
fn detect(cfg: &DaemonConfig, image: &Path, draw: Option<&Path>, embed: bool, json: bool) -> anyhow::Result<()> {
    use swarm_reid_daemon::perception::{Detector, Embedder, Timings, detect::COCO_KEYPOINTS, draw, frame::Rgb};
    let pc = &cfg.perception;
    let mut detector = Detector::open(pc)?;
    let bytes = std::fs::read(image).with_context(|| format!("{}", image.display()))?;
    let mut t = Timings::default();
    let start = std::time::Instant::now();
    let img = Rgb::decode(&bytes).with_context(|| format!("{}", image.display()))?;
    t.decode = start.elapsed();
    let dets = detector.detect(&img, &mut t)?;
    let embeddings = if embed {
        let mut e = Embedder::open(pc, cfg.dim)?;
        let boxes: Vec<_> = dets.iter().map(|d| d.bbox).collect();
        e.embed(&img, &boxes, &mut t)?
    } else {
        Vec::new()
    };
    let kt = pc.detector.keypoint_threshold;
    if let Some(out) = draw {
        let mut canvas = img.clone();
        draw::overlay(&mut canvas, &dets, kt);
        draw::save_png(&canvas, out).map_err(anyhow::Error::msg)?;
    }
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    if json {
        let people: Vec<_> = dets
            .iter()
            .enumerate()
            .map(|(i, d)| {
                serde_json::json!({
                    "bbox": d.bbox,
                    "score": d.score,
                    "class": d.class,
                    "joints_visible": d.joints_visible(kt),
                    "keypoints": d.keypoints.iter().enumerate().map(|(k, p)| serde_json::json!({
                        "name": COCO_KEYPOINTS.get(k).copied().unwrap_or("keypoint"),
                        "x": p.x, "y": p.y, "visibility": p.visibility,
                    })).collect::<Vec<_>>(),
                    "embedding_dim": embeddings.get(i).map(|e| e.as_ref().map_or(0, Vec::len)),
                })
            })
            .collect();
        let timings: serde_json::Map<String, serde_json::Value> =
            t.by_stage().iter().map(|(s, d)| (s.to_string(), serde_json::json!(ms(*d)))).collect();
        let doc = serde_json::json!({
            "image": image.display().to_string(),
            "width": img.width,
            "height": img.height,
            "layout": format!("{:?}", detector.shape().layout),
            "people": people,
            "timings_ms": timings,
        });
        println!("{doc}");
        return Ok(());
    }
    println!(
        "{}: {}x{}, {} people ({:?})",
        image.display(),
        img.width,
        img.height,
        dets.len(),
        detector.shape().layout
    );
    for (i, d) in dets.iter().enumerate() {
        let b = d.bbox;
        let joints =
            d.joints_visible(kt).map_or("no keypoints".to_string(), |j| format!("{j}/{} joints", d.keypoints.len()));
        println!(
            "  person {i}: box ({:.0}, {:.0})-({:.0}, {:.0}), score {:.2}, class {}, {joints}",
            b.x1, b.y1, b.x2, b.y2, d.score, d.class
        );
        for (k, p) in d.keypoints.iter().enumerate().filter(|(_, p)| p.visibility >= kt) {
            println!(
                "    {:<15} ({:.0}, {:.0}) {:.2}",
                COCO_KEYPOINTS.get(k).copied().unwrap_or("keypoint"),
                p.x,
                p.y,
                p.visibility
            );
        }
        if let Some(e) = embeddings.get(i) {
            println!(
                "    embedding: {}",
                e.as_ref().map_or("not finite (dropped)".to_string(), |v| format!("{} dimensions", v.len()))
            );
        }
    }
    let stages: Vec<String> =
        t.by_stage().iter().filter(|(_, d)| !d.is_zero()).map(|(s, d)| format!("{s} {:.1} ms", ms(*d))).collect();
    println!("  time: {}", stages.join(", "));
    Ok(())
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
