//! Never leave daemons behind. Every daemon this process starts is registered here by its pid
//! and is told to stop when this process dies (`--exit-with-parent`: the Linux parent-death
//! signal, so even a `kill -9` of the harness stops them). `swarm-sim run` also catches
//! SIGTERM, SIGINT and SIGHUP ([`stop_on_signal`]): it stops the daemons it started by their
//! ids (SIGTERM, so that they write their snapshots; SIGKILL after a grace period) and exits
//! with 128 + the signal. A normal end stops them in `SocketFleet::shutdown`, a panic in its
//! `Drop`.

use std::collections::BTreeSet;
use std::sync::Mutex;
use std::time::Duration;

/// The daemons this process started and has not yet seen exit.
static STARTED: Mutex<BTreeSet<u32>> = Mutex::new(BTreeSet::new());

fn started() -> std::sync::MutexGuard<'static, BTreeSet<u32>> {
    STARTED.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

pub(super) fn register(pid: u32) {
    started().insert(pid);
}

pub(super) fn unregister(pid: u32) {
    started().remove(&pid);
}

/// The pids of the daemons this process started that are still registered.
pub fn started_daemons() -> Vec<u32> {
    started().iter().copied().collect()
}

/// Whether `pid` has exited (gone, or a zombie waiting to be reaped).
pub fn exited(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        // The state follows the command name in parentheses.
        Ok(stat) => stat.rsplit_once(')').is_some_and(|(_, rest)| rest.trim_start().starts_with(['Z', 'X'])),
        Err(_) => true,
    }
}

/// Stop every registered daemon: SIGTERM, then SIGKILL for those still running after `grace`.
/// Returns how many had to be killed.
pub fn stop_started_daemons(grace: Duration) -> usize {
    let pids = started_daemons();
    let signal = |pid: u32, s: rustix::process::Signal| {
        if let Some(p) = rustix::process::Pid::from_raw(pid as i32) {
            let _ = rustix::process::kill_process(p, s);
        }
    };
    for &pid in &pids {
        signal(pid, rustix::process::Signal::TERM);
    }
    let step = Duration::from_millis(20);
    let mut waited = Duration::ZERO;
    while waited < grace && !pids.iter().all(|&p| exited(p)) {
        std::thread::sleep(step);
        waited += step;
    }
    let stubborn: Vec<u32> = pids.iter().copied().filter(|&p| !exited(p)).collect();
    for &pid in &stubborn {
        signal(pid, rustix::process::Signal::KILL);
    }
    for pid in pids {
        unregister(pid);
    }
    stubborn.len()
}

/// Catch SIGTERM, SIGINT and SIGHUP on a thread of their own: stop the daemons this process
/// started, then exit with 128 + the signal. Call once, before starting daemons.
pub fn stop_on_signal() -> std::io::Result<()> {
    use tokio::signal::unix::{SignalKind, signal};
    let rt = tokio::runtime::Builder::new_current_thread().enable_io().build()?;
    // Registered now, so that a signal that comes before the thread runs is not lost.
    let (mut term, mut int, mut hup) = rt.block_on(async {
        Ok::<_, std::io::Error>((
            signal(SignalKind::terminate())?,
            signal(SignalKind::interrupt())?,
            signal(SignalKind::hangup())?,
        ))
    })?;
    std::thread::Builder::new().name("signals".into()).spawn(move || {
        let code = rt.block_on(async {
            tokio::select! {
                _ = term.recv() => 15,
                _ = int.recv() => 2,
                _ = hup.recv() => 1,
            }
        });
        let n = started_daemons().len();
        let killed = stop_started_daemons(Duration::from_secs(5));
        eprintln!("swarm-sim: stopped by signal {code}; {n} daemons stopped ({killed} killed after 5 s)");
        std::process::exit(128 + code);
    })?;
    Ok(())
}
