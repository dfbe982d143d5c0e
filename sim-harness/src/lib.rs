//! `swarm-reid-sim`: the Swarm-ReID harness. `swarm-sim replay` runs one gallery over a recorded
//! or synthetic feature stream; `swarm-sim run` runs the simulated world with a swarm of robots,
//! as real daemons over zenoh ([`socket`]) or in this process ([`swarm::InProcessFleet`]);
//! `swarm-sim experiment` runs the paper's grid.

pub mod calibrate;
pub mod cli;
pub mod experiment;
pub mod oracle;
pub mod replay;
pub mod socket;
pub mod stream;
pub mod svg;
pub mod swarm;
pub mod world;
