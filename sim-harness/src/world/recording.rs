//! A world stepped once and kept: the frames of every step, for runs that share the world.
//!
//! The world's evolution depends only on its config, its seed and how long it runs (module
//! docs of [`super`]), never on what the robots do with what they see. A grid's runs of one
//! scenario and seed (the methods, strategies, radii and offer precisions) therefore all see the
//! same frames, and stepping the world was a sixth of each run: the grid records it once and
//! every run replays a copy of the frames (a copy, because a run hands its observations to its
//! robots). The replay is the same frames in the same order, so the same report.

use super::{Frame, World, WorldConfig};
use swarm_reid_core::{Pose, SimTime};

/// Every step of one world, from its start.
#[derive(Debug)]
pub struct Recording {
    cfg: WorldConfig,
    seed: u64,
    poses: Vec<Pose>,
    start: SimTime,
    steps: Vec<(Vec<Frame>, SimTime)>,
}

impl Recording {
    /// Step the world of `cfg` and `seed` `steps` times and keep every frame (about the
    /// embeddings' size: 66 MB for 20 minutes of 8 robots among 50 people).
    pub fn record(cfg: WorldConfig, seed: u64, steps: u64) -> Recording {
        let mut world = World::new(cfg.clone(), seed);
        let poses = world.robots.iter().map(|r| r.pose).collect();
        let start = world.now();
        let steps = (0..steps)
            .map(|_| {
                let frames = world.step();
                (frames, world.now())
            })
            .collect();
        Recording { cfg, seed, poses, start, steps }
    }

    /// Is this the world a run of `cfg`, `seed` and `steps` would step?
    pub fn fits(&self, cfg: &WorldConfig, seed: u64, steps: u64) -> bool {
        self.cfg == *cfg && self.seed == seed && self.steps.len() as u64 == steps
    }

    /// The robots' poses before the first step.
    pub fn poses(&self) -> &[Pose] {
        &self.poses
    }

    /// The world's time before the first step.
    pub fn start(&self) -> SimTime {
        self.start
    }

    /// Each step's frames (copied) and the time after it, in order.
    pub fn replay(&self) -> impl Iterator<Item = (Vec<Frame>, SimTime)> + '_ {
        self.steps.iter().map(|(frames, now)| (frames.clone(), *now))
    }

    /// Steps recorded.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replay_is_the_world_stepped_again() {
        let cfg = WorldConfig { people: 6, robots: 2, ..WorldConfig::default() };
        let rec = Recording::record(cfg.clone(), 7, 40);
        assert_eq!(rec.len(), 40);
        assert!(rec.fits(&cfg, 7, 40));
        assert!(!rec.fits(&cfg, 8, 40) && !rec.fits(&cfg, 7, 41));
        assert!(!rec.fits(&WorldConfig { people: 7, ..cfg.clone() }, 7, 40));
        let mut world = World::new(cfg, 7);
        assert_eq!(rec.start(), world.now());
        let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
        assert_eq!(rec.poses(), &poses[..]);
        let mut seen = 0;
        for (frames, now) in rec.replay() {
            let fresh = world.step();
            assert_eq!(now, world.now());
            // (Frame has no PartialEq: its Debug form is every field, floats exactly.)
            assert_eq!(format!("{frames:?}"), format!("{fresh:?}"));
            seen += frames.iter().map(|f| f.detections.len()).sum::<usize>();
        }
        assert!(seen > 0, "the recorded world saw nobody");
    }
}
