//! The daemon's Prometheus metrics (`prometheus-client`, OpenMetrics text) and the HTTP endpoint
//! that serves them.
//!
//! Names: one prefix `swarmreid_`, base units, counters end in `_total`. Labels are small closed
//! sets (reason, outcome, direction, kind, result): never a person, class or sample id.
//! The owner loop updates the gallery gauges after every step; producers (decoders) count their
//! refusals themselves, so a flood of bad messages never reaches the loop.

use http_body_util::Full;
use hyper::body::Bytes;
use hyper::{Request, Response};
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::{Registry, Unit};
use std::collections::HashSet;
use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::Arc;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ReasonLabel {
    pub reason: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct OutcomeLabel {
    pub outcome: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StageLabel {
    pub stage: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ResultLabel {
    pub result: &'static str,
}

/// One side of the exchange: `direction` in|out, `kind` of message, `result` ok or why not.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct MessageLabels {
    pub direction: &'static str,
    pub kind: &'static str,
    pub result: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct BuildLabels {
    version: &'static str,
    wire_version: String,
    method: &'static str,
}

/// Every metric the daemon exports.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    pub frames: Counter,
    pub observations: Counter,
    pub rejected: Family<ReasonLabel, Counter>,
    pub decisions: Family<OutcomeLabel, Counter>,
    pub classes: Gauge,
    pub samples: Gauge,
    pub unknowns: Gauge,
    pub peers_known: Gauge,
    pub peers_in_range: Gauge,
    pub meetings: Counter,
    pub meeting_duration: Histogram,
    pub messages: Family<MessageLabels, Counter>,
    pub bytes: Family<MessageLabels, Counter>,
    pub merged_samples: Family<ResultLabel, Counter>,
    pub step_latency: Histogram,
    pub peers_missed: Counter,
    pub snapshot_writes: Family<ResultLabel, Counter>,
    /// Perception (camera sources): frames refused or dropped, by reason.
    pub frames_dropped: Family<ReasonLabel, Counter>,
    pub detections: Counter,
    pub perception_stage: Family<StageLabel, Histogram, fn() -> Histogram>,
    /// People frames to the robot's software: published, dropped (queue full) or error.
    pub people_frames: Family<ResultLabel, Counter>,
    /// Identity queries: answered, unknown_id (no reply) or malformed.
    pub identity_queries: Family<ResultLabel, Counter>,
}

/// Why a frame never reached the gallery (a closed set: every one starts at zero).
pub const FRAME_DROP_REASONS: [&str; 10] = [
    "queue_full",
    "decode_error",
    "bad_size",
    "short_data",
    "unsupported_encoding",
    "malformed_cdr",
    "read_error",
    "perception_error",
    "bad_embedding",
    "camera_error",
];

fn stage_histogram() -> Histogram {
    // 20 us .. ~1.3 s
    Histogram::new(exponential_buckets(20e-6, 2.0, 17))
}

impl Metrics {
    /// One stage's time on one frame.
    pub fn stage(&self, stage: &'static str, d: std::time::Duration) {
        self.perception_stage.get_or_create(&StageLabel { stage }).observe(d.as_secs_f64());
    }

    pub fn frame_dropped(&self, reason: &'static str) {
        self.frames_dropped.get_or_create(&ReasonLabel { reason }).inc();
    }
}

/// The timed stages of one frame: perception's, then the gallery's.
pub const PERCEPTION_STAGES: [&str; 7] =
    ["decode", "letterbox", "detector", "postprocess", "crops", "embedder", "gallery"];

impl Metrics {
    pub fn new(method: &'static str) -> Metrics {
        let mut r = Registry::with_prefix("swarmreid");
        let m = Metrics {
            registry: Registry::default(),
            frames: Counter::default(),
            observations: Counter::default(),
            rejected: Family::default(),
            decisions: Family::default(),
            classes: Gauge::default(),
            samples: Gauge::default(),
            unknowns: Gauge::default(),
            peers_known: Gauge::default(),
            peers_in_range: Gauge::default(),
            meetings: Counter::default(),
            // 0.2 s .. ~14 min
            meeting_duration: Histogram::new(exponential_buckets(0.2, 2.0, 13)),
            messages: Family::default(),
            bytes: Family::default(),
            merged_samples: Family::default(),
            // 50 us .. ~1.6 s
            step_latency: Histogram::new(exponential_buckets(50e-6, 2.0, 16)),
            peers_missed: Counter::default(),
            snapshot_writes: Family::default(),
            frames_dropped: Family::default(),
            detections: Counter::default(),
            perception_stage: Family::new_with_constructor(stage_histogram),
            people_frames: Family::default(),
            identity_queries: Family::default(),
        };
        for result in ["published", "dropped", "error"] {
            m.people_frames.get_or_create(&ResultLabel { result }).inc_by(0);
        }
        for result in ["answered", "unknown_id", "malformed"] {
            m.identity_queries.get_or_create(&ResultLabel { result }).inc_by(0);
        }
        for reason in FRAME_DROP_REASONS {
            m.frames_dropped.get_or_create(&ReasonLabel { reason }).inc_by(0);
        }
        for stage in PERCEPTION_STAGES {
            let _ = m.perception_stage.get_or_create(&StageLabel { stage });
        }
        // Closed label sets start at zero, so that a page always names every series.
        for reason in swarm_reid_core::RejectReason::ALL {
            m.rejected.get_or_create(&ReasonLabel { reason: reason.as_str() }).inc_by(0);
        }
        for outcome in swarm_reid_core::Decision::OUTCOMES {
            m.decisions.get_or_create(&OutcomeLabel { outcome }).inc_by(0);
        }
        r.register("frames_ingested", "Frames (world steps or camera frames) ingested", m.frames.clone());
        r.register("observations_ingested", "Person observations ingested", m.observations.clone());
        r.register("samples_rejected", "Samples refused as invalid, by reason", m.rejected.clone());
        r.register("match_decisions", "Gallery decisions on observations, by outcome", m.decisions.clone());
        r.register("gallery_classes", "Identity classes in the gallery", m.classes.clone());
        r.register("gallery_samples", "Samples stored in the gallery classes", m.samples.clone());
        r.register("gallery_unknowns", "Samples waiting in the unknown buffer", m.unknowns.clone());
        r.register("peers_known", "Peers heard from within the time-out", m.peers_known.clone());
        r.register("peers_in_range", "Peers in a meeting (within the radio range) now", m.peers_in_range.clone());
        r.register("meetings", "Meetings started with a peer", m.meetings.clone());
        r.register_with_unit(
            "meeting_duration",
            "Duration of ended meetings (simulated or wall time)",
            Unit::Seconds,
            m.meeting_duration.clone(),
        );
        r.register(
            "exchange_messages",
            "Messages between world and robots, by direction, kind and result",
            m.messages.clone(),
        );
        r.register_with_unit("exchange", "Bytes of those messages", Unit::Bytes, m.bytes.clone());
        r.register("merged_samples", "Remote samples offered, by result", m.merged_samples.clone());
        r.register_with_unit(
            "step_latency",
            "Wall time from a step's arrival to its acknowledgement",
            Unit::Seconds,
            m.step_latency.clone(),
        );
        r.register("peers_missed", "Peers a step went on without after the wait", m.peers_missed.clone());
        r.register("snapshot_writes", "Gallery snapshot writes, by result", m.snapshot_writes.clone());
        r.register(
            "frames_dropped",
            "Camera frames refused or dropped before the gallery (bad_embedding: person crops), by reason",
            m.frames_dropped.clone(),
        );
        r.register("detections", "People detected in camera frames", m.detections.clone());
        r.register_with_unit(
            "perception_stage",
            "Wall time of each stage of a camera frame (decode .. embedder, then gallery)",
            Unit::Seconds,
            m.perception_stage.clone(),
        );
        r.register(
            "people_frames",
            "Frames of people and decisions for the robot's software, by result (dropped: the queue was full)",
            m.people_frames.clone(),
        );
        r.register(
            "identity_queries",
            "Queries of where an identity was last seen, by result",
            m.identity_queries.clone(),
        );
        r.register(
            "links_refused",
            "Links zenoh refused or lost at the QUIC handshake (no client certificate, another CA's, ...)",
            crate::links::QUIC_REFUSED.clone(),
        );
        // A gauge at 1 rather than an OpenMetrics `info` metric: Prometheus' own text parser
        // (promtool, older servers) does not know the `info` type.
        let build: Family<BuildLabels, Gauge> = Family::default();
        build
            .get_or_create(&BuildLabels {
                version: env!("CARGO_PKG_VERSION"),
                wire_version: swarm_reid_proto::WIRE_VERSION.to_string(),
                method,
            })
            .set(1);
        r.register("build_info", "Build information (always 1)", build);
        Metrics { registry: r, ..m }
    }

    pub fn message(&self, direction: &'static str, kind: &'static str, result: &'static str, bytes: usize) {
        let l = MessageLabels { direction, kind, result };
        self.messages.get_or_create(&l).inc();
        self.bytes.get_or_create(&l).inc_by(bytes as u64);
    }

    /// The exposition (OpenMetrics text).
    pub fn render(&self) -> String {
        let mut s = String::new();
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut s, &self.registry);
        s
    }

    /// The exposition in Prometheus' classic text format (0.0.4), for clients that do not ask
    /// for OpenMetrics (promtool, curl, older scrapers).
    pub fn render_classic(&self) -> String {
        openmetrics_to_classic(&self.render())
    }
}

/// OpenMetrics text to Prometheus text 0.0.4. prometheus-client writes OpenMetrics only; the
/// two differ, for what we export, in three ways: a counter family is named without `_total`
/// in its HELP and TYPE lines (its samples carry it), `# UNIT` lines, and the `# EOF` marker.
pub fn openmetrics_to_classic(text: &str) -> String {
    let counters: HashSet<&str> =
        text.lines().filter_map(|l| l.strip_prefix("# TYPE ")).filter_map(|l| l.strip_suffix(" counter")).collect();
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        if line.starts_with("# UNIT ") || line == "# EOF" {
            continue;
        }
        let rewritten = ["# HELP ", "# TYPE "].iter().find_map(|p| {
            let rest = line.strip_prefix(p)?;
            let (name, tail) = rest.split_once(' ').unwrap_or((rest, ""));
            counters.contains(name).then(|| format!("{p}{name}_total {tail}"))
        });
        out.push_str(rewritten.as_deref().unwrap_or(line));
        out.push('\n');
    }
    out
}

/// Serve `/metrics` (and `/healthz`) on `listener` until `shutdown`.
pub async fn serve(listener: TcpListener, metrics: Arc<Metrics>, shutdown: CancellationToken) {
    loop {
        let (stream, _) = tokio::select! {
            _ = shutdown.cancelled() => return,
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    tracing::warn!(error = %e, "metrics: accept failed");
                    continue;
                }
            },
        };
        let metrics = metrics.clone();
        tokio::spawn(async move {
            let service = hyper::service::service_fn(move |req: Request<hyper::body::Incoming>| {
                let metrics = metrics.clone();
                async move { Ok::<_, Infallible>(respond(&req, &metrics)) }
            });
            let io = hyper_util::rt::TokioIo::new(stream);
            // A client that hangs up mid-request is its own problem, not the daemon's.
            let _ = hyper::server::conn::http1::Builder::new().serve_connection(io, service).await;
        });
    }
}

fn respond(req: &Request<hyper::body::Incoming>, metrics: &Metrics) -> Response<Full<Bytes>> {
    let (status, ctype, body) = match req.uri().path() {
        "/metrics" if wants_openmetrics(req) => {
            (200, "application/openmetrics-text; version=1.0.0; charset=utf-8", metrics.render())
        }
        "/metrics" => (200, "text/plain; version=0.0.4; charset=utf-8", metrics.render_classic()),
        "/healthz" => (200, "text/plain", "ok\n".to_string()),
        _ => (404, "text/plain", "not found\n".to_string()),
    };
    let mut resp = Response::new(Full::new(Bytes::from(body)));
    *resp.status_mut() = hyper::StatusCode::from_u16(status).unwrap_or(hyper::StatusCode::OK);
    if let Ok(v) = hyper::header::HeaderValue::from_str(ctype) {
        resp.headers_mut().insert(hyper::header::CONTENT_TYPE, v);
    }
    resp
}

/// Prometheus asks for OpenMetrics in its Accept header; everyone else gets the classic format.
fn wants_openmetrics(req: &Request<hyper::body::Incoming>) -> bool {
    req.headers()
        .get_all(hyper::header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| v.contains("application/openmetrics-text"))
}

/// Bind the endpoint (port 0 picks one) and report where it is.
pub async fn bind(addr: SocketAddr) -> std::io::Result<(TcpListener, SocketAddr)> {
    let l = TcpListener::bind(addr).await?;
    let a = l.local_addr()?;
    Ok((l, a))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_carry_the_prefix_and_base_units() {
        let m = Metrics::new("swarm-reid");
        m.message("in", "beacon", "ok", 40);
        m.rejected.get_or_create(&ReasonLabel { reason: "non_finite" }).inc();
        let text = m.render();
        for name in [
            "swarmreid_frames_ingested_total",
            "swarmreid_samples_rejected_total{reason=\"non_finite\"} 1",
            "swarmreid_exchange_bytes_total{direction=\"in\",kind=\"beacon\",result=\"ok\"} 40",
            "swarmreid_step_latency_seconds_bucket",
            "swarmreid_meeting_duration_seconds_count",
            "swarmreid_build_info{",
            "swarmreid_gallery_classes 0",
        ] {
            assert!(text.contains(name), "{name} missing:\n{text}");
        }
        let classic = m.render_classic();
        assert!(classic.contains("# TYPE swarmreid_frames_ingested_total counter\n"));
        assert!(classic.contains("# HELP swarmreid_meetings_total Meetings started"));
        assert!(classic.contains("# TYPE swarmreid_step_latency_seconds histogram\n"));
        assert!(!classic.contains("# EOF") && !classic.contains("# UNIT"));
    }
}
