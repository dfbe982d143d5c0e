//! Command-line interface of `swarm-sim`.

use crate::replay::{self, Method, ReplayConfig};
use crate::run_config::RunConfig;
use crate::stream;
use crate::swarm;
use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use std::io::Write;
use std::path::PathBuf;
use swarm_reid_core::{Precision, Strategy};

#[derive(Debug, Parser)]
#[command(name = "swarm-sim", version, about = "Swarm-ReID simulator and experiment harness")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

impl Cli {
    /// The allocator's arenas for this command ([`crate::malloc`]): one per job for the
    /// commands that run simulations side by side, one otherwise.
    pub fn arenas(&self) -> usize {
        let jobs = |j: Option<usize>| j.unwrap_or_else(default_jobs);
        match &self.command {
            Command::Experiment(a) if a.action.is_none() => jobs(a.jobs),
            Command::Partition(a) => jobs(a.jobs),
            _ => 1,
        }
    }
}

/// Parallel runs when `--jobs` is not given: the machine's cores.
fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run one gallery over a recorded feature stream (or a synthetic one) and score it.
    Replay(ReplayArgs),
    /// Run one swarm experiment in the simulated world and score every robot's gallery.
    Run(RunArgs),
    /// Run a grid of experiments (Table I) and write runs.csv, tables.md and the figures.
    Experiment(ExperimentArgs),
    /// Print (and plot) the similarity statistics of the world's appearance model.
    Calibrate(CalibrateArgs),
    /// Replay a stream with our gallery and compare its decisions, row by row, with a
    /// reference implementation's decision trace.
    Oracle(OracleArgs),
    /// Split the swarm in two by the radio for a while, then heal it: swarm-id agreement and
    /// strict CMC@1 over time against the unsplit swarm (partition.md, fig_partition.svg).
    Partition(PartitionArgs),
}

#[derive(Debug, Args)]
pub struct PartitionArgs {
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Parallel runs (default: the cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Args)]
pub struct OracleArgs {
    /// Folder of .npy files the reference trace was made on.
    #[arg(long)]
    pub stream: PathBuf,
    /// The reference's decision trace (reference_trace.json).
    #[arg(long)]
    pub reference: PathBuf,
    /// TOML file: rate_hz, [gallery] (its profile is overridden by --profile).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The gallery profile to compare.
    #[arg(long, value_enum, default_value_t = ProfileArg::Reference)]
    pub profile: ProfileArg,
    /// Also write our trace here.
    #[arg(long)]
    pub ours: Option<PathBuf>,
    /// Print the comparison as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// `--profile` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ProfileArg {
    Default,
    Reference,
}

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// TOML file of a run config; its [world] section is used.
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long, default_value_t = 600.0)]
    pub duration: f64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// At most this many detections are compared pairwise.
    #[arg(long, default_value_t = 3000)]
    pub samples: usize,
    /// Write calibration.svg (the two distributions) here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    pub action: Option<ExperimentAction>,
    #[arg(long, value_enum, default_value_t = crate::experiment::Grid::Quick)]
    pub grid: crate::experiment::Grid,
    /// Seeds per grid cell (1..=K).
    #[arg(long, default_value_t = 1)]
    pub seeds: u64,
    /// Runs in parallel (default: the number of cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Override every run's simulated duration (seconds), e.g. for a smoke test of the grid.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Run only slice I of N of the grid (1-based) and write shard-I-of-N.json into --out;
    /// `experiment merge` joins the slices.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<crate::experiment::Shard>,
    /// Output folder.
    #[arg(long, required = true)]
    pub out: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
pub enum ExperimentAction {
    /// Join the slices written by `--shard` runs into runs.csv, tables and figures, exactly
    /// as one unsharded run writes them.
    Merge(MergeArgs),
}

#[derive(Debug, Args)]
pub struct MergeArgs {
    /// Folders holding shard-*-of-*.json files.
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
}

/// `--topology auto` starts a router beyond this many robots: at 8 robots the mesh and the
/// router run alike, at 16 the router is 1.2x faster, at 32 2x (README, "Scale").
pub const ROUTER_ABOVE_ROBOTS: usize = 8;

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Run the robots in this process (the fast mode for sweeps) instead of as daemons.
    #[arg(long)]
    pub inprocess: bool,
    /// --inprocess: threads for the run (default: the machine's cores): the world steps ahead
    /// of the robots on one, the galleries are ranked side by side. The report is the same for
    /// any number.
    #[arg(long, requires = "inprocess")]
    pub threads: Option<usize>,
    /// The daemon program (default: swarm-reid-daemon next to this program).
    #[arg(long, conflicts_with = "inprocess")]
    pub daemon: Option<PathBuf>,
    /// Folder for the daemons' configs, logs and snapshots (default: a fresh temporary one).
    #[arg(long, conflicts_with = "inprocess")]
    pub run_dir: Option<PathBuf>,
    /// Pace the simulated clock to the wall clock (for demos).
    #[arg(long, conflicts_with = "inprocess")]
    pub realtime: bool,
    /// The asynchronous swarm: no lockstep. The world publishes each robot's observations and
    /// pose when their time comes on a clock --time-scale times the wall clock, and waits for
    /// no one; the daemons run free on a clock of the same rate.
    #[arg(long = "async", conflicts_with_all = ["inprocess", "realtime"])]
    pub asynchronous: bool,
    /// How the daemons and the world connect: `mesh` (every pair linked directly, the harness
    /// dialling), `router` (zenoh clients of a `swarm-reid-daemon router` that the harness
    /// starts), or `auto`: the mesh up to 8 robots, the router beyond (README, "Scale").
    #[arg(long, default_value = "auto", value_parser = ["auto", "mesh", "router"], conflicts_with_all = ["inprocess", "attach"])]
    pub topology: String,
    /// --async: simulated seconds per wall second (K).
    #[arg(long, default_value_t = 1.0, requires = "asynchronous")]
    pub time_scale: f64,
    /// zenoh's own JSON5 config for the world and every daemon (TLS, user/password, access
    /// control; see deploy/zenoh/).
    #[arg(long, conflicts_with = "inprocess")]
    pub zenoh_config: Option<PathBuf>,
    /// Drive daemons that already run (compose, Kubernetes) instead of spawning them: the
    /// world connects to this zenoh endpoint (repeatable), e.g. tcp/router:7447.
    #[arg(long, conflicts_with_all = ["inprocess", "daemon"])]
    pub attach: Vec<String>,
    /// Link protocol of every endpoint (tcp, tls, quic), on 127.0.0.1. For encrypted links use
    /// quic: zenoh 1.10.2's tls link is unsound (eclipse-zenoh/zenoh#2557) and crashes daemons.
    #[arg(long, default_value = "tcp", value_parser = ["tcp", "tls", "quic"], conflicts_with = "inprocess")]
    pub scheme: String,
    /// A daemon that does not acknowledge a step within this many seconds is dead.
    #[arg(long, default_value_t = 10.0, conflicts_with = "inprocess")]
    pub ack_timeout: f64,
    /// TOML file with any RunConfig field ([world], [radio], [gallery], ...); flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub people: Option<usize>,
    #[arg(long)]
    pub robots: Option<usize>,
    /// Communication radius R_c in metres, or "none" for no limit.
    #[arg(long, allow_hyphen_values = true)]
    pub radius: Option<String>,
    /// Place obstacles in the arena.
    #[arg(long)]
    pub obstacles: bool,
    #[arg(long, value_enum)]
    pub behaviour: Option<crate::world::Behaviour>,
    #[arg(long, value_enum)]
    pub comm: Option<CommArg>,
    /// Gallery optimisation on or off.
    #[arg(long)]
    pub optimize: Option<bool>,
    #[arg(long)]
    pub method: Option<Method>,
    /// Simulated seconds.
    #[arg(long, allow_negative_numbers = true)]
    pub duration: Option<f64>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Packet loss probability of every message.
    #[arg(long)]
    pub loss: Option<f64>,
    /// Link capacity for offers in bytes/s per direction, or "unlimited".
    #[arg(long)]
    pub capacity: Option<String>,
    /// How offered vectors are encoded: f32, f16, i8 or q4 (the default: [exchange] precision).
    #[arg(long, value_parser = parse_precision)]
    pub precision: Option<Precision>,
    #[arg(long)]
    pub json: bool,
}

/// `--comm` values (paper Table IV's strategies).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum CommArg {
    None,
    Galleries,
    Unknowns,
    Both,
}

#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// Folder of .npy files (gallery_features, gallery_ids, query_features, query_ids, ...).
    #[arg(long, required_unless_present = "demo", conflicts_with = "demo")]
    pub stream: Option<PathBuf>,
    /// Generate a seeded synthetic stream in memory instead (no files needed).
    #[arg(long)]
    pub demo: bool,
    /// Seed of the --demo stream.
    #[arg(long, default_value_t = 7, requires = "demo")]
    pub seed: u64,
    /// Rows of the --demo stream (queries included).
    #[arg(long, default_value_t = 20_000, requires = "demo")]
    pub samples: usize,
    #[arg(long, default_value_t = Method::SwarmReid)]
    pub method: Method,
    /// TOML file: rate_hz, max_rank, [gallery], [baseline].
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Also write the final gallery to this folder (final_features/classes/index.npy).
    #[arg(long)]
    pub dump: Option<PathBuf>,
    /// Same-camera matches of the query's identity: removed (torchreid) or kept (the
    /// reference's protocol). Applies when the stream has gallery and query cameras.
    #[arg(long, value_enum, default_value_t = replay::SameCamera::Remove)]
    pub same_camera: replay::SameCamera,
    /// Write the gallery's decision for every row to this JSON file (the reference trace's
    /// schema; `swarm-sim oracle` compares two). Swarm-ReID only.
    #[arg(long)]
    pub trace: Option<PathBuf>,
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Replay(args) => replay_cmd(args),
        Command::Run(args) => run_cmd(args),
        Command::Experiment(args) => experiment_cmd(args),
        Command::Calibrate(args) => calibrate_cmd(args),
        Command::Partition(args) => partition_cmd(args),
        Command::Oracle(args) => oracle_cmd(args),
    }
}

fn partition_cmd(args: PartitionArgs) -> anyhow::Result<()> {
    anyhow::ensure!((1..=100).contains(&args.seeds), "--seeds must be 1..=100");
    let jobs = args.jobs.unwrap_or_else(default_jobs);
    let setup = crate::partition::Setup::default();
    let total = 2 * args.seeds;
    let reports = crate::partition::run(&setup, args.seeds, jobs, |done| eprint!("\r{done} of {total} runs"));
    eprintln!();
    let md = crate::partition::write(&args.out, &setup, &reports)?;
    print!("{md}");
    Ok(())
}

fn calibrate_cmd(args: CalibrateArgs) -> anyhow::Result<()> {
    let cfg = match &args.config {
        Some(path) => RunConfig::load(path)?,
        None => RunConfig::default(),
    };
    cfg.validate()?;
    let c = crate::calibrate::calibrate(&cfg.world, args.seed, args.duration, args.samples);
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir)?;
        let series = vec![
            ("same person".to_owned(), c.histogram.iter().map(|h| (h.0, h.1)).collect()),
            ("different people".to_owned(), c.histogram.iter().map(|h| (h.0, h.2)).collect()),
        ];
        let svg =
            crate::svg::lines("Cosine similarity of detections", "cosine similarity", "share of pairs", &series, None);
        std::fs::write(dir.join("calibration.svg"), svg)?;
    }
    let mut stdout = std::io::stdout().lock();
    if args.json {
        serde_json::to_writer(&mut stdout, &c)?;
        writeln!(stdout)?;
        return Ok(());
    }
    let p = |v: &[f64; 5]| v.iter().map(|x| format!("{x:.3}")).collect::<Vec<_>>().join("  ");
    writeln!(stdout, "samples             {} detections of {} people", c.samples, c.identities)?;
    writeln!(stdout, "cosine percentiles  5%     25%    50%    75%    95%")?;
    writeln!(stdout, "  same person       {}", p(&c.same_person))?;
    writeln!(stdout, "  different people  {}", p(&c.different_people))?;
    writeln!(stdout, "nearest neighbour is the same person: {:.3}", c.nn_same_identity)?;
    writeln!(stdout, "a same-person neighbour within distance 0.1: {:.3}", c.neighbour_within_0_1)?;
    writeln!(stdout, "histogram (cosine: same | different)")?;
    for (start, s, d) in &c.histogram {
        let bar = |v: f64| "#".repeat((v * 100.0).round() as usize);
        writeln!(stdout, "  {start:>5.2}  {:<30} | {}", bar(*s), bar(*d))?;
    }
    Ok(())
}

fn experiment_cmd(args: ExperimentArgs) -> anyhow::Result<()> {
    if let Some(ExperimentAction::Merge(m)) = &args.action {
        let reports = crate::experiment::merge(&m.dirs)?;
        crate::experiment::write_outputs(&m.out, &reports)
            .with_context(|| format!("{}: cannot write the results", m.out.display()))?;
        println!("{} runs merged; results in {}", reports.len(), m.out.display());
        return Ok(());
    }
    let out = args.out.clone().context("--out is required")?;
    if args.seeds == 0 {
        anyhow::bail!("--seeds must be at least 1");
    }
    let cfgs = crate::experiment::grid_with(args.grid, args.seeds, args.duration);
    for c in &cfgs {
        c.validate()?;
    }
    let jobs = args.jobs.unwrap_or_else(default_jobs);
    let bar = indicatif::ProgressBar::new(cfgs.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} experiment [{bar:40}] {pos}/{len} runs ({elapsed}, eta {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    if let Some(shard) = args.shard {
        bar.set_length(shard.positions(cfgs.len()).len() as u64);
        let file = crate::experiment::run_shard(args.grid, args.seeds, args.duration, shard, jobs, |done| {
            bar.set_position(done as u64)
        });
        bar.finish_and_clear();
        std::fs::create_dir_all(&out).with_context(|| format!("{}", out.display()))?;
        let path = out.join(crate::experiment::ShardFile::name(shard));
        let text = serde_json::to_string(&file)?;
        // Written whole then renamed: a killed slice leaves no half file for `merge` to read.
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, text).with_context(|| format!("{}", tmp.display()))?;
        std::fs::rename(&tmp, &path).with_context(|| format!("{}", path.display()))?;
        println!(
            "{} of {} runs (slice {}/{}); written to {}",
            file.runs.len(),
            file.total,
            shard.index,
            shard.of,
            path.display()
        );
        return Ok(());
    }
    let reports = crate::experiment::run_all(&cfgs, jobs, |done| bar.set_position(done as u64));
    bar.finish_and_clear();
    crate::experiment::write_outputs(&out, &reports)
        .with_context(|| format!("{}: cannot write the results", out.display()))?;
    println!("{} runs; results in {}", reports.len(), out.display());
    Ok(())
}

/// Apply the flags to a config (file values first, flags override).
pub fn run_config(args: &RunArgs) -> anyhow::Result<RunConfig> {
    let mut cfg = match &args.config {
        Some(path) => RunConfig::load(path)?,
        None => RunConfig::default(),
    };
    let mut bad = Vec::new();
    if let Some(v) = args.people {
        cfg.world.people = v;
    }
    if let Some(v) = args.robots {
        cfg.world.robots = v;
    }
    if let Some(r) = &args.radius {
        cfg.radio.radius_m = number_or_word("--radius", r, "metres", "none", &mut bad);
    }
    if args.obstacles {
        cfg.world.obstacles = true;
    }
    if let Some(b) = args.behaviour {
        cfg.world.behaviour = b;
    }
    if let Some(c) = args.comm {
        cfg.strategy = match c {
            CommArg::None => Strategy::None,
            CommArg::Galleries => Strategy::Galleries,
            CommArg::Unknowns => Strategy::Unknowns,
            CommArg::Both => Strategy::Both,
        };
    }
    if let Some(o) = args.optimize {
        cfg.gallery.optimize = o;
    }
    if let Some(m) = args.method {
        cfg.method = m;
    }
    if let Some(d) = args.duration {
        cfg.duration_secs = d;
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    if let Some(c) = &args.capacity {
        cfg.radio.link_bytes_per_sec = number_or_word("--capacity", c, "bytes/s", "unlimited", &mut bad);
    }
    if let Some(l) = args.loss {
        cfg.radio.packet_loss = l;
    }
    if let Some(p) = args.precision {
        cfg.exchange.precision = p;
    }
    if let Err(e) = cfg.validate() {
        bad.extend(e.0);
    }
    if !bad.is_empty() {
        anyhow::bail!("invalid run config: {}", bad.join("; "));
    }
    Ok(cfg)
}

fn run_cmd(args: RunArgs) -> anyhow::Result<()> {
    let cfg = run_config(&args)?;
    let bar = indicatif::ProgressBar::new(1000);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} run [{bar:30}] {percent}% ({eta}) {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let show = |p: &swarm::Progress| {
        bar.set_position((p.fraction * 1000.0) as u64);
        let classes = p.classes.map_or("-".to_owned(), |c| format!("{c:.1}"));
        bar.set_message(format!(
            "t {:.0} s, classes/robot {classes}, {} meetings, {:.1} MB offered",
            p.sim_secs,
            p.meetings,
            p.bytes as f64 / 1e6
        ));
    };
    let r = if args.inprocess {
        let workers = match args.threads {
            Some(0) => anyhow::bail!("--threads must be at least 1"),
            Some(n) => crate::parallel::Workers::new(n),
            None => crate::parallel::Workers::all_cores(),
        };
        swarm::run_on(&cfg, &workers, show)
    } else {
        if !(args.ack_timeout > 0.0 && args.ack_timeout.is_finite()) {
            anyhow::bail!("--ack-timeout must be a positive number of seconds");
        }
        if !(args.time_scale > 0.0 && args.time_scale <= 10_000.0) {
            anyhow::bail!("--time-scale must be above 0 and at most 10000 (simulated seconds per wall second)");
        }
        // A SIGTERM (kill, systemd, a CI time-out) stops the daemons this run started.
        crate::fleet::cleanup::stop_on_signal().context("cannot watch for signals")?;
        let run_dir = match &args.run_dir {
            Some(d) => d.clone(),
            None => std::env::temp_dir().join(format!("swarm-sim-{}", std::process::id())),
        };
        let opts = crate::fleet::SocketOptions {
            realtime: args.realtime,
            time_scale: args.asynchronous.then_some(args.time_scale),
            router: args.topology == "router" || (args.topology == "auto" && cfg.world.robots > ROUTER_ABOVE_ROBOTS),
            ack_timeout: std::time::Duration::from_secs_f64(args.ack_timeout),
            zenoh_config: args.zenoh_config.clone(),
            scheme: args.scheme.clone(),
            attach: (!args.attach.is_empty()).then(|| args.attach.clone()),
            ..crate::fleet::SocketOptions::new(
                args.daemon.clone().unwrap_or_else(crate::fleet::SocketOptions::default_daemon),
                run_dir.clone(),
            )
        };
        let attached = opts.attach.is_some();
        let r = swarm::run_sockets(
            &cfg,
            opts,
            |urls| {
                bar.suspend(|| {
                    if attached {
                        // Their logs and metrics are wherever they were started.
                        eprintln!("{} daemons attached", urls.len());
                        return;
                    }
                    eprintln!("{} daemons up (logs and snapshots in {}); metrics:", urls.len(), run_dir.display());
                    for (i, u) in urls.iter().enumerate() {
                        eprintln!("  robot {i}: {u}");
                    }
                })
            },
            show,
        );
        if args.run_dir.is_none() {
            let _ = std::fs::remove_dir_all(&run_dir);
        }
        r?
    };
    bar.finish_and_clear();
    let mut stdout = std::io::stdout().lock();
    if args.json {
        serde_json::to_writer(&mut stdout, &r)?;
        writeln!(stdout)?;
        return Ok(());
    }
    let radius = r.radius.map_or("none".to_owned(), |v| format!("{v} m"));
    let capacity = r.capacity.map_or("unlimited".to_owned(), |v| format!("{:.0} kB/s", v / 1e3));
    writeln!(
        stdout,
        "scenario          {} people, {} robots, obstacles {}, {}, R_c {radius}, link {capacity}",
        r.people, r.robots, r.obstacles, r.behaviour
    )?;
    writeln!(stdout, "method            {} (comm {:?}, optimize {})", r.method, r.comm, r.optimize)?;
    writeln!(
        stdout,
        "simulated         {:.0} s in {:.1} s wall ({} real time)",
        r.duration_secs,
        r.wall_secs,
        speed_of(r.duration_secs / r.wall_secs.max(1e-9))
    )?;
    writeln!(stdout, "CMC@1 / @5 / @10  {:.3} / {:.3} / {:.3}", r.cmc1, r.cmc5, r.cmc10)?;
    writeln!(stdout, "mAP               {:.3}", r.map)?;
    writeln!(stdout, "strict CMC@1      {:.3} (skipped {:.1}%)", r.strict_cmc1, 100.0 * r.skipped_fraction)?;
    writeln!(stdout, "strict mAP        {:.3}", r.strict_map)?;
    writeln!(
        stdout,
        "gallery (mean)    {:.1} classes for {:.1} identities, purity {:.3}",
        r.classes, r.identities, r.purity
    )?;
    writeln!(
        stdout,
        "meetings          {} ({:.3}/s, {:.1} s mean)",
        r.meetings, r.meetings_per_sec, r.mean_meeting_secs
    )?;
    writeln!(
        stdout,
        "exchange          {} offers, {} bytes ({:.0} per meeting), {} complete, {} bytes dropped",
        r.offers,
        r.bytes_total,
        r.bytes_per_meeting,
        r.complete_fraction.map_or("-".to_owned(), |f| format!("{:.0}%", 100.0 * f)),
        r.bytes_dropped
    )?;
    match r.swarm_id_agreement {
        Some(a) => writeln!(stdout, "swarm-id agreement {a:.3}")?,
        None => writeln!(stdout, "swarm-id agreement - (no person held by two robots)")?,
    }
    match r.swarm_id_correct {
        Some(c) => {
            let per: Vec<String> =
                r.swarm_id_correct_by_robot.iter().map(|x| x.map_or("-".into(), |v| format!("{v:.3}"))).collect();
            writeln!(stdout, "published swarm ids correct {c:.3} of {} (per robot {})", r.id_decisions, per.join(" "))?
        }
        None => writeln!(stdout, "published swarm ids correct - (no accepted decision)")?,
    }
    writeln!(stdout, "queries           {} of {} observations", r.queries, r.observations + r.queries as u64)?;
    for i in &r.initialising {
        if i.waiting > 0 {
            writeln!(
                stdout,
                "robot {}: still initialising, {} samples in candidate classes and no class yet (it recognises no one)",
                i.robot, i.waiting
            )?;
        } else {
            writeln!(stdout, "robot {}: no class (it saw no one it could keep)", i.robot)?;
        }
    }
    if let Some(s) = &r.sockets {
        if s.time_scale.is_none() {
            writeln!(stdout, "step latency      p50 {:.2} ms, p99 {:.2} ms", s.step_p50_ms, s.step_p99_ms)?;
        }
        // Attached daemons are not this process's children: their memory is not known here.
        if s.daemon_peak_rss_mb.iter().any(|&m| m > 0.0) {
            let rss: Vec<String> = s.daemon_peak_rss_mb.iter().map(|m| format!("{m:.0}")).collect();
            writeln!(stdout, "daemon peak RSS   {} MB", rss.join(" / "))?;
        }
        if !s.dead.is_empty() {
            writeln!(stdout, "dead robots       {:?}", s.dead)?;
        }
        if let Some(k) = s.time_scale {
            writeln!(
                stdout,
                "asynchronous      K = {k}: steps acknowledged {:.1} / {:.1} / {:.1} ms after sent (p50 / p99 / max), the world late by {:.1} ms (p99)",
                s.ack_lag_p50_ms, s.ack_lag_p99_ms, s.ack_lag_max_ms, s.world_late_p99_ms
            )?;
            if !s.unfinished.is_empty() {
                writeln!(stdout, "unfinished        robots {:?} had not acknowledged the last step", s.unfinished)?;
            }
        }
    }
    Ok(())
}

fn replay_cmd(args: ReplayArgs) -> anyhow::Result<()> {
    let cfg = match &args.config {
        Some(path) => ReplayConfig::load(path)?,
        None => ReplayConfig::default(),
    };
    let s = match &args.stream {
        Some(dir) => stream::load(dir)?,
        None => stream::demo(args.seed, args.samples),
    };
    let bar = indicatif::ProgressBar::new(s.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} replay [{bar:40}] {pos}/{len} samples ({per_sec}, {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    if args.trace.is_some() && args.method != Method::SwarmReid {
        anyhow::bail!(
            "--trace records the Swarm-ReID gallery's decisions; it has no meaning for --method {}",
            args.method
        );
    }
    let opts = replay::ReplayOptions { same_camera: args.same_camera, trace: args.trace.is_some() };
    let out = replay::replay_with(&s, args.method, &cfg, opts, |done| bar.set_position(done as u64));
    bar.finish_and_clear();
    if let Some(dir) = &args.dump {
        replay::dump(dir, &out.snapshot)
            .with_context(|| format!("{}: cannot write the gallery dump", dir.display()))?;
    }
    if let (Some(path), Some(trace)) = (&args.trace, &out.trace) {
        write_json(path, trace)?;
    }
    let mut stdout = std::io::stdout().lock();
    let r = &out.report;
    if args.json {
        serde_json::to_writer(&mut stdout, r)?;
        writeln!(stdout)?;
    } else {
        writeln!(stdout, "method            {}", r.method)?;
        writeln!(stdout, "samples           {} x {}-d ({:.0} samples/s)", r.samples, r.dim, r.samples_per_sec)?;
        writeln!(stdout, "queries           {} ({} invalid)", r.queries, r.invalid_queries)?;
        writeln!(stdout, "CMC@1 / @5 / @10  {:.3} / {:.3} / {:.3}", r.cmc1, r.cmc5, r.cmc10)?;
        writeln!(stdout, "mAP               {:.3}", r.map)?;
        writeln!(stdout, "strict CMC@1      {:.3} (skipped {:.1}%)", r.strict_cmc1, 100.0 * r.skipped_fraction)?;
        writeln!(stdout, "strict mAP        {:.3}", r.strict_map)?;
        writeln!(stdout, "cameras           {}", r.camera_protocol)?;
        writeln!(stdout, "profile           {}", r.profile)?;
        writeln!(stdout, "classes           {} for {} identities", r.classes, r.identities)?;
        writeln!(stdout, "purity            {:.3}, fragmentation {:.2}", r.purity, r.fragmentation)?;
        writeln!(stdout, "stored / pending  {} / {}", r.stored_samples, r.pending)?;
        let rejected: u64 = r.rejected.values().sum();
        if rejected > 0 {
            writeln!(stdout, "rejected rows     {rejected} {:?}", r.rejected)?;
        }
    }
    Ok(())
}

fn write_json(path: &std::path::Path, value: &impl serde::Serialize) -> anyhow::Result<()> {
    let text = serde_json::to_string(value)?;
    std::fs::write(path, text).with_context(|| format!("{}: cannot write", path.display()))
}

fn oracle_cmd(args: OracleArgs) -> anyhow::Result<()> {
    let mut cfg = match &args.config {
        Some(path) => ReplayConfig::load(path)?,
        None => ReplayConfig::default(),
    };
    cfg.gallery.profile = match args.profile {
        ProfileArg::Default => swarm_reid_core::Profile::Default,
        ProfileArg::Reference => swarm_reid_core::Profile::Reference,
    };
    cfg.validate()?;
    let theirs = crate::oracle::load(&args.reference)?;
    let s = stream::load(&args.stream)?;
    if s.len() != theirs.rows.len() {
        anyhow::bail!(
            "{}: {} rows, but the stream in {} has {}",
            args.reference.display(),
            theirs.rows.len(),
            args.stream.display(),
            s.len()
        );
    }
    let opts = replay::ReplayOptions { same_camera: replay::SameCamera::Keep, trace: true };
    let out = replay::replay_with(&s, Method::SwarmReid, &cfg, opts, |_| {});
    let ours = out.trace.context("the replay recorded no trace")?;
    if let Some(path) = &args.ours {
        write_json(path, &ours)?;
    }
    let cmp = crate::oracle::compare(&ours, &theirs);
    let mut stdout = std::io::stdout().lock();
    if args.json {
        serde_json::to_writer(&mut stdout, &cmp)?;
        writeln!(stdout)?;
    } else {
        writeln!(
            stdout,
            "ours: profile {}, {}; reference: {}",
            out.report.profile,
            out.report.camera_protocol,
            args.reference.display()
        )?;
        writeln!(stdout, "{cmp}")?;
    }
    Ok(())
}

/// A flag that takes a number or one word for "no limit" (`None`); anything else is named in
/// `bad`.
/// `--precision`: the names `[exchange] precision` takes in a config.
fn parse_precision(v: &str) -> Result<Precision, String> {
    [Precision::F32, Precision::F16, Precision::I8, Precision::Q4]
        .into_iter()
        .find(|p| p.as_str() == v)
        .ok_or_else(|| format!("{v:?} is not a precision (f32, f16, i8 or q4)"))
}

fn number_or_word(flag: &str, v: &str, unit: &str, word: &str, bad: &mut Vec<String>) -> Option<f64> {
    if v == word {
        return None;
    }
    v.parse::<f64>().map_err(|_| bad.push(format!("{flag}: {v:?} is neither a number of {unit} nor \"{word}\""))).ok()
}

/// Simulated seconds per wall second, as the summary prints it: whole from 10x up, else with
/// two decimals, so that a swarm slower than real time does not read "0x".
fn speed_of(ratio: f64) -> String {
    if ratio >= 10.0 { format!("{ratio:.0}x") } else { format!("{ratio:.2}x") }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_speed_below_real_time_does_not_read_zero() {
        assert_eq!(super::speed_of(30.0 / 100.6), "0.30x");
        assert_eq!(super::speed_of(1.54), "1.54x");
        assert_eq!(super::speed_of(124.4), "124x");
    }

    #[test]
    fn the_grid_commands_ask_for_an_arena_per_job() {
        use clap::Parser;
        let arenas = |args: &[&str]| super::Cli::try_parse_from(args).map(|c| c.arenas()).unwrap();
        assert_eq!(arenas(&["swarm-sim", "experiment", "--grid", "paper", "--jobs", "3", "--out", "x"]), 3);
        assert_eq!(arenas(&["swarm-sim", "partition", "--jobs", "2", "--out", "x"]), 2);
        assert_eq!(arenas(&["swarm-sim", "experiment", "--grid", "paper", "--out", "x"]), super::default_jobs());
        assert_eq!(arenas(&["swarm-sim", "experiment", "merge", "--out", "x", "a"]), 1);
        assert_eq!(arenas(&["swarm-sim", "run", "--inprocess"]), 1);
    }
}
