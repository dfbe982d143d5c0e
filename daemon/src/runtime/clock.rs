//! The clock of a free-running daemon: the wall clock since an anchor, at a rate, continuing a
//! base time (a resumed snapshot's, or the world's time when its first step came).

use swarm_reid_core::SimTime;
use tokio::time::Instant;

#[derive(Clone, Copy, Debug)]
pub struct Clock {
    started: Instant,
    base: SimTime,
    /// Simulated seconds per wall second (1 on a robot; K for a world run K times faster).
    scale: f64,
}

impl Clock {
    /// Reads `base` now, and runs `scale` times faster than the wall clock.
    pub fn starting_at(base: SimTime, scale: f64) -> Clock {
        Clock { started: Instant::now(), base, scale }
    }

    pub fn now(&self) -> SimTime {
        self.at(Instant::now())
    }

    /// What the clock reads at wall time `t`.
    fn at(&self, t: Instant) -> SimTime {
        let wall = t.saturating_duration_since(self.started).as_secs_f64();
        SimTime(self.base.0 + (wall * self.scale * 1e6) as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn a_scaled_clock_runs_k_times_faster_from_its_base() {
        let c = Clock::starting_at(SimTime(5_000_000), 10.0);
        assert_eq!(c.at(c.started), SimTime(5_000_000));
        assert_eq!(c.at(c.started + Duration::from_millis(300)), SimTime(8_000_000), "0.3 s wall = 3 s simulated");
        let one = Clock::starting_at(SimTime(0), 1.0);
        assert_eq!(one.at(one.started + Duration::from_millis(250)), SimTime(250_000));
        assert!(one.now() >= SimTime(0));
    }
}
