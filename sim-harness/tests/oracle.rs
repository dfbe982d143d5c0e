//! The differential oracle: our gallery under `profile = "reference"` against the reference
//! implementation's decision for every row of `tests/data/oracle/` (see its README). Fails on
//! any regression of agreement.

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test

use std::path::{Path, PathBuf};
use std::process::Command;
use swarm_reid_core::Profile;
use swarm_reid_sim::oracle::{self, DecisionTrace};
use swarm_reid_sim::replay::{self, Method, ReplayConfig, ReplayOptions, SameCamera};
use swarm_reid_sim::stream;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/oracle")
}

fn ours(profile: Profile) -> (DecisionTrace, replay::ReplayReport) {
    let s = stream::load(&data().join("stream")).unwrap();
    let mut cfg = ReplayConfig::default();
    cfg.gallery.profile = profile;
    let opts = ReplayOptions { same_camera: SameCamera::Keep, trace: true };
    let out = replay::replay_with(&s, Method::SwarmReid, &cfg, opts, |_| {});
    (out.trace.unwrap(), out.report)
}

#[test]
fn the_reference_profile_decides_as_the_reference_does() {
    let theirs = oracle::load(&data().join("reference_trace.json")).unwrap();
    let (ours, report) = ours(Profile::Reference);
    let c = oracle::compare(&ours, &theirs);
    eprintln!("{c}");
    // The bar ...
    assert_eq!(c.clustering_rows.0, c.clustering_rows.1, "clustering rows");
    assert_eq!(c.classes.0, c.classes.1, "classes");
    assert!(c.ari >= 0.99, "co-membership ARI {}", c.ari);
    let stored = (c.stored_rows.0 as f64 - c.stored_rows.1 as f64).abs() / c.stored_rows.1 as f64;
    assert!(stored <= 0.01, "stored rows {:?}", c.stored_rows);
    assert!((report.cmc1 - theirs.metrics.cmc1).abs() <= 0.005, "CMC@1 {} vs {}", report.cmc1, theirs.metrics.cmc1);
    assert!((report.map - theirs.metrics.map).abs() <= 0.005, "mAP {} vs {}", report.map, theirs.metrics.map);
    // ... and what the port reaches today: every row decided alike, the same final gallery.
    assert_eq!(c.first_divergence, None);
    assert_eq!(c.rows_agreeing, theirs.rows.len());
    assert_eq!(c.stored_by_both, c.stored_rows.1);
    assert_eq!(ours.end.model_order, theirs.end.model_order);
    assert_eq!(ours.end.gallery, theirs.end.gallery, "final members, in the reference's list order");
    assert_eq!(ours.end.unknown_pool, theirs.end.unknown_pool);
    assert_eq!(ours.init.model_order, theirs.init.model_order);
    for (a, b) in ours.unknown_clustering.iter().zip(&theirs.unknown_clustering) {
        assert_eq!(a.pool_rows, b.pool_rows, "pool at row {}", a.row);
        assert_eq!(a.dbscan_labels, b.dbscan_labels, "labels at row {}", a.row);
    }
    // Its numbers too: the classification ratio and the diversities agree to f32 rounding.
    for (a, b) in ours.rows.iter().zip(&theirs.rows) {
        for (x, y) in
            [(a.p_ratio, b.p_ratio), (a.query_diversity, b.query_diversity), (a.class_diversity, b.class_diversity)]
        {
            assert_eq!(x.is_some(), y.is_some(), "row {}", a.row);
            if let (Some(x), Some(y)) = (x, y) {
                assert!((x - y).abs() <= 1e-5 * y.abs().max(1e-3), "row {}: {x} vs {y}", a.row);
            }
        }
    }
}

/// Our own trace reads back through the same loader, and compares equal to itself.
#[test]
fn our_trace_round_trips_and_agrees_with_itself() {
    let dir = tempfile::tempdir().unwrap();
    let (ours, _) = ours(Profile::Reference);
    let path = dir.path().join("ours.json");
    std::fs::write(&path, serde_json::to_string(&ours).unwrap()).unwrap();
    let back = oracle::load(&path).unwrap();
    assert_eq!(back, ours);
    let c = oracle::compare(&back, &ours);
    assert_eq!(c.first_divergence, None);
    assert!((c.ari - 1.0).abs() < 1e-12);
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_swarm-sim"))
}

#[test]
fn the_oracle_command_reports_the_agreement() {
    let d = data();
    let o = bin()
        .args(["oracle", "--stream"])
        .arg(d.join("stream"))
        .arg("--reference")
        .arg(d.join("reference_trace.json"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8_lossy(&o.stdout);
    for want in ["rows agreeing         5393 of 5393", "first divergence      none", "classes               67 / 67"] {
        assert!(out.contains(want), "{want:?} not in\n{out}");
    }
}

/// A trace that is not one, or does not fit the stream, is a one-line error naming the file.
#[test]
fn bad_trace_files_get_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = data();
    let run = |trace: &Path| {
        let o =
            bin().args(["oracle", "--stream"]).arg(d.join("stream")).arg("--reference").arg(trace).output().unwrap();
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr).trim().to_owned();
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(err.contains(&trace.display().to_string()), "{err}");
        err
    };
    let garbage = dir.path().join("garbage.json");
    std::fs::write(&garbage, b"{\"format\": 3, \"rows\": [").unwrap();
    assert!(run(&garbage).contains("not a decision trace"));
    let text = std::fs::read_to_string(d.join("reference_trace.json")).unwrap();
    let mut t: serde_json::Value = serde_json::from_str(&text).unwrap();
    t["rows"].as_array_mut().unwrap().swap(3, 4);
    let shuffled = dir.path().join("shuffled.json");
    std::fs::write(&shuffled, t.to_string()).unwrap();
    assert!(run(&shuffled).contains("rows[3] is row 4"));
    t["rows"].as_array_mut().unwrap().swap(3, 4);
    t["rows"].as_array_mut().unwrap().truncate(10);
    let short = dir.path().join("short.json");
    std::fs::write(&short, t.to_string()).unwrap();
    assert!(run(&short).contains("10 rows"));
    let missing = dir.path().join("missing.json");
    assert!(run(&missing).contains("cannot read"));
}
