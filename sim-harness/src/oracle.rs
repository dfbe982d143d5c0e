//! The differential oracle: our gallery's decision trace in the schema of the reference
//! implementation's (`tests/data/oracle/README.md`), and the comparison of two traces: the
//! first row where they decide differently, with the state around it, and the agreement of the
//! final galleries (co-membership adjusted Rand index over the rows both keep, classes, stored
//! rows, clustering rows).
//!
//! Rows are stream rows (the replay gives row `i` observation id `i`). Class ids are our class
//! counters, which the gallery assigns as the reference assigns its ids: a candidate's on
//! reaching `min_class_size` members, then one per new class in creation order.

use crate::replay::ReplayReport;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::fmt::{self, Write as _};
use std::path::Path;
use swarm_reid_core::gallery::trace::{Filter, Placed, RowOutcome, Selection, Stage, Trace};
use swarm_reid_core::{ClassKey, SampleMeta};

/// The schema of a decision trace (the fields both implementations write; the reference's
/// others are ignored).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DecisionTrace {
    pub format: String,
    #[serde(default)]
    pub source: serde_json::Value,
    #[serde(default)]
    pub settings: serde_json::Value,
    #[serde(default)]
    pub metrics: Metrics,
    pub init: InitSection,
    pub unknown_clustering: Vec<ClusteringEvent>,
    #[serde(default)]
    pub class_creations: Vec<ClassEvent>,
    #[serde(default)]
    pub merges: Vec<ClassEvent>,
    #[serde(rename = "final")]
    pub end: FinalSection,
    pub rows: Vec<Row>,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub cmc1: f64,
    #[serde(default)]
    pub cmc5: f64,
    #[serde(rename = "mAP")]
    pub map: f64,
    #[serde(default)]
    pub strict_cmc1: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strict_map: Option<f64>,
    #[serde(default)]
    pub n_classes: usize,
    #[serde(default)]
    pub n_gallery_samples: usize,
    #[serde(default)]
    pub purity: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InitSection {
    pub end_row: u64,
    pub model_order: Vec<i64>,
    pub classes: BTreeMap<String, Vec<u64>>,
    pub candidates: Vec<CandidateEntry>,
    pub unknown_pool: Vec<u64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CandidateEntry {
    pub candidate: u64,
    pub class_id: Option<i64>,
    pub rows: Vec<u64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClusteringEvent {
    pub row: u64,
    pub pool_rows: Vec<u64>,
    pub dbscan_labels: Vec<i64>,
    #[serde(default)]
    pub noise_rows: Vec<u64>,
    pub clusters: Vec<Cluster>,
    #[serde(default)]
    pub pool_size_after: usize,
    #[serde(default)]
    pub classes_after: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Cluster {
    pub dbscan_label: i64,
    pub rows: Vec<u64>,
    #[serde(default)]
    pub candidate_classes: Vec<i64>,
    #[serde(default)]
    pub candidate_votes: Vec<(i64, u32)>,
    #[serde(default)]
    pub candidate_tie: bool,
    #[serde(default)]
    pub candidate_min_dist: Vec<Option<f64>>,
    pub decision: String,
    pub class_id: Option<i64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassEvent {
    pub row: u64,
    pub class_id: i64,
    pub model_position: usize,
    pub cluster_rows: Vec<u64>,
    #[serde(default)]
    pub members_before: Vec<u64>,
    #[serde(default, alias = "members")]
    pub members_after: Vec<u64>,
    #[serde(default)]
    pub rows_evicted: Vec<u64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FinalSection {
    pub model_order: Vec<i64>,
    pub gallery: BTreeMap<String, Vec<u64>>,
    pub unknown_pool: Vec<u64>,
}

/// One row's decision. Absent fields are `None`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub row: u64,
    pub stage: String,
    #[serde(default)]
    pub joints_pct: f64,
    pub outcome: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub filter: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub candidate: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub class_id: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub candidate_became_class: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub evicted: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub query_diversity: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub class_diversity: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub top_class: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub second_class: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p_ratio: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clustering_event: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_end: Option<bool>,
}

/// Why a trace file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    #[error("{path}: cannot read: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: not a decision trace: {reason}")]
    Parse { path: String, reason: String },
}

/// Read a trace file (ours or the reference's), with a one-line error.
pub fn load(path: &Path) -> Result<DecisionTrace, TraceError> {
    let p = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| TraceError::Io { path: p.clone(), source })?;
    let t: DecisionTrace =
        serde_json::from_str(&text).map_err(|e| TraceError::Parse { path: p.clone(), reason: e.to_string() })?;
    let bad = |reason: String| TraceError::Parse { path: p.clone(), reason };
    for (i, r) in t.rows.iter().enumerate() {
        if r.row != i as u64 {
            return Err(bad(format!("rows[{i}] is row {}, expected {i} (one record per row, in order)", r.row)));
        }
    }
    for (e, c) in t.unknown_clustering.iter().enumerate() {
        if c.pool_rows.len() != c.dbscan_labels.len() {
            return Err(bad(format!(
                "unknown_clustering[{e}]: {} pool rows, {} labels",
                c.pool_rows.len(),
                c.dbscan_labels.len()
            )));
        }
    }
    Ok(t)
}

fn class_id(k: ClassKey) -> i64 {
    i64::from(k.counter)
}

fn ids(metas: &[SampleMeta]) -> Vec<u64> {
    metas.iter().map(|m| m.id.0).collect()
}

/// Our gallery's trace in the schema, from what the replay recorded.
pub fn from_core(
    trace: &Trace,
    classes: &[(ClassKey, Vec<SampleMeta>)],
    pool: &[SampleMeta],
    report: &ReplayReport,
    settings: serde_json::Value,
) -> DecisionTrace {
    let rows = trace.rows.iter().map(row_of).collect();
    let init = match &trace.init {
        Some(i) => InitSection {
            end_row: i.end.0,
            model_order: i.classes.iter().map(|c| class_id(c.0)).collect(),
            classes: i
                .classes
                .iter()
                .map(|(k, m)| (class_id(*k).to_string(), m.iter().map(|o| o.0).collect()))
                .collect(),
            candidates: i
                .candidates
                .iter()
                .enumerate()
                .map(|(n, (counter, m))| CandidateEntry {
                    candidate: n as u64,
                    class_id: counter.map(i64::from),
                    rows: m.iter().map(|o| o.0).collect(),
                })
                .collect(),
            unknown_pool: i.unknown_pool.iter().map(|o| o.0).collect(),
        },
        None => InitSection {
            end_row: u64::MAX,
            model_order: Vec::new(),
            classes: BTreeMap::new(),
            candidates: Vec::new(),
            unknown_pool: Vec::new(),
        },
    };
    let unknown_clustering = trace
        .clusterings
        .iter()
        .map(|c| ClusteringEvent {
            row: c.trigger.0,
            pool_rows: c.pool.iter().map(|o| o.0).collect(),
            dbscan_labels: c.labels.iter().map(|l| l.map_or(-1, |v| v as i64)).collect(),
            noise_rows: c.noise.iter().map(|o| o.0).collect(),
            clusters: c
                .clusters
                .iter()
                .map(|k| {
                    let (decision, id) = match k.placed {
                        Placed::New(key) => ("new_class", class_id(key)),
                        Placed::Merged(key) => ("merge", class_id(key)),
                    };
                    Cluster {
                        dbscan_label: k.label.map_or(-1, |v| v as i64),
                        rows: k.rows.iter().map(|o| o.0).collect(),
                        candidate_classes: k.candidates.iter().map(|&c| class_id(c)).collect(),
                        candidate_votes: k.votes.iter().map(|&(c, v)| (class_id(c), v)).collect(),
                        candidate_tie: k.tie,
                        candidate_min_dist: k.min_dist.iter().map(|&d| d.is_finite().then_some(f64::from(d))).collect(),
                        decision: decision.into(),
                        class_id: Some(id),
                    }
                })
                .collect(),
            pool_size_after: c.pool_after,
            classes_after: c.classes_after,
        })
        .collect();
    // Class events happen inside clusterings; each one belongs to the clustering row before it.
    let mut creations = Vec::new();
    let mut merges = Vec::new();
    let mut event_rows = trace.clusterings.iter().flat_map(|c| std::iter::repeat_n(c.trigger.0, c.clusters.len()));
    for e in &trace.class_events {
        let ev = ClassEvent {
            row: event_rows.next().unwrap_or(u64::MAX),
            class_id: class_id(e.class),
            model_position: e.position,
            cluster_rows: e.cluster.iter().map(|o| o.0).collect(),
            members_before: e.before.iter().map(|o| o.0).collect(),
            members_after: e.after.iter().map(|o| o.0).collect(),
            rows_evicted: e.evicted.iter().map(|o| o.0).collect(),
        };
        if e.merged { merges.push(ev) } else { creations.push(ev) }
    }
    DecisionTrace {
        format: "reference-decision-trace/1".into(),
        source: serde_json::json!({ "implementation": "swarm-reid-core", "version": env!("CARGO_PKG_VERSION") }),
        settings,
        metrics: Metrics {
            cmc1: report.cmc1,
            cmc5: report.cmc5,
            map: report.map,
            strict_cmc1: report.strict_cmc1,
            strict_map: Some(report.strict_map),
            n_classes: report.classes,
            n_gallery_samples: report.stored_samples,
            purity: report.purity,
        },
        init,
        unknown_clustering,
        class_creations: creations,
        merges,
        end: FinalSection {
            model_order: classes.iter().map(|c| class_id(c.0)).collect(),
            gallery: classes.iter().map(|(k, m)| (class_id(*k).to_string(), ids(m))).collect(),
            unknown_pool: ids(pool),
        },
        rows,
    }
}

fn row_of(r: &swarm_reid_core::gallery::trace::RowTrace) -> Row {
    let mut row = Row {
        row: r.id.0,
        stage: match r.stage {
            Stage::Init => "init",
            Stage::Incremental => "incremental",
        }
        .into(),
        joints_pct: f64::from(r.joint_fraction),
        ..Row::default()
    };
    match r.outcome {
        RowOutcome::Rejected => row.outcome = "rejected".into(),
        RowOutcome::Filtered(f) => {
            row.outcome = "filtered".into();
            row.filter = Some(
                match f {
                    Filter::NoPerson => "person_exist",
                    Filter::TooFewJoints => "check_person",
                }
                .into(),
            );
        }
        RowOutcome::Candidate { candidate, class, became_class } => {
            row.outcome = "init_candidate".into();
            row.candidate = Some(candidate);
            row.class_id = class.map(i64::from);
            row.candidate_became_class = became_class.then_some(true);
        }
        RowOutcome::Accepted { class } => {
            row.outcome = "accepted".into();
            row.class_id = Some(class_id(class));
        }
        RowOutcome::Unknown => row.outcome = "unknown".into(),
    }
    if let Some(s) = r.selection {
        let (name, evicted) = match s {
            Selection::NewCandidate => ("new_candidate", None),
            Selection::Appended => ("appended", None),
            Selection::Stored => ("stored", None),
            Selection::StoredEvicted(id) => ("stored_evicted", Some(id.0)),
            Selection::RejectedBudget => ("rejected_budget", None),
            Selection::RejectedDiversity => ("rejected_diversity", None),
        };
        row.selection = Some(name.into());
        row.evicted = evicted;
    }
    row.query_diversity = r.query_diversity.map(f64::from);
    row.class_diversity = r.class_diversity.filter(|d| d.is_finite()).map(f64::from);
    if let Some((top, second, ratio)) = r.top {
        row.top_class = Some(class_id(top));
        row.second_class = Some(class_id(second));
        row.p_ratio = Some(ratio);
    }
    row.clustering_event = r.clustering;
    row.init_end = r.init_end.then_some(true);
    row
}

/// Where two traces first decide differently.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Divergence {
    pub row: u64,
    /// The first field that differs, and both values.
    pub field: &'static str,
    pub ours: String,
    pub theirs: String,
    /// Both records of the row, whole.
    pub ours_row: Row,
    pub theirs_row: Row,
    /// The clusterings each side ran before this row.
    pub clusterings_before: (usize, usize),
    /// Rows each side had stored as accepted so far, and its unknown additions since its last
    /// clustering.
    pub context: String,
}

/// The agreement of two traces.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Comparison {
    pub rows: usize,
    /// Rows whose outcome, class, candidate and selection all agree.
    pub rows_agreeing: usize,
    pub first_divergence: Option<Divergence>,
    pub init_end: (u64, u64),
    pub clustering_rows: (Vec<u64>, Vec<u64>),
    pub classes: (usize, usize),
    pub stored_rows: (usize, usize),
    pub stored_by_both: usize,
    pub unknown_pool: (usize, usize),
    /// Adjusted Rand index of co-membership over the rows both galleries store.
    pub ari: f64,
    pub cmc1: (f64, f64),
    pub map: (f64, f64),
    pub strict_cmc1: (f64, f64),
}

type Key = (String, Option<String>, Option<u64>, Option<i64>, Option<String>, Option<u64>);

fn key(r: &Row) -> Key {
    (r.outcome.clone(), r.filter.clone(), r.candidate, r.class_id, r.selection.clone(), r.evicted)
}

fn first_difference(a: &Row, b: &Row) -> Option<(&'static str, String, String)> {
    let fields: [(&'static str, String, String); 7] = [
        ("stage", a.stage.clone(), b.stage.clone()),
        ("outcome", a.outcome.clone(), b.outcome.clone()),
        ("filter", format!("{:?}", a.filter), format!("{:?}", b.filter)),
        ("candidate", format!("{:?}", a.candidate), format!("{:?}", b.candidate)),
        ("class_id", format!("{:?}", a.class_id), format!("{:?}", b.class_id)),
        ("selection", format!("{:?}", a.selection), format!("{:?}", b.selection)),
        ("evicted", format!("{:?}", a.evicted), format!("{:?}", b.evicted)),
    ];
    fields.into_iter().find(|f| f.1 != f.2)
}

/// Compare our trace with the reference's.
pub fn compare(ours: &DecisionTrace, theirs: &DecisionTrace) -> Comparison {
    let n = ours.rows.len().min(theirs.rows.len());
    let mut agreeing = 0;
    let mut first = None;
    for i in 0..n {
        let (a, b) = (&ours.rows[i], &theirs.rows[i]);
        if key(a) == key(b) && a.stage == b.stage {
            agreeing += 1;
        } else if first.is_none()
            && let Some((field, x, y)) = first_difference(a, b)
        {
            let before = |t: &DecisionTrace| t.unknown_clustering.iter().filter(|c| c.row < i as u64).count();
            let context = context_at(ours, theirs, i);
            first = Some(Divergence {
                row: i as u64,
                field,
                ours: x,
                theirs: y,
                ours_row: a.clone(),
                theirs_row: b.clone(),
                clusterings_before: (before(ours), before(theirs)),
                context,
            });
        }
    }
    let membership = |t: &DecisionTrace| -> HashMap<u64, String> {
        t.end.gallery.iter().flat_map(|(c, rows)| rows.iter().map(move |&r| (r, c.clone()))).collect()
    };
    let (ma, mb) = (membership(ours), membership(theirs));
    let mut both: Vec<u64> = ma.keys().filter(|r| mb.contains_key(r)).copied().collect();
    both.sort_unstable();
    let labels_a: Vec<&str> = both.iter().map(|r| ma[r].as_str()).collect();
    let labels_b: Vec<&str> = both.iter().map(|r| mb[r].as_str()).collect();
    let stored = |t: &DecisionTrace| t.end.gallery.values().map(Vec::len).sum::<usize>();
    Comparison {
        rows: n,
        rows_agreeing: agreeing,
        first_divergence: first,
        init_end: (ours.init.end_row, theirs.init.end_row),
        clustering_rows: (
            ours.unknown_clustering.iter().map(|c| c.row).collect(),
            theirs.unknown_clustering.iter().map(|c| c.row).collect(),
        ),
        classes: (ours.end.gallery.len(), theirs.end.gallery.len()),
        stored_rows: (stored(ours), stored(theirs)),
        stored_by_both: both.len(),
        unknown_pool: (ours.end.unknown_pool.len(), theirs.end.unknown_pool.len()),
        ari: adjusted_rand_index(&labels_a, &labels_b),
        cmc1: (ours.metrics.cmc1, theirs.metrics.cmc1),
        map: (ours.metrics.map, theirs.metrics.map),
        strict_cmc1: (ours.metrics.strict_cmc1, theirs.metrics.strict_cmc1),
    }
}

/// What each side had done up to row `i`: rows accepted, unknowns added since the last
/// clustering, classes.
fn context_at(ours: &DecisionTrace, theirs: &DecisionTrace, i: usize) -> String {
    let mut s = String::new();
    for (name, t) in [("ours", ours), ("theirs", theirs)] {
        let rows = &t.rows[..i];
        let accepted = rows.iter().filter(|r| r.outcome == "accepted").count();
        let last = t.unknown_clustering.iter().rfind(|c| c.row < i as u64);
        let since = rows
            .iter()
            .filter(|r| r.outcome == "unknown" && last.is_none_or(|c| r.row > c.row) && r.row > t.init.end_row)
            .count();
        let initialised = (i as u64) > t.init.end_row;
        let classes = last.map_or(if initialised { t.init.model_order.len() } else { 0 }, |c| c.classes_after);
        let _ = write!(
            s,
            "{name}: {accepted} accepted, {classes} classes after the last clustering ({}), {since} unknowns added since; ",
            last.map_or("none".to_string(), |c| format!("row {}", c.row))
        );
    }
    s.trim_end_matches("; ").to_string()
}

/// The adjusted Rand index (Hubert and Arabie) of two labellings of the same items; 1.0 for
/// identical partitions (and for fewer than two items).
pub fn adjusted_rand_index(a: &[&str], b: &[&str]) -> f64 {
    let n = a.len();
    if n < 2 {
        return 1.0;
    }
    let mut table: HashMap<(&str, &str), u64> = HashMap::new();
    let mut rows: HashMap<&str, u64> = HashMap::new();
    let mut cols: HashMap<&str, u64> = HashMap::new();
    for (&x, &y) in a.iter().zip(b) {
        *table.entry((x, y)).or_default() += 1;
        *rows.entry(x).or_default() += 1;
        *cols.entry(y).or_default() += 1;
    }
    let pairs = |v: u64| (v * v.saturating_sub(1) / 2) as f64;
    let index: f64 = table.values().map(|&v| pairs(v)).sum();
    let sum_a: f64 = rows.values().map(|&v| pairs(v)).sum();
    let sum_b: f64 = cols.values().map(|&v| pairs(v)).sum();
    let expected = sum_a * sum_b / pairs(n as u64);
    let max = 0.5 * (sum_a + sum_b);
    if (max - expected).abs() < 1e-12 { 1.0 } else { (index - expected) / (max - expected) }
}

impl fmt::Display for Comparison {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "rows agreeing         {} of {}", self.rows_agreeing, self.rows)?;
        match &self.first_divergence {
            None => writeln!(f, "first divergence      none")?,
            Some(d) => {
                writeln!(
                    f,
                    "first divergence      row {} ({}): ours {} / reference {}",
                    d.row, d.field, d.ours, d.theirs
                )?;
                let show = |r: &Row| serde_json::to_string(r).unwrap_or_default();
                writeln!(f, "  ours                {}", show(&d.ours_row))?;
                writeln!(f, "  reference           {}", show(&d.theirs_row))?;
                writeln!(
                    f,
                    "  clusterings before  ours {} / reference {}",
                    d.clusterings_before.0, d.clusterings_before.1
                )?;
                writeln!(f, "  state               {}", d.context)?;
            }
        }
        writeln!(f, "initialisation ends   row {} / {}", self.init_end.0, self.init_end.1)?;
        let rows = |v: &[u64]| v.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
        writeln!(f, "clusterings (ours)    {}", rows(&self.clustering_rows.0))?;
        writeln!(f, "clusterings (ref.)    {}", rows(&self.clustering_rows.1))?;
        writeln!(f, "classes               {} / {}", self.classes.0, self.classes.1)?;
        writeln!(
            f,
            "stored rows           {} / {} ({} by both)",
            self.stored_rows.0, self.stored_rows.1, self.stored_by_both
        )?;
        writeln!(f, "unknown pool          {} / {}", self.unknown_pool.0, self.unknown_pool.1)?;
        writeln!(f, "co-membership ARI     {:.4} (over the rows both store)", self.ari)?;
        writeln!(f, "CMC@1                 {:.4} / {:.4}", self.cmc1.0, self.cmc1.1)?;
        writeln!(f, "mAP                   {:.4} / {:.4}", self.map.0, self.map.1)?;
        write!(f, "strict CMC@1          {:.4} / {:.4}", self.strict_cmc1.0, self.strict_cmc1.1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ari_of_identical_and_of_relabelled_partitions_is_one() {
        let a = ["x", "x", "y", "y", "z"];
        let b = ["1", "1", "2", "2", "3"];
        assert!((adjusted_rand_index(&a, &b) - 1.0).abs() < 1e-12);
    }

    /// Hand-computed: a = {0,1,2},{3,4,5}; b = {0,1},{2,3},{4,5}: pairs together in both: (0,1),
    /// (4,5) = 2; sum_a = 6, sum_b = 3, C(6,2) = 15; expected 6*3/15 = 1.2; max 4.5:
    /// (2 - 1.2) / (4.5 - 1.2) = 0.2424...
    #[test]
    fn ari_matches_a_hand_computed_case() {
        let a = ["a", "a", "a", "b", "b", "b"];
        let b = ["p", "p", "q", "q", "r", "r"];
        assert!((adjusted_rand_index(&a, &b) - 0.8 / 3.3).abs() < 1e-12);
    }
}
