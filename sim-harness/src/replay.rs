//! `swarm-sim replay`: one gallery over one recorded (or synthetic) feature stream, scored
//! against the stream's withheld queries.
//!
//! Row `i` of `gallery_features.npy` becomes observation `i` of robot 0 at time `i / rate_hz`;
//! its true identity stays here, in the harness, and is used only to label the final gallery for
//! scoring (`docs/algorithm.md`, "Evaluation").

use crate::stream::Stream;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use swarm_reid_core::config::Checker;
use swarm_reid_core::eval;
use swarm_reid_core::{
    BaselineConfig, ConfigErrors, Engine, ExchangeConfig, GalleryConfig, GallerySnapshot, Observation, ObservationId,
    RejectReason, RobotId, SampleMeta, SimTime, SwarmReidGallery, TrackId, kernels,
};

pub use swarm_reid_core::Method;

/// The `--config` file of `replay`: TOML, every field optional.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// Arrival rate of the stream's rows, in samples per second of simulated time.
    pub rate_hz: f64,
    /// Ranks of the CMC curve.
    pub max_rank: usize,
    pub gallery: GalleryConfig,
    pub baseline: BaselineConfig,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            rate_hz: 30.0,
            max_rank: 20,
            gallery: GalleryConfig::default(),
            baseline: BaselineConfig::default(),
        }
    }
}

impl ReplayConfig {
    pub fn validate(&self) -> Result<(), ConfigErrors> {
        let mut c = Checker::new("");
        c.range_open_low("rate_hz", self.rate_hz, 0.0, 1e9);
        c.at_least("max_rank", self.max_rank, 10);
        c.section("gallery.", |c| self.gallery.check(c));
        c.section("baseline.", |c| self.baseline.check(c));
        c.finish()
    }

    /// Read and validate a TOML config file.
    pub fn load(path: &Path) -> anyhow::Result<ReplayConfig> {
        let text =
            std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", path.display()))?;
        let cfg: ReplayConfig =
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.message()))?;
        cfg.validate().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Ok(cfg)
    }
}

/// Whether gallery samples of the query's identity seen by the query's camera count when a
/// query is ranked (only when the stream gives both cameras).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum SameCamera {
    /// Removed first, as torchreid's `eval_market1501` does.
    #[default]
    Remove,
    /// Kept, as the reference implementation's evaluation does.
    Keep,
}

impl SameCamera {
    pub fn protocol(self) -> &'static str {
        match self {
            SameCamera::Remove => "same-camera matches removed (torchreid)",
            SameCamera::Keep => "same-camera matches kept (the reference's protocol)",
        }
    }
}

/// How to replay, beside the config.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReplayOptions {
    pub same_camera: SameCamera,
    /// Record the gallery's decision trace (Swarm-ReID only).
    pub trace: bool,
}

/// The figures of one replay. Timing fields aside, a pure function of (stream, method, config).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReplayReport {
    pub method: &'static str,
    pub samples: usize,
    pub dim: usize,
    pub queries: usize,
    /// Query rows that could not be scored (NaN, inf or zero norm).
    pub invalid_queries: usize,
    pub cmc1: f64,
    pub cmc5: f64,
    pub cmc10: f64,
    pub cmc: Vec<f64>,
    pub map: f64,
    pub strict_cmc1: f64,
    /// mAP with the skipped queries counted as AP 0.
    pub strict_map: f64,
    pub skipped_fraction: f64,
    /// How same-camera matches were treated (see [`SameCamera`]); "no cameras" when the stream
    /// has none.
    pub camera_protocol: &'static str,
    /// The gallery profile (`default` or `reference`).
    pub profile: &'static str,
    pub classes: usize,
    pub identities: usize,
    pub purity: f64,
    pub fragmentation: f64,
    /// Samples stored in the final gallery.
    pub stored_samples: usize,
    /// Samples still waiting in the unknown buffer (or as initialisation candidates).
    pub pending: usize,
    /// Decisions by outcome.
    pub decisions: BTreeMap<&'static str, u64>,
    /// Rejected input rows by reason.
    pub rejected: BTreeMap<&'static str, u64>,
    pub evictions: u64,
    pub clustering_runs: u64,
    /// Wall-clock seconds spent ingesting the stream (timing: not deterministic).
    pub ingest_secs: f64,
    pub samples_per_sec: f64,
    /// Wall-clock seconds of the whole replay, scoring included (timing).
    pub wall_secs: f64,
}

/// A finished replay: the report, the final gallery and, when asked for, the decision trace.
#[derive(Debug)]
pub struct ReplayOutcome {
    pub report: ReplayReport,
    pub snapshot: GallerySnapshot,
    pub trace: Option<crate::oracle::DecisionTrace>,
}

/// Run one gallery over `stream`. `progress` is called with the number of rows done.
pub fn replay(stream: &Stream, method: Method, cfg: &ReplayConfig, progress: impl FnMut(usize)) -> ReplayOutcome {
    replay_with(stream, method, cfg, ReplayOptions::default(), progress)
}

/// [`replay`] with its options. A trace needs the Swarm-ReID method (the caller checks).
#[allow(clippy::disallowed_methods)] // wall-clock timing of the run is reported, never used
pub fn replay_with(
    stream: &Stream,
    method: Method,
    cfg: &ReplayConfig,
    opts: ReplayOptions,
    mut progress: impl FnMut(usize),
) -> ReplayOutcome {
    let started = std::time::Instant::now();
    let robot = RobotId(0);
    let traced = opts.trace && method == Method::SwarmReid;
    let xcfg = ExchangeConfig::default();
    let (decisions, snapshot, stats, recorded) = if traced {
        let mut g = SwarmReidGallery::new(robot, stream.dim, cfg.gallery.clone(), xcfg);
        g.trace_on();
        let decisions = feed(&mut g, stream, cfg, &mut progress);
        let (classes, pool) = g.ordered_contents();
        (decisions, g.snapshot(), g.stats().clone(), Some((g.take_trace(), classes, pool)))
    } else {
        let mut g = method.engine(robot, stream.dim, &cfg.gallery, &cfg.baseline, &xcfg);
        let decisions = feed(g.as_mut(), stream, cfg, &mut progress);
        (decisions, g.snapshot(), g.stats().clone(), None)
    };
    let ingest_secs = started.elapsed().as_secs_f64();
    let mut labelled = eval::label_snapshot(&snapshot, |m| stream.ids[m.id.0 as usize]);
    let filter = opts.same_camera == SameCamera::Remove;
    if let (Some(cams), true) = (&stream.cams, filter) {
        labelled.cams = Some(gallery_rows(&snapshot).iter().map(|&r| cams[r]).collect());
    }
    let (queries, labels, cams, invalid) = valid_queries(stream);
    let cams = cams.filter(|_| filter);
    let camera_protocol =
        if stream.cams.is_some() && stream.query_cams.is_some() { opts.same_camera.protocol() } else { "no cameras" };
    let scores = eval::evaluate(&labelled, &queries, &labels, cams.as_deref(), cfg.max_rank);
    let quality = eval::quality(&labelled);
    let report = ReplayReport {
        method: method.as_str(),
        samples: stream.len(),
        dim: stream.dim,
        queries: labels.len(),
        invalid_queries: invalid,
        cmc1: scores.cmc_at(1),
        cmc5: scores.cmc_at(5),
        cmc10: scores.cmc_at(10),
        cmc: scores.cmc.clone(),
        map: scores.map,
        strict_cmc1: scores.strict_cmc1,
        strict_map: scores.strict_map,
        skipped_fraction: scores.skipped_fraction,
        camera_protocol,
        profile: if method == Method::SwarmReid { cfg.gallery.profile.as_str() } else { "-" },
        classes: quality.classes,
        identities: quality.identities,
        purity: quality.purity,
        fragmentation: quality.fragmentation,
        stored_samples: quality.samples,
        pending: snapshot.pending,
        decisions,
        rejected: RejectReason::ALL.iter().map(|r| (r.as_str(), stats.rejected.get(*r))).collect(),
        evictions: stats.evictions,
        clustering_runs: stats.clustering_runs,
        ingest_secs,
        samples_per_sec: if ingest_secs > 0.0 { stream.len() as f64 / ingest_secs } else { 0.0 },
        wall_secs: started.elapsed().as_secs_f64(),
    };
    let trace = recorded.map(|(t, classes, pool)| {
        let settings = serde_json::to_value(&cfg.gallery).unwrap_or_default();
        crate::oracle::from_core(&t, &classes, &pool, &report, settings)
    });
    ReplayOutcome { report, snapshot, trace }
}

/// Row `i` of the stream as observation `i` of robot 0 at `i / rate_hz`; the decisions by
/// outcome.
fn feed(
    g: &mut dyn Engine,
    stream: &Stream,
    cfg: &ReplayConfig,
    progress: &mut impl FnMut(usize),
) -> BTreeMap<&'static str, u64> {
    let mut decisions: BTreeMap<&'static str, u64> = BTreeMap::new();
    for i in 0..stream.len() {
        let meta = SampleMeta {
            id: ObservationId(i as u64),
            origin: g.robot(),
            joints_visible: stream.joints[i],
            observed_at: SimTime::from_secs_f64(i as f64 / cfg.rate_hz),
            track: stream.tracks.as_ref().map(|t| TrackId(t[i] as u64)),
        };
        let d = g.observe(meta.observed_at, Observation { embedding: stream.row(i).to_vec(), meta });
        *decisions.entry(d.outcome()).or_default() += 1;
        if i % 4096 == 4095 {
            progress(i + 1);
        }
    }
    progress(stream.len());
    decisions
}

/// Normalised query rows, their labels and cameras; rows that cannot be normalised are left out
/// and counted.
fn valid_queries(s: &Stream) -> (Vec<f32>, Vec<i64>, Option<Vec<i64>>, usize) {
    let mut q = Vec::with_capacity(s.query_features.len());
    let mut labels = Vec::new();
    let mut cams = s.query_cams.as_ref().map(|_| Vec::new());
    let mut invalid = 0;
    for (i, row) in s.query_features.chunks_exact(s.dim).enumerate() {
        let mut v = row.to_vec();
        if v.iter().any(|x| !x.is_finite()) || !kernels::normalize(&mut v) {
            invalid += 1;
            continue;
        }
        q.extend(v);
        labels.push(s.query_ids[i]);
        if let (Some(c), Some(src)) = (cams.as_mut(), &s.query_cams) {
            c.push(src[i]);
        }
    }
    (q, labels, cams, invalid)
}

/// The stream row of every stored sample, in snapshot order.
fn gallery_rows(s: &GallerySnapshot) -> Vec<usize> {
    s.classes.iter().flat_map(|c| c.members.iter().map(|m| m.id.0 as usize)).collect()
}

/// `--dump OUT`: the final gallery as `final_features.npy` (float32 [M, D]), `final_classes.npy`
/// (int64 [M], the class index in key order) and `final_index.npy` (int64 [M], the row of
/// `gallery_features.npy`).
pub fn dump(out: &Path, s: &GallerySnapshot) -> std::io::Result<()> {
    std::fs::create_dir_all(out)?;
    let m = s.samples() as u64;
    let features: Vec<f32> = s.classes.iter().flat_map(|c| c.embeddings.iter().copied()).collect();
    let classes: Vec<i64> =
        s.classes.iter().enumerate().flat_map(|(k, c)| std::iter::repeat_n(k as i64, c.members.len())).collect();
    let index: Vec<i64> = gallery_rows(s).into_iter().map(|r| r as i64).collect();
    crate::stream::write_npy(&out.join("final_features.npy"), &[m, s.dim as u64], &features)?;
    crate::stream::write_npy(&out.join("final_classes.npy"), &[m], &classes)?;
    crate::stream::write_npy(&out.join("final_index.npy"), &[m], &index)?;
    Ok(())
}
