//! The daemon binary: flags ([`cli`]), config, logging, runtime, then [`swarm_reid_daemon::run`].

use clap::Parser;
use std::process::ExitCode;
use swarm_reid_daemon::cli::{self, Args, Command};
use swarm_reid_daemon::{DaemonConfig, detect};
use tokio_util::sync::CancellationToken;

fn main() -> ExitCode {
    let args = Args::parse();
    let cfg = match cli::layers(&args).and_then(|l| DaemonConfig::load(&l).map_err(anyhow::Error::from)) {
        Ok(c) => c,
        Err(e) => return fail(2, &e),
    };
    if let Some(Command::Detect { image, draw, embed, json }) = &args.command {
        return detect::detect(&cfg, image, draw.as_deref(), *embed, *json)
            .map_or_else(|e| fail(1, &e), |()| ExitCode::SUCCESS);
    }
    let router = matches!(args.command, Some(Command::Router));
    if args.print_config {
        return cli::config_toml(&cfg).map_or_else(
            |e| fail(1, &e),
            |s| {
                print!("{s}");
                ExitCode::SUCCESS
            },
        );
    }
    if let Err(e) = cli::exit_with_parent(args.exit_with_parent) {
        return fail(1, &e);
    }
    cli::init_logging(&cfg);
    // zenoh needs a multi-thread runtime; one worker is enough (zenoh runs its own).
    let rt = match tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build() {
        Ok(rt) => rt,
        Err(e) => return fail(1, &anyhow::Error::from(e).context("cannot start the runtime")),
    };
    let result = rt.block_on(async {
        let shutdown = CancellationToken::new();
        let signal = shutdown.clone();
        tokio::spawn(async move {
            cli::wait_for_signal().await;
            signal.cancel();
        });
        if router {
            swarm_reid_daemon::router::run(&cfg.zenoh, shutdown).await
        } else {
            // On the worker, beside the producers that feed its channel: an event then wakes
            // the loop on the thread it is already on, not the main thread across a futex.
            match tokio::spawn(swarm_reid_daemon::run(cfg, shutdown, cli::announce)).await {
                Ok(r) => r,
                Err(e) => Err(anyhow::Error::from(e).context("the daemon's loop")),
            }
        }
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        // Once, through the log (plain or JSON, as configured), which goes to stderr.
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

/// A fatal error before logging starts: one line on stderr.
fn fail(code: u8, e: &anyhow::Error) -> ExitCode {
    eprintln!("swarm-reid-daemon: {e:#}");
    ExitCode::from(code)
}
