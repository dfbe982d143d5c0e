//! What one swarm run reports: the scores, the gallery quality, the meetings and the bytes.

use crate::fleet::{MeetingRecord, SocketStats};
use serde::{Deserialize, Serialize};
use swarm_reid_core::{Precision, Strategy};

/// One point of the accuracy-over-time curves.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    pub t_secs: f64,
    pub cmc1: f64,
    pub map: f64,
    #[serde(default)]
    pub strict_cmc1: f64,
    #[serde(default)]
    pub strict_map: f64,
    /// [`RunReport::swarm_id_agreement`] at that time.
    #[serde(default)]
    pub swarm_id_agreement: Option<f64>,
}

/// A robot whose gallery has no class at the end of a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Initialising {
    pub robot: u32,
    /// Samples waiting in its candidate classes.
    pub waiting: usize,
}

/// The figures of one run. Timing fields aside, a pure function of the config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    pub method: String,
    pub comm: Strategy,
    pub people: usize,
    pub robots: usize,
    pub obstacles: bool,
    pub behaviour: String,
    pub radius: Option<f64>,
    pub optimize: bool,
    /// How offered vectors were encoded.
    pub precision: Precision,
    /// Packet loss of the radio.
    pub loss: f64,
    /// Link capacity of the radio (bytes/s; `None`: unlimited).
    #[serde(default)]
    pub capacity: Option<f64>,
    /// The radio's partition, if the run had one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub partition: Option<swarm_reid_core::radio::Partition>,
    pub seed: u64,
    pub duration_secs: f64,
    /// torchreid-style: means over the robots with at least one evaluated query
    /// (`robots_scored`; 0 when there is none).
    pub cmc1: f64,
    pub cmc5: f64,
    pub cmc10: f64,
    pub map: f64,
    /// Robots with at least one evaluated query.
    #[serde(default)]
    pub robots_scored: usize,
    /// Strict: the skipped queries count as misses (AP 0); means over every robot.
    pub strict_cmc1: f64,
    #[serde(default)]
    pub strict_map: f64,
    pub skipped_fraction: f64,
    pub classes: f64,
    pub identities: f64,
    pub purity: f64,
    pub fragmentation: f64,
    /// CMC@1..20, torchreid-style (as `cmc1`).
    pub cmc: Vec<f64>,
    /// Strict CMC@1..20 (as `strict_cmc1`).
    #[serde(default)]
    pub strict_cmc: Vec<f64>,
    /// Queries scored at the end...
    pub queries: usize,
    /// ...and the run's minimum (fewer only when the world had too few detections).
    #[serde(default)]
    pub min_queries: usize,
    /// True detections of the run (queries and observations).
    #[serde(default)]
    pub true_detections: u64,
    /// Fingerprint of the query set ([`crate::score::fingerprint`]): runs that share it scored
    /// the same queries.
    #[serde(default)]
    pub query_set: u64,
    pub observations: u64,
    pub meetings: usize,
    pub meetings_per_sec: f64,
    pub mean_meeting_secs: f64,
    pub offers: u64,
    pub bytes_total: u64,
    pub bytes_per_meeting: f64,
    /// Offers every chunk of which arrived, of the offers built (`None`: none built).
    #[serde(default)]
    pub complete_fraction: Option<f64>,
    /// Bytes still queued on a link when its meeting ended.
    #[serde(default)]
    pub bytes_dropped: u64,
    /// Of `bytes_total`, per tier: new classes, headers, members, unknowns.
    #[serde(default)]
    pub bytes_by_tier: [u64; 4],
    /// For each person whose classes two robots both hold: the share of such robot pairs whose
    /// classes for that person share a swarm id. `None` when no person is held by two robots.
    pub swarm_id_agreement: Option<f64>,
    /// Accepted decisions the robots published on true detections over the run (in socket mode
    /// from the daemons' people frames).
    #[serde(default)]
    pub id_decisions: u64,
    /// Of those, the fraction whose swarm id is the person's majority swarm id across the swarm
    /// ([`crate::score::IdCorrectness`]); `None` without a decision.
    #[serde(default)]
    pub swarm_id_correct: Option<f64>,
    /// The same per robot.
    #[serde(default)]
    pub swarm_id_correct_by_robot: Vec<Option<f64>>,
    /// Robots that ended the run with no class: still initialising (or never saw anyone). Their
    /// CMC and mAP are 0 because they recognise nobody yet, not because they confuse people.
    #[serde(default)]
    pub initialising: Vec<Initialising>,
    pub curve: Vec<CurvePoint>,
    #[serde(skip)]
    pub meeting_log: Vec<MeetingRecord>,
    /// Per robot, its strict rank-1 hits at the end ([`crate::score::SwarmScores::hits`]), for
    /// paired comparisons; kept out of `run --json` (the grid's shard files carry it).
    #[serde(skip)]
    pub hits: Vec<Vec<u64>>,
    /// Wall-clock seconds (timing: not deterministic).
    pub wall_secs: f64,
    /// The socket mode's process and timing facts (none in process).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sockets: Option<SocketStats>,
}
