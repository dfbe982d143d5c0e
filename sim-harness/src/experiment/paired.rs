//! Paired comparisons. The world, and so the queries, do not depend on the exchange or on the
//! method: two runs of one scenario, behaviour and seed score the same queries (their
//! `query_set` fingerprints agree). A strategy is then compared with another on the same
//! queries: per run pair, the difference of the strict figures; over the pairs, the mean and a
//! 95% interval (Student's t over the pairs, which are independent worlds); and, per query and
//! robot, how many rank-1 hits one side has that the other lacks. The queries of one run are not
//! independent (one person is queried many times), so the interval, not the query counts, says
//! whether a difference is more than noise.
//!
//! The factors of Table I (people, robots, obstacles) change the world, so no query pairs
//! there; they are compared over matched cells (same other factors, seed and strategy).

use crate::report::RunReport;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use swarm_reid_core::{Precision, Strategy};

/// One side of a comparison: a method and an exchange setting.
#[derive(Clone, Copy, Debug)]
struct Side {
    method: &'static str,
    comm: Strategy,
    /// Ignored without communication.
    radius: f64,
    optimize: bool,
    precision: Precision,
    loss: f64,
    /// Bytes/s; `None`: unlimited.
    capacity: Option<f64>,
}

const fn side(method: &'static str, comm: Strategy, radius: f64) -> Side {
    Side { method, comm, radius, optimize: false, precision: Precision::F32, loss: 0.0, capacity: None }
}

impl Side {
    fn matches(&self, r: &RunReport) -> bool {
        r.method == self.method
            && r.comm == self.comm
            && (self.comm == Strategy::None || r.radius == Some(self.radius))
            && r.optimize == self.optimize
            && r.precision == self.precision
            && r.loss == self.loss
            && r.capacity == self.capacity
    }
}

const SR: &str = "swarm-reid";
const BL: &str = "baseline";

/// The differences of one comparison, one per run pair.
#[derive(Default)]
struct Diffs {
    cmc1: Vec<f64>,
    map: Vec<f64>,
    /// torchreid-style mAP, over the pairs in which both sides scored a robot.
    torchreid_map: Vec<f64>,
    only_a: u64,
    only_b: u64,
    /// Pairs of runs of one world whose query sets differ (none expected).
    unpaired: usize,
}

/// Student's t, two-sided 95%, for `df` degrees of freedom (tabulated to 30, then the normal
/// approximation's neighbours).
fn t975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => T[df - 1],
        31..=40 => 2.021,
        41..=60 => 2.000,
        61..=120 => 1.980,
        _ => 1.960,
    }
}

/// `mean [lo, hi]` with a 95% interval; one value has no interval.
fn interval(v: &[f64]) -> String {
    let n = v.len();
    if n == 0 {
        return "-".into();
    }
    let mean = v.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return format!("{mean:+.3}");
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let h = t975(n - 1) * (var / n as f64).sqrt();
    format!("{mean:+.3} [{:+.3}, {:+.3}]", mean - h, mean + h)
}

/// Hits of `a` that `b` lacks, over the robots both have.
fn only(a: &[Vec<u64>], b: &[Vec<u64>]) -> u64 {
    a.iter().zip(b).map(|(x, y)| x.iter().zip(y).map(|(p, q)| (p & !q).count_ones() as u64).sum::<u64>()).sum()
}

/// Runs of one world: scenario, behaviour, seed and duration.
type World<'a> = (usize, usize, bool, &'a str, u64, u64);

fn world(r: &RunReport) -> World<'_> {
    (r.people, r.robots, r.obstacles, r.behaviour.as_str(), r.seed, r.duration_secs.to_bits())
}

fn compare(reports: &[&RunReport], behaviour: &str, pairs: &[(Side, Side)]) -> Diffs {
    let mut by_world: BTreeMap<World<'_>, Vec<&RunReport>> = BTreeMap::new();
    for &r in reports.iter().filter(|r| r.behaviour == behaviour) {
        by_world.entry(world(r)).or_default().push(r);
    }
    let mut d = Diffs::default();
    for runs in by_world.values() {
        for (a, b) in pairs {
            let (Some(ra), Some(rb)) = (runs.iter().find(|r| a.matches(r)), runs.iter().find(|r| b.matches(r))) else {
                continue;
            };
            if ra.query_set != rb.query_set {
                d.unpaired += 1;
                continue;
            }
            d.cmc1.push(ra.strict_cmc1 - rb.strict_cmc1);
            d.map.push(ra.strict_map - rb.strict_map);
            if ra.robots_scored > 0 && rb.robots_scored > 0 {
                d.torchreid_map.push(ra.map - rb.map);
            }
            d.only_a += only(&ra.hits, &rb.hits);
            d.only_b += only(&rb.hits, &ra.hits);
        }
    }
    d
}

/// The paired comparisons (random walk) and the factor table, as Markdown.
pub(crate) fn section(reports: &[&RunReport]) -> String {
    use Strategy::{Both, Galleries, None, Unknowns};
    let radii = super::RADII;
    let at_radii = |a: &dyn Fn(f64) -> Side, b: &dyn Fn(f64) -> Side| -> Vec<(Side, Side)> {
        radii.iter().map(|&r| (a(r), b(r))).collect()
    };
    let opt = |r: f64| Side { optimize: true, ..side(SR, Both, r) };
    let f16 = |r: f64| Side { precision: Precision::F16, ..side(SR, Both, r) };
    // (what, finding, the run pairs of one world that compare)
    type Row = (String, &'static str, Vec<(Side, Side)>);
    let mut rows: Vec<Row> = Vec::new();
    rows.push(("Swarm-ReID - baseline, no comm".into(), "F1", vec![(side(SR, None, 0.0), side(BL, None, 0.0))]));
    for r in radii {
        rows.push((format!("Swarm-ReID - baseline, comm {r} m"), "F1", vec![(side(SR, Both, r), side(BL, Both, r))]));
    }
    rows.push((
        "Swarm-ReID no comm - baseline comm 10 m".into(),
        "F2",
        vec![(side(SR, None, 0.0), side(BL, Both, 10.0))],
    ));
    for (name, m) in [("baseline", BL), ("Swarm-ReID", SR)] {
        let finding = if m == BL { "F3" } else { "F5, F7" };
        let mut prev = side(m, None, 0.0);
        for r in radii {
            let what = if prev.comm == None { "no comm".to_owned() } else { format!("comm {} m", prev.radius) };
            rows.push((format!("{name}: comm {r} m - {what}"), finding, vec![(side(m, Both, r), prev)]));
            prev = side(m, Both, r);
        }
    }
    rows.push((
        "comm both - comm galleries (per radius)".into(),
        "F6",
        at_radii(&|r| side(SR, Both, r), &|r| side(SR, Galleries, r)),
    ));
    rows.push((
        "comm galleries - comm unknowns (per radius)".into(),
        "F6",
        at_radii(&|r| side(SR, Galleries, r), &|r| side(SR, Unknowns, r)),
    ));
    rows.push((
        "comm unknowns - no comm (per radius)".into(),
        "F6",
        at_radii(&|r| side(SR, Unknowns, r), &|_| side(SR, None, 0.0)),
    ));
    rows.push((
        "comm both + optimisation - comm both (per radius)".into(),
        "F6",
        at_radii(&opt, &|r| side(SR, Both, r)),
    ));
    rows.push(("comm both, f16 offers - f32 (per radius)".into(), "", at_radii(&f16, &|r| side(SR, Both, r))));
    // The loss and bandwidth grids: against the lossless, unlimited radio of the same world.
    let mut losses: Vec<f64> = reports.iter().map(|r| r.loss).filter(|&l| l > 0.0).collect();
    losses.sort_by(f64::total_cmp);
    losses.dedup();
    for l in losses {
        for (name, m) in [("Swarm-ReID", SR), ("baseline", BL)] {
            let lossy = Side { loss: l, ..side(m, Both, 10.0) };
            rows.push((
                format!("{name}: {:.0}% loss - none, comm 10 m", l * 100.0),
                "",
                vec![(lossy, side(m, Both, 10.0))],
            ));
        }
    }
    let mut caps: Vec<f64> = reports.iter().filter_map(|r| r.capacity).collect();
    caps.sort_by(f64::total_cmp);
    caps.dedup();
    for &c in &caps {
        for r in [1.5, 10.0] {
            let slow = Side { capacity: Some(c), ..side(SR, Both, r) };
            rows.push((
                format!("Swarm-ReID: {:.0} kB/s - unlimited, comm {r} m", c / 1000.0),
                "",
                vec![(slow, side(SR, Both, r))],
            ));
        }
    }
    // The bandwidth grid's precisions: 4-bit against the default 8-bit offers, per link.
    if !caps.is_empty() {
        for c in caps.iter().map(|&c| Some(c)).chain([Option::<f64>::None]) {
            for r in [1.5, 10.0] {
                let at = |precision| Side { capacity: c, precision, ..side(SR, Both, r) };
                let link = c.map_or("unlimited".into(), |c| format!("{:.0} kB/s", c / 1000.0));
                rows.push((
                    format!("Swarm-ReID: q4 - i8 offers, {link}, comm {r} m"),
                    "",
                    vec![(at(Precision::Q4), at(Precision::I8))],
                ));
            }
        }
    }

    let mut s = String::new();
    let mut body = String::new();
    let mut unpaired = 0;
    for (name, finding, pairs) in &rows {
        let d = compare(reports, "random-walk", pairs);
        unpaired += d.unpaired;
        if d.cmc1.is_empty() {
            continue;
        }
        let wins = d.cmc1.iter().filter(|&&x| x > 0.0).count();
        let _ = writeln!(
            body,
            "| {name} | {finding} | {} | {} | {} | {} | {wins} of {} | {} / {} |",
            d.cmc1.len(),
            interval(&d.cmc1),
            interval(&d.map),
            interval(&d.torchreid_map),
            d.cmc1.len(),
            d.only_a,
            d.only_b,
        );
    }
    if body.is_empty() {
        return s;
    }
    let _ = write!(
        s,
        "\n## Paired comparisons (random walk, same worlds and queries)\n\n\
         A - B: per pair of runs of one scenario and seed (the same world and the same queries), the difference of the \
         strict figures; the mean over the pairs with a 95% interval (Student's t over the pairs). \"A better in\": pairs \
         in which A's strict CMC@1 is higher. Hits only A / only B: query-robot pairs with a strict rank-1 hit on one \
         side only, summed over the pairs. Per radius: one pair per radius and world.\n\n\
         | A - B | finding | pairs | strict CMC@1 | strict mAP | mAP (torchreid) | A better in | hits only A / only B |\n\
         |---|---|---|---|---|---|---|---|\n{body}"
    );
    if unpaired > 0 {
        let _ = writeln!(s, "\n{unpaired} run pair(s) of one world with different query sets were left out.");
    }
    s.push_str(&factors(reports));
    s
}

/// Table I's factors: 50 - 25 people, 8 - 4 robots, obstacles - none, over matched cells.
fn factors(reports: &[&RunReport]) -> String {
    type Cell = (String, usize, usize, bool, String, u8, u64, u64);
    let plain = |r: &&&RunReport| {
        r.behaviour == "random-walk"
            && !r.optimize
            && r.precision == Precision::F32
            && r.loss == 0.0
            && r.capacity.is_none()
            && matches!(r.comm, Strategy::None | Strategy::Both)
    };
    let cell = |r: &RunReport| -> Cell {
        let radius = if r.comm == Strategy::None { 0 } else { r.radius.map_or(u64::MAX, f64::to_bits) };
        (r.method.clone(), r.people, r.robots, r.obstacles, r.behaviour.clone(), r.comm as u8, radius, r.seed)
    };
    let mut body = String::new();
    for (method, name) in [(SR, "Swarm-ReID"), (BL, "baseline")] {
        let runs: BTreeMap<Cell, &RunReport> =
            reports.iter().filter(plain).filter(|r| r.method == method).map(|&r| (cell(r), r)).collect();
        // Set a cell's factor to its low level; was it high?
        type Lower = fn(&mut Cell) -> bool;
        let factor_rows: [(&str, Lower); 3] = [
            ("50 - 25 people", |c| {
                let hi = c.1 == 50;
                c.1 = 25;
                hi
            }),
            ("8 - 4 robots", |c| {
                let hi = c.2 == 8;
                c.2 = 4;
                hi
            }),
            ("obstacles - none", |c| {
                let hi = c.3;
                c.3 = false;
                hi
            }),
        ];
        for (label, lower) in factor_rows {
            let (mut cmc, mut map) = (Vec::new(), Vec::new());
            for (k, hi) in &runs {
                let mut base = k.clone();
                if !lower(&mut base) {
                    continue;
                }
                if let Some(lo) = runs.get(&base) {
                    cmc.push(hi.strict_cmc1 - lo.strict_cmc1);
                    map.push(hi.strict_map - lo.strict_map);
                }
            }
            if !cmc.is_empty() {
                let _ =
                    writeln!(body, "| {name} | {label} | {} | {} | {} |", cmc.len(), interval(&cmc), interval(&map));
            }
        }
    }
    if body.is_empty() {
        return String::new();
    }
    format!(
        "\n## Factors (F8; random walk, no comm and comm both at each radius)\n\n\
         Each factor's high level minus its low level over cells that match in everything else (method, the other \
         factors, strategy, radius, seed): different worlds, so no query pairs. Mean and 95% interval over the cells.\n\n\
         | method | factor | cells | strict CMC@1 | strict mAP |\n|---|---|---|---|---|\n{body}"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intervals_follow_students_t() {
        let v = [1.0, 3.0, 1.0, 3.0]; // mean 2, sample sd 2/sqrt(3)
        let h = 3.182 * (4.0f64 / 3.0 / 4.0).sqrt();
        assert_eq!(interval(&v), format!("+2.000 [{:+.3}, {:+.3}]", 2.0 - h, 2.0 + h));
        assert_eq!(interval(&[0.5]), "+0.500");
        assert_eq!(interval(&[]), "-");
    }

    #[test]
    fn hits_only_one_side_count_bits_per_robot() {
        let a = vec![vec![0b1011u64], vec![0b1]];
        let b = vec![vec![0b0110u64], vec![0b0]];
        assert_eq!(only(&a, &b), 2 + 1);
        assert_eq!(only(&b, &a), 1);
    }
}
