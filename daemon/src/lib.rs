//! `swarm-reid-daemon`: one robot's daemon. It drives the core's sans-IO [`swarm_reid_core::Node`]
//! over zenoh: the world's steps in (lockstep), or camera frames through the perception
//! (free-running on the wall clock: [`ingest`], [`perception`]); beacons and offers to peers
//! through a simulated radio gate, a gallery snapshot queryable, Prometheus metrics over HTTP,
//! snapshots on disk, and a designed shutdown.
//!
//! **Architecture Invariant:** the daemon makes no re-id decision of its own: every decision is
//! the node's, so a swarm of daemons computes what the in-process swarm computes.

pub mod cli;
pub mod config;
pub mod detect;
pub mod ingest;
pub mod links;
pub mod metrics;
pub mod output;
pub mod perception;
pub mod persist;
pub mod router;
pub mod runtime;

pub use config::{DaemonConfig, Layers};
pub use runtime::{Ready, run};
