//! What robots exchange: gallery summaries and unknown samples (paper III-C; `docs/algorithm.md`, "Exchange").
//!
//! These are core types, not wire types: `proto/` converts them at the boundary. An [`Offer`] is
//! built by [`crate::Engine::offer`] and merged by [`crate::Engine::merge`], a pure function of
//! (engine state, offer, now). Merges are idempotent (a remote class id is aliased to the local
//! class it went into; a remote observation is taken once) and bounded (at most so many classes,
//! members and unknowns are read from one offer, and the alias and seen tables have a capacity).

use crate::ids::{ClassKey, RobotId, SimTime};
use crate::sample::{Sample, SampleError, SampleMeta};
use half::f16;
use std::collections::{HashMap, HashSet, VecDeque};
use std::hash::Hash;

/// An offered vector, full precision or quantised to IEEE half precision.
#[derive(Clone, Debug, PartialEq)]
pub enum Embedding {
    F32(Vec<f32>),
    F16(Vec<f16>),
}

impl Embedding {
    pub fn encode(v: &[f32], quantize_f16: bool) -> Embedding {
        if quantize_f16 {
            Embedding::F16(v.iter().map(|&x| f16::from_f32(x)).collect())
        } else {
            Embedding::F32(v.to_vec())
        }
    }

    pub fn to_f32(&self) -> Vec<f32> {
        let mut v = Vec::with_capacity(self.len());
        self.extend_f32(&mut v);
        v
    }

    /// The values as f32, appended to `out`.
    pub fn extend_f32(&self, out: &mut Vec<f32>) {
        match self {
            Embedding::F32(v) => out.extend_from_slice(v),
            Embedding::F16(v) => out.extend(v.iter().map(|x| x.to_f32())),
        }
    }

    pub fn len(&self) -> usize {
        match self {
            Embedding::F32(v) => v.len(),
            Embedding::F16(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Payload size in bytes (what the vector costs on the wire).
    pub fn payload_bytes(&self) -> usize {
        match self {
            Embedding::F32(v) => 4 * v.len(),
            Embedding::F16(v) => 2 * v.len(),
        }
    }
}

/// One shared sample: provenance plus vector.
#[derive(Clone, Debug, PartialEq)]
pub struct SharedSample {
    pub meta: SampleMeta,
    pub embedding: Embedding,
}

impl SharedSample {
    /// Validate and normalise, exactly as a local observation is.
    pub fn to_sample(&self, dim: usize, joints_total: u8) -> Result<Sample, SampleError> {
        Sample::new(self.embedding.to_f32(), self.meta, dim, joints_total)
    }

    /// [`Self::to_sample`] decoded onto the end of `rows` (validated and normalised there, no
    /// allocation of its own); on error `rows` is as it was.
    pub fn decode_onto(&self, rows: &mut Vec<f32>, dim: usize, joints_total: u8) -> Result<(), SampleError> {
        let start = rows.len();
        self.embedding.extend_f32(rows);
        let r = Sample::validate_in_place(&mut rows[start..], &self.meta, dim, joints_total);
        if r.is_err() {
            rows.truncate(start);
        }
        r
    }
}

/// The compact summary of one class.
#[derive(Clone, Debug, PartialEq)]
pub struct ClassSummary {
    /// Swarm-unique id of the class lineage (see [`ClassKey`]).
    pub key: ClassKey,
    pub swarm_id: ClassKey,
    /// Members the class holds (or, for the baseline, samples it has absorbed).
    pub size: u32,
    pub centroid: Embedding,
    /// Up to `k_share` members, the most diverse first.
    pub members: Vec<SharedSample>,
}

/// One robot's offer to a peer.
#[derive(Clone, Debug, PartialEq)]
pub struct Offer {
    pub from: RobotId,
    pub created_at: SimTime,
    pub classes: Vec<ClassSummary>,
    pub unknowns: Vec<SharedSample>,
    /// Sequence number of the newest unknown included; pass it back as
    /// [`OfferRequest::unknowns_after`] next time to send only newer ones.
    pub unknowns_high_water: u64,
}

impl Offer {
    pub fn is_empty(&self) -> bool {
        self.classes.is_empty() && self.unknowns.is_empty()
    }

    /// Vector payload in bytes (an estimate of the wire size without framing).
    pub fn payload_bytes(&self) -> usize {
        let per_sample = |s: &SharedSample| s.embedding.payload_bytes() + 32;
        self.classes
            .iter()
            .map(|c| c.centroid.payload_bytes() + 24 + c.members.iter().map(per_sample).sum::<usize>())
            .sum::<usize>()
            + self.unknowns.iter().map(per_sample).sum::<usize>()
    }
}

/// What to put in an offer.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct OfferRequest {
    /// The peer the offer is for: classes whose only news since `classes_since` came from
    /// this peer are left out (it has them already: no echo).
    pub to: Option<RobotId>,
    /// Include the classes updated at or after this time (`Some(SimTime::ZERO)`: all).
    pub classes_since: Option<SimTime>,
    /// Include own unknowns with a sequence number above this (`Some(0)`: all).
    pub unknowns_after: Option<u64>,
}

/// What a merge did, for metrics and tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MergeReport {
    /// Remote classes added as classes of their own.
    pub classes_added: u32,
    /// Remote classes merged into an existing local class (first contact).
    pub classes_merged: u32,
    /// Remote classes already aliased: their news went into the known local class.
    pub classes_updated: u32,
    /// Remote samples stored (class members or unknowns).
    pub samples_taken: u32,
    /// Remote samples already seen (or our own, echoed back): ignored.
    pub samples_duplicate: u32,
    /// Remote samples refused as invalid (wrong dimension, NaN, ...).
    pub samples_rejected: u32,
    /// Classes or samples beyond the per-offer bounds: ignored.
    pub truncated: u32,
}

impl MergeReport {
    pub fn changed(&self) -> bool {
        self.classes_added + self.classes_merged + self.samples_taken > 0
    }
}

/// When a class (or cluster) last changed, by source: our own observations, or a merge of a
/// peer's offer. Lets an offer to peer p skip classes whose news all came from p.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub(crate) struct Freshness {
    local_at: Option<SimTime>,
    remote_at: Vec<(RobotId, SimTime)>,
}

impl Freshness {
    pub fn touch(&mut self, source: Option<RobotId>, now: SimTime) {
        match source {
            None => self.local_at = Some(now),
            Some(p) => match self.remote_at.iter_mut().find(|(q, _)| *q == p) {
                Some(e) => e.1 = now,
                None => self.remote_at.push((p, now)),
            },
        }
    }

    /// Has anything but `to` changed it at or after `since`?
    pub fn news_for(&self, to: Option<RobotId>, since: SimTime) -> bool {
        self.local_at.is_some_and(|t| t >= since) || self.remote_at.iter().any(|&(q, t)| Some(q) != to && t >= since)
    }

    /// The last change from any source.
    pub fn latest(&self) -> SimTime {
        self.remote_at.iter().map(|e| e.1).chain(self.local_at).max().unwrap_or(SimTime::ZERO)
    }
}

/// A set with a capacity: when full, the oldest entry is forgotten.
#[derive(Clone, Debug)]
pub(crate) struct BoundedSet<T: Eq + Hash + Clone> {
    set: HashSet<T>,
    order: VecDeque<T>,
    cap: usize,
}

impl<T: Eq + Hash + Clone> BoundedSet<T> {
    pub fn new(cap: usize) -> Self {
        BoundedSet { set: HashSet::new(), order: VecDeque::new(), cap: cap.max(1) }
    }
    pub fn contains(&self, t: &T) -> bool {
        self.set.contains(t)
    }
    /// Returns false if it was already there.
    pub fn insert(&mut self, t: T) -> bool {
        if !self.set.insert(t.clone()) {
            return false;
        }
        self.order.push_back(t);
        while self.order.len() > self.cap {
            if let Some(old) = self.order.pop_front() {
                self.set.remove(&old);
            }
        }
        true
    }
}

/// A map with a capacity: when full, the oldest key is forgotten.
#[derive(Clone, Debug)]
pub(crate) struct BoundedMap<K: Eq + Hash + Clone, V> {
    map: HashMap<K, V>,
    order: VecDeque<K>,
    cap: usize,
}

impl<K: Eq + Hash + Clone, V> BoundedMap<K, V> {
    pub fn new(cap: usize) -> Self {
        BoundedMap { map: HashMap::new(), order: VecDeque::new(), cap: cap.max(1) }
    }
    pub fn get(&self, k: &K) -> Option<&V> {
        self.map.get(k)
    }
    pub fn insert(&mut self, k: K, v: V) {
        if self.map.insert(k.clone(), v).is_none() {
            self.order.push_back(k);
            while self.order.len() > self.cap {
                if let Some(old) = self.order.pop_front() {
                    self.map.remove(&old);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ids::ObservationId;

    fn shared(embedding: Embedding) -> SharedSample {
        let meta = SampleMeta {
            id: ObservationId(1),
            origin: RobotId(2),
            joints_visible: 17,
            observed_at: SimTime(0),
            track: None,
        };
        SharedSample { meta, embedding }
    }

    /// Decoding onto a buffer gives `to_sample`'s row; a bad sample leaves the buffer as it was.
    #[test]
    fn decode_onto_is_to_sample_and_refuses_in_place() {
        let mut rows = vec![7.0f32];
        for e in [Embedding::F32(vec![3.0, 4.0, 0.0]), Embedding::encode(&[0.6, 0.8, 0.0], true)] {
            let s = shared(e);
            let start = rows.len();
            s.decode_onto(&mut rows, 3, 17).unwrap();
            assert_eq!(&rows[start..], s.to_sample(3, 17).unwrap().embedding());
        }
        let before = rows.clone();
        for bad in [vec![f32::NAN, 1.0, 0.0], vec![0.0; 3], vec![1.0; 4]] {
            let s = shared(Embedding::F32(bad));
            assert_eq!(s.decode_onto(&mut rows, 3, 17).unwrap_err(), s.to_sample(3, 17).unwrap_err());
            assert_eq!(rows, before);
        }
    }
}
