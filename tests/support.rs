//! Helpers of the end-to-end tests: where the built programs are, a short scenario, and a
//! scratch folder per test.

use std::path::PathBuf;
use swarm_reid_sim::socket::SocketOptions;
use swarm_reid_sim::swarm::RunConfig;

/// The target folder the tests were built into (`target/<profile>`).
pub fn target_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    // target/<profile>/deps/<test>
    exe.parent().and_then(|d| d.parent()).map(PathBuf::from).unwrap_or_default()
}

/// The daemon program built with these tests (`cargo test --workspace` builds every binary).
pub fn daemon() -> PathBuf {
    target_dir().join("swarm-reid-daemon")
}

/// A fresh scratch folder for one test.
pub fn scratch(name: &str) -> PathBuf {
    let d = target_dir().join("e2e").join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    let _ = std::fs::create_dir_all(&d);
    d
}

pub fn options(name: &str) -> SocketOptions {
    SocketOptions {
        daemon: daemon(),
        run_dir: scratch(name),
        realtime: false,
        ack_timeout: std::time::Duration::from_secs(10),
    }
}

/// A short scenario in which galleries form and robots meet and exchange.
pub fn short(robots: usize, duration_secs: f64) -> RunConfig {
    let mut cfg = RunConfig { duration_secs, seed: 11, eval_every_secs: 60.0, ..RunConfig::default() };
    cfg.world.dim = 64;
    cfg.world.people = 15;
    cfg.world.robots = robots;
    cfg.gallery.min_classes = 5;
    cfg.gallery.min_class_size = 10;
    cfg
}
