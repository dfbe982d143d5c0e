//! The contract between a daemon and whoever started it (the harness, a supervisor, a test):
//! the ready line a daemon prints on standard output once it can be reached, and the names of
//! the files it persists. Both sides use these types; nobody parses them by string keys.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Where a daemon can be reached, once everything is declared.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ready {
    pub robot: u32,
    pub metrics_url: String,
    pub zenoh_id: String,
    /// Classes taken from a snapshot at start (0 for a fresh gallery).
    pub resumed_classes: usize,
}

/// The one line on standard output: `{"ready":{...}}`.
#[derive(Serialize, Deserialize)]
struct ReadyLine {
    ready: Ready,
}

impl Ready {
    /// The line to print (without its newline).
    pub fn to_line(&self) -> String {
        serde_json::to_string(&ReadyLine { ready: self.clone() }).expect("a ready line always serialises")
    }

    /// Parse a line printed by [`Ready::to_line`].
    pub fn from_line(line: &str) -> Result<Ready, String> {
        serde_json::from_str::<ReadyLine>(line.trim())
            .map(|l| l.ready)
            .map_err(|e| format!("not a ready line ({e}): {:?}", line.chars().take(200).collect::<String>()))
    }
}

/// The snapshot file of `robot` in a snapshot directory.
pub fn snapshot_path(dir: &Path, robot: u32) -> PathBuf {
    dir.join(format!("robot-{robot}.snapshot"))
}

/// zenoh's autoconnect strategy for every process of a swarm (daemons, routers, the world):
/// a peer dials a peer it learns of (gossip, multicast) only if its id is the greater, so that
/// two peers never dial each other at once. Under user/password auth that collision can leave
/// the pair unconnected for good in zenoh 1.10 (eclipse-zenoh/zenoh#2577).
pub const ZENOH_AUTOCONNECT: &str = r#"{ peer: { to_router: "always", to_peer: "greater-zid" } }"#;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ready_line_parses_back_and_garbage_is_refused() {
        let r = Ready {
            robot: 2,
            metrics_url: "http://127.0.0.1:9/metrics".into(),
            zenoh_id: "ab".into(),
            resumed_classes: 4,
        };
        let line = r.to_line();
        assert!(line.starts_with("{\"ready\":{"), "{line}");
        assert_eq!(Ready::from_line(&format!("{line}\n")), Ok(r));
        for bad in ["", "ready", "{\"ready\":{}}", "{\"robot\":2}"] {
            assert!(Ready::from_line(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn snapshot_files_are_named_by_robot() {
        assert_eq!(snapshot_path(Path::new("/s"), 7), Path::new("/s/robot-7.snapshot"));
    }
}
