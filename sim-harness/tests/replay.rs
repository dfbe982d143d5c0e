//! End-to-end tests of `swarm-sim replay`: the library entry point and the binary.

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test

use std::path::Path;
use std::process::Command;
use swarm_reid_sim::replay::{self, Method, ReplayConfig};
use swarm_reid_sim::stream::{self, Stream};

fn small_demo() -> Stream {
    stream::demo(3, 4000)
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_swarm-sim"))
}

#[test]
fn demo_replay_scores_well_and_is_deterministic() {
    let s = small_demo();
    let cfg = ReplayConfig::default();
    let a = replay::replay(&s, Method::SwarmReid, &cfg, |_| {});
    let b = replay::replay(&s, Method::SwarmReid, &cfg, |_| {});
    let strip = |r: &replay::ReplayReport| {
        let mut r = r.clone();
        r.ingest_secs = 0.0;
        r.samples_per_sec = 0.0;
        r.wall_secs = 0.0;
        r
    };
    assert_eq!(strip(&a.report), strip(&b.report));
    assert_eq!(a.snapshot, b.snapshot);
    // The synthetic people are well separated: the gallery must find most of them.
    assert!(a.report.cmc1 > 0.8, "{:?}", a.report);
    assert!(a.report.classes >= 20, "{:?}", a.report);
    assert!(a.report.purity > 0.9, "{:?}", a.report);
    let base = replay::replay(&s, Method::Baseline, &cfg, |_| {});
    assert!(base.report.classes > 0);
}

#[test]
fn stream_files_round_trip_and_dump_is_bit_identical() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = small_demo();
    s.cams = Some((0..s.len() as i64).map(|i| i % 4).collect());
    s.query_cams = Some((0..s.query_ids.len() as i64).map(|i| i % 4).collect());
    stream::save(&dir.path().join("in"), &s).unwrap();
    let loaded = stream::load(&dir.path().join("in")).unwrap();
    assert_eq!(loaded, s);

    let run = |out: &Path| {
        let o = bin()
            .args(["replay", "--json", "--stream"])
            .arg(dir.path().join("in"))
            .arg("--dump")
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let mut v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        for k in [
            "cmc1",
            "cmc5",
            "cmc10",
            "map",
            "strict_cmc1",
            "skipped_fraction",
            "classes",
            "identities",
            "purity",
            "samples",
            "samples_per_sec",
        ] {
            assert!(v.get(k).is_some(), "missing {k} in {v}");
        }
        for k in ["ingest_secs", "samples_per_sec", "wall_secs"] {
            v[k] = serde_json::Value::Null;
        }
        v
    };
    let a = run(&dir.path().join("a"));
    let b = run(&dir.path().join("b"));
    assert_eq!(a, b);
    for f in ["final_features.npy", "final_classes.npy", "final_index.npy"] {
        let x = std::fs::read(dir.path().join("a").join(f)).unwrap();
        let y = std::fs::read(dir.path().join("b").join(f)).unwrap();
        assert!(!x.is_empty());
        assert_eq!(x, y, "{f} differs");
    }
    // The dump is consistent: every stored row is a row of the input, normalised.
    let feats = npy_f32(&dir.path().join("a/final_features.npy"));
    let index = npy_i64(&dir.path().join("a/final_index.npy"));
    assert_eq!(feats.len(), index.len() * s.dim);
    for (k, &row) in index.iter().enumerate().take(50) {
        let stored = &feats[k * s.dim..(k + 1) * s.dim];
        let input = s.row(row as usize);
        let dot: f32 = stored.iter().zip(input).map(|(a, b)| a * b).sum();
        assert!((dot - 1.0).abs() < 1e-4);
    }
}

fn npy_f32(p: &Path) -> Vec<f32> {
    npyz::NpyFile::new(std::fs::File::open(p).unwrap()).unwrap().into_vec().unwrap()
}
fn npy_i64(p: &Path) -> Vec<i64> {
    npyz::NpyFile::new(std::fs::File::open(p).unwrap()).unwrap().into_vec().unwrap()
}

/// Run replay on a broken folder; return its one-line error.
fn replay_error(dir: &Path) -> String {
    let o = bin().args(["replay", "--stream"]).arg(dir).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr).trim().to_owned();
    assert_eq!(err.lines().count(), 1, "{err}");
    err
}

#[test]
fn bad_stream_folders_get_one_line_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good");
    stream::save(&good, &stream::demo(1, 300)).unwrap();
    let copy = |name: &str| {
        let d = dir.path().join(name);
        std::fs::create_dir_all(&d).unwrap();
        for e in std::fs::read_dir(&good).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), d.join(e.file_name())).unwrap();
        }
        d
    };

    let d = copy("missing");
    std::fs::remove_file(d.join("query_ids.npy")).unwrap();
    let e = replay_error(&d);
    assert!(e.contains("query_ids.npy") && e.contains("missing") && e.contains("int64"), "{e}");

    let d = copy("dtype");
    stream::write_npy(&d.join("gallery_ids.npy"), &[3], &[1.0f64, 2.0, 3.0]).unwrap();
    let e = replay_error(&d);
    assert!(e.contains("gallery_ids.npy") && e.contains("<f8") && e.contains("int64"), "{e}");

    let d = copy("shape");
    stream::write_npy(&d.join("gallery_ids.npy"), &[2], &[1i64, 2]).unwrap();
    let e = replay_error(&d);
    assert!(e.contains("gallery_ids.npy") && e.contains("shape"), "{e}");

    let d = copy("dim");
    stream::write_npy(&d.join("query_features.npy"), &[1, 3], &[1.0f32, 0.0, 0.0]).unwrap();
    let e = replay_error(&d);
    assert!(e.contains("query_features.npy") && e.contains("512"), "{e}");

    let d = copy("corrupt");
    std::fs::write(d.join("gallery_features.npy"), b"\x93NUMPY garbage").unwrap();
    let e = replay_error(&d);
    assert!(e.contains("gallery_features.npy") && e.contains("not a valid .npy"), "{e}");

    let d = copy("truncated");
    let bytes = std::fs::read(good.join("gallery_features.npy")).unwrap();
    std::fs::write(d.join("gallery_features.npy"), &bytes[..bytes.len() / 2]).unwrap();
    let e = replay_error(&d);
    assert!(e.contains("gallery_features.npy"), "{e}");

    let e = replay_error(&dir.path().join("nowhere"));
    assert!(e.contains("nowhere"), "{e}");
}

#[test]
fn bad_rows_are_rejected_and_counted_not_fatal() {
    let mut s = stream::demo(2, 2000);
    let d = s.dim;
    s.features[0] = f32::NAN;
    s.features[d..2 * d].fill(0.0);
    s.joints[2] = 99;
    let out = replay::replay(&s, Method::SwarmReid, &ReplayConfig::default(), |_| {});
    assert_eq!(out.report.rejected["non_finite"], 1);
    assert_eq!(out.report.rejected["zero_norm"], 1);
    assert_eq!(out.report.rejected["joints_out_of_range"], 1);
    assert!(out.report.cmc1 > 0.5);
}

#[test]
fn a_bad_config_names_every_bad_value() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "rate_hz = -1\n[gallery]\ntau = 0.5\nmemory_per_class = 0\n[baseline]\ntheta = 9\n").unwrap();
    let o = bin().args(["replay", "--demo", "--config"]).arg(&p).output().unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    for f in ["rate_hz", "tau", "memory_per_class", "theta"] {
        assert!(e.contains(f), "{f} not named in {e}");
    }
    std::fs::write(&p, "[gallery]\ntua = 2.0\n").unwrap();
    let o = bin().args(["replay", "--demo", "--config"]).arg(&p).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("tua"));
}

/// `--trace` writes a decision trace the oracle loader reads, one record per row; it is refused
/// with one line for the baseline, which has no such decisions.
#[test]
fn replay_writes_a_trace_of_every_row() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("trace.json");
    let o = bin().args(["replay", "--demo", "--samples", "3000", "--json", "--trace"]).arg(&trace).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = swarm_reid_sim::oracle::load(&trace).unwrap();
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(t.rows.len() as u64, report["samples"].as_u64().unwrap());
    assert_eq!(t.end.gallery.len() as u64, report["classes"].as_u64().unwrap());
    assert_eq!(report["profile"], "default");
    assert_eq!(report["camera_protocol"], "no cameras");
    let o = bin().args(["replay", "--demo", "--method", "baseline", "--trace"]).arg(&trace).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("--trace"), "{err}");
}
