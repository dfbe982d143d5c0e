//! A grid in slices: `--shard I/N` runs every N-th run of the grid and writes one file;
//! `experiment merge` joins the slices back into the whole grid's reports, checking that they fit.

use super::{Grid, grid_with, run_all};
use crate::fleet::MeetingRecord;
use crate::report::RunReport;
use crate::run_config::RunConfig;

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
    pub meetings: Vec<MeetingRecord>,
    /// The report's per-robot strict hits (for the paired comparisons).
    #[serde(default)]
    pub hits: Vec<Vec<u64>>,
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
            let hits = std::mem::take(&mut report.hits);
            ShardRun { position, report, meetings, hits }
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
            report.hits = r.hits;
            runs[r.position] = Some(report);
        }
    }
    let missing: Vec<usize> = (1..=of).filter(|i| !seen.contains(i)).collect();
    if !missing.is_empty() {
        return Err(MergeError::Missing(missing, of));
    }
    Ok(runs.into_iter().flatten().collect())
}
