//! The SVG figures: Fig. 4 (meetings per robot pair, as a graph and a timeline), Figs. 5-6
//! (CMC@1 and mAP over time, torchreid-style and strict), the CMC curve (both), and strict CMC@1
//! against link capacity.

use super::RADII;
use super::tables::Mean;
use crate::report::RunReport;
use crate::svg;
use std::collections::BTreeMap;
use std::path::Path;
use swarm_reid_core::Strategy;

/// Strict CMC@1 against link capacity (the bandwidth grid), one line per radius and offer
/// precision; unlimited is drawn at 10^8 B/s.
fn capacity_figure(dir: &Path, reports: &[RunReport]) -> std::io::Result<()> {
    if !reports.iter().any(|r| r.capacity.is_some()) {
        return Ok(());
    }
    let mut series = Vec::new();
    for radius in [1.5, 10.0] {
        for precision in super::BANDWIDTH_PRECISIONS {
            let mut by_cap: BTreeMap<u64, Mean> = BTreeMap::new();
            for r in reports.iter().filter(|r| {
                r.method == "swarm-reid"
                    && r.comm == Strategy::Both
                    && r.behaviour == "random-walk"
                    && !r.optimize
                    && r.precision == precision
                    && r.loss == 0.0
                    && r.radius == Some(radius)
            }) {
                by_cap.entry(r.capacity.map_or(100_000_000, |c| c as u64)).or_default().add(r);
            }
            if by_cap.is_empty() {
                continue;
            }
            let pts = by_cap.iter().map(|(&c, m)| ((c as f64).log10(), m.strict_cmc1())).collect();
            series.push((format!("R_c = {radius} m, {}", precision.as_str()), pts));
        }
    }
    std::fs::write(
        dir.join("fig_capacity_strict_cmc1.svg"),
        svg::lines(
            "Strict CMC@1 against link capacity (unlimited drawn at 10^8)",
            "log10 capacity (B/s)",
            "strict CMC@1",
            &series,
            Some(1.0),
        ),
    )
}

/// Every figure of the grid into `dir`.
pub(crate) fn write(dir: &Path, reports: &[RunReport]) -> std::io::Result<()> {
    capacity_figure(dir, reports)?;
    let reports: Vec<RunReport> = reports.iter().filter(|r| r.capacity.is_none()).cloned().collect();
    let reports = &reports[..];
    // The largest scenario of the grid, first seed, no obstacles (the paper: 50 people, 8 robots).
    let Some(top) = reports.iter().max_by_key(|r| (r.people * r.robots, std::cmp::Reverse(r.seed), !r.obstacles))
    else {
        return Ok(());
    };
    let pick = |method: &str, comm: Strategy, radius: Option<f64>| {
        reports.iter().find(|r| {
            r.people == top.people
                && r.robots == top.robots
                && r.obstacles == top.obstacles
                && r.seed == top.seed
                && r.method == method
                && r.behaviour == "random-walk"
                && r.comm == comm
                && !r.optimize
                && (radius.is_none() || r.radius == radius)
        })
    };
    for radius in RADII {
        if let Some(r) = pick("swarm-reid", Strategy::Both, Some(radius)) {
            let mut counts: BTreeMap<(u32, u32), usize> = BTreeMap::new();
            for m in &r.meeting_log {
                *counts.entry((m.a, m.b)).or_default() += 1;
            }
            let counts: Vec<_> = counts.into_iter().collect();
            let title = format!("Fig. 4: meetings, {} people, {} robots, R_c = {radius} m", r.people, r.robots);
            std::fs::write(
                dir.join(format!("fig4_graph_{radius}m.svg")),
                svg::meeting_graph(&title, r.robots, &counts),
            )?;
            let log: Vec<_> = r.meeting_log.iter().map(|m| (m.a, m.b, m.started, m.ended)).collect();
            std::fs::write(
                dir.join(format!("fig4_timeline_{radius}m.svg")),
                svg::timeline(&title, r.duration_secs, &log),
            )?;
        }
    }
    let curves = [
        ("Swarm-ReID, comm 10 m", pick("swarm-reid", Strategy::Both, Some(10.0))),
        ("Swarm-ReID, no comm", pick("swarm-reid", Strategy::None, None)),
        ("Baseline, comm 10 m", pick("baseline", Strategy::Both, Some(10.0))),
        ("Baseline, no comm", pick("baseline", Strategy::None, None)),
    ];
    // Each curve twice: torchreid-style (solid: skipped queries left out) and strict (dashed:
    // counted as misses).
    for (file, title, metric) in [
        ("fig5_cmc1_over_time.svg", "Fig. 5: CMC@1 over time", 0),
        ("fig6_map_over_time.svg", "Fig. 6: mAP over time", 1),
    ] {
        let series: Vec<_> = curves
            .iter()
            .filter_map(|(name, r)| {
                let r = (*r)?;
                let at = |f: fn(&crate::report::CurvePoint) -> f64| r.curve.iter().map(|p| (p.t_secs, f(p))).collect();
                Some(if metric == 0 {
                    ((*name).to_owned(), at(|p| p.cmc1), at(|p| p.strict_cmc1))
                } else {
                    ((*name).to_owned(), at(|p| p.map), at(|p| p.strict_map))
                })
            })
            .collect();
        let y = if metric == 0 { "CMC@1 (dashed: strict)" } else { "mAP (dashed: strict)" };
        std::fs::write(
            dir.join(file),
            svg::line_pairs(
                &format!("{title} ({} people, {} robots)", top.people, top.robots),
                "time (s)",
                y,
                &series,
                Some(1.0),
            ),
        )?;
    }
    let ranks = |v: &[f64]| v.iter().enumerate().map(|(k, &v)| ((k + 1) as f64, v)).collect::<Vec<_>>();
    let series: Vec<_> = curves
        .iter()
        .filter_map(|(name, r)| r.map(|r| ((*name).to_owned(), ranks(&r.cmc), ranks(&r.strict_cmc))))
        .collect();
    std::fs::write(
        dir.join("cmc_curve.svg"),
        svg::line_pairs("CMC curve", "rank k", "CMC@k (dashed: strict)", &series, Some(1.0)),
    )?;
    Ok(())
}
