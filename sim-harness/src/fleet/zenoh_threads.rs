//! zenoh's thread pools in a socket run's processes (the world and every daemon it starts).
//!
//! zenoh sizes its pools from its own `ZENOH_RUNTIME` variable, read once, when a process
//! first uses zenoh. By default each process runs six zenoh threads (`app`, `acc`, `tx`, two
//! `rx`, `net`), and a message crosses several of them on its way through. Nine such processes
//! on two cores spent a fifth of the CPU switching between threads (perf: `finish_task_switch`
//! and the scheduler's unlocks). A socket run therefore hands the receiving, accepting and
//! network pools over to the single `app` worker ([`SHARED`]). The `tx` pool keeps its own
//! thread: a put under `CongestionControl::Block` (every lockstep message) waits for room in
//! the transmission queue, and with `tx` handed over too the one thread that would make room
//! could be the one waiting (the router test and the slow-link test lost daemons so). A
//! `ZENOH_RUNTIME` of the user's own is left alone, here and in the children (which inherit
//! it). Measured: README, "The swarm over sockets".

use std::process::Command;

/// The variable zenoh reads.
pub const VAR: &str = "ZENOH_RUNTIME";

/// The `rx`, `acc` and `net` pools handed over to the `app` runtime (one worker thread,
/// zenoh's default); `tx` keeps its own (see above).
pub const SHARED: &str = "(rx: (handover: app), acc: (handover: app), net: (handover: app))";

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

#[cfg(test)]
mod tests {
    use super::*;
    use std::ffi::OsStr;

    /// A child gets the shared pools, unless this process's environment names pools of its own
    /// (then the child inherits those and nothing is set on it). Whether zenoh takes [`SHARED`]
    /// is shown by every socket test: zenoh panics at its first use on a value it cannot parse.
    #[test]
    fn a_child_gets_the_shared_pools_unless_the_user_chose_others() {
        let mut cmd = Command::new("true");
        for_child(&mut cmd);
        let set: Vec<_> = cmd.get_envs().filter(|(k, _)| *k == OsStr::new(VAR)).collect();
        match std::env::var_os(VAR) {
            None => assert_eq!(set, [(OsStr::new(VAR), Some(OsStr::new(SHARED)))]),
            Some(_) => assert!(set.is_empty(), "the user's {VAR} overridden: {set:?}"),
        }
    }
}
