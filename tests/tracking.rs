//! The camera's tracker against the truth, scored by an implementation nobody here wrote:
//! py-motmetrics (`tests/tools/mot_eval.py`, the MOTChallenge metrics) on synthetic box
//! sequences this test makes: people walking and crossing, hiding each other (lower scores,
//! then no box at all), missed detections, jitter and false positives.
//!
//! Run with `--nocapture` to see the numbers the README quotes.

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test

use std::fmt::Write;
use swarm_reid_core::synth::SplitMix64;
use swarm_reid_daemon::perception::frame::BoxXyxy;
use swarm_reid_daemon::perception::track::{Tracker, TrackerConfig};

const W: f64 = 960.0;
const H: f64 = 540.0;

/// A scenario of synthetic people.
struct Scenario {
    name: &'static str,
    people: usize,
    frames: usize,
    /// Probability that a visible person's box is missed anyway.
    miss: f64,
    /// False positives per frame.
    false_positives: f64,
    /// Two people walk straight through each other (the first two), the rest wander.
    crossing: bool,
}

struct Person {
    x: f64,
    y: f64,
    vx: f64,
    vy: f64,
    w: f64,
    h: f64,
}

/// One frame: the true boxes (id, box, visibility) and the detections (box, score).
type Frame = (Vec<(usize, [f64; 4], f64)>, Vec<([f64; 4], f32)>);

fn simulate(s: &Scenario, seed: u64) -> Vec<Frame> {
    let mut rng = SplitMix64::new(seed);
    let mut people: Vec<Person> = (0..s.people)
        .map(|i| {
            let h = 120.0 + 80.0 * rng.next_f64();
            let (x, vx) = if s.crossing && i < 2 {
                (if i == 0 { 100.0 } else { W - 160.0 }, if i == 0 { 4.0 } else { -4.0 })
            } else {
                (W * rng.next_f64(), 3.0 * (rng.next_f64() - 0.5))
            };
            let y = if s.crossing && i < 2 { 300.0 + 20.0 * i as f64 } else { (H - h) * rng.next_f64() };
            Person { x, y, vx, vy: 1.5 * (rng.next_f64() - 0.5), w: 0.4 * h, h }
        })
        .collect();
    let mut frames = Vec::with_capacity(s.frames);
    for _ in 0..s.frames {
        for p in &mut people {
            p.x += p.vx;
            p.y += p.vy;
            if p.x < 0.0 || p.x + p.w > W {
                p.vx = -p.vx;
            }
            if p.y < 0.0 || p.y + p.h > H {
                p.vy = -p.vy;
            }
            // Wanderers change their minds now and then.
            if rng.next_f64() < 0.01 {
                p.vx = 3.0 * (rng.next_f64() - 0.5);
            }
        }
        let boxes: Vec<[f64; 4]> = people.iter().map(|p| [p.x, p.y, p.x + p.w, p.y + p.h]).collect();
        let (mut truth, mut dets) = (Vec::new(), Vec::new());
        for (i, b) in boxes.iter().enumerate() {
            // The share of this box hidden by the people in front (lower feet: nearer).
            let hidden = boxes
                .iter()
                .enumerate()
                .filter(|&(j, o)| j != i && o[3] > b[3])
                .map(|(_, o)| overlap(b, o))
                .fold(0.0, f64::max);
            let visible = 1.0 - hidden;
            let clipped = [b[0].max(0.0), b[1].max(0.0), b[2].min(W), b[3].min(H)];
            if visible < 0.25 {
                continue; // hidden: neither in the truth nor detected
            }
            truth.push((i, clipped, visible));
            if rng.next_f64() < s.miss {
                continue;
            }
            let jitter = |rng: &mut SplitMix64| 0.02 * (clipped[3] - clipped[1]) * rng.normal();
            let det = [
                clipped[0] + jitter(&mut rng),
                clipped[1] + jitter(&mut rng),
                clipped[2] + jitter(&mut rng),
                clipped[3] + jitter(&mut rng),
            ];
            // Half hidden people are found with low confidence.
            let score = if visible < 0.6 { 0.15 + 0.3 * rng.next_f64() } else { 0.6 + 0.35 * rng.next_f64() };
            dets.push((det, score as f32));
        }
        let mut fp = s.false_positives;
        while rng.next_f64() < fp {
            fp -= 1.0;
            let (x, y, h) = (W * rng.next_f64(), H * rng.next_f64(), 60.0 + 100.0 * rng.next_f64());
            dets.push(([x, y, x + 0.4 * h, y + h], (0.2 + 0.5 * rng.next_f64()) as f32));
        }
        frames.push((truth, dets));
    }
    frames
}

/// The share of `a` covered by `b`.
fn overlap(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    w * h / ((a[2] - a[0]) * (a[3] - a[1]))
}

fn mot_line(out: &mut String, frame: usize, id: u64, b: &[f64; 4], conf: f64) {
    writeln!(out, "{},{},{:.2},{:.2},{:.2},{:.2},{conf},-1,-1,-1", frame + 1, id, b[0], b[1], b[2] - b[0], b[3] - b[1])
        .unwrap();
}

/// Track the scenario; motmetrics' figures.
fn score(s: &Scenario, seed: u64, cfg: &TrackerConfig) -> serde_json::Value {
    let frames = simulate(s, seed);
    let mut tracker = Tracker::new(cfg.clone());
    let (mut gt, mut hyp) = (String::new(), String::new());
    for (f, (truth, dets)) in frames.iter().enumerate() {
        for (id, b, _) in truth {
            mot_line(&mut gt, f, *id as u64 + 1, b, 1.0);
        }
        let boxes: Vec<(BoxXyxy, f32)> = dets
            .iter()
            .map(|(b, s)| (BoxXyxy { x1: b[0] as f32, y1: b[1] as f32, x2: b[2] as f32, y2: b[3] as f32 }, *s))
            .collect();
        for ((b, s), id) in dets.iter().zip(tracker.update(&boxes)) {
            if let Some(id) = id {
                mot_line(&mut hyp, f, id, b, f64::from(*s));
            }
        }
    }
    let dir = swarm_reid_e2e::scratch(&format!("tracking-{}-{}", s.name, cfg.max_lost_frames));
    std::fs::write(dir.join("gt.txt"), gt).unwrap();
    std::fs::write(dir.join("hyp.txt"), hyp).unwrap();
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/mot_eval.py");
    let out = std::process::Command::new("python3")
        .arg(script)
        .arg(dir.join("gt.txt"))
        .arg(dir.join("hyp.txt"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "motmetrics failed (scripts/test.sh installs it: pip install motmetrics): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("{:<10} max_lost_frames {:>3}: {v}", s.name, cfg.max_lost_frames);
    v
}

#[test]
fn the_tracker_keeps_identities_through_crossings_occlusions_and_misses() {
    let scenarios = [
        Scenario { name: "crossing", people: 2, frames: 300, miss: 0.05, false_positives: 0.0, crossing: true },
        Scenario { name: "crowd", people: 8, frames: 600, miss: 0.05, false_positives: 0.2, crossing: true },
        Scenario { name: "hard", people: 14, frames: 600, miss: 0.15, false_positives: 0.5, crossing: true },
    ];
    // ByteTrack's default keeps a lost track 30 frames (1 s at 30 fps); people hidden longer
    // come back under a new id. A longer memory bridges those gaps. Each bound holds with a
    // margin on this seed (the README gives the figures).
    let default = TrackerConfig::default();
    let long = TrackerConfig { max_lost_frames: 120, ..TrackerConfig::default() };
    let bounds = [
        // measured on 2026-12-18: IDF1 0.964, 0 switches (both)
        ("crossing", &default, 0.95, 1.0),
        ("crossing", &long, 0.95, 1.0),
        // 0.644, 10 switches; 0.886, 2 switches
        ("crowd", &default, 0.58, 14.0),
        ("crowd", &long, 0.80, 4.0),
        // 0.575, 22 switches; 0.757, 9 switches
        ("hard", &default, 0.50, 30.0),
        ("hard", &long, 0.68, 14.0),
    ];
    for (name, cfg, min_idf1, max_switches) in bounds {
        let s = scenarios.iter().find(|s| s.name == name).unwrap();
        let v = score(s, 17, cfg);
        let (idf1, switches) = (v["idf1"].as_f64().unwrap(), v["num_switches"].as_f64().unwrap());
        let lost = cfg.max_lost_frames;
        assert!(idf1 >= min_idf1, "{name}, {lost} frames: IDF1 {idf1:.3} < {min_idf1}: {v}");
        assert!(switches <= max_switches, "{name}, {lost} frames: {switches} identity switches > {max_switches}: {v}");
    }
}

/// The same boxes give the same ids.
#[test]
fn tracking_is_deterministic() {
    let s = Scenario { name: "det", people: 6, frames: 200, miss: 0.1, false_positives: 0.3, crossing: false };
    let run = || {
        let mut t = Tracker::new(TrackerConfig::default());
        simulate(&s, 3)
            .iter()
            .map(|(_, d)| {
                let b: Vec<_> = d
                    .iter()
                    .map(|(b, s)| (BoxXyxy { x1: b[0] as f32, y1: b[1] as f32, x2: b[2] as f32, y2: b[3] as f32 }, *s))
                    .collect();
                t.update(&b)
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
}
