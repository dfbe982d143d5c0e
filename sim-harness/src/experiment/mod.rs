//! `swarm-sim experiment`: the grids of runs (the paper's Table I, loss, bandwidth), run in
//! parallel over cores and written as `runs.csv` ([`csv`]), `tables.md` ([`tables`], with the
//! paired comparisons of [`paired`]) and SVG figures ([`figures`]); [`shards`] splits a grid over
//! processes or machines and joins it again.

mod csv;
mod figures;
mod paired;
mod shards;
mod tables;
mod worlds;

pub use csv::csv;
pub use shards::{MergeError, Shard, ShardFile, ShardRun, merge, run_shard};
pub use tables::tables;

use crate::replay::Method;
use crate::report::RunReport;
use crate::run_config::RunConfig;
use crate::score::QueryPlan;
use crate::world::Behaviour;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use swarm_reid_core::{Precision, Strategy};

/// Which grid to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Grid {
    /// Table I: 25/50 people x 4/8 robots x obstacles or not, 20-minute runs.
    Paper,
    /// One scenario (25 people, 4 robots, no obstacles), one seed: the same tables in about a
    /// minute on 2 cores.
    Quick,
    /// Packet loss 0 / 10 / 30 / 50% at R_c = 10 m.
    Loss,
    /// Link capacity 25 kB/s, 250 kB/s, 2.5 MB/s and unlimited, at R_c = 1.5 and 10 m, with
    /// f32, 8-bit and 4-bit offers (Swarm-ReID, random walk, both exchanged).
    Bandwidth,
}

/// The link capacities of the bandwidth grid (bytes/s; `None`: unlimited).
pub const CAPACITIES: [Option<f64>; 4] = [Some(25e3), Some(250e3), Some(2.5e6), None];

/// The offer precisions of the bandwidth grid: the paper's, the default and the smallest.
pub const BANDWIDTH_PRECISIONS: [Precision; 3] = [Precision::F32, Precision::I8, Precision::Q4];

pub(crate) const RADII: [f64; 3] = [1.5, 5.0, 10.0];

fn base(people: usize, robots: usize, obstacles: bool, duration: f64, seed: u64) -> RunConfig {
    let mut c = RunConfig { duration_secs: duration, seed, ..RunConfig::default() };
    // The paper's radio has no capacity limit (only the bandwidth grid sets one), and its
    // offers are full precision (Table IV's f16 row is the variant).
    c.radio.link_bytes_per_sec = None;
    c.exchange.precision = Precision::F32;
    c.world.people = people;
    c.world.robots = robots;
    c.world.obstacles = obstacles;
    c
}

fn variant(
    b: &RunConfig,
    method: Method,
    behaviour: Behaviour,
    strategy: Strategy,
    radius: f64,
    optimize: bool,
) -> RunConfig {
    let mut c = b.clone();
    c.method = method;
    c.world.behaviour = behaviour;
    c.strategy = strategy;
    c.radio.radius_m = Some(radius);
    c.gallery.optimize = optimize;
    c
}

/// The runs of a grid, in a fixed order.
pub fn grid(kind: Grid, seeds: u64) -> Vec<RunConfig> {
    let scenarios: Vec<(usize, usize, bool, f64)> = match kind {
        Grid::Paper => {
            let mut v = Vec::new();
            for people in [25, 50] {
                for robots in [4, 8] {
                    for obstacles in [false, true] {
                        v.push((people, robots, obstacles, 1200.0));
                    }
                }
            }
            v
        }
        Grid::Quick | Grid::Loss | Grid::Bandwidth => vec![(25, 4, false, 1200.0)],
    };
    let mut runs = Vec::new();
    for seed in 1..=seeds {
        for &(people, robots, obstacles, duration) in &scenarios {
            let b = base(people, robots, obstacles, duration, seed);
            if kind == Grid::Loss {
                for loss in [0.0, 0.1, 0.3, 0.5] {
                    for method in [Method::SwarmReid, Method::Baseline] {
                        let mut c = variant(&b, method, Behaviour::RandomWalk, Strategy::Both, 10.0, false);
                        c.radio.packet_loss = loss;
                        runs.push(c);
                    }
                }
                continue;
            }
            if kind == Grid::Bandwidth {
                for r in [1.5, 10.0] {
                    for precision in BANDWIDTH_PRECISIONS {
                        for cap in CAPACITIES {
                            let mut c = variant(&b, Method::SwarmReid, Behaviour::RandomWalk, Strategy::Both, r, false);
                            c.radio.link_bytes_per_sec = cap;
                            c.exchange.precision = precision;
                            runs.push(c);
                        }
                    }
                }
                continue;
            }
            // No communication: radius only matters for counting meetings (10 m).
            for method in [Method::Baseline, Method::SwarmReid] {
                runs.push(variant(&b, method, Behaviour::RandomWalk, Strategy::None, 10.0, false));
                for r in RADII {
                    runs.push(variant(&b, method, Behaviour::RandomWalk, Strategy::Both, r, false));
                }
            }
            for behaviour in [Behaviour::NaiveAr, Behaviour::ClosestAr] {
                runs.push(variant(&b, Method::SwarmReid, behaviour, Strategy::None, 10.0, false));
                for r in RADII {
                    runs.push(variant(&b, Method::SwarmReid, behaviour, Strategy::Both, r, false));
                }
            }
            for r in RADII {
                runs.push(variant(&b, Method::SwarmReid, Behaviour::RandomWalk, Strategy::Galleries, r, false));
                runs.push(variant(&b, Method::SwarmReid, Behaviour::RandomWalk, Strategy::Unknowns, r, false));
                runs.push(variant(&b, Method::SwarmReid, Behaviour::RandomWalk, Strategy::Both, r, true));
                let mut f16 = variant(&b, Method::SwarmReid, Behaviour::RandomWalk, Strategy::Both, r, false);
                f16.exchange.precision = Precision::F16;
                runs.push(f16);
            }
        }
    }
    runs
}

/// `f` over `items` on `jobs` threads; results in item order. `progress` gets the count done.
fn par_map<T: Sync, R: Send>(
    items: &[T],
    jobs: usize,
    f: impl Fn(&T) -> R + Sync,
    progress: impl Fn(usize) + Sync,
) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..jobs.max(1) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(item) = items.get(i) else { break };
                    let r = f(item);
                    if let Ok(mut v) = results.lock() {
                        v[i] = Some(r);
                    }
                    progress(done.fetch_add(1, Ordering::Relaxed) + 1);
                }
            });
        }
    });
    results.into_inner().unwrap_or_default().into_iter().flatten().collect()
}

/// The world of a run, as far as its queries go: runs with the same key see the same
/// detections, so one count of them serves all.
fn world_key(cfg: &RunConfig) -> String {
    format!("{}|{}|{}", serde_json::to_string(&cfg.world).unwrap_or_default(), cfg.seed, cfg.duration_secs.to_bits())
}

/// Run every config on `jobs` threads; reports come back in grid order. Each distinct world is
/// counted once for the query plans ([`QueryPlan`]), then every run goes, the runs of one world
/// on one recording of it ([`worlds`]).
pub fn run_all(cfgs: &[RunConfig], jobs: usize, progress: impl Fn(usize) + Sync) -> Vec<RunReport> {
    let mut worlds: BTreeMap<String, usize> = BTreeMap::new();
    let mut firsts: Vec<&RunConfig> = Vec::new();
    for c in cfgs {
        worlds.entry(world_key(c)).or_insert_with(|| {
            firsts.push(c);
            firsts.len() - 1
        });
    }
    let counts = par_map(&firsts, jobs, |c| QueryPlan::of(c).true_detections, |_| {});
    let plans: Vec<QueryPlan> = cfgs.iter().map(|c| QueryPlan::from_count(c, counts[worlds[&world_key(c)]])).collect();
    worlds::run_all(cfgs, &plans, jobs, progress)
}

/// A grid, with every run's duration overridden when `duration_secs` is given.
pub fn grid_with(kind: Grid, seeds: u64, duration_secs: Option<f64>) -> Vec<RunConfig> {
    let mut g = grid(kind, seeds);
    if let Some(d) = duration_secs {
        g.iter_mut().for_each(|c| c.duration_secs = d);
    }
    // Only the runs Figs. 5-6 draw are scored over time: nothing reads another run's curve,
    // and its scorings were a fifth of a grid's time. The others are scored once, at the end.
    let drawn = figures::curve_runs(&g);
    for (c, drawn) in g.iter_mut().zip(drawn) {
        if !drawn {
            c.eval_every_secs = c.duration_secs;
        }
    }
    g
}

/// Write runs.csv, timing.csv, tables.md and the figures.
pub fn write_outputs(dir: &Path, reports: &[RunReport]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("runs.csv"), csv(reports))?;
    let mut timing = String::from("run,wall_secs\n");
    for (i, r) in reports.iter().enumerate() {
        let _ = writeln!(timing, "{i},{:.3}", r.wall_secs);
    }
    std::fs::write(dir.join("timing.csv"), timing)?;
    std::fs::write(dir.join("tables.md"), tables(reports))?;
    figures::write(dir, reports)
}
