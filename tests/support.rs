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

/// Call `start` with a free loopback endpoint (`tcp/127.0.0.1:PORT`) until it succeeds, at most
/// five times; what it returned. The port is found by binding port 0 and releasing it, so another
/// process may take it before `start` binds it (tests run side by side): `start` then fails, with
/// what it saw, and this tries another port.
pub fn on_free_port<T>(mut start: impl FnMut(&str) -> Result<T, String>) -> T {
    let mut last = String::new();
    for _ in 0..5 {
        let free = std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr());
        let port = free.expect("a free loopback port").port();
        match start(&format!("tcp/127.0.0.1:{port}")) {
            Ok(started) => return started,
            Err(said) => last = said,
        }
    }
    panic!("nothing started on five free ports; the last said {last:?}")
}

/// Spawn `cmd` with its stdout piped; it and its first line if that line contains `ready`, or
/// else the line (the child is stopped).
pub fn spawn_ready(cmd: &mut std::process::Command, ready: &str) -> Result<(std::process::Child, String), String> {
    use std::io::BufRead;
    let mut child = cmd.stdout(std::process::Stdio::piped()).spawn().map_err(|e| e.to_string())?;
    let mut line = String::new();
    let read = std::io::BufReader::new(child.stdout.take().expect("piped")).read_line(&mut line);
    if read.is_ok() && line.contains(ready) {
        Ok((child, line))
    } else {
        let _ = child.kill();
        let _ = child.wait();
        Err(line)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_start_that_finds_its_port_taken_is_tried_again_on_another() {
        let mut tried = Vec::new();
        let got = super::on_free_port(|at| {
            tried.push(at.to_string());
            if tried.len() < 3 { Err(format!("{at}: Address already in use")) } else { Ok(at.to_string()) }
        });
        assert_eq!(tried.len(), 3);
        assert_eq!(Some(&got), tried.last());
        assert!(got.starts_with("tcp/127.0.0.1:"), "{got}");
    }

    #[test]
    #[should_panic(expected = "nothing started on five free ports")]
    fn a_start_that_always_fails_stops_after_five_ports() {
        super::on_free_port(|at| Err::<(), _>(format!("{at}: no")));
    }

    #[test]
    fn a_program_without_a_ready_line_is_stopped_and_its_line_returned() {
        let said = super::spawn_ready(std::process::Command::new("echo").arg("not yet"), "ready");
        assert_eq!(said.err().as_deref(), Some("not yet\n"));
        let (mut child, line) = super::spawn_ready(std::process::Command::new("echo").arg("ready"), "ready").unwrap();
        assert_eq!(line, "ready\n");
        assert!(child.wait().unwrap().success());
    }
}
