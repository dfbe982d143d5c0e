//! A run's own threads (`swarm-sim run --threads`): a scoring ranks the robots' galleries side
//! by side, and the products of the queries with the galleries' rows go two blocks at a time.
//! Each task touches only its own state (a ranker, a block of products) and does its work in
//! the order one thread does it, so the results are the same bits whatever the number of
//! threads (tested: `sim-harness/tests/swarm.rs`). (The world's own thread, a few steps ahead
//! of the robots, is a plain scoped thread: `swarm::drive_planned_on`.)
//!
//! rayon, because this is the job it is made for: a scoring has tens of blocks and a few
//! rankers of uneven size each, which work stealing evens out. Stepping the robots themselves
//! side by side was tried and measured slower (8 x 50: 3.1 s of fleet steps on one thread, 3.3-3.7
//! on two): a step's work per robot is tens of microseconds, about the cost of handing it to
//! another thread. A grid keeps one thread per run (its runs already fill the cores).

/// The threads of one run: none of its own with one, a pool with more.
#[derive(Debug)]
pub struct Workers {
    pool: Option<rayon::ThreadPool>,
}

impl Workers {
    /// `threads` threads (1: the caller's alone). A pool that cannot be built (the system
    /// refuses threads) leaves the run on one thread: the same results, slower.
    pub fn new(threads: usize) -> Workers {
        let pool = (threads > 1)
            .then(|| rayon::ThreadPoolBuilder::new().num_threads(threads).thread_name(|i| format!("run-{i}")).build())
            .and_then(Result::ok);
        Workers { pool }
    }

    /// The caller's thread alone.
    pub fn one() -> Workers {
        Workers { pool: None }
    }

    /// The machine's cores.
    pub fn all_cores() -> Workers {
        Workers::new(std::thread::available_parallelism().map_or(1, usize::from))
    }

    pub fn threads(&self) -> usize {
        self.pool.as_ref().map_or(1, rayon::ThreadPool::current_num_threads)
    }

    /// `f(i, item)` for every item, side by side; the results in item order.
    pub fn each<T: Send, R: Send>(&self, items: &mut [T], f: impl Fn(usize, &mut T) -> R + Sync + Send) -> Vec<R> {
        use rayon::prelude::*;
        match &self.pool {
            Some(pool) if items.len() > 1 => {
                pool.install(|| items.par_iter_mut().enumerate().map(|(i, t)| f(i, t)).collect())
            }
            _ => items.iter_mut().enumerate().map(|(i, t)| f(i, t)).collect(),
        }
    }

    /// [`Self::each`] with a scratch value per thread (made by `init`, reused across items).
    pub fn each_with<T: Send, S, R: Send>(
        &self,
        items: &mut [T],
        init: impl Fn() -> S + Sync + Send,
        f: impl Fn(&mut S, &mut T) -> R + Sync + Send,
    ) -> Vec<R> {
        use rayon::prelude::*;
        match &self.pool {
            Some(pool) if items.len() > 1 => {
                pool.install(|| items.par_iter_mut().map_init(&init, |s, t| f(s, t)).collect())
            }
            _ => {
                let mut s = init();
                items.iter_mut().map(|t| f(&mut s, t)).collect()
            }
        }
    }

    /// `a` and `b` side by side.
    pub fn join<A: Send, B: Send>(&self, a: impl FnOnce() -> A + Send, b: impl FnOnce() -> B + Send) -> (A, B) {
        match &self.pool {
            Some(pool) => pool.join(a, b),
            None => (a(), b()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_come_back_in_item_order_whatever_the_threads() {
        for w in [Workers::one(), Workers::new(2), Workers::new(3)] {
            let mut items: Vec<u64> = (0..100).collect();
            let out = w.each(&mut items, |i, x| {
                *x += 1;
                (i as u64) * 10 + *x
            });
            assert_eq!(out, (0..100).map(|i| i * 11 + 1).collect::<Vec<_>>(), "{} threads", w.threads());
            let sums = w.each_with(&mut items, Vec::new, |scratch: &mut Vec<u64>, x| {
                scratch.clear();
                scratch.extend([*x, *x]);
                scratch.iter().sum::<u64>()
            });
            assert_eq!(sums, (1..=100).map(|x| 2 * x).collect::<Vec<_>>());
            assert_eq!(w.join(|| 1, || 2), (1, 2));
        }
        assert_eq!(Workers::one().threads(), 1);
        assert_eq!(Workers::new(2).threads(), 2);
    }
}
