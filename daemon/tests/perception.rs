//! Perception on the real models of the minimal set (models/fetch.py minimal, which the test
//! script runs first): the person detector on the two photos, batching, and the start-up errors
//! of a wrong model or library. A missing model cache fails these tests; it never skips them.

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test

use std::path::PathBuf;
use std::process::Command;
use swarm_reid_daemon::perception::frame::{BoxXyxy, Rgb};
use swarm_reid_daemon::perception::{Detector, Embedder, PerceptionConfig, Timings, model_cache};

fn cache() -> PathBuf {
    let c = model_cache(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".."));
    for f in ["libonnxruntime.so", "person-detector.onnx", "embedder-random.onnx", "photos/parkour.jpg"] {
        assert!(
            c.join(f).is_file(),
            "{} missing: run models/fetch.py minimal (scripts/test.sh does)",
            c.join(f).display()
        );
    }
    c
}

/// The minimal set's detector: a 2-class (normal, fall) YOLOv8s whose both classes are people.
/// Its person scores are low (0.30-0.57 on parkour.jpg; YOLO11n-pose gives 0.81-0.92), hence
/// a lower threshold and a tighter NMS than the defaults (models/README.md).
fn config() -> PerceptionConfig {
    let c = cache();
    let mut p = PerceptionConfig { onnx_runtime: c.join("libonnxruntime.so"), ..PerceptionConfig::default() };
    p.detector.model = c.join("person-detector.onnx");
    p.detector.person_classes = vec![0, 1];
    p.detector.score_threshold = 0.3;
    p.detector.iou_threshold = 0.4;
    p.embedder.model = c.join("embedder-random.onnx");
    p
}

fn photo(name: &str) -> Rgb {
    Rgb::decode(&std::fs::read(cache().join("photos").join(name)).unwrap()).unwrap()
}

/// The people in the photos, boxes read off YOLO11n-pose's output (and checked by eye).
const PARKOUR: [BoxXyxy; 3] = [
    BoxXyxy { x1: 368.0, y1: 67.0, x2: 597.0, y2: 275.0 },
    BoxXyxy { x1: 677.0, y1: 235.0, x2: 831.0, y2: 428.0 },
    BoxXyxy { x1: 393.0, y1: 448.0, x2: 1032.0, y2: 790.0 },
];
const GUGGENHEIM: [BoxXyxy; 1] = [BoxXyxy { x1: 828.0, y1: 86.0, x2: 1496.0, y2: 614.0 }];

/// Every person matched by exactly one detection that overlaps it (IoU >= 0.3: the detectors
/// box a crouching jumper differently), and nothing else.
fn assert_finds(found: &[BoxXyxy], people: &[BoxXyxy]) {
    assert_eq!(found.len(), people.len(), "found {found:?}");
    for p in people {
        let hits = found.iter().filter(|f| f.iou(p) >= 0.3).count();
        assert_eq!(hits, 1, "{p:?} matched by {hits} of {found:?}");
    }
}

#[test]
fn the_person_detector_finds_the_three_people_in_parkour_and_the_one_in_guggenheim() {
    let mut d = Detector::open(&config()).unwrap();
    assert_eq!(d.input_size(), (640, 640));
    let mut t = Timings::default();
    let parkour: Vec<BoxXyxy> = d.detect(&photo("parkour.jpg"), &mut t).unwrap().iter().map(|d| d.bbox).collect();
    assert_finds(&parkour, &PARKOUR);
    let gug: Vec<BoxXyxy> = d.detect(&photo("guggenheim-bilbao.jpg"), &mut t).unwrap().iter().map(|d| d.bbox).collect();
    assert_finds(&gug, &GUGGENHEIM);
    assert!(t.detector > t.letterbox && t.postprocess > std::time::Duration::ZERO);
}

#[test]
fn batched_embeddings_equal_one_by_one_and_are_unit_length() {
    let cfg = config();
    let mut e = Embedder::open(&cfg, 128).unwrap();
    assert_eq!((e.crop_size(), e.batch()), ((128, 256), 16));
    let img = photo("parkour.jpg");
    let boxes: Vec<BoxXyxy> = (0..19)
        .map(|i| {
            let x = 20.0 + 50.0 * i as f32;
            BoxXyxy { x1: x, y1: 10.0 + 20.0 * (i % 5) as f32, x2: x + 120.0 + i as f32, y2: 400.0 + 10.0 * i as f32 }
        })
        .collect();
    let mut t = Timings::default();
    let batched = e.embed(&img, &boxes, &mut t).unwrap();
    let single = e.embed_in_batches(&img, &boxes, 1, &mut t).unwrap();
    assert_eq!(batched.len(), 19);
    for (i, (b, s)) in batched.iter().zip(&single).enumerate() {
        let (b, s) = (b.as_ref().unwrap(), s.as_ref().unwrap());
        let norm: f32 = b.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "crop {i}: norm {norm}");
        let diff = b.iter().zip(s).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(diff < 1e-5, "crop {i}: batched and single differ by {diff}");
    }
    // Different crops give different vectors (the random net is still a function of the pixels).
    let d01: f32 =
        batched[0].as_ref().unwrap().iter().zip(batched[1].as_ref().unwrap()).map(|(a, b)| (a - b).abs()).sum();
    assert!(d01 > 1e-3);
}

#[test]
fn a_model_that_does_not_fit_its_role_is_refused_at_start() {
    let cfg = config();
    // The embedder as a detector: a [N, 3, 256, 128] -> [N, 128] model.
    let mut as_detector = cfg.clone();
    as_detector.detector.model = cfg.embedder.model.clone();
    let e = Detector::open(&as_detector).unwrap_err().to_string();
    assert!(e.contains("embedder-random.onnx") && e.contains("[1, channels, anchors]"), "{e}");
    // The detector as an embedder: output [1, 6, 8400] is no [N, D].
    let mut as_embedder = cfg.clone();
    as_embedder.embedder.model = cfg.detector.model.clone();
    let e = Embedder::open(&as_embedder, 128).unwrap_err().to_string();
    assert!(e.contains("person-detector.onnx") && e.contains("[N, D]"), "{e}");
    // The gallery's dimension is not the model's.
    let e = Embedder::open(&cfg, 512).unwrap_err().to_string();
    assert!(e.contains("128") && e.contains("512"), "{e}");
    // A class that the detector does not have.
    let mut classes = cfg.clone();
    classes.detector.person_classes = vec![0, 5];
    let e = Detector::open(&classes).unwrap_err().to_string();
    assert!(e.contains("person_classes"), "{e}");
    // Not a model at all, and no file.
    let dir = std::env::temp_dir().join(format!("swarm-reid-perception-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let junk = dir.join("junk.onnx");
    std::fs::write(&junk, b"this is not a protobuf").unwrap();
    let mut bad = cfg.clone();
    bad.detector.model = junk;
    let e = Detector::open(&bad).unwrap_err().to_string();
    assert!(e.contains("junk.onnx") && e.contains("not a model"), "{e}");
    bad.detector.model = dir.join("absent.onnx");
    let e = Detector::open(&bad).unwrap_err().to_string();
    assert!(e.contains("absent.onnx") && e.contains("no such file"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn detect_cli(extra: &[&str]) -> std::process::Output {
    let c = cache();
    let q = |p: PathBuf| format!("\"{}\"", p.display());
    Command::new(env!("CARGO_BIN_EXE_swarm-reid-daemon"))
        .args(["--set", &format!("perception.onnx_runtime={}", q(c.join("libonnxruntime.so")))])
        .args(["--set", &format!("perception.detector.model={}", q(c.join("person-detector.onnx")))])
        .args(["--set", "perception.detector.person_classes=[0, 1]"])
        .args(["--set", "perception.detector.score_threshold=0.3", "--set", "perception.detector.iou_threshold=0.4"])
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn detect_prints_the_people_and_draws_them() {
    let c = cache();
    let out_png = std::env::temp_dir().join(format!("swarm-reid-detect-{}.png", std::process::id()));
    let image = c.join("photos/parkour.jpg");
    let out =
        detect_cli(&["detect", "--json", "--image", image.to_str().unwrap(), "--draw", out_png.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(doc["people"].as_array().unwrap().len(), 3, "{doc}");
    assert_eq!((doc["width"].as_u64(), doc["height"].as_u64()), (Some(1280), Some(852)));
    // The overlay: same size as the photo, and not the photo (boxes drawn).
    let drawn = Rgb::decode(&std::fs::read(&out_png).unwrap()).unwrap();
    let photo = photo("parkour.jpg");
    assert_eq!((drawn.width, drawn.height), (photo.width, photo.height));
    let changed = drawn.data.chunks(3).zip(photo.data.chunks(3)).filter(|(a, b)| a != b).count();
    assert!(changed > 1000, "{changed} pixels drawn");
    std::fs::remove_file(&out_png).unwrap();
    // Text output names every person.
    let text = detect_cli(&["detect", "--image", c.join("photos/guggenheim-bilbao.jpg").to_str().unwrap()]);
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(text.contains("1 people") && text.contains("person 0"), "{text}");
}

#[test]
fn a_missing_onnx_runtime_is_one_clear_error() {
    let c = cache();
    let image = c.join("photos/parkour.jpg");
    let out = detect_cli(&[
        "--set",
        "perception.onnx_runtime=\"/nonexistent/libonnxruntime.so\"",
        "detect",
        "--image",
        image.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("ONNX Runtime library /nonexistent/libonnxruntime.so: no such file"), "{err}");
    assert!(err.contains("models/fetch.py"), "{err}");
    // Not a library: dlopen's own complaint, with the path.
    let out = detect_cli(&[
        "--set",
        &format!("perception.onnx_runtime=\"{}\"", image.display()),
        "detect",
        "--image",
        image.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.code() == Some(1) && err.contains("cannot load"), "{err}");
}

#[test]
fn a_camera_daemon_with_a_wrong_model_does_not_start() {
    let c = cache();
    let q = |p: PathBuf| format!("\"{}\"", p.display());
    let out = Command::new(env!("CARGO_BIN_EXE_swarm-reid-daemon"))
        .args(["--set", "source.kind=\"images\"", "--set", &format!("source.folder={}", q(c.join("photos")))])
        .args(["--set", &format!("perception.onnx_runtime={}", q(c.join("libonnxruntime.so")))])
        .args(["--set", &format!("perception.detector.model={}", q(c.join("person-detector.onnx")))])
        .args(["--set", "perception.detector.person_classes=[0, 1]"])
        // The embedder gives 128 dimensions; the gallery expects the default 512.
        .args(["--set", &format!("perception.embedder.model={}", q(c.join("embedder-random.onnx")))])
        .args(["--metrics-listen", "127.0.0.1:0"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("perception") && err.contains("embedder-random.onnx") && err.contains("512"), "{err}");
    assert!(out.stdout.is_empty(), "no ready line: {}", String::from_utf8_lossy(&out.stdout));
}
