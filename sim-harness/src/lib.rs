//! `swarm-reid-sim`: the Swarm-ReID harness. `swarm-sim replay` runs one gallery over a recorded
//! or synthetic feature stream; `swarm-sim run` runs the simulated world with a swarm of robots,
//! as real daemons over zenoh ([`fleet::SocketFleet`]) or in this process
//! ([`fleet::InProcessFleet`]);
//! `swarm-sim experiment` runs the paper's grid; `swarm-sim partition` splits the swarm and heals it.

pub mod calibrate;
pub mod cli;
pub mod experiment;
pub mod fleet;
pub mod malloc;
pub mod oracle;
pub mod parallel;
pub mod partition;
pub mod replay;
pub mod report;
pub mod run_config;
pub mod score;
pub mod stream;
pub mod svg;
pub mod swarm;
pub mod world;
