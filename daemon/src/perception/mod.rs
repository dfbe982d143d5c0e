//! Perception: frames in, people out. A YOLOv8 / YOLO11 detector (detect or pose layout) finds
//! the people, a re-id embedder (`[N, 3, H, W] -> [N, D]`, OSNet 256 x 128 by default) turns each
//! crop into an L2-normalised embedding; both run in ONNX Runtime ([`onnx`]).
//!
//! Everything here is blocking and CPU-heavy: the daemon runs it on a thread of its own, never
//! on the async loop. Each stage is timed ([`Timings`]) for the metrics and the benchmark.

pub mod assign;
pub mod detect;
pub mod draw;
pub mod frame;
pub mod kalman;
pub mod onnx;
pub mod track;

use detect::{DecodeParams, Detection, LayoutChoice, OutputShape};
use frame::{BoxXyxy, Letterbox, Normalize, Rgb};
use ort::session::Session;
use ort::value::TensorRef;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use swarm_reid_core::config::Checker;

pub use onnx::ModelError;

/// The most people one frame may give (`detector.max_detections`): observation ids are made
/// unique per frame with it.
pub const MAX_DETECTIONS: usize = 1024;

/// `[perception]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PerceptionConfig {
    /// The ONNX Runtime shared library (1.31 or later).
    pub onnx_runtime: PathBuf,
    /// ONNX Runtime's intra-op threads, one pool for both models (per process).
    pub threads: usize,
    /// Let those threads spin while waiting for work (ONNX Runtime's default): measured here,
    /// YOLO11n-pose 45 vs 50-64 ms and OSNet x0_25 at batch 16 17.4 vs 23-30 ms without (the
    /// perception benchmark); the price is CPU burnt between runs. Off on a robot whose cores
    /// are busy elsewhere.
    pub spin: bool,
    pub detector: DetectorConfig,
    pub embedder: EmbedderConfig,
    pub tracker: track::TrackerConfig,
    /// At most one sample per track in this many seconds, unless its view changes (visible
    /// joints by 3 or more, or the box's aspect ratio by more than a quarter): a camera at
    /// 15 fps would otherwise fill the gallery with near-copies. 0: every detection is a sample.
    pub sample_every_secs: f64,
}

/// `[perception.detector]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetectorConfig {
    pub model: PathBuf,
    pub layout: LayoutChoice,
    /// The input side for a model with dynamic spatial dimensions (a fixed input wins).
    pub input_size: usize,
    pub score_threshold: f32,
    pub iou_threshold: f32,
    /// For detect layouts: which classes are people (COCO: `[0]`).
    pub person_classes: Vec<usize>,
    pub max_detections: usize,
    /// People shorter than this many pixels are not embedded.
    pub min_height_px: f32,
    /// A keypoint at or above this visibility counts as a visible joint.
    pub keypoint_threshold: f32,
}

/// `[perception.embedder]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EmbedderConfig {
    pub model: PathBuf,
    /// The crop size for a model with dynamic spatial dimensions (OSNet: 256 x 128).
    pub height: usize,
    pub width: usize,
    /// Crops per run (a fixed batch dimension in the model wins).
    pub batch: usize,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        PerceptionConfig {
            onnx_runtime: "models/cache/libonnxruntime.so".into(),
            threads: 2,
            spin: true,
            detector: DetectorConfig::default(),
            embedder: EmbedderConfig::default(),
            tracker: track::TrackerConfig::default(),
            sample_every_secs: 0.5,
        }
    }
}

impl Default for DetectorConfig {
    fn default() -> Self {
        DetectorConfig {
            model: "models/cache/yolo11n-pose.onnx".into(),
            layout: LayoutChoice::Auto,
            input_size: 640,
            score_threshold: 0.4,
            iou_threshold: 0.5,
            person_classes: vec![0],
            max_detections: 50,
            min_height_px: 32.0,
            keypoint_threshold: 0.5,
        }
    }
}

impl Default for EmbedderConfig {
    fn default() -> Self {
        EmbedderConfig { model: "models/cache/osnet_x0_25.onnx".into(), height: 256, width: 128, batch: 16 }
    }
}

impl PerceptionConfig {
    pub fn check(&self, c: &mut Checker) {
        c.range("threads", self.threads as f64, 1.0, 256.0);
        let d = &self.detector;
        c.range("detector.input_size", d.input_size as f64, 32.0, 4096.0);
        c.check(d.input_size.is_multiple_of(32), "detector.input_size", "must be a multiple of 32 (the YOLO stride)");
        c.range("detector.score_threshold", d.score_threshold.into(), 0.0, 1.0);
        c.range("detector.iou_threshold", d.iou_threshold.into(), 0.0, 1.0);
        c.range("detector.max_detections", d.max_detections as f64, 1.0, MAX_DETECTIONS as f64);
        c.range("detector.min_height_px", d.min_height_px.into(), 0.0, 16_384.0);
        c.range("detector.keypoint_threshold", d.keypoint_threshold.into(), 0.0, 1.0);
        c.check(!d.person_classes.is_empty(), "detector.person_classes", "needs at least one class");
        let e = &self.embedder;
        c.range("embedder.height", e.height as f64, 8.0, 2048.0);
        c.range("embedder.width", e.width as f64, 8.0, 2048.0);
        c.range("embedder.batch", e.batch as f64, 1.0, 1024.0);
        self.tracker.check(c);
        c.range("sample_every_secs", self.sample_every_secs, 0.0, 3_600.0);
    }

    fn settings(&self) -> onnx::PoolSettings {
        onnx::PoolSettings { threads: self.threads, spin: self.spin }
    }
}

/// Time spent per stage of one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Timings {
    pub decode: Duration,
    pub letterbox: Duration,
    pub detector: Duration,
    /// Output decoding and NMS.
    pub postprocess: Duration,
    pub crops: Duration,
    pub embedder: Duration,
}

impl Timings {
    pub fn by_stage(&self) -> [(&'static str, Duration); 6] {
        [
            ("decode", self.decode),
            ("letterbox", self.letterbox),
            ("detector", self.detector),
            ("postprocess", self.postprocess),
            ("crops", self.crops),
            ("embedder", self.embedder),
        ]
    }

    pub fn add(&mut self, o: &Timings) {
        self.decode += o.decode;
        self.letterbox += o.letterbox;
        self.detector += o.detector;
        self.postprocess += o.postprocess;
        self.crops += o.crops;
        self.embedder += o.embedder;
    }
}

/// A failure on one frame (the model ran before, at start-up: this is rare and per frame).
#[derive(Debug, thiserror::Error)]
#[error("{stage}: {reason}")]
pub struct RunError {
    pub stage: &'static str,
    pub reason: String,
}

fn run_err(stage: &'static str) -> impl Fn(ort::Error) -> RunError {
    move |e| RunError { stage, reason: e.to_string() }
}

/// The detector: a session, its input geometry and its output layout.
pub struct Detector {
    session: Session,
    input_w: usize,
    input_h: usize,
    shape: OutputShape,
    params: DecodeParams,
    input: Vec<f32>,
}

impl std::fmt::Debug for Detector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Detector").field("input", &(self.input_w, self.input_h)).field("shape", &self.shape).finish()
    }
}

/// A fixed dimension, or `dynamic` when the model leaves it open.
fn dim_or(d: i64, dynamic: usize) -> usize {
    if d > 0 { d as usize } else { dynamic }
}

/// A session on an image model: one float `[batch, 3, height, width]` input (`expect` names
/// the batch for the error) and one float output. The input's and the output's shapes.
fn open_image_model(
    cfg: &PerceptionConfig,
    path: &Path,
    expect: &str,
) -> Result<(Session, [i64; 4], Vec<i64>), ModelError> {
    let env = onnx::environment(&cfg.onnx_runtime, cfg.settings())?;
    let session = onnx::open(&env, path)?;
    let input = onnx::float_tensor(&session, path, false)?;
    let output = onnx::float_tensor(&session, path, true)?;
    match input[..] {
        [b, 3, h, w] => Ok((session, [b, 3, h, w], output)),
        _ => Err(ModelError::Model {
            path: path.to_path_buf(),
            reason: format!("input {input:?}: expected [{expect}, 3, height, width]"),
        }),
    }
}

/// One run of `session` on `input` (of `shape`, planar RGB).
fn infer<'s>(
    session: &'s mut Session,
    shape: [usize; 4],
    input: &[f32],
    stage: &'static str,
) -> Result<ort::session::SessionOutputs<'s>, RunError> {
    let tensor = TensorRef::from_array_view((shape, input)).map_err(run_err(stage))?;
    session.run(ort::inputs![tensor]).map_err(run_err(stage))
}

impl Detector {
    pub fn open(cfg: &PerceptionConfig) -> Result<Detector, ModelError> {
        let path = &cfg.detector.model;
        let bad = |reason: String| ModelError::Model { path: path.clone(), reason };
        let (session, input, _) = open_image_model(cfg, path, "1")?;
        let [b, _, h, w] = input;
        if !(b == 1 || b == -1) {
            return Err(bad(format!("input {input:?}: expected [1, 3, height, width] (one RGB image)")));
        }
        let d = &cfg.detector;
        let (input_w, input_h) = (dim_or(w, d.input_size), dim_or(h, d.input_size));
        let params = DecodeParams {
            score_threshold: d.score_threshold,
            iou_threshold: d.iou_threshold,
            person_classes: d.person_classes.clone(),
            max_detections: d.max_detections,
            min_height_px: d.min_height_px,
        };
        let task = onnx::meta(&session, "task");
        let kpt = onnx::meta(&session, "kpt_shape");
        let mut det = Detector {
            session,
            input_w,
            input_h,
            shape: OutputShape {
                layout: detect::Layout::Detect { classes: 1 },
                channels: 5,
                anchors: 0,
                anchors_first: false,
            },
            params,
            input: vec![0f32; 3 * input_w * input_h],
        };
        // One run on a black image: proves the model runs, and gives the real output shape
        // (an export with dynamic axes leaves the anchor count open).
        let out_shape = det.run_shape().map_err(|e| bad(e.to_string()))?;
        det.shape = detect::parse_layout(&out_shape, d.layout, task.as_deref(), kpt.as_deref()).map_err(bad)?;
        if let detect::Layout::Detect { classes } = det.shape.layout
            && let Some(&c) = d.person_classes.iter().find(|&&c| c >= classes)
        {
            return Err(bad(format!("perception.detector.person_classes has {c}, the model has {classes} classes")));
        }
        Ok(det)
    }

    pub fn shape(&self) -> &OutputShape {
        &self.shape
    }

    pub fn input_size(&self) -> (usize, usize) {
        (self.input_w, self.input_h)
    }

    fn infer(&mut self) -> Result<ort::session::SessionOutputs<'_>, RunError> {
        infer(&mut self.session, [1, 3, self.input_h, self.input_w], &self.input, "detector")
    }

    /// The output's shape on the current input buffer.
    fn run_shape(&mut self) -> Result<Vec<i64>, RunError> {
        let outputs = self.infer()?;
        Ok(outputs[0].try_extract_tensor::<f32>().map_err(run_err("detector"))?.0.to_vec())
    }

    /// Bare inference on whatever the input buffer holds (the benchmark's reference).
    pub fn run_bare(&mut self) -> Result<usize, RunError> {
        Ok(self.infer()?.len())
    }

    /// The people in `img`.
    #[allow(clippy::disallowed_methods)] // wall-clock stage timings, reported in the metrics
    pub fn detect(&mut self, img: &Rgb, t: &mut Timings) -> Result<Vec<Detection>, RunError> {
        let start = Instant::now();
        let lb = Letterbox::new(img.width, img.height, self.input_w, self.input_h);
        lb.fill(img, &mut self.input);
        let ran = Instant::now();
        t.letterbox += ran - start;
        let (expected, layout, params) = (self.shape.channels * self.shape.anchors, self.shape, &self.params);
        let outputs = infer(&mut self.session, [1, 3, self.input_h, self.input_w], &self.input, "detector")?;
        let (shape, data) = outputs[0].try_extract_tensor::<f32>().map_err(run_err("detector"))?;
        let decoded = Instant::now();
        t.detector += decoded - ran;
        if shape.num_elements() != expected {
            return Err(RunError { stage: "detector", reason: format!("output {shape} changed since start-up") });
        }
        let dets = detect::decode(data, &layout, &lb, params);
        t.postprocess += decoded.elapsed();
        Ok(dets)
    }
}

/// The re-id embedder.
pub struct Embedder {
    session: Session,
    height: usize,
    width: usize,
    batch: usize,
    /// The model's batch dimension is fixed: every run carries exactly `batch` crops.
    fixed_batch: bool,
    dim: usize,
    input: Vec<f32>,
}

impl std::fmt::Debug for Embedder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Embedder")
            .field("crop", &(self.width, self.height))
            .field("batch", &self.batch)
            .field("dim", &self.dim)
            .finish()
    }
}

impl Embedder {
    /// `dim`: the gallery's embedding dimension, which the model's output must have.
    pub fn open(cfg: &PerceptionConfig, dim: usize) -> Result<Embedder, ModelError> {
        let path = &cfg.embedder.model;
        let bad = |reason: String| ModelError::Model { path: path.clone(), reason };
        let (session, [b, _, h, w], output) = open_image_model(cfg, path, "N")?;
        if output.len() != 2 {
            return Err(bad(format!("output {output:?}: expected [N, D] (one embedding per crop)")));
        }
        if output[1] > 0 && output[1] as usize != dim {
            return Err(bad(format!("output {output:?}: {} dimensions, the gallery's dim is {dim}", output[1])));
        }
        let e = &cfg.embedder;
        let (height, width) = (dim_or(h, e.height), dim_or(w, e.width));
        let (batch, fixed_batch) = if b > 0 { (b as usize, true) } else { (e.batch, false) };
        let mut emb =
            Embedder { session, height, width, batch, fixed_batch, dim, input: vec![0f32; batch * 3 * height * width] };
        // One run: proves the model runs and gives D when the model leaves it open.
        let n = if fixed_batch { batch } else { 1 };
        let shape = emb.run_shape(n).map_err(|e| bad(e.to_string()))?;
        if shape.len() != 2 || shape[0] as usize != n || shape[1] as usize != dim {
            return Err(bad(format!("output {shape:?} for {n} crops: expected [{n}, {dim}] (the gallery's dim)")));
        }
        Ok(emb)
    }

    pub fn crop_size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    pub fn batch(&self) -> usize {
        self.batch
    }

    /// The model on the first `n` crops of the input buffer.
    fn infer(&mut self, n: usize) -> Result<ort::session::SessionOutputs<'_>, RunError> {
        let len = n * 3 * self.height * self.width;
        infer(&mut self.session, [n, 3, self.height, self.width], &self.input[..len], "embedder")
    }

    fn run_shape(&mut self, n: usize) -> Result<Vec<i64>, RunError> {
        let outputs = self.infer(n)?;
        Ok(outputs[0].try_extract_tensor::<f32>().map_err(run_err("embedder"))?.0.to_vec())
    }

    /// Bare inference on the first `n` crops the input buffer holds (the benchmark's reference).
    pub fn run_bare(&mut self, n: usize) -> Result<usize, RunError> {
        let n = n.clamp(1, self.batch);
        Ok(self.infer(n)?.len())
    }

    /// One L2-normalised embedding per box, in order; `None` for a crop whose embedding is not
    /// finite or is zero. `batch` crops per run at most (`batch = 1`: one by one).
    pub fn embed(&mut self, img: &Rgb, boxes: &[BoxXyxy], t: &mut Timings) -> Result<Vec<Option<Vec<f32>>>, RunError> {
        self.embed_in_batches(img, boxes, self.batch, t)
    }

    /// [`Embedder::embed`] with another batch size (at most the configured one).
    #[allow(clippy::disallowed_methods)] // wall-clock stage timings, reported in the metrics
    pub fn embed_in_batches(
        &mut self,
        img: &Rgb,
        boxes: &[BoxXyxy],
        batch: usize,
        t: &mut Timings,
    ) -> Result<Vec<Option<Vec<f32>>>, RunError> {
        let batch = batch.clamp(1, self.batch);
        let slot = 3 * self.height * self.width;
        let norm = Normalize::imagenet();
        let mut out = Vec::with_capacity(boxes.len());
        for chunk in boxes.chunks(batch) {
            let start = Instant::now();
            for (i, b) in chunk.iter().enumerate() {
                frame::crop_into(img, b, self.width, self.height, norm, &mut self.input[i * slot..(i + 1) * slot]);
            }
            let n = if self.fixed_batch {
                self.input[chunk.len() * slot..].fill(0.0);
                self.batch
            } else {
                chunk.len()
            };
            let ran = Instant::now();
            t.crops += ran - start;
            let dim = self.dim;
            let outputs = self.infer(n)?;
            let (shape, data) = outputs[0].try_extract_tensor::<f32>().map_err(run_err("embedder"))?;
            if shape[..] != [n as i64, dim as i64] {
                return Err(RunError { stage: "embedder", reason: format!("output {shape} for {n} crops") });
            }
            out.extend(data.chunks_exact(dim).take(chunk.len()).map(normalized));
            t.embedder += ran.elapsed();
        }
        Ok(out)
    }
}

/// `v / |v|`, or `None` when not finite or zero.
pub fn normalized(v: &[f32]) -> Option<Vec<f32>> {
    let n = v.iter().map(|x| f64::from(*x) * f64::from(*x)).sum::<f64>().sqrt();
    (n.is_finite() && n > 1e-12).then(|| v.iter().map(|x| (f64::from(*x) / n) as f32).collect())
}

/// A person seen in a frame, ready for the gallery.
#[derive(Clone, Debug, PartialEq)]
pub struct Person {
    pub detection: Detection,
    pub embedding: Vec<f32>,
    /// Visible joints; a detect-only model counts all `joints_total`.
    pub joints_visible: u8,
}

/// Detector and embedder together.
#[derive(Debug)]
pub struct Perception {
    pub detector: Detector,
    pub embedder: Embedder,
    keypoint_threshold: f32,
}

/// What one frame gave.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Perceived {
    pub people: Vec<Person>,
    /// Crops whose embedding was not finite or zero.
    pub bad_embeddings: usize,
    pub timings: Timings,
}

impl Perception {
    /// Both models, checked; one clear error otherwise.
    pub fn open(cfg: &PerceptionConfig, dim: usize) -> Result<Perception, ModelError> {
        Ok(Perception {
            detector: Detector::open(cfg)?,
            embedder: Embedder::open(cfg, dim)?,
            keypoint_threshold: cfg.detector.keypoint_threshold,
        })
    }

    /// Detect, crop, embed. `joints_total` is the gallery's J.
    pub fn perceive(&mut self, img: &Rgb, joints_total: u8, mut timings: Timings) -> Result<Perceived, RunError> {
        let dets = self.detector.detect(img, &mut timings)?;
        let boxes: Vec<BoxXyxy> = dets.iter().map(|d| d.bbox).collect();
        let embeddings = self.embedder.embed(img, &boxes, &mut timings)?;
        let mut out = Perceived { timings, ..Perceived::default() };
        for (d, e) in dets.into_iter().zip(embeddings) {
            let Some(embedding) = e else {
                out.bad_embeddings += 1;
                continue;
            };
            let joints = d.joints_visible(self.keypoint_threshold).unwrap_or(usize::from(joints_total));
            let joints_visible = joints.min(usize::from(joints_total)) as u8;
            out.people.push(Person { detection: d, embedding, joints_visible });
        }
        Ok(out)
    }
}

/// The default model cache of a checkout (`models/cache`, or `$SWARM_REID_MODELS`).
pub fn model_cache(workspace: &Path) -> PathBuf {
    std::env::var_os("SWARM_REID_MODELS").map(PathBuf::from).unwrap_or_else(|| workspace.join("models/cache"))
}
