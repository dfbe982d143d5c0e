//! Helpers of the end-to-end tests: where the built programs are, a short scenario, and a
//! scratch folder per test.

#[path = "fuzz_targets.rs"]
pub mod fuzz;

use std::path::PathBuf;
use swarm_reid_sim::fleet::SocketOptions;
use swarm_reid_sim::run_config::RunConfig;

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
        // Often, so that the kill test finds a recent snapshot.
        snapshot_every_secs: 1.0,
        ..SocketOptions::new(daemon(), scratch(name))
    }
}

/// A short scenario in which galleries form and robots meet and exchange.
pub fn short(robots: usize, duration_secs: f64) -> RunConfig {
    // Short runs have few detections: the protocol's 1,000-query minimum would withhold most.
    let mut cfg = RunConfig { duration_secs, seed: 11, eval_every_secs: 60.0, min_queries: 50, ..RunConfig::default() };
    cfg.world.dim = 64;
    cfg.world.people = 15;
    cfg.world.robots = robots;
    cfg.gallery.min_classes = 5;
    cfg.gallery.min_class_size = 10;
    cfg
}

/// `GET url` over plain HTTP/1.1 (the metrics endpoint); the body.
pub fn http_get(url: &str) -> anyhow::Result<String> {
    use std::io::{Read, Write};
    let rest = url.strip_prefix("http://").ok_or_else(|| anyhow::anyhow!("not http: {url}"))?;
    let (host, path) = rest.split_once('/').map(|(h, p)| (h, format!("/{p}"))).unwrap_or((rest, "/".into()));
    let mut s = std::net::TcpStream::connect(host)?;
    s.set_read_timeout(Some(std::time::Duration::from_secs(10)))?;
    write!(s, "GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n")?;
    let mut resp = String::new();
    s.read_to_string(&mut resp)?;
    let (head, body) = resp.split_once("\r\n\r\n").ok_or_else(|| anyhow::anyhow!("no HTTP response"))?;
    anyhow::ensure!(head.starts_with("HTTP/1.1 200"), "{head}");
    Ok(body.to_string())
}

/// Run `promtool check metrics` on a metrics page; its complaints on error.
pub fn promtool_check(page: &str) -> anyhow::Result<()> {
    use std::io::Write;
    let mut child = std::process::Command::new("promtool")
        .args(["check", "metrics"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .map_err(|e| anyhow::anyhow!("promtool not runnable ({e}): the test set-up installs it (scripts/test.sh)"))?;
    child.stdin.take().ok_or_else(|| anyhow::anyhow!("stdin"))?.write_all(page.as_bytes())?;
    let out = child.wait_with_output()?;
    anyhow::ensure!(
        out.status.success(),
        "promtool: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    Ok(())
}

/// A metric's value on a page (classic text format), summed over label sets matching `labels`.
pub fn metric(page: &str, name: &str, labels: &str) -> f64 {
    page.lines()
        .filter(|l| !l.starts_with('#'))
        .filter(|l| l.starts_with(name) && l[name.len()..].starts_with(['{', ' ']) && l.contains(labels))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}
