//! `swarm-reid-sim`: the Swarm-ReID harness. For now it replays recorded or synthetic feature
//! streams through one gallery (`swarm-sim replay`); the simulated world, the in-process swarm
//! and the experiment grid come next.

pub mod calibrate;
pub mod cli;
pub mod experiment;
pub mod replay;
pub mod stream;
pub mod svg;
pub mod swarm;
pub mod world;
