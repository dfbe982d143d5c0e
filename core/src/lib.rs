//! `swarm-reid-core`: the pure heart of Swarm-ReID.
//!
//! One robot's open-world person re-identification gallery ([`SwarmReidGallery`], paper
//! Section III-B), the baseline it is compared with ([`BaselineGallery`]), the exchange of gallery
//! summaries and unknown samples between robots ([`Offer`], paper III-C) and the evaluation
//! ([`eval`]). Both galleries implement [`Engine`], the interface the simulator, the replay tool
//! and the daemon drive; [`Node`] wraps an engine with one robot's peer view and exchange
//! schedule, the sans-IO robot that the in-process swarm and the daemon both drive.
//!
//! **Architecture Invariant:** this crate does no I/O: no file system, network, async runtime or
//! clock. Time arrives as [`SimTime`] arguments; bad input becomes a value
//! ([`Decision::Rejected`], [`MergeReport::samples_rejected`]), never a panic.

pub mod baseline;
pub mod config;
pub mod dbscan;
pub mod engine;
pub mod eval;
pub mod gallery;
pub mod ids;
pub mod kernels;
pub mod method;
pub mod node;
pub mod offer;
pub mod q4;
pub mod radio;
pub mod sample;
pub mod synth;

pub use baseline::BaselineGallery;
pub use config::{BaselineConfig, ConfigErrors, EvictionRule, ExchangeConfig, GalleryConfig, Precision, Profile};
pub use engine::{
    Alias, ClassMass, ClassView, Decision, Engine, GallerySnapshot, GalleryState, PeerMass, RestoreError,
    SnapshotClass, Stats,
};
pub use gallery::SwarmReidGallery;
pub use ids::{ClassKey, ObservationId, RobotId, SimTime, TrackId};
pub use method::Method;
pub use node::{Beacon, Node, NodeConfig, NodeStats, Outgoing, Pose, Strategy, Traffic};
pub use offer::{
    Chunk, ClassSummary, Digest, DigestEntry, Embedding, HELD_KEY_BYTES, Item, MergeReport, Offer, OfferRequest,
    SampleKey, SharedSample, Tier,
};
pub use sample::{Observation, RejectReason, Sample, SampleError, SampleMeta};
