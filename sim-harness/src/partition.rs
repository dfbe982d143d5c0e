//! `swarm-sim partition`: the swarm split in two by the radio for a while, then healed, against
//! the same runs without the split. Per seed two runs share world and queries; the figure and
//! the table give the swarm-id agreement and the strict CMC@1 over time (means over seeds),
//! and how long agreement takes after the heal to come back within 0.02 of the unsplit
//! swarm's.

use crate::experiment::run_all;
use crate::report::RunReport;
use crate::run_config::RunConfig;
use crate::svg;
use std::fmt::Write as _;
use std::path::Path;
use swarm_reid_core::radio::Partition;

/// The study's scenario.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Setup {
    pub people: usize,
    pub robots: usize,
    pub duration_secs: f64,
    pub partition: Partition,
    pub eval_every_secs: f64,
}

impl Default for Setup {
    /// 8 robots and 50 people for 20 minutes, split 4 | 4 from minute 5 to minute 15.
    fn default() -> Self {
        Setup {
            people: 50,
            robots: 8,
            duration_secs: 1200.0,
            partition: Partition { from_secs: 300.0, until_secs: 900.0, split: 4 },
            eval_every_secs: 30.0,
        }
    }
}

/// Agreement within this of the unsplit swarm's counts as recovered.
pub const RECOVERED_WITHIN: f64 = 0.02;

/// Per seed, the run without the partition, then the run with it.
pub fn configs(setup: &Setup, seeds: u64) -> Vec<RunConfig> {
    let mut out = Vec::new();
    for seed in 1..=seeds {
        let mut c = RunConfig {
            duration_secs: setup.duration_secs,
            seed,
            eval_every_secs: setup.eval_every_secs,
            ..RunConfig::default()
        };
        c.world.people = setup.people;
        c.world.robots = setup.robots;
        out.push(c.clone());
        c.radio.partition = Some(setup.partition);
        out.push(c);
    }
    out
}

/// Run the study on `jobs` threads.
pub fn run(setup: &Setup, seeds: u64, jobs: usize, progress: impl Fn(usize) + Sync) -> Vec<RunReport> {
    run_all(&configs(setup, seeds), jobs, progress)
}

/// The mean curves over seeds: (t, agreement, strict CMC@1), of the runs with (`split`) or
/// without the partition.
pub fn mean_curve(reports: &[RunReport], split: bool) -> Vec<(f64, f64, f64)> {
    let runs: Vec<&RunReport> = reports.iter().filter(|r| r.partition.is_some() == split).collect();
    let Some(first) = runs.first() else { return Vec::new() };
    (0..first.curve.len())
        .map(|i| {
            let n = runs.len() as f64;
            let t = first.curve[i].t_secs;
            let at = |f: &dyn Fn(&crate::report::CurvePoint) -> f64| {
                runs.iter().filter_map(|r| r.curve.get(i)).map(f).sum::<f64>() / n
            };
            (t, at(&|p| p.swarm_id_agreement.unwrap_or(0.0)), at(&|p| p.strict_cmc1))
        })
        .collect()
}

/// Seconds after the heal until the split swarm's agreement is within
/// [`RECOVERED_WITHIN`] of the unsplit swarm's (`None`: not by the end of the run).
pub fn recovery_secs(setup: &Setup, intact: &[(f64, f64, f64)], split: &[(f64, f64, f64)]) -> Option<f64> {
    intact
        .iter()
        .zip(split)
        .find(|(a, b)| a.0 >= setup.partition.until_secs && b.1 >= a.1 - RECOVERED_WITHIN)
        .map(|(a, _)| a.0 - setup.partition.until_secs)
}

/// `partition.md` and `fig_partition.svg` into `dir`.
pub fn write(dir: &Path, setup: &Setup, reports: &[RunReport]) -> std::io::Result<String> {
    std::fs::create_dir_all(dir)?;
    let intact = mean_curve(reports, false);
    let split = mean_curve(reports, true);
    let p = setup.partition;
    let seeds = reports.len() / 2;
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# A partition and its healing\n\n{} robots, {} people, {:.0} s; robots 0-{} and {}-{} cannot hear each other \
         from {:.0} s until {:.0} s. Means over {seeds} seed(s); each seed's two runs share world and queries.\n",
        setup.robots,
        setup.people,
        setup.duration_secs,
        p.split - 1,
        p.split,
        setup.robots - 1,
        p.from_secs,
        p.until_secs,
    );
    let _ = writeln!(md, "| t (s) | | swarm-id agreement, unsplit / split | strict CMC@1, unsplit / split |");
    let _ = writeln!(md, "|---|---|---|---|");
    let near = |curve: &[(f64, f64, f64)], t: f64| {
        curve.iter().min_by(|a, b| (a.0 - t).abs().total_cmp(&(b.0 - t).abs())).copied().unwrap_or_default()
    };
    for (t, what) in [(p.from_secs, "split begins"), (p.until_secs, "healed"), (setup.duration_secs, "end")] {
        let (a, b) = (near(&intact, t), near(&split, t));
        let _ = writeln!(md, "| {:.0} | {what} | {:.3} / {:.3} | {:.3} / {:.3} |", a.0, a.1, b.1, a.2, b.2);
    }
    let lowest =
        split.iter().filter(|x| x.0 >= p.from_secs && x.0 <= p.until_secs).map(|x| x.1).fold(f64::INFINITY, f64::min);
    let recovery = recovery_secs(setup, &intact, &split)
        .map_or(format!("not within {RECOVERED_WITHIN} by the end of the run"), |s| format!("{s:.0} s"));
    let _ = writeln!(
        md,
        "\nLowest agreement while split: {lowest:.3}. Agreement back within {RECOVERED_WITHIN} of the unsplit swarm's \
         after the heal: {recovery}."
    );
    let series = vec![
        (
            "swarm-id agreement".to_owned(),
            split.iter().map(|x| (x.0, x.1)).collect::<Vec<_>>(),
            intact.iter().map(|x| (x.0, x.1)).collect::<Vec<_>>(),
        ),
        (
            "strict CMC@1".to_owned(),
            split.iter().map(|x| (x.0, x.2)).collect(),
            intact.iter().map(|x| (x.0, x.2)).collect(),
        ),
    ];
    std::fs::write(
        dir.join("fig_partition.svg"),
        svg::line_pairs(
            &format!("Split {:.0}-{:.0} s (solid) against unsplit (dashed)", p.from_secs, p.until_secs),
            "time (s)",
            "agreement, strict CMC@1",
            &series,
            Some(1.0),
        ),
    )?;
    std::fs::write(dir.join("partition.md"), &md)?;
    Ok(md)
}
