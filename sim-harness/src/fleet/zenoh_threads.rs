//! zenoh's thread pools in a socket run's processes (the world and every daemon it starts).
//!
//! zenoh sizes its pools from its own `ZENOH_RUNTIME` variable, read once, when a process
//! first uses zenoh. By default each process runs six zenoh threads (`app`, `acc`, `tx`, two
//! `rx`, `net`), and a message crosses three of them on its way through. Nine such processes on
//! two cores spent a fifth of the CPU switching between threads (perf: `finish_task_switch`
//! and the scheduler's unlocks). A socket run therefore hands every pool over to the single
//! `app` worker ([`SHARED`]). A 20-minute 8 x 50 socket run, 2026-12-21, three interleaved runs
//! of each: 21.6 s (median) with zenoh's defaults, 20.3 s with the daemons' pools shared,
//! 18.8 s with the world's shared too; the reports the same. A `ZENOH_RUNTIME` of the user's
//! own is left alone, here and in the children (which inherit it).

use std::process::Command;

/// The variable zenoh reads.
pub const VAR: &str = "ZENOH_RUNTIME";

/// Every pool handed over to the `app` runtime (one worker thread, zenoh's default).
pub const SHARED: &str = "(rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app))";

/// [`SHARED`] for a child process, unless the user set the variable.
pub fn for_child(cmd: &mut Command) -> &mut Command {
    if std::env::var_os(VAR).is_none() {
        cmd.env(VAR, SHARED);
    }
    cmd
}

/// [`SHARED`] for this process, unless the user set the variable. Call it in `main` before
/// any thread starts and before zenoh is first used.
pub fn for_this_process() {
    if std::env::var_os(VAR).is_none() {
        #[allow(unsafe_code)]
        // SAFETY: `set_var` is unsound only while another thread reads or writes the
        // environment; `main` calls this first, before it starts any thread (clap's parsing
        // starts none, and no static initialiser of ours or of a dependency spawns one).
        unsafe {
            std::env::set_var(VAR, SHARED);
        }
    }
}
