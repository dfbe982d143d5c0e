//! A list of runs on `jobs` threads, the runs of one world on one recording of it
//! ([`Recording`]).
//!
//! A world is recorded by the first of its runs to start and dropped once its last run has
//! started and every run on it has ended. A job takes the first run not started whose world is
//! not being recorded by another job: it records that world if nobody has yet, and replays it
//! if it is there. So no job waits for another's recording while other work is left, and since
//! a grid lists each world's runs together, only the worlds in progress are held (one or two
//! per job). A world with a single run is not recorded: that run steps it, as a lone run does.

use super::world_key;
use crate::report::RunReport;
use crate::run_config::RunConfig;
use crate::score::{self, QueryPlan};
use crate::swarm;
use crate::world::Recording;
use std::collections::{BTreeSet, HashMap};
use std::sync::{Arc, Condvar, Mutex, PoisonError};

/// Run `cfgs[i]` with `plans[i]` for every `i` on `jobs` threads; reports in the order of
/// `cfgs`. `progress` gets the count done.
pub(super) fn run_all(
    cfgs: &[RunConfig],
    plans: &[QueryPlan],
    jobs: usize,
    progress: impl Fn(usize) + Sync,
) -> Vec<RunReport> {
    let keys: Vec<String> = cfgs.iter().map(world_key).collect();
    let mut worlds: HashMap<&str, World> = HashMap::new();
    for k in &keys {
        let w = worlds.entry(k).or_insert(World { runs: 0, left: 0, state: State::Unrecorded });
        w.runs += 1;
        w.left += 1;
    }
    let board = Mutex::new(Board { pending: (0..cfgs.len()).collect(), worlds });
    let changed = Condvar::new();
    let results: Mutex<Vec<Option<RunReport>>> = Mutex::new((0..cfgs.len()).map(|_| None).collect());
    let done = std::sync::atomic::AtomicUsize::new(0);
    std::thread::scope(|s| {
        for _ in 0..jobs.max(1) {
            s.spawn(|| {
                let _abandon = Abandon { board: &board, changed: &changed };
                while let Some((i, task)) = take(&board, &changed, &keys) {
                    let (cfg, plan) = (&cfgs[i], &plans[i]);
                    let report = match task {
                        Task::Alone => swarm::run_planned(cfg, plan, |_| {}),
                        Task::Replay(recording) => swarm::run_recorded(cfg, plan, &recording, |_| {}),
                        Task::Record => {
                            let (recording, secs) = record(cfg);
                            let recording = Arc::new(recording);
                            ready(&board, &changed, &keys[i], &recording);
                            let report = swarm::run_recorded(cfg, plan, &recording, |_| {});
                            // (This run's wall time includes the recording.)
                            RunReport { wall_secs: report.wall_secs + secs, ..report }
                        }
                    };
                    results.lock().unwrap_or_else(PoisonError::into_inner)[i] = Some(report);
                    progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
                }
            });
        }
    });
    results.into_inner().unwrap_or_else(PoisonError::into_inner).into_iter().flatten().collect()
}

/// The runs not started and the state of each world.
struct Board<'k> {
    pending: BTreeSet<usize>,
    worlds: HashMap<&'k str, World>,
}

struct World {
    /// Runs on this world in all, and those not started.
    runs: usize,
    left: usize,
    state: State,
}

enum State {
    Unrecorded,
    Recording,
    /// Recorded; held while runs on it are left to start.
    Ready(Arc<Recording>),
}

/// What a job does with the run it took.
enum Task {
    /// The world's only run: step the world as the run goes.
    Alone,
    /// Record the world, then run on the recording.
    Record,
    Replay(Arc<Recording>),
}

/// The next run for a job, `None` when every run has started; waits while the only runs left
/// are on worlds another job is recording.
fn take(board: &Mutex<Board<'_>>, changed: &Condvar, keys: &[String]) -> Option<(usize, Task)> {
    let mut b = board.lock().unwrap_or_else(PoisonError::into_inner);
    loop {
        if b.pending.is_empty() {
            return None;
        }
        let Board { pending, worlds } = &mut *b;
        let pick = pending.iter().copied().find(|&i| !matches!(worlds[keys[i].as_str()].state, State::Recording));
        if let Some(i) = pick {
            pending.remove(&i);
            let w = worlds.get_mut(keys[i].as_str()).unwrap_or_else(|| unreachable!("every run's world is listed"));
            w.left -= 1;
            let task = match &w.state {
                _ if w.runs == 1 => Task::Alone,
                State::Unrecorded => {
                    w.state = State::Recording;
                    Task::Record
                }
                State::Ready(r) => Task::Replay(Arc::clone(r)),
                State::Recording => unreachable!("skipped above"),
            };
            if w.left == 0 {
                // The runs on it hold it until they end.
                w.state = State::Unrecorded;
            }
            return Some((i, task));
        }
        b = changed.wait(b).unwrap_or_else(PoisonError::into_inner);
    }
}

/// Held by each job: if its run panics, no run starts any more and the jobs waiting for the
/// world it was recording are woken (they find nothing to take and end), so the grid ends with
/// the panic (the scope re-raises it) instead of waiting for a recording that never comes.
struct Abandon<'a, 'k> {
    board: &'a Mutex<Board<'k>>,
    changed: &'a Condvar,
}

impl Drop for Abandon<'_, '_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.board.lock().unwrap_or_else(PoisonError::into_inner).pending.clear();
            self.changed.notify_all();
        }
    }
}

/// The world of `key` is recorded: its runs left may start.
fn ready(board: &Mutex<Board<'_>>, changed: &Condvar, key: &str, recording: &Arc<Recording>) {
    let mut b = board.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some(w) = b.worlds.get_mut(key)
        && w.left > 0
    {
        w.state = State::Ready(Arc::clone(recording));
    }
    changed.notify_all();
}

/// Record the world of `cfg`, and how long that took.
#[allow(clippy::disallowed_methods)] // wall-clock timing of the run is reported, never used
fn record(cfg: &RunConfig) -> (Recording, f64) {
    let t0 = std::time::Instant::now();
    let r = Recording::record(cfg.world.clone(), cfg.seed, score::steps(cfg));
    (r, t0.elapsed().as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;
    use swarm_reid_core::Strategy;

    fn short(seed: u64, strategy: Strategy, radius: f64) -> RunConfig {
        let mut c = RunConfig { strategy, duration_secs: 120.0, seed, min_queries: 30, ..RunConfig::default() };
        c.world.dim = 64;
        c.world.people = 12;
        c.world.robots = 3;
        c.gallery.min_classes = 5;
        c.gallery.min_class_size = 10;
        c.radio.radius_m = Some(radius);
        c
    }

    #[test]
    fn runs_on_a_recorded_world_report_what_runs_on_their_own_do() {
        // Three runs on one world, two on another, one alone on a third: recorded, replayed and
        // stepped as it goes, on two jobs.
        let cfgs = vec![
            short(1, Strategy::Both, 10.0),
            short(1, Strategy::None, 10.0),
            short(2, Strategy::Both, 1.5),
            short(1, Strategy::Both, 1.5),
            short(2, Strategy::Unknowns, 10.0),
            short(3, Strategy::Both, 10.0),
        ];
        let plans: Vec<QueryPlan> = cfgs.iter().map(QueryPlan::of).collect();
        let done = std::sync::atomic::AtomicUsize::new(0);
        let got = run_all(&cfgs, &plans, 2, |_| {
            done.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        });
        assert_eq!(done.into_inner(), cfgs.len());
        assert_eq!(got.len(), cfgs.len());
        for ((c, p), g) in cfgs.iter().zip(&plans).zip(got) {
            let alone = swarm::run_planned(c, p, |_| {});
            assert!(alone.queries > 0 && alone.observations > 0);
            assert_eq!(RunReport { wall_secs: 0.0, ..g }, RunReport { wall_secs: 0.0, ..alone }, "seed {}", c.seed);
        }
    }

    #[test]
    fn a_job_that_panics_while_recording_does_not_leave_the_others_waiting() {
        // Run 0 is being recorded by a job that then panics; run 1, on the same world, waits
        // for that recording until the panicking job's guard gives up the board.
        // Leaked, so that the waiting job can be a thread of its own, and a failing guard
        // fails the test after the time-out instead of hanging it.
        let keys: &'static [String] = Box::leak(vec!["w".to_string(), "w".to_string()].into_boxed_slice());
        let worlds = HashMap::from([("w", World { runs: 2, left: 1, state: State::Recording })]);
        let board: &'static Mutex<Board<'static>> =
            Box::leak(Box::new(Mutex::new(Board { pending: BTreeSet::from([1]), worlds })));
        let changed: &'static Condvar = Box::leak(Box::new(Condvar::new()));
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        std::thread::spawn(move || {
            let _ = tx.send(take(board, changed, keys).map(|(i, _)| i));
        });
        let job = std::thread::spawn(move || {
            let _abandon = Abandon { board, changed };
            std::thread::sleep(std::time::Duration::from_millis(50));
            panic!("the run failed");
        });
        assert!(job.join().is_err(), "the job panicked");
        assert_eq!(rx.recv_timeout(std::time::Duration::from_secs(10)), Ok(None));
    }

    #[test]
    fn a_recording_of_another_world_is_not_replayed() {
        let (a, b) = (short(1, Strategy::Both, 10.0), short(2, Strategy::Both, 10.0));
        let wrong = Recording::record(a.world.clone(), a.seed, score::steps(&a));
        let plan = QueryPlan::of(&b);
        let got = swarm::run_recorded(&b, &plan, &wrong, |_| {});
        let alone = swarm::run_planned(&b, &plan, |_| {});
        assert_eq!(RunReport { wall_secs: 0.0, ..got }, RunReport { wall_secs: 0.0, ..alone });
    }
}
