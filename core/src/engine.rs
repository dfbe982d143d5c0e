//! The interface every re-id method offers its drivers, so the simulator, the replay command and
//! the daemon can run the Swarm-ReID gallery or the baseline interchangeably.

use crate::ids::{ClassKey, ObservationId, RobotId, SimTime};
use crate::offer::{MergeReport, Offer, OfferRequest};
use crate::sample::{Observation, RejectReason, Rejections, SampleMeta};

/// What happened to one observation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Decision {
    /// Invalid input, refused and counted.
    Rejected(RejectReason),
    /// No joints visible: not a person (person filter).
    Filtered,
    /// Initialisation: the sample joined (or started) a candidate class.
    Candidate,
    /// Initialisation: too few joints to seed a candidate; dropped.
    CandidateRefused,
    /// Confidently classified into `class`, which carries `swarm_id` (the identity the swarm
    /// agrees on) at that moment; `stored` is false when the optimisation's diversity gate kept
    /// it out of the class. `confidence` is the method's own score of the choice, in [0, 1]:
    /// for Swarm-ReID the top class's share of the two highest softmax probabilities,
    /// `r / (1 + r)` for the paper's ratio `r` (accepted from `tau / (1 + tau)`; 1 with a single
    /// class), for the baseline the cosine similarity to the cluster's centroid, floored at 0
    /// (1 for a sample that opened a cluster).
    Accepted { class: ClassKey, swarm_id: ClassKey, confidence: f32, stored: bool },
    /// Not confidently classified; `buffered` is false when too few joints were visible for the
    /// unknown buffer.
    Unknown { buffered: bool },
}

impl Decision {
    /// Stable name of the outcome, a metrics label.
    /// Every value [`Decision::outcome`] returns.
    pub const OUTCOMES: [&'static str; 8] = [
        "rejected",
        "filtered",
        "candidate",
        "candidate_refused",
        "accepted_stored",
        "accepted_not_stored",
        "unknown",
        "unknown_dropped",
    ];

    pub fn outcome(&self) -> &'static str {
        match self {
            Decision::Rejected(_) => "rejected",
            Decision::Filtered => "filtered",
            Decision::Candidate => "candidate",
            Decision::CandidateRefused => "candidate_refused",
            Decision::Accepted { stored: true, .. } => "accepted_stored",
            Decision::Accepted { stored: false, .. } => "accepted_not_stored",
            Decision::Unknown { buffered: true } => "unknown",
            Decision::Unknown { buffered: false } => "unknown_dropped",
        }
    }
}

/// Running counters of an engine. Plain numbers: drivers export them as metrics.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Stats {
    pub observed: u64,
    pub rejected: Rejections,
    pub filtered: u64,
    pub candidates: u64,
    pub candidate_refused: u64,
    pub accepted: u64,
    pub stored: u64,
    pub gate_refused: u64,
    pub unknown: u64,
    pub unknown_dropped: u64,
    /// Unknowns dropped because the buffer was full (oldest first).
    pub unknown_overflow: u64,
    pub clustering_runs: u64,
    /// Unknowns deleted as DBSCAN noise.
    pub noise_deleted: u64,
    pub classes_created: u64,
    pub clusters_merged: u64,
    pub evictions: u64,
    pub offers_built: u64,
    pub offers_merged: u64,
    pub merge: MergeTotals,
}

/// [`MergeReport`]s summed over the life of an engine.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MergeTotals {
    pub classes_added: u64,
    pub classes_merged: u64,
    pub classes_updated: u64,
    pub samples_taken: u64,
    pub samples_duplicate: u64,
    pub samples_rejected: u64,
    pub truncated: u64,
    pub samples_not_diverse: u64,
    pub headers_orphaned: u64,
    pub samples_referenced: u64,
    pub references_missing: u64,
}

impl MergeTotals {
    pub fn add(&mut self, r: &MergeReport) {
        self.classes_added += u64::from(r.classes_added);
        self.classes_merged += u64::from(r.classes_merged);
        self.classes_updated += u64::from(r.classes_updated);
        self.samples_taken += u64::from(r.samples_taken);
        self.samples_duplicate += u64::from(r.samples_duplicate);
        self.samples_rejected += u64::from(r.samples_rejected);
        self.truncated += u64::from(r.truncated);
        self.samples_not_diverse += u64::from(r.samples_not_diverse);
        self.headers_orphaned += u64::from(r.headers_orphaned);
        self.samples_referenced += u64::from(r.samples_referenced);
        self.references_missing += u64::from(r.references_missing);
    }
}

impl Stats {
    pub(crate) fn count(&mut self, d: &Decision) {
        self.observed += 1;
        match *d {
            Decision::Rejected(r) => self.rejected.count(r),
            Decision::Filtered => self.filtered += 1,
            Decision::Candidate => self.candidates += 1,
            Decision::CandidateRefused => self.candidate_refused += 1,
            Decision::Accepted { stored, .. } => {
                self.accepted += 1;
                if stored {
                    self.stored += 1;
                } else {
                    self.gate_refused += 1;
                }
            }
            Decision::Unknown { buffered: true } => self.unknown += 1,
            Decision::Unknown { buffered: false } => self.unknown_dropped += 1,
        }
    }
}

/// One class of a gallery snapshot.
#[derive(Clone, Debug, PartialEq)]
pub struct SnapshotClass {
    pub key: ClassKey,
    pub swarm_id: ClassKey,
    pub members: Vec<SampleMeta>,
    /// `members.len() x dim`, row-major, unit rows.
    pub embeddings: Vec<f32>,
}

/// A class as the engine holds it, borrowed where the engine stores it contiguously (the
/// snapshot writer encodes these without copying a whole gallery first).
#[derive(Clone, Debug, PartialEq)]
pub struct ClassView<'a> {
    pub key: ClassKey,
    pub swarm_id: ClassKey,
    pub members: std::borrow::Cow<'a, [SampleMeta]>,
    /// `members.len() x dim`, row-major, unit rows.
    pub embeddings: std::borrow::Cow<'a, [f32]>,
}

/// Everything a gallery holds that evaluation or persistence needs, classes sorted by key.
#[derive(Clone, Debug, PartialEq)]
pub struct GallerySnapshot {
    pub robot: RobotId,
    pub dim: usize,
    pub classes: Vec<SnapshotClass>,
    /// Samples waiting in the unknown buffer (or initialisation candidates).
    pub pending: usize,
}

impl GallerySnapshot {
    pub fn samples(&self) -> usize {
        self.classes.iter().map(|c| c.members.len()).sum()
    }
}

/// What a daemon persists to resume a gallery: the snapshot, the samples still waiting (with
/// their vectors) and the next own class counter (so that no class id is ever reused).
#[derive(Clone, Debug, PartialEq)]
pub struct GalleryState {
    pub snapshot: GallerySnapshot,
    pub pending: Vec<Observation>,
    pub next_counter: u32,
    /// Remote class keys and the local class each was placed in (oldest first), so that a
    /// restarted robot places a re-sent class by its key again.
    pub aliases: Vec<Alias>,
    /// The mass folded into each class, for a method whose centroids outlive their members
    /// (the baseline), in its class order; empty for Swarm-ReID, whose classes are their members.
    pub masses: Vec<ClassMass>,
    /// Peers' samples taken (or refused as duplicates) so far, oldest first: a resumed gallery
    /// does not take again what it took and since evicted.
    pub seen: Vec<(RobotId, ObservationId)>,
}

impl GalleryState {
    /// Whether this state is robot `robot`'s, of `dim`-d vectors: what every restore checks
    /// first.
    pub fn check_owner(&self, robot: RobotId, dim: usize) -> Result<(), RestoreError> {
        if self.snapshot.robot != robot {
            return Err(RestoreError::WrongRobot { found: self.snapshot.robot.0, want: robot.0 });
        }
        if self.snapshot.dim != dim {
            return Err(RestoreError::WrongDim { found: self.snapshot.dim, want: dim });
        }
        Ok(())
    }
}

/// A remote class placed in a local one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Alias {
    pub remote: ClassKey,
    pub local: ClassKey,
    /// How many of the remote class's samples are already fused into the local centroid (the
    /// baseline's fusion weight: a re-sent class adds only what grew since); 0 for Swarm-ReID,
    /// which takes members, not mass.
    pub fused: u32,
}

/// What a baseline class has absorbed: the sum of every embedding folded into its centroid
/// (members long evicted included), how many, and the part of it fused from each peer (what an
/// offer to that peer leaves out, so that it never re-absorbs its own mass).
#[derive(Clone, Debug, PartialEq)]
pub struct ClassMass {
    pub key: ClassKey,
    /// Here too: a class fused from a peer that sent no members is not in the snapshot.
    pub swarm_id: ClassKey,
    pub sum: Vec<f64>,
    pub absorbed: u64,
    pub from_peers: Vec<PeerMass>,
}

/// The part of a [`ClassMass`] fused from one peer.
#[derive(Clone, Debug, PartialEq)]
pub struct PeerMass {
    pub peer: RobotId,
    pub sum: Vec<f64>,
    pub absorbed: u64,
}

/// Why a state cannot be restored. The engine is left as it was (empty) on error.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RestoreError {
    #[error("the state belongs to robot {found}, this is robot {want}")]
    WrongRobot { found: u32, want: u32 },
    #[error("the state has {found}-d vectors, the gallery {want}-d")]
    WrongDim { found: usize, want: usize },
    #[error("class {class}: {reason}")]
    BadClass { class: String, reason: String },
    #[error("restore needs an empty gallery")]
    NotEmpty,
    #[error("the state was written by another method than {0}")]
    WrongMethod(&'static str),
}

/// A re-id method as the drivers see it: observations and peer offers in, decisions and offers
/// out, time as an argument.
pub trait Engine: Send + Sync {
    fn robot(&self) -> RobotId;
    fn dim(&self) -> usize;
    fn observe(&mut self, now: SimTime, obs: Observation) -> Decision;
    /// Build an offer of what a peer holding our stamps through `req.after` lacks (see
    /// [`crate::offer::Tier`]). Counted in [`Stats::offers_built`], hence `&mut`.
    fn offer(&mut self, now: SimTime, req: &OfferRequest) -> Offer;
    /// The highest stamp of each tier this engine has published: a peer's digest claiming more
    /// is wrong (or from an earlier incarnation) and is not believed.
    fn tier_heads(&self) -> [u64; 4];
    fn merge(&mut self, now: SimTime, offer: &Offer) -> MergeReport;
    fn snapshot(&self) -> GallerySnapshot;
    fn stats(&self) -> &Stats;
    /// Number of gallery classes now.
    fn class_count(&self) -> usize;
    /// Samples stored in the classes now.
    fn sample_count(&self) -> usize;
    /// Samples waiting (unknown buffer, initialisation candidates).
    fn pending_count(&self) -> usize;
    /// Everything needed to resume this gallery after a restart.
    fn export(&self) -> GalleryState;
    /// The classes, sorted by key, borrowed where possible (see [`ClassView`]).
    fn class_views(&self) -> Vec<ClassView<'_>>;
    /// The samples waiting (unknowns, initialisation candidates) in arrival order, and the next
    /// own class counter: with [`Engine::class_views`], what [`Engine::export`] returns.
    fn pending_and_counter(&self) -> (Vec<Observation>, u32);
    /// The alias table ([`GalleryState::aliases`]); empty for a method that keeps none to resume.
    fn aliases(&self) -> Vec<Alias> {
        Vec::new()
    }
    /// The absorbed mass of each class ([`GalleryState::masses`]); empty for a method whose
    /// classes are their members.
    fn masses(&self) -> Vec<ClassMass> {
        Vec::new()
    }
    /// The seen set ([`GalleryState::seen`]).
    fn seen(&self) -> Vec<(RobotId, ObservationId)>;
    /// Resume an empty gallery from `state`, checked whole before anything is taken.
    fn restore(&mut self, now: SimTime, state: &GalleryState) -> Result<(), RestoreError>;
}
