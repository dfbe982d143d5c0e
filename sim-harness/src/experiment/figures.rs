//! The SVG figures: Fig. 4 (meetings per robot pair, as a graph and a timeline), Figs. 5-6
//! (CMC@1 and mAP over time, torchreid-style and strict), the CMC curve (both), and strict CMC@1
//! against link capacity.

use super::RADII;
use super::tables::Mean;
use crate::report::RunReport;
use crate::run_config::RunConfig;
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

/// What the figures pick a run by: the same fields of a report and of the config it ran.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Key<'a> {
    method: &'a str,
    comm: Strategy,
    people: usize,
    robots: usize,
    obstacles: bool,
    behaviour: &'a str,
    radius: Option<f64>,
    optimize: bool,
    seed: u64,
    capped: bool,
}

impl<'a> Key<'a> {
    fn of_report(r: &'a RunReport) -> Key<'a> {
        Key {
            method: &r.method,
            comm: r.comm,
            people: r.people,
            robots: r.robots,
            obstacles: r.obstacles,
            behaviour: &r.behaviour,
            radius: r.radius,
            optimize: r.optimize,
            seed: r.seed,
            capped: r.capacity.is_some(),
        }
    }

    fn of_config(c: &'a RunConfig) -> Key<'a> {
        Key {
            method: c.method.as_str(),
            comm: c.strategy,
            people: c.world.people,
            robots: c.world.robots,
            obstacles: c.world.obstacles,
            behaviour: c.world.behaviour.as_str(),
            radius: c.radio.radius_m,
            optimize: c.gallery.optimize,
            seed: c.seed,
            capped: c.radio.link_bytes_per_sec.is_some(),
        }
    }
}

/// The runs of Figs. 5-6, as (label, method, strategy, radius: any if `None`).
const CURVES: [(&str, &str, Strategy, Option<f64>); 4] = [
    ("Swarm-ReID, comm 10 m", "swarm-reid", Strategy::Both, Some(10.0)),
    ("Swarm-ReID, no comm", "swarm-reid", Strategy::None, None),
    ("Baseline, comm 10 m", "baseline", Strategy::Both, Some(10.0)),
    ("Baseline, no comm", "baseline", Strategy::None, None),
];

/// The run (an index into `keys`) the figures draw for `method`, `comm` and `radius`: in the
/// largest scenario of the grid (its first seed, no obstacles; the paper: 50 people, 8 robots),
/// random walk, no optimisation, an unlimited link, the first in grid order.
fn pick(keys: &[Key], method: &str, comm: Strategy, radius: Option<f64>) -> Option<usize> {
    let top = top(keys)?;
    keys.iter()
        .enumerate()
        .filter(|(_, k)| !k.capped)
        .find(|(_, k)| {
            k.people == top.people
                && k.robots == top.robots
                && k.obstacles == top.obstacles
                && k.seed == top.seed
                && k.method == method
                && k.behaviour == "random-walk"
                && k.comm == comm
                && !k.optimize
                && (radius.is_none() || k.radius == radius)
        })
        .map(|(i, _)| i)
}

/// The largest scenario of the grid's runs on an unlimited link, first seed, no obstacles.
fn top<'a>(keys: &[Key<'a>]) -> Option<Key<'a>> {
    keys.iter()
        .filter(|k| !k.capped)
        .max_by_key(|k| (k.people * k.robots, std::cmp::Reverse(k.seed), !k.obstacles))
        .copied()
}

/// Which runs of a grid Figs. 5-6 draw over time: the only curves anything reads, so the grid
/// scores the others' galleries at the end alone. [`write`] picks the same runs from the
/// reports (tested).
pub(crate) fn curve_runs(cfgs: &[RunConfig]) -> Vec<bool> {
    let keys: Vec<Key> = cfgs.iter().map(Key::of_config).collect();
    let mut drawn = vec![false; cfgs.len()];
    for (_, method, comm, radius) in CURVES {
        if let Some(i) = pick(&keys, method, comm, radius) {
            drawn[i] = true;
        }
    }
    drawn
}

/// Every figure of the grid into `dir`.
pub(crate) fn write(dir: &Path, reports: &[RunReport]) -> std::io::Result<()> {
    capacity_figure(dir, reports)?;
    let keys: Vec<Key> = reports.iter().map(Key::of_report).collect();
    let Some(top) = top(&keys) else {
        return Ok(());
    };
    let pick =
        |method: &str, comm: Strategy, radius: Option<f64>| pick(&keys, method, comm, radius).map(|i| &reports[i]);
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
    let curves = CURVES.map(|(label, method, comm, radius)| (label, pick(method, comm, radius)));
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::{Grid, grid};

    /// The paper grid scores over time exactly the four runs Figs. 5-6 draw: its largest
    /// scenario, first seed, no obstacles, random walk, no optimisation.
    #[test]
    fn only_the_runs_the_figures_draw_get_curves() {
        let cfgs = grid(Grid::Paper, 3);
        let drawn = curve_runs(&cfgs);
        let picked: Vec<&RunConfig> = cfgs.iter().zip(&drawn).filter(|(_, d)| **d).map(|(c, _)| c).collect();
        assert_eq!(picked.len(), 4);
        for c in &picked {
            assert_eq!((c.world.people, c.world.robots, c.world.obstacles, c.seed), (50, 8, false, 1));
            assert_eq!(c.world.behaviour.as_str(), "random-walk");
            assert!(!c.gallery.optimize && c.radio.link_bytes_per_sec.is_none());
        }
        let combos: Vec<(&str, Strategy)> = picked.iter().map(|c| (c.method.as_str(), c.strategy)).collect();
        for (_, method, comm, _) in CURVES {
            assert!(combos.contains(&(method, comm)), "{method} {comm:?}");
        }
        // The bandwidth grid's capped runs are never drawn over time.
        let cfgs = grid(Grid::Bandwidth, 1);
        for (c, d) in cfgs.iter().zip(curve_runs(&cfgs)) {
            assert!(!d || c.radio.link_bytes_per_sec.is_none());
        }
    }
}
