//! `swarm-sim run` never leaves its daemons behind: stopped by SIGTERM it stops them by their
//! ids before it exits; killed outright, the parent-death signal stops them.

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test
#![allow(clippy::disallowed_methods)] // waits bounded in wall time

use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use swarm_reid_e2e::{daemon, scratch, target_dir};
use swarm_reid_sim::fleet::cleanup::exited as gone;

/// The children of `pid`, from /proc.
fn children(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(child) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{child}/stat")) else { continue };
        // pid (comm) state ppid ...
        let ppid = stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().nth(1)?.parse::<u32>().ok());
        if ppid == Some(pid) {
            out.push(child);
        }
    }
    out
}

/// A long real-time run of 2 daemons; the harness and its daemons' pids once they are up.
fn start_run(tag: &str) -> (std::process::Child, Vec<u32>) {
    let dir = scratch(tag);
    let mut harness = Command::new(target_dir().join("swarm-sim"))
        .args(["run", "--robots", "2", "--people", "5", "--duration", "600", "--realtime", "--json"])
        .arg("--run-dir")
        .arg(&dir)
        .arg("--daemon")
        .arg(daemon())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // "2 daemons up" on stderr once every daemon heard every other.
    let mut err = std::io::BufReader::new(harness.stderr.take().unwrap());
    let mut line = String::new();
    let t0 = Instant::now();
    while !line.contains("daemons up") {
        line.clear();
        assert!(err.read_line(&mut line).unwrap() > 0, "the harness ended before its daemons were up");
        assert!(t0.elapsed() < Duration::from_secs(60));
    }
    // Keep draining its stderr so that it never blocks on a full pipe.
    std::thread::spawn(move || for _ in err.lines() {});
    let daemons = children(harness.id());
    assert_eq!(daemons.len(), 2, "{daemons:?}");
    (harness, daemons)
}

fn wait_gone(pids: &[u32], within: Duration) -> Vec<u32> {
    let t0 = Instant::now();
    while t0.elapsed() < within && !pids.iter().all(|&p| gone(p)) {
        std::thread::sleep(Duration::from_millis(50));
    }
    pids.iter().copied().filter(|&p| !gone(p)).collect()
}

fn kill_them(pids: &[u32]) {
    for &p in pids {
        let _ = rustix::process::kill_process(
            rustix::process::Pid::from_raw(p as i32).unwrap(),
            rustix::process::Signal::KILL,
        );
    }
}

#[test]
fn sigterm_stops_the_harness_and_every_daemon_it_started() {
    let (mut harness, daemons) = start_run("cleanup-term");
    let pid = rustix::process::Pid::from_raw(harness.id() as i32).unwrap();
    rustix::process::kill_process(pid, rustix::process::Signal::TERM).unwrap();
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = harness.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "the harness ignored SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    let left = wait_gone(&daemons, Duration::from_secs(10));
    kill_them(&left);
    assert!(left.is_empty(), "daemons left running: {left:?}");
    assert_eq!(status.code(), Some(143), "exit 128 + SIGTERM: {status}");
}

#[test]
fn a_killed_harness_takes_its_daemons_with_it() {
    let (mut harness, daemons) = start_run("cleanup-kill");
    harness.kill().unwrap(); // SIGKILL: no handler runs
    harness.wait().unwrap();
    let left = wait_gone(&daemons, Duration::from_secs(15));
    kill_them(&left);
    assert!(left.is_empty(), "daemons left running after SIGKILL of the harness: {left:?}");
}
