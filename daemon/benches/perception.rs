//! Perception speed on this machine, per frame: decode, letterbox, detector, postprocess,
//! crops, embedder, gallery; each model also timed bare (the same session on a ready tensor),
//! interleaved with the pipeline in one run so that the ratios hold on a noisy machine.
//!
//!     python3 models/fetch.py full      # YOLO11n-pose and OSNet (random weights: speed only)
//!     cargo bench -p swarm-reid-daemon --bench perception
//!
//! Targets (issue 5): the detector in the pipeline within 10% of bare ONNX Runtime; OSNet x0_25
//! at batch 16 at most 1.2 ms a crop; all pre- and post-processing at most 10% of model time.
//! `PERCEPTION_BENCH_ITERS` (default 40) sets the timed iterations; `PERCEPTION_BENCH_SPIN=0`
//! stops ONNX Runtime's threads spinning (on by default, as in the daemon).

#![allow(clippy::unwrap_used, clippy::disallowed_methods)] // a benchmark: wall-clock timing is the point

use std::path::PathBuf;
use std::time::{Duration, Instant};
use swarm_reid_core::{
    BaselineConfig, ExchangeConfig, GalleryConfig, Method, Observation, ObservationId, RobotId, SampleMeta, SimTime,
};
use swarm_reid_daemon::perception::frame::{BoxXyxy, Rgb};
use swarm_reid_daemon::perception::{Perception, PerceptionConfig, Timings, model_cache};

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn main() {
    let cache = model_cache(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".."));
    let need = ["libonnxruntime.so", "yolo11n-pose.onnx", "osnet_x0_25.onnx", "photos/parkour.jpg"];
    for f in need {
        assert!(cache.join(f).is_file(), "{} missing: run `python3 models/fetch.py full`", cache.join(f).display());
    }
    let iters: usize = std::env::var("PERCEPTION_BENCH_ITERS").ok().and_then(|s| s.parse().ok()).unwrap_or(40);
    let mut cfg = PerceptionConfig { onnx_runtime: cache.join("libonnxruntime.so"), ..PerceptionConfig::default() };
    // The config's default (spinning on) unless PERCEPTION_BENCH_SPIN=0|1 says otherwise.
    if let Ok(v) = std::env::var("PERCEPTION_BENCH_SPIN") {
        cfg.spin = v == "1";
    }
    cfg.detector.model = cache.join("yolo11n-pose.onnx");
    cfg.embedder.model = cache.join("osnet_x0_25.onnx");
    let dim = 512;
    let mut p = Perception::open(&cfg, dim).unwrap();
    let jpeg = std::fs::read(cache.join("photos/parkour.jpg")).unwrap();
    let img = Rgb::decode(&jpeg).unwrap();
    let gallery_cfg = GalleryConfig::default();
    let mut engine =
        Method::SwarmReid.engine(RobotId(0), dim, &gallery_cfg, &BaselineConfig::default(), &ExchangeConfig::default());
    // 16 crops for the batch measurement: the three people, repeated with small shifts.
    let people: Vec<BoxXyxy> =
        p.detector.detect(&img, &mut Timings::default()).unwrap().iter().map(|d| d.bbox).collect();
    assert_eq!(people.len(), 3, "YOLO11n-pose finds the 3 people of parkour.jpg");
    let crops16: Vec<BoxXyxy> = (0..16)
        .map(|i| {
            let b = people[i % 3];
            let s = (i / 3) as f32 * 2.0;
            BoxXyxy { x1: b.x1 + s, y1: b.y1 + s, x2: b.x2 - s, y2: b.y2 - s }
        })
        .collect();
    let (mut bare_det, mut bare_emb16, mut pipe_emb16, mut totals) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut stages: Vec<Timings> = Vec::new();
    let mut gallery = Vec::new();
    let mut now = 0u64;
    for i in 0..(iters + 3) {
        // Bare detector: the session on the tensor the letterbox left in its input buffer.
        let t0 = Instant::now();
        p.detector.run_bare().unwrap();
        let bare = t0.elapsed();
        // Bare embedder at batch 16 vs the pipeline's crops + embedder at batch 16.
        let mut te = Timings::default();
        p.embedder.embed(&img, &crops16, &mut te).unwrap();
        let t1 = Instant::now();
        p.embedder.run_bare(16).unwrap();
        let bare16 = t1.elapsed();
        // The whole frame: decode, detect, embed, gallery.
        let t2 = Instant::now();
        let mut t = Timings::default();
        let frame = Rgb::decode(&jpeg).unwrap();
        t.decode = t2.elapsed();
        let out = p.perceive(&frame, gallery_cfg.joints_total, t).unwrap();
        let tg = Instant::now();
        for (k, person) in out.people.iter().enumerate() {
            now += 200_000;
            let meta = SampleMeta {
                id: ObservationId(now * 64 + k as u64),
                origin: RobotId(0),
                joints_visible: person.joints_visible,
                observed_at: SimTime(now),
                track: None,
            };
            engine.observe(SimTime(now), Observation { embedding: person.embedding.clone(), meta });
        }
        let g = tg.elapsed();
        let total = t2.elapsed();
        if i >= 3 {
            bare_det.push(bare);
            bare_emb16.push(bare16);
            pipe_emb16.push(te.crops + te.embedder);
            stages.push(out.timings);
            gallery.push(g);
            totals.push(total);
        }
    }
    let stage = |f: fn(&Timings) -> Duration| median(stages.iter().map(f).collect());
    let (decode, letterbox, detector, post, crops, embedder) = (
        stage(|t| t.decode),
        stage(|t| t.letterbox),
        stage(|t| t.detector),
        stage(|t| t.postprocess),
        stage(|t| t.crops),
        stage(|t| t.embedder),
    );
    let (bare_det, bare16, pipe16, g, total) =
        (median(bare_det), median(bare_emb16), median(pipe_emb16), median(gallery), median(totals));
    println!(
        "perception on parkour.jpg (1280x852, 3 people), {iters} iterations, medians, threads {}, spin {}",
        cfg.threads, cfg.spin
    );
    println!("  YOLO11n-pose 640 px; OSNet x0_25 256x128 (RANDOM weights: speed only)");
    println!("stage        ms");
    for (name, d) in [
        ("decode", decode),
        ("letterbox", letterbox),
        ("detector", detector),
        ("postprocess", post),
        ("crops", crops),
        ("embedder", embedder),
        ("gallery", g),
    ] {
        println!("  {name:<11} {:>7.2}", ms(d));
    }
    println!("  {:<11} {:>7.2}  ({:.1} frames/s end to end)", "total", ms(total), 1.0 / total.as_secs_f64());
    let det_ratio = detector.as_secs_f64() / bare_det.as_secs_f64();
    println!(
        "detector in the pipeline / bare ONNX Runtime: {:.2} / {:.2} ms = {det_ratio:.3}  [target <= 1.10]",
        ms(detector),
        ms(bare_det)
    );
    println!(
        "OSNet x0_25 batch 16: bare {:.2} ms ({:.3} ms/crop), with crops {:.2} ms ({:.3} ms/crop)  [target <= 1.2 ms/crop]",
        ms(bare16),
        ms(bare16) / 16.0,
        ms(pipe16),
        ms(pipe16) / 16.0
    );
    let model = detector + embedder;
    let pre_post = letterbox + post + crops;
    println!(
        "pre- and post-processing (letterbox + postprocess + crops) / model time: {:.2} / {:.2} ms = {:.3}  [target <= 0.10]",
        ms(pre_post),
        ms(model),
        pre_post.as_secs_f64() / model.as_secs_f64()
    );
    println!(
        "  with JPEG decoding counted too: {:.3} (a ROS 2 or YUYV camera frame needs no decoding)",
        (pre_post + decode).as_secs_f64() / model.as_secs_f64()
    );
}
