//! The daemon binary's command line: every bad setting reported at once with exit status 2,
//! the layers applied in order, `--print-config` showing the result (floats as written), a fatal
//! error reported once with status 1. (This test also makes
//! `cargo test` build the daemon program, which the end-to-end tests start.)

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test

use std::process::Command;

fn daemon() -> Command {
    Command::new(env!("CARGO_BIN_EXE_swarm-reid-daemon"))
}

#[test]
fn bad_settings_are_all_reported_and_exit_2() {
    let out = daemon()
        .args(["--set", "gallery.dbscan_eps=7", "--set", "no_such_key=1", "--metrics-listen", "not-an-address"])
        .env("SWARM_REID_DIM", "0")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    for needle in ["gallery.dbscan_eps", "no_such_key", "metrics_listen", "dim"] {
        assert!(err.contains(needle), "{needle} missing from:\n{err}");
    }
}

#[test]
fn flags_override_the_environment_which_overrides_the_file() {
    let out = daemon()
        .args(["--config", concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/robot.toml"), "--robot-id", "7"])
        .args(["--print-config"])
        .env("SWARM_REID_ROBOT_ID", "5")
        .env("SWARM_REID_GALLERY__DBSCAN_EPS", "0.125")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cfg: toml::Table = String::from_utf8_lossy(&out.stdout).parse().unwrap();
    assert_eq!(cfg["robot_id"].as_integer(), Some(7));
    assert_eq!(cfg["gallery"]["dbscan_eps"].as_float(), Some(0.125));
    assert_eq!(cfg["snapshot_dir"].as_str(), Some("/var/lib/swarm-reid"), "from the file");
}

#[test]
fn print_config_shows_floats_as_written_and_a_fatal_error_is_reported_once() {
    let out = daemon().args(["--print-config", "--set", "gallery.nu=0.1"]).output().unwrap();
    assert_eq!(out.status.code(), Some(0));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("nu = 0.1\n"), "{text}");
    assert!(!text.contains("0000000"), "f32 settings print as written:\n{text}");
    // A fatal error at start (the metrics address is taken) is reported once, with status 1.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let out = daemon()
        .args(["--metrics-listen", &addr, "--listen", "tcp/127.0.0.1:0", "--set", "zenoh.multicast=false"])
        .args(["--snapshot-dir", std::env::temp_dir().to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.matches(&addr).count(), 1, "the error once:\n{err}");
}
