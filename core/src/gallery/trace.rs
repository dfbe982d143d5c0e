//! The gallery's own account of its decisions, in the vocabulary of the reference
//! implementation's decision trace (`sim-harness/tests/data/oracle/README.md`), so that a
//! differential oracle can find the first row where the two decide differently.
//!
//! Off unless a driver asks for it ([`super::SwarmReidGallery::trace_on`]); then every
//! `observe` appends one [`RowTrace`], and initialisation, every clustering and every class
//! creation or merge append their events. Plain data: the harness writes it as JSON.

use crate::ids::{ClassKey, ObservationId};

/// The stage a row arrived in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    Init,
    Incremental,
}

/// Which person filter dropped a row.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Filter {
    /// No joint visible (the reference's `person_exist`).
    NoPerson,
    /// Too few joints for a candidate or the unknown pool (the reference's `check_person`).
    TooFewJoints,
}

/// What the selection step did with a row that reached a class or a candidate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Selection {
    /// No candidate within `eps_init`: a new candidate was started.
    NewCandidate,
    /// Joined a candidate below `min_class_size` members (no selection step).
    Appended,
    /// Passed the diversity test, class under budget.
    Stored,
    /// Stored, and this member was removed to keep the budget.
    StoredEvicted(ObservationId),
    /// Passed the diversity test but was itself the member removed.
    RejectedBudget,
    /// Failed the diversity test.
    RejectedDiversity,
}

/// Where a row went.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RowOutcome {
    /// Invalid input (dimension, NaN, zero norm, joints out of range).
    Rejected,
    Filtered(Filter),
    /// Initial stage: joined candidate `candidate` (creation serial); `class` is the class
    /// counter it was given on reaching `min_class_size`, if it has.
    Candidate {
        candidate: u64,
        class: Option<u32>,
        became_class: bool,
    },
    Accepted {
        class: ClassKey,
    },
    Unknown,
}

/// One `observe` call.
#[derive(Clone, Debug, PartialEq)]
pub struct RowTrace {
    pub id: ObservationId,
    pub stage: Stage,
    /// The joint fraction the filters and centroid weights use.
    pub joint_fraction: f32,
    pub outcome: RowOutcome,
    pub selection: Option<Selection>,
    /// Distance to the nearest member of the class or candidate it was tested against.
    pub query_diversity: Option<f32>,
    /// That class's `D(C)`.
    pub class_diversity: Option<f32>,
    /// Classification: the two most probable classes and `p_top1 / p_top2`.
    pub top: Option<(ClassKey, ClassKey, f64)>,
    /// Index into [`Trace::clusterings`] of the clustering this row triggered.
    pub clustering: Option<usize>,
    /// This row completed initialisation.
    pub init_end: bool,
}

impl RowTrace {
    pub(crate) fn new(id: ObservationId, stage: Stage) -> RowTrace {
        RowTrace {
            id,
            stage,
            joint_fraction: 0.0,
            outcome: RowOutcome::Rejected,
            selection: None,
            query_diversity: None,
            class_diversity: None,
            top: None,
            clustering: None,
            init_end: false,
        }
    }
}

/// The gallery when initialisation ended.
#[derive(Clone, Debug, PartialEq)]
pub struct InitTrace {
    pub end: ObservationId,
    /// The classes in gallery order, with their members in insertion order.
    pub classes: Vec<(ClassKey, Vec<ObservationId>)>,
    /// Every candidate in creation order: its reserved class counter and members.
    pub candidates: Vec<(Option<u32>, Vec<ObservationId>)>,
    /// The rows that seeded the unknown buffer.
    pub unknown_pool: Vec<ObservationId>,
}

/// Where one cluster of the unknown buffer went.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Placed {
    New(ClassKey),
    Merged(ClassKey),
}

/// One cluster of at least `min_class_size` rows.
#[derive(Clone, Debug, PartialEq)]
pub struct ClusterTrace {
    /// DBSCAN label, `None` for the noise (taken as a cluster under the reference profile).
    pub label: Option<usize>,
    pub rows: Vec<ObservationId>,
    /// The candidate classes of Eq. 5 in gallery order, their votes, and the minimum distance
    /// from the cluster to each (NaN where pruning showed it is beyond `alpha_merge`).
    pub candidates: Vec<ClassKey>,
    pub votes: Vec<(ClassKey, u32)>,
    pub min_dist: Vec<f32>,
    /// Several classes tied for the last candidate place.
    pub tie: bool,
    pub placed: Placed,
}

/// One run of the unknown data manager.
#[derive(Clone, Debug, PartialEq)]
pub struct ClusteringTrace {
    pub trigger: ObservationId,
    /// The DBSCAN input in buffer order, and its labels.
    pub pool: Vec<ObservationId>,
    pub labels: Vec<Option<usize>>,
    pub noise: Vec<ObservationId>,
    pub clusters: Vec<ClusterTrace>,
    pub pool_after: usize,
    pub classes_after: usize,
}

/// A class created from, or merged with, a cluster of unknowns.
#[derive(Clone, Debug, PartialEq)]
pub struct ClassEventTrace {
    pub class: ClassKey,
    pub position: usize,
    pub merged: bool,
    pub cluster: Vec<ObservationId>,
    /// Members before (empty for a new class) and after the selection step, in insertion order.
    pub before: Vec<ObservationId>,
    pub after: Vec<ObservationId>,
    /// Rows the selection step removed.
    pub evicted: Vec<ObservationId>,
}

/// Everything traced so far.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trace {
    pub rows: Vec<RowTrace>,
    pub init: Option<InitTrace>,
    pub clusterings: Vec<ClusteringTrace>,
    pub class_events: Vec<ClassEventTrace>,
}
