//! `swarm-sim experiment`: the paper's grid of runs (Table I), parallel over cores, written as
//! `runs.csv`, `tables.md` (Tables II-IV with the paper's values beside ours) and SVG figures
//! (Fig. 4 meeting graphs and timelines, Figs. 5-6 accuracy over time, the CMC curve).

use crate::replay::Method;
use crate::svg;
use crate::swarm::{self, RunConfig, RunReport};
use crate::world::Behaviour;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use swarm_reid_core::Strategy;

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
    /// Link capacity 25 kB/s, 250 kB/s, 2.5 MB/s and unlimited, at R_c = 1.5 and 10 m
    /// (Swarm-ReID, random walk, both exchanged).
    Bandwidth,
}

/// The link capacities of the bandwidth grid (bytes/s; `None`: unlimited).
pub const CAPACITIES: [Option<f64>; 4] = [Some(25e3), Some(250e3), Some(2.5e6), None];

const RADII: [f64; 3] = [1.5, 5.0, 10.0];

fn base(people: usize, robots: usize, obstacles: bool, duration: f64, seed: u64) -> RunConfig {
    let mut c = RunConfig { duration_secs: duration, seed, ..RunConfig::default() };
    // The paper's radio has no capacity limit (only the bandwidth grid sets one), and its
    // offers are full precision (Table IV's f16 row is the variant).
    c.radio.link_bytes_per_sec = None;
    c.exchange.quantize_f16 = false;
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
                    for cap in CAPACITIES {
                        let mut c = variant(&b, Method::SwarmReid, Behaviour::RandomWalk, Strategy::Both, r, false);
                        c.radio.link_bytes_per_sec = cap;
                        runs.push(c);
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
                f16.exchange.quantize_f16 = true;
                runs.push(f16);
            }
        }
    }
    runs
}

/// Run every config on `jobs` threads; reports come back in grid order.
pub fn run_all(cfgs: &[RunConfig], jobs: usize, progress: impl Fn(usize) + Sync) -> Vec<RunReport> {
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<RunReport>>> = Mutex::new(vec![None; cfgs.len()]);
    std::thread::scope(|s| {
        for _ in 0..jobs.max(1) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(cfg) = cfgs.get(i) else { break };
                    let r = swarm::run(cfg, |_| {});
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

fn comm_name(r: &RunReport) -> String {
    match r.comm {
        Strategy::None => "none".into(),
        Strategy::Galleries => "galleries".into(),
        Strategy::Unknowns => "unknowns".into(),
        Strategy::Both => "both".into(),
    }
}

/// One CSV row per run (timing is in `timing.csv`, so rows are deterministic).
pub fn csv(reports: &[RunReport]) -> String {
    let mut s = String::from(
        "method,people,robots,obstacles,behaviour,comm,radius,optimize,f16,seed,loss,cmc1,cmc5,cmc10,map,strict_cmc1,\
         strict_map,skipped_fraction,classes,identities,purity,fragmentation,queries,observations,meetings,meetings_per_sec,\
         mean_meeting_secs,offers,bytes_total,bytes_per_meeting,swarm_id_agreement,capacity,complete_fraction,bytes_dropped\n",
    );
    for r in reports {
        let radius =
            if r.comm == Strategy::None { String::new() } else { r.radius.map_or("inf".into(), |v| v.to_string()) };
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.3},{:.3},{:.6},{:.6},{},{},{},{:.6},{:.3},{},{},{:.1},{},{},{},{}",
            r.method,
            r.people,
            r.robots,
            r.obstacles,
            r.behaviour,
            comm_name(r),
            radius,
            r.optimize,
            r.f16,
            r.seed,
            r.loss,
            r.cmc1,
            r.cmc5,
            r.cmc10,
            r.map,
            r.strict_cmc1,
            r.strict_map,
            r.skipped_fraction,
            r.classes,
            r.identities,
            r.purity,
            r.fragmentation,
            r.queries,
            r.observations,
            r.meetings,
            r.meetings_per_sec,
            r.mean_meeting_secs,
            r.offers,
            r.bytes_total,
            r.bytes_per_meeting,
            r.swarm_id_agreement.map_or(String::new(), |a| format!("{a:.6}")),
            r.capacity.map_or("unlimited".into(), |c| c.to_string()),
            r.complete_fraction.map_or(String::new(), |f| format!("{f:.6}")),
            r.bytes_dropped,
        );
    }
    s
}

#[derive(Default)]
struct Mean {
    n: f64,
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
    fn add(&mut self, r: &RunReport) {
        self.n += 1.0;
        self.cmc1 += r.cmc1;
        self.map += r.map;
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
    fn get(&self, v: f64) -> f64 {
        if self.n > 0.0 { v / self.n } else { f64::NAN }
    }
    /// `CMC@1 / mAP (strict CMC@1 / strict mAP)`.
    fn pair(&self) -> String {
        if self.n == 0.0 {
            "- / -".into()
        } else {
            format!(
                "{:.3} / {:.3} ({:.3} / {:.3})",
                self.get(self.cmc1),
                self.get(self.map),
                self.get(self.strict_cmc1),
                self.get(self.strict_map)
            )
        }
    }
}

/// The comm column a run belongs to in Tables II and III.
fn column(r: &RunReport) -> Option<usize> {
    match (r.comm, r.radius) {
        (Strategy::None, _) => Some(0),
        (Strategy::Both, Some(x)) => RADII.iter().position(|&v| (v - x).abs() < 1e-9).map(|i| i + 1),
        _ => None,
    }
}

/// Tables II, III and IV, ours beside the paper's.
pub fn tables(reports: &[RunReport]) -> String {
    let mut s = String::new();
    let n_seeds = reports.iter().map(|r| r.seed).collect::<std::collections::BTreeSet<_>>().len();
    let _ = writeln!(
        s,
        "# Results\n\n{} runs, {} seed(s); every cell of ours is CMC@1 / mAP (strict CMC@1 / strict mAP: queries whose person \
         has no class in that robot's gallery count as misses), the mean over runs (and over the robots of each run). \
         Paper values from Tables II-IV of the Swarm-ReID paper.\n",
        reports.len(),
        n_seeds
    );
    // Table II: method x comm, random walk, no optimisation.
    let mut t2: BTreeMap<(&str, usize), Mean> = BTreeMap::new();
    let mut t3: BTreeMap<(&str, usize), Mean> = BTreeMap::new();
    let mut t4: BTreeMap<&str, Mean> = BTreeMap::new();
    let mut meet: BTreeMap<&str, Mean> = BTreeMap::new();
    let mut loss: BTreeMap<(&str, u64), Mean> = BTreeMap::new();
    // Capacity-limited runs are the bandwidth grid's alone.
    let mut bandwidth: BTreeMap<(u64, u64), Mean> = BTreeMap::new();
    for r in reports.iter().filter(|r| r.capacity.is_some()) {
        let cap = r.capacity.map_or(u64::MAX, |c| c as u64);
        bandwidth.entry((cap, r.radius.map_or(0, |x| (x * 10.0) as u64))).or_default().add(r);
    }
    let reports: Vec<&RunReport> = reports.iter().filter(|r| r.capacity.is_none()).collect();
    let reports = &reports[..];
    for r in reports.iter().filter(|r| r.loss > 0.0 || r.f16) {
        if r.f16 {
            t4.entry("Comm Both, f16 offers").or_default().add(r);
        }
        if r.loss > 0.0 {
            loss.entry((r.method.as_str(), (r.loss * 100.0).round() as u64)).or_default().add(r);
        }
    }
    for r in reports.iter().filter(|r| r.loss == 0.0 && !r.f16) {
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
            bandwidth.entry((u64::MAX, r.radius.map_or(0, |x| (x * 10.0) as u64))).or_default().add(r);
        }
        let _ = write!(
            s,
            "\n## Link capacity (Swarm-ReID, random walk, comm both)\n\nEach cell: CMC@1 / mAP (strict CMC@1 / strict mAP), \
             bytes per meeting, share of offers that arrived complete.\n\n| capacity | R_c = 1.5 m | R_c = 10 m |\n|---|---|---|\n"
        );
        let caps: std::collections::BTreeSet<u64> = bandwidth.keys().map(|k| k.0).collect();
        for cap in caps {
            let cell = |r: u64| {
                bandwidth.get(&(cap, r)).map_or("-".into(), |m| {
                    let complete =
                        if m.complete_n > 0.0 { format!("{:.2}", m.complete / m.complete_n) } else { "-".into() };
                    format!("{}, {:.0} B, {complete}", m.pair(), m.get(m.bytes_meeting))
                })
            };
            let name = if cap == u64::MAX { "unlimited".into() } else { format!("{} kB/s", cap / 1000) };
            let _ = writeln!(s, "| {name} | {} | {} |", cell(15), cell(100));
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
    s
}

/// Strict CMC@1 against link capacity (the bandwidth grid), one line per radius; unlimited is
/// drawn at 10^8 B/s.
fn capacity_figure(dir: &Path, reports: &[RunReport]) -> std::io::Result<()> {
    if !reports.iter().any(|r| r.capacity.is_some()) {
        return Ok(());
    }
    let mut series = Vec::new();
    for radius in [1.5, 10.0] {
        let mut by_cap: BTreeMap<u64, Mean> = BTreeMap::new();
        for r in reports.iter().filter(|r| {
            r.method == "swarm-reid"
                && r.comm == Strategy::Both
                && r.behaviour == "random-walk"
                && !r.optimize
                && !r.f16
                && r.loss == 0.0
                && r.radius == Some(radius)
        }) {
            by_cap.entry(r.capacity.map_or(100_000_000, |c| c as u64)).or_default().add(r);
        }
        let pts = by_cap.iter().map(|(&c, m)| ((c as f64).log10(), m.get(m.strict_cmc1))).collect();
        series.push((format!("R_c = {radius} m"), pts));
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
    figures(dir, reports)
}

fn figures(dir: &Path, reports: &[RunReport]) -> std::io::Result<()> {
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
    for (file, title, metric) in [
        ("fig5_cmc1_over_time.svg", "Fig. 5: CMC@1 over time", 0),
        ("fig6_map_over_time.svg", "Fig. 6: mAP over time", 1),
    ] {
        let series: Vec<(String, Vec<(f64, f64)>)> = curves
            .iter()
            .filter_map(|(name, r)| {
                r.map(|r| {
                    let pts = r.curve.iter().map(|p| (p.t_secs, if metric == 0 { p.cmc1 } else { p.map })).collect();
                    ((*name).to_owned(), pts)
                })
            })
            .collect();
        let y = if metric == 0 { "CMC@1" } else { "mAP" };
        std::fs::write(
            dir.join(file),
            svg::lines(
                &format!("{title} ({} people, {} robots)", top.people, top.robots),
                "time (s)",
                y,
                &series,
                Some(1.0),
            ),
        )?;
    }
    let series: Vec<(String, Vec<(f64, f64)>)> = curves
        .iter()
        .filter_map(|(name, r)| {
            r.map(|r| ((*name).to_owned(), r.cmc.iter().enumerate().map(|(k, &v)| ((k + 1) as f64, v)).collect()))
        })
        .collect();
    std::fs::write(dir.join("cmc_curve.svg"), svg::lines("CMC curve", "rank k", "CMC@k", &series, Some(1.0)))?;
    Ok(())
}

/// Slice `index` (1-based) of `of` of a grid: runs `index - 1`, `index - 1 + of`, ... (a stride,
/// so that every slice gets a share of each scenario's long and short runs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    pub index: usize,
    pub of: usize,
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Shard, String> {
        let (i, n) = s.split_once('/').ok_or_else(|| format!("{s:?}: expected I/N, e.g. 2/8"))?;
        let parse = |v: &str| v.trim().parse::<usize>().map_err(|_| format!("{s:?}: {v:?} is not a number"));
        let (index, of) = (parse(i)?, parse(n)?);
        if of == 0 || index == 0 || index > of {
            return Err(format!("{s:?}: need 1 <= I <= N"));
        }
        Ok(Shard { index, of })
    }
}

impl Shard {
    /// The grid positions of this slice.
    pub fn positions(self, total: usize) -> Vec<usize> {
        (self.index - 1..total).step_by(self.of).collect()
    }
}

/// One run of a slice, with what `runs.csv`, the tables and the figures need.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ShardRun {
    pub position: usize,
    pub report: RunReport,
    pub meetings: Vec<swarm::MeetingRecord>,
}

/// The file one slice writes: `shard-I-of-N.json`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ShardFile {
    pub grid: Grid,
    pub seeds: u64,
    pub duration_secs: Option<f64>,
    pub shard: Shard,
    pub total: usize,
    pub runs: Vec<ShardRun>,
}

impl ShardFile {
    pub fn name(shard: Shard) -> String {
        format!("shard-{}-of-{}.json", shard.index, shard.of)
    }
}

/// A grid, with every run's duration overridden when `duration_secs` is given.
pub fn grid_with(kind: Grid, seeds: u64, duration_secs: Option<f64>) -> Vec<RunConfig> {
    let mut g = grid(kind, seeds);
    if let Some(d) = duration_secs {
        g.iter_mut().for_each(|c| c.duration_secs = d);
    }
    g
}

/// Run one slice of a grid.
pub fn run_shard(
    grid: Grid,
    seeds: u64,
    duration_secs: Option<f64>,
    shard: Shard,
    jobs: usize,
    progress: impl Fn(usize) + Sync,
) -> ShardFile {
    let all = grid_with(grid, seeds, duration_secs);
    let positions = shard.positions(all.len());
    let cfgs: Vec<RunConfig> = positions.iter().map(|&p| all[p].clone()).collect();
    let reports = run_all(&cfgs, jobs, progress);
    let runs = positions
        .into_iter()
        .zip(reports)
        .map(|(position, mut report)| {
            let meetings = std::mem::take(&mut report.meeting_log);
            ShardRun { position, report, meetings }
        })
        .collect();
    ShardFile { grid, seeds, duration_secs, shard, total: all.len(), runs }
}

/// Why slices do not join into one grid.
#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    #[error("{0}: {1}")]
    Read(std::path::PathBuf, String),
    #[error("no shard-*-of-*.json files in the folders given")]
    Empty,
    #[error("{0}: a slice of another grid ({1})")]
    Mismatch(std::path::PathBuf, String),
    #[error("slice {0} of {1} appears twice")]
    Duplicate(usize, usize),
    #[error("slices missing: {0:?} of {1}")]
    Missing(Vec<usize>, usize),
}

/// Read every `shard-*-of-*.json` in `dirs` and join them, in grid order, into the reports of
/// the whole grid (meeting logs restored), checking that they are the slices of one grid, each
/// once, none missing.
pub fn merge(dirs: &[std::path::PathBuf]) -> Result<Vec<RunReport>, MergeError> {
    let mut files: Vec<(std::path::PathBuf, ShardFile)> = Vec::new();
    for dir in dirs {
        let entries = std::fs::read_dir(dir).map_err(|e| MergeError::Read(dir.clone(), e.to_string()))?;
        let mut names: Vec<std::path::PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("shard-") && n.ends_with(".json"))
            })
            .collect();
        names.sort();
        for path in names {
            let text = std::fs::read_to_string(&path).map_err(|e| MergeError::Read(path.clone(), e.to_string()))?;
            let f: ShardFile =
                serde_json::from_str(&text).map_err(|e| MergeError::Read(path.clone(), e.to_string()))?;
            files.push((path, f));
        }
    }
    let Some((_, first)) = files.first() else { return Err(MergeError::Empty) };
    let key = |f: &ShardFile| (f.grid, f.seeds, f.duration_secs.map(f64::to_bits), f.shard.of, f.total);
    let want = key(first);
    let (of, total) = (first.shard.of, first.total);
    let mut seen = std::collections::BTreeSet::new();
    let mut runs: Vec<Option<RunReport>> = vec![None; total];
    for (path, f) in files {
        if key(&f) != want {
            let what = format!(
                "{:?}, {} seeds, duration {:?}, {} slices, {} runs",
                f.grid, f.seeds, f.duration_secs, f.shard.of, f.total
            );
            return Err(MergeError::Mismatch(path, what));
        }
        if !seen.insert(f.shard.index) {
            return Err(MergeError::Duplicate(f.shard.index, of));
        }
        if f.runs.iter().map(|r| r.position).ne(f.shard.positions(total)) {
            return Err(MergeError::Mismatch(path, "its runs are not its slice's".into()));
        }
        for r in f.runs {
            let mut report = r.report;
            report.meeting_log = r.meetings;
            runs[r.position] = Some(report);
        }
    }
    let missing: Vec<usize> = (1..=of).filter(|i| !seen.contains(i)).collect();
    if !missing.is_empty() {
        return Err(MergeError::Missing(missing, of));
    }
    Ok(runs.into_iter().flatten().collect())
}
