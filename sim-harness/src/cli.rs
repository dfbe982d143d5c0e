//! Command-line interface of `swarm-sim`.

use crate::replay::{self, Method, ReplayConfig};
use crate::stream;
use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use std::io::Write;
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(name = "swarm-sim", version, about = "Swarm-ReID simulator and experiment harness")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run one gallery over a recorded feature stream (or a synthetic one) and score it.
    Replay(ReplayArgs),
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
    #[arg(long, value_enum, default_value_t = Method::SwarmReid)]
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
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Replay(args) => replay_cmd(args),
    }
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
    let out = replay::replay(&s, args.method, &cfg, |done| bar.set_position(done as u64));
    bar.finish_and_clear();
    if let Some(dir) = &args.dump {
        replay::dump(dir, &out.snapshot)
            .with_context(|| format!("{}: cannot write the gallery dump", dir.display()))?;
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
