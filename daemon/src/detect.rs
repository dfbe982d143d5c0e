//! `swarm-reid-daemon detect`: the perception on one image, printed (and drawn).

use crate::config::DaemonConfig;
use anyhow::Context;
use std::path::Path;

/// `swarm-reid-daemon detect`.
#[allow(clippy::disallowed_methods)] // the decode stage's wall-clock time, printed
pub fn detect(cfg: &DaemonConfig, image: &Path, draw: Option<&Path>, embed: bool, json: bool) -> anyhow::Result<()> {
    use crate::perception::{Detector, Embedder, Timings, detect::COCO_KEYPOINTS, draw, frame::Rgb};
    let pc = &cfg.perception;
    let mut detector = Detector::open(pc)?;
    let bytes = std::fs::read(image).with_context(|| format!("{}", image.display()))?;
    let mut t = Timings::default();
    let start = std::time::Instant::now();
    let img = Rgb::decode(&bytes).with_context(|| format!("{}", image.display()))?;
    t.decode = start.elapsed();
    let dets = detector.detect(&img, &mut t)?;
    let embeddings = if embed {
        let mut e = Embedder::open(pc, cfg.dim)?;
        let boxes: Vec<_> = dets.iter().map(|d| d.bbox).collect();
        e.embed(&img, &boxes, &mut t)?
    } else {
        Vec::new()
    };
    let kt = pc.detector.keypoint_threshold;
    if let Some(out) = draw {
        let mut canvas = img.clone();
        draw::overlay(&mut canvas, &dets, kt);
        draw::save_png(&canvas, out).map_err(anyhow::Error::msg)?;
    }
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    if json {
        let people: Vec<_> = dets
            .iter()
            .enumerate()
            .map(|(i, d)| {
                serde_json::json!({
                    "bbox": d.bbox,
                    "score": d.score,
                    "class": d.class,
                    "joints_visible": d.joints_visible(kt),
                    "keypoints": d.keypoints.iter().enumerate().map(|(k, p)| serde_json::json!({
                        "name": COCO_KEYPOINTS.get(k).copied().unwrap_or("keypoint"),
                        "x": p.x, "y": p.y, "visibility": p.visibility,
                    })).collect::<Vec<_>>(),
                    "embedding_dim": embeddings.get(i).map(|e| e.as_ref().map_or(0, Vec::len)),
                })
            })
            .collect();
        let timings: serde_json::Map<String, serde_json::Value> =
            t.by_stage().iter().map(|(s, d)| (s.to_string(), serde_json::json!(ms(*d)))).collect();
        let doc = serde_json::json!({
            "image": image.display().to_string(),
            "width": img.width,
            "height": img.height,
            "layout": format!("{:?}", detector.shape().layout),
            "people": people,
            "timings_ms": timings,
        });
        println!("{doc}");
        return Ok(());
    }
    println!(
        "{}: {}x{}, {} people ({:?})",
        image.display(),
        img.width,
        img.height,
        dets.len(),
        detector.shape().layout
    );
    for (i, d) in dets.iter().enumerate() {
        let b = d.bbox;
        let joints =
            d.joints_visible(kt).map_or("no keypoints".to_string(), |j| format!("{j}/{} joints", d.keypoints.len()));
        println!(
            "  person {i}: box ({:.0}, {:.0})-({:.0}, {:.0}), score {:.2}, class {}, {joints}",
            b.x1, b.y1, b.x2, b.y2, d.score, d.class
        );
        for (k, p) in d.keypoints.iter().enumerate().filter(|(_, p)| p.visibility >= kt) {
            println!(
                "    {:<15} ({:.0}, {:.0}) {:.2}",
                COCO_KEYPOINTS.get(k).copied().unwrap_or("keypoint"),
                p.x,
                p.y,
                p.visibility
            );
        }
        if let Some(e) = embeddings.get(i) {
            println!(
                "    embedding: {}",
                e.as_ref().map_or("not finite (dropped)".to_string(), |v| format!("{} dimensions", v.len()))
            );
        }
    }
    let stages: Vec<String> =
        t.by_stage().iter().filter(|(_, d)| !d.is_zero()).map(|(s, d)| format!("{s} {:.1} ms", ms(*d))).collect();
    println!("  time: {}", stages.join(", "));
    Ok(())
}
