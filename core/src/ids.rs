//! Identifier newtypes and simulated time.
//!
//! Every id that crosses a module boundary is a newtype so a robot id can never be passed where an
//! observation id is expected. Time is [`SimTime`], microseconds since the start of a run, handed
//! in by the caller: the core never reads a clock.

use std::fmt;

/// A robot of the swarm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct RobotId(pub u32);

/// One detection of one person by one robot. Unique per origin robot; `(origin, id)` is unique in
/// the swarm. The core never learns which person an observation shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ObservationId(pub u64);

/// A track id given by a tracker (the baseline's BoT-SORT stand-in). Unique per origin robot.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct TrackId(pub u64);

/// The swarm-wide name of a class: the robot that created it and that robot's local counter.
///
/// The derived order (robot first, then counter) is the order of the swarm-id min-register.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ClassKey {
    pub origin: RobotId,
    pub counter: u32,
}

impl fmt::Display for ClassKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "r{}c{}", self.origin.0, self.counter)
    }
}

/// Simulated (or driver-supplied) time: whole microseconds since the start of a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct SimTime(pub u64);

impl SimTime {
    pub const ZERO: SimTime = SimTime(0);

    /// Time from seconds, rounded to the nearest microsecond; negative and non-finite input
    /// saturates to zero.
    pub fn from_secs_f64(secs: f64) -> SimTime {
        if secs.is_finite() && secs > 0.0 { SimTime((secs * 1e6).round() as u64) } else { SimTime::ZERO }
    }

    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-6
    }

    /// `self - earlier`, zero if `earlier` is later.
    pub fn saturating_since(self, earlier: SimTime) -> f64 {
        self.0.saturating_sub(earlier.0) as f64 * 1e-6
    }
}
