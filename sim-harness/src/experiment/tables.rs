//! `tables.md`: Tables II-IV of the paper with its values beside ours, meetings per second, the
//! link capacity and packet loss tables, then the paired comparisons.

use super::RADII;
use crate::report::RunReport;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use swarm_reid_core::{Precision, Strategy};

/// Means over runs. The torchreid-style figures are means over the runs in which some robot had
/// a query left to score (`scored`), as within a run they are means over such robots; the strict
/// figures and the rest are means over every run.
#[derive(Default)]
pub(crate) struct Mean {
    n: f64,
    scored: f64,
    cmc1: f64,
    map: f64,
    strict_cmc1: f64,
    strict_map: f64,
    meetings: f64,
    bytes: f64,
    bytes_meeting: f64,
    agreement: f64,
    agreement_n: f64,
    complete: f64,
    complete_n: f64,
}

impl Mean {
    pub(crate) fn add(&mut self, r: &RunReport) {
        self.n += 1.0;
        if r.robots_scored > 0 {
            self.scored += 1.0;
            self.cmc1 += r.cmc1;
            self.map += r.map;
        }
        self.strict_cmc1 += r.strict_cmc1;
        self.strict_map += r.strict_map;
        self.meetings += r.meetings_per_sec;
        self.bytes += r.bytes_total as f64;
        self.bytes_meeting += r.bytes_per_meeting;
        if let Some(a) = r.swarm_id_agreement {
            self.agreement += a;
            self.agreement_n += 1.0;
        }
        if let Some(f) = r.complete_fraction {
            self.complete += f;
            self.complete_n += 1.0;
        }
    }
    pub(crate) fn get(&self, v: f64) -> f64 {
        if self.n > 0.0 { v / self.n } else { f64::NAN }
    }
    pub(crate) fn strict_cmc1(&self) -> f64 {
        self.get(self.strict_cmc1)
    }
    /// `CMC@1 / mAP (strict CMC@1 / strict mAP)`.
    fn pair(&self) -> String {
        if self.n == 0.0 {
            return "- / -".into();
        }
        let torchreid = if self.scored > 0.0 {
            format!("{:.3} / {:.3}", self.cmc1 / self.scored, self.map / self.scored)
        } else {
            "- / -".into()
        };
        format!("{torchreid} ({:.3} / {:.3})", self.get(self.strict_cmc1), self.get(self.strict_map))
    }
}

/// The comm column a run belongs to in Tables II and III.
pub(crate) fn column(r: &RunReport) -> Option<usize> {
    match (r.comm, r.radius) {
        (Strategy::None, _) => Some(0),
        (Strategy::Both, Some(x)) => RADII.iter().position(|&v| (v - x).abs() < 1e-9).map(|i| i + 1),
        _ => None,
    }
}

/// Tables II, III and IV, ours beside the paper's, the link capacity and packet loss tables,
/// and the paired comparisons ([`super::paired`]). Runs that scored fewer queries than their
/// `min_queries` (a world with too few detections) are left out, and counted.
pub fn tables(reports: &[RunReport]) -> String {
    let mut s = String::new();
    let all = reports.len();
    let reports: Vec<RunReport> = reports.iter().filter(|r| r.queries >= r.min_queries).cloned().collect();
    let reports = &reports[..];
    let n_seeds = reports.iter().map(|r| r.seed).collect::<std::collections::BTreeSet<_>>().len();
    let min_q = reports.iter().map(|r| r.queries).min().unwrap_or(0);
    let left_out = match all - reports.len() {
        0 => String::new(),
        n => format!(" {n} run(s) that scored fewer queries than their minimum are left out."),
    };
    let _ = writeln!(
        s,
        "# Results\n\n{} runs, {} seed(s); every cell of ours is CMC@1 / mAP (strict CMC@1 / strict mAP: queries whose person \
         has no class in that robot's gallery count as misses), the mean over runs. Within a run, CMC@1 and mAP are means \
         over the robots with a query left to score, the strict figures means over every robot. Every run scored at least \
         {min_q} queries.{left_out} Paper values from Tables II-IV of the Swarm-ReID paper.\n",
        reports.len(),
        n_seeds,
    );
    // Table II: method x comm, random walk, no optimisation.
    let mut t2: BTreeMap<(&str, usize), Mean> = BTreeMap::new();
    let mut t3: BTreeMap<(&str, usize), Mean> = BTreeMap::new();
    let mut t4: BTreeMap<&str, Mean> = BTreeMap::new();
    let mut meet: BTreeMap<&str, Mean> = BTreeMap::new();
    let mut loss: BTreeMap<(&str, u64), Mean> = BTreeMap::new();
    // Capacity-limited runs are the bandwidth grid's alone.
    // Keyed by (capacity, precision, radius in tenths of a metre).
    let mut bandwidth: BTreeMap<(u64, Precision, u64), Mean> = BTreeMap::new();
    for r in reports.iter().filter(|r| r.capacity.is_some()) {
        let cap = r.capacity.map_or(u64::MAX, |c| c as u64);
        bandwidth.entry((cap, r.precision, r.radius.map_or(0, |x| (x * 10.0) as u64))).or_default().add(r);
    }
    // Every run, for the paired comparisons; the tables below leave the bandwidth grid's out.
    let kept: Vec<&RunReport> = reports.iter().collect();
    let reports: Vec<&RunReport> = reports.iter().filter(|r| r.capacity.is_none()).collect();
    let reports = &reports[..];
    for r in reports.iter().filter(|r| r.loss > 0.0 || r.precision == Precision::F16) {
        if r.precision == Precision::F16 {
            t4.entry("Comm Both, f16 offers").or_default().add(r);
        }
        if r.loss > 0.0 {
            loss.entry((r.method.as_str(), (r.loss * 100.0).round() as u64)).or_default().add(r);
        }
    }
    for r in reports.iter().filter(|r| r.loss == 0.0 && r.precision == Precision::F32) {
        if r.comm == Strategy::Both && r.radius == Some(10.0) && r.behaviour == "random-walk" && !r.optimize {
            loss.entry((r.method.as_str(), 0)).or_default().add(r);
        }
        let plain = !r.optimize;
        if let Some(col) = column(r)
            && plain
        {
            if r.behaviour == "random-walk" {
                t2.entry((r.method.as_str(), col)).or_default().add(r);
            }
            if r.method == "swarm-reid" {
                t3.entry((r.behaviour.as_str(), col)).or_default().add(r);
            }
        }
        if r.method == "swarm-reid" && r.behaviour == "random-walk" {
            let row = match (r.comm, r.optimize) {
                (Strategy::None, false) => Some("No Communication"),
                (Strategy::Galleries, false) => Some("Comm Galleries"),
                (Strategy::Unknowns, false) => Some("Comm Unknowns"),
                (Strategy::Both, false) => Some("Comm Both"),
                (Strategy::Both, true) => Some("Comm Both + Opt"),
                _ => None,
            };
            if let Some(row) = row {
                t4.entry(row).or_default().add(r);
            }
        }
        if r.method == "swarm-reid" && r.comm == Strategy::Both && !r.optimize {
            meet.entry(r.behaviour.as_str()).or_default().add(r);
        }
    }
    let head = "| | No Comm | Comm 1.5 | Comm 5 | Comm 10 |\n|---|---|---|---|---|\n";
    let _ = write!(s, "## Table II: Swarm-ReID against the baseline (random walk, comm both)\n\n{head}");
    let paper2 = [
        ("baseline", "Kegeleirs et al.", ["0.288 / 0.189", "0.534 / 0.213", "0.602 / 0.187", "0.644 / 0.201"]),
        ("swarm-reid", "Swarm-ReID", ["0.784 / 0.676", "0.827 / 0.731", "0.843 / 0.759", "0.859 / 0.784"]),
    ];
    for (key, name, paper) in paper2 {
        let ours: Vec<String> = (0..4).map(|c| t2.get(&(key, c)).map_or("- / -".into(), Mean::pair)).collect();
        let _ = writeln!(s, "| {name} (ours) | {} |", ours.join(" | "));
        let _ = writeln!(s, "| {name} (paper) | {} |", paper.join(" | "));
    }
    let _ = write!(s, "\n## Table III: behaviours (Swarm-ReID, comm both)\n\n{head}");
    let paper3 = [
        ("random-walk", "Random Walk", ["0.784 / 0.676", "0.827 / 0.731", "0.843 / 0.759", "0.859 / 0.784"]),
        ("naive-ar", "Naive A-R", ["0.821 / 0.597", "0.884 / 0.715", "0.885 / 0.765", "0.890 / 0.778"]),
        ("closest-ar", "Closest N. A-R", ["0.840 / 0.681", "0.896 / 0.803", "0.891 / 0.783", "0.894 / 0.812"]),
    ];
    for (key, name, paper) in paper3 {
        let ours: Vec<String> = (0..4).map(|c| t3.get(&(key, c)).map_or("- / -".into(), Mean::pair)).collect();
        let _ = writeln!(s, "| {name} (ours) | {} |", ours.join(" | "));
        let _ = writeln!(s, "| {name} (paper) | {} |", paper.join(" | "));
    }
    let _ = write!(s, "\nMeetings per second (comm both, mean over radii):\n\n| | ours | paper |\n|---|---|---|\n");
    for (key, name, paper) in
        [("random-walk", "Random Walk", 0.29), ("naive-ar", "Naive A-R", 0.34), ("closest-ar", "Closest N. A-R", 0.40)]
    {
        let ours = meet.get(key).map_or("-".into(), |m| format!("{:.3}", m.get(m.meetings)));
        let _ = writeln!(s, "| {name} | {ours} | {paper:.2} |");
    }
    let _ = write!(
        s,
        "\n## Table IV: communication strategies (Swarm-ReID, random walk, mean over radii)\n\n\
         | | ours | paper | bytes per run | bytes per meeting | swarm-id agreement |\n|---|---|---|---|---|---|\n"
    );
    for (row, paper) in [
        ("No Communication", "0.700 / 0.654"),
        ("Comm Galleries", "0.849 / 0.764"),
        ("Comm Unknowns", "0.816 / 0.714"),
        ("Comm Both", "0.850 / 0.766"),
        ("Comm Both + Opt", "0.833 / 0.730"),
        ("Comm Both, f16 offers", "-"),
    ] {
        let m = t4.get(row);
        let cell = |f: &dyn Fn(&Mean) -> String| m.map_or("-".into(), f);
        let _ = writeln!(
            s,
            "| {row} | {} | {paper} | {} | {} | {} |",
            cell(&Mean::pair),
            cell(&|m| format!("{:.0}", m.get(m.bytes))),
            cell(&|m| format!("{:.0}", m.get(m.bytes_meeting))),
            cell(&|m| if m.agreement_n > 0.0 { format!("{:.3}", m.agreement / m.agreement_n) } else { "-".into() }),
        );
    }
    if !bandwidth.is_empty() {
        // The unlimited runs of the same scenario, as the last row.
        for r in reports.iter().filter(|r| {
            r.method == "swarm-reid"
                && r.comm == Strategy::Both
                && r.behaviour == "random-walk"
                && !r.optimize
                && r.loss == 0.0
                && matches!(r.radius, Some(x) if x == 1.5 || x == 10.0)
        }) {
            bandwidth.entry((u64::MAX, r.precision, r.radius.map_or(0, |x| (x * 10.0) as u64))).or_default().add(r);
        }
        let _ = write!(
            s,
            "\n## Link capacity (Swarm-ReID, random walk, comm both)\n\nEach cell: CMC@1 / mAP (strict CMC@1 / strict mAP), \
             bytes per meeting, share of offers that arrived complete.\n\n| capacity | offers | R_c = 1.5 m | R_c = 10 m |\n\
             |---|---|---|---|\n"
        );
        let rows: std::collections::BTreeSet<(u64, Precision)> = bandwidth.keys().map(|k| (k.0, k.1)).collect();
        for (cap, precision) in rows {
            let cell = |r: u64| {
                bandwidth.get(&(cap, precision, r)).map_or("-".into(), |m| {
                    let complete =
                        if m.complete_n > 0.0 { format!("{:.2}", m.complete / m.complete_n) } else { "-".into() };
                    format!("{}, {:.0} B, {complete}", m.pair(), m.get(m.bytes_meeting))
                })
            };
            let name = if cap == u64::MAX { "unlimited".into() } else { format!("{} kB/s", cap / 1000) };
            let _ = writeln!(s, "| {name} | {} | {} | {} |", precision.as_str(), cell(15), cell(100));
        }
    }
    if loss.keys().any(|k| k.1 > 0) {
        let _ = write!(
            s,
            "\n## Packet loss (random walk, comm both, R_c = 10 m)\n\n| loss | Swarm-ReID | baseline |\n|---|---|---|\n"
        );
        let levels: std::collections::BTreeSet<u64> = loss.keys().map(|k| k.1).collect();
        for l in levels {
            let cell = |m: &str| loss.get(&(m, l)).map_or("- / -".into(), Mean::pair);
            let _ = writeln!(s, "| {l}% | {} | {} |", cell("swarm-reid"), cell("baseline"));
        }
    }
    s.push_str(&super::paired::section(&kept));
    s
}
