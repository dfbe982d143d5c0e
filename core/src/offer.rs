//! What robots exchange: gallery summaries and unknown samples (paper III-C; `docs/algorithm.md`, "Exchange").
//!
//! These are core types, not wire types: `proto/` converts them at the boundary. An [`Offer`] is
//! built by [`crate::Engine::offer`] and merged by [`crate::Engine::merge`], a pure function of
//! (engine state, offer, now). Merges are idempotent (a remote class id is aliased to the local
//! class it went into; a remote observation is taken once) and bounded (at most so many classes,
//! members and unknowns are read from one offer, and the alias and seen tables have a capacity).

use crate::config::Precision;
use crate::ids::{ClassKey, ObservationId, RobotId, SimTime};
use crate::sample::{Sample, SampleError, SampleMeta};
use half::f16;
use half::slice::HalfFloatSliceExt;
use std::collections::{HashMap, HashSet, VecDeque};
use std::hash::Hash;

/// An offered vector: full precision, IEEE half precision, one signed byte a value times a
/// scale (value `i` is `values[i] as f32 * scale`), or four bits a value of a rotated vector
/// ([`crate::q4`]: `len` values, the codes covering their padded length).
#[derive(Clone, Debug, PartialEq)]
pub enum Embedding {
    F32(Vec<f32>),
    F16(Vec<f16>),
    I8 { scale: f32, values: Vec<i8> },
    Q4 { scale: f32, len: u32, codes: Vec<u8> },
}

impl Embedding {
    pub fn encode(v: &[f32], precision: Precision) -> Embedding {
        match precision {
            Precision::F32 => Embedding::F32(v.to_vec()),
            Precision::F16 => {
                let mut h = vec![f16::ZERO; v.len()];
                h.convert_from_f32_slice(v);
                Embedding::F16(h)
            }
            Precision::I8 => Embedding::quantize_i8(v),
            Precision::Q4 => {
                let (scale, codes) = crate::q4::encode(v);
                // (An embedding of 2^32 values or more is no embedding; it saturates, and the
                // receiver refuses the length.)
                Embedding::Q4 { scale, len: u32::try_from(v.len()).unwrap_or(u32::MAX), codes }
            }
        }
    }

    /// Symmetric 8-bit quantisation: the largest magnitude maps to 127, every value to the
    /// nearest step. A vector with no finite nonzero magnitude gets scale 0 (it decodes to zeros,
    /// which the receiver refuses, as it would refuse the vector itself).
    fn quantize_i8(v: &[f32]) -> Embedding {
        let max = v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        if !(max.is_finite() && max > 0.0) {
            return Embedding::I8 { scale: 0.0, values: vec![0; v.len()] };
        }
        let scale = max / 127.0;
        let inv = 127.0 / max;
        // `x * inv` is within [-127, 127] up to rounding, so the clamp only guards that rounding;
        // NaN values (a vector with NaN and finite values) become 0.
        // In the widest vector unit (`kernels::wide`): compiled for the SSE2 baseline alone,
        // `trunc` is a call to libm per value (1.5% of an 8 x 50 run, 2026-12-21), not one
        // instruction. The same operations either way, so the same bits.
        let values =
            crate::kernels::wide(|| v.iter().map(|&x| round_half_away(x * inv).clamp(-127.0, 127.0) as i8).collect());
        Embedding::I8 { scale, values }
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
            // The slice conversion detects F16C once and converts 8 lanes per instruction; one
            // `to_f32` per value detected it per value (a quarter of a first-contact merge).
            Embedding::F16(v) => {
                let start = out.len();
                out.resize(start + v.len(), 0.0);
                v.convert_to_f32_slice(&mut out[start..]);
            }
            Embedding::I8 { scale, values } => {
                let start = out.len();
                out.resize(start + values.len(), 0.0);
                crate::kernels::dequantize_i8(values, *scale, &mut out[start..]);
            }
            Embedding::Q4 { scale, len, codes } => crate::q4::decode_onto(*scale, codes, *len as usize, out),
        }
    }

    pub fn len(&self) -> usize {
        match self {
            Embedding::F32(v) => v.len(),
            Embedding::F16(v) => v.len(),
            Embedding::I8 { values, .. } => values.len(),
            Embedding::Q4 { len, .. } => *len as usize,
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
            Embedding::I8 { values, .. } => values.len() + 4,
            Embedding::Q4 { codes, .. } => codes.len() + 8,
        }
    }
}

/// `f32::round` (half away from zero) from operations that vectorise: `round` itself is a
/// call per value (no instruction rounds half away from zero), `trunc` is one. `x - trunc(x)`
/// is exact, so this is `round(x)` for every input, infinities included, and NaN for NaN
/// (tested).
#[inline(always)]
fn round_half_away(x: f32) -> f32 {
    let t = x.trunc();
    if (x - t).abs() >= 0.5 { t + 1.0f32.copysign(x) } else { t }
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
        self.check_len(dim)?;
        Sample::new(self.embedding.to_f32(), self.meta, dim, joints_total)
    }

    /// A vector of the wrong length is refused before it is decoded: a 4-bit vector's claimed
    /// length sizes the decoding (a 32 MB message could otherwise claim 64 million values).
    fn check_len(&self, dim: usize) -> Result<(), SampleError> {
        let got = self.embedding.len();
        if got == dim { Ok(()) } else { Err(SampleError::WrongDimension { expected: dim, got }) }
    }

    /// [`Self::to_sample`] decoded onto the end of `rows` (validated and normalised there, no
    /// allocation of its own); on error `rows` is as it was.
    pub fn decode_onto(&self, rows: &mut Vec<f32>, dim: usize, joints_total: u8) -> Result<(), SampleError> {
        self.check_len(dim)?;
        let start = rows.len();
        self.embedding.extend_f32(rows);
        let r = Sample::validate_in_place(&mut rows[start..], &self.meta, dim, joints_total);
        if r.is_err() {
            rows.truncate(start);
        }
        r
    }
}

impl SharedSample {
    /// The vector plus a fixed allowance for the provenance.
    pub fn payload_bytes(&self) -> usize {
        self.embedding.payload_bytes() + 32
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
    /// Empty unless needed: the baseline's cluster centre, or a Swarm-ReID class offered new
    /// without a member to send.
    pub centroid: Embedding,
    /// Up to `k_share` members, the most diverse first.
    pub members: Vec<SharedSample>,
    /// Members the receiver is known to hold already (it observed them, or received them from
    /// this sender: see `gallery/held.rs`), named rather than sent: a class new to the receiver
    /// is placed with its own copies of these rows.
    pub held: Vec<SampleKey>,
}

/// A sample's swarm-wide name: the robot that observed it and its id there.
pub type SampleKey = (RobotId, ObservationId);

/// What naming a held member costs on the wire (its origin and id, as varints).
pub const HELD_KEY_BYTES: usize = 12;

impl ClassSummary {
    pub fn payload_bytes(&self) -> usize {
        self.centroid.payload_bytes()
            + 24
            + self.members.iter().map(SharedSample::payload_bytes).sum::<usize>()
            + HELD_KEY_BYTES * self.held.len()
    }
}

/// The priority tiers of an offer, in the order they cross a link of limited capacity: classes
/// the peer has never had, then changed summaries (a lower swarm id, a fused centroid), then new
/// members of classes it has, then unknowns. Each tier is its own stamp sequence: the peer's
/// [`Digest`] holds, per sender and tier, the stamp through which it has everything.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Tier {
    NewClass = 0,
    Summary = 1,
    Members = 2,
    Unknowns = 3,
}

impl Tier {
    pub const ALL: [Tier; 4] = [Tier::NewClass, Tier::Summary, Tier::Members, Tier::Unknowns];

    pub fn index(self) -> usize {
        self as usize
    }

    pub fn from_index(i: usize) -> Option<Tier> {
        Tier::ALL.get(i).copied()
    }
}

/// What one chunk carries.
#[derive(Clone, Debug, PartialEq)]
pub enum Item {
    /// A class summary: whole (a new class: its most diverse members, or its centroid if it has
    /// none to send), a header (key, swarm id, size; empty centroid, no members), or members of a
    /// class the peer has.
    Class(ClassSummary),
    /// One of the sender's own unknown samples.
    Unknown(SharedSample),
}

/// One piece of an offer, with its place in its tier's sequence: the receiver that has
/// everything of this tier through `after` has everything through `stamp` once it holds this.
#[derive(Clone, Debug, PartialEq)]
pub struct Chunk {
    pub tier: Tier,
    pub after: u64,
    pub stamp: u64,
    pub item: Item,
}

impl Chunk {
    /// What the chunk costs on a link of limited capacity (the vector payload plus a fixed
    /// allowance per sample and per class header).
    pub fn cost_bytes(&self) -> usize {
        16 + match &self.item {
            Item::Class(c) => c.payload_bytes(),
            Item::Unknown(s) => s.payload_bytes(),
        }
    }
}

/// One robot's offer to a peer: chunks in tier order, each tier in stamp order.
#[derive(Clone, Debug, PartialEq)]
pub struct Offer {
    pub from: RobotId,
    pub created_at: SimTime,
    /// The sender's incarnation: stamps compare only within one epoch (a restarted robot
    /// numbers its stamps again).
    pub epoch: u64,
    pub chunks: Vec<Chunk>,
}

impl Offer {
    pub fn is_empty(&self) -> bool {
        self.chunks.is_empty()
    }

    /// The class summaries, in order.
    pub fn classes(&self) -> impl Iterator<Item = &ClassSummary> {
        self.chunks.iter().filter_map(|c| match &c.item {
            Item::Class(s) => Some(s),
            Item::Unknown(_) => None,
        })
    }

    /// The unknown samples, in order.
    pub fn unknowns(&self) -> impl Iterator<Item = &SharedSample> {
        self.chunks.iter().filter_map(|c| match &c.item {
            Item::Unknown(s) => Some(s),
            Item::Class(_) => None,
        })
    }

    /// Vector payload in bytes (an estimate of the wire size without framing).
    pub fn payload_bytes(&self) -> usize {
        self.chunks.iter().map(Chunk::cost_bytes).sum()
    }
}

/// What to put in an offer: the peer it is for, what it already has (per tier, the stamp
/// through which it holds everything of ours), and what the strategy shares.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct OfferRequest {
    /// The peer: what came from it (its own samples, classes it gave us, changes it caused) is
    /// not sent back (no echo).
    pub to: Option<RobotId>,
    /// Per tier: send what is stamped after this (0: everything).
    pub after: [u64; 4],
    pub galleries: bool,
    pub unknowns: bool,
}

impl OfferRequest {
    /// Everything the strategy shares, for a peer that has nothing.
    pub fn all(galleries: bool, unknowns: bool) -> OfferRequest {
        OfferRequest { to: None, after: [0; 4], galleries, unknowns }
    }
}

/// What a robot holds of each sender's offers: per sender, its epoch and per tier the stamp
/// through which everything arrived (a version vector). Beacons carry it.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Digest {
    pub entries: Vec<DigestEntry>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DigestEntry {
    pub robot: RobotId,
    pub epoch: u64,
    pub through: [u64; 4],
}

impl Digest {
    /// The entry about `robot`, if any.
    pub fn entry(&self, robot: RobotId) -> Option<&DigestEntry> {
        self.entries.iter().find(|e| e.robot == robot)
    }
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
    /// Remote members the receiver's diversity gate refused (optimisation on).
    pub samples_not_diverse: u32,
    /// Members named as held here rather than sent (see [`ClassSummary::held`]).
    pub samples_referenced: u32,
    /// Named members whose row this robot no longer holds (evicted): placed without them.
    pub references_missing: u32,
    /// Headers of classes not held here (nothing to apply them to).
    pub headers_orphaned: u32,
}

impl MergeReport {
    pub fn changed(&self) -> bool {
        self.classes_added + self.classes_merged + self.samples_taken > 0
    }
}

/// Where one class stands in its robot's publication sequences: when offers first carried it,
/// when its header last changed and because of whom. Lets an offer to peer p skip what p has
/// (stamped through p's digest) and what p itself caused (no echo).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub(crate) struct Published {
    /// Stamp of the first publication (0: not yet published).
    pub born: u64,
    /// The peer the class was adopted from (it has the class already).
    pub born_via: Option<RobotId>,
    /// Stamp of the last published header change (0: none since birth)...
    pub summary: u64,
    /// ...and the one peer that caused all of it (`None`: ourselves, or several).
    pub summary_via: Option<RobotId>,
    /// Header changes since the last publication: `None` none; `Some(source)`: all from that
    /// source (`Some(None)`: ours, or several sources).
    pending: Option<Option<RobotId>>,
}

impl Published {
    /// A header change, from `source` (`None`: our own).
    pub fn touch(&mut self, source: Option<RobotId>) {
        self.pending = Some(match self.pending {
            None => source,
            Some(s) if s == source => s,
            Some(_) => None,
        });
    }

    /// Publish the pending change (if any) under the stamp `next()` returns; true if stamped.
    /// A class not yet born is born instead (its header goes with it).
    pub fn publish(&mut self, next: &mut impl FnMut() -> u64) -> bool {
        if self.born == 0 {
            self.born = next();
            // Adopted from a peer, which is never offered it as new: a header change of ours
            // (or a third robot's) made before birth goes to that peer as a change.
            if let (Some(via), Some(source)) = (self.born_via, self.pending)
                && source != Some(via)
            {
                self.summary = next();
                self.summary_via = source;
            }
            self.pending = None;
            return true;
        }
        match self.pending.take() {
            Some(via) => {
                self.summary = next();
                self.summary_via = via;
                true
            }
            None => false,
        }
    }

    /// Whether peer `to`, which holds our tier stamps through `after`, lacks the class itself,
    /// or only its header.
    pub fn lacks(&self, to: Option<RobotId>, after: &[u64; 4]) -> (bool, bool) {
        let new = self.born > after[Tier::NewClass.index()] && (to.is_none() || self.born_via != to);
        let header = !new && self.summary > after[Tier::Summary.index()] && (to.is_none() || self.summary_via != to);
        (new, header)
    }
}

/// A set with a capacity: when full, the oldest entry is forgotten.
#[derive(Clone, Debug)]
pub(crate) struct BoundedSet<T: Eq + Hash + Clone> {
    set: HashSet<T>,
    order: VecDeque<T>,
    cap: usize,
    /// Whether an entry was ever forgotten.
    forgot: bool,
}

impl<T: Eq + Hash + Clone> BoundedSet<T> {
    pub fn new(cap: usize) -> Self {
        BoundedSet { set: HashSet::new(), order: VecDeque::new(), cap: cap.max(1), forgot: false }
    }
    /// Whether an entry was ever forgotten to stay within the capacity.
    pub fn has_forgotten(&self) -> bool {
        self.forgot
    }
    pub fn contains(&self, t: &T) -> bool {
        self.set.contains(t)
    }
    /// Oldest first.
    pub fn iter(&self) -> impl Iterator<Item = &T> {
        self.order.iter()
    }
    /// Room for `extra` more entries (as far as the capacity goes) at once, rather than the
    /// rehashes of a set growing entry by entry.
    pub fn reserve(&mut self, extra: usize) {
        let extra = extra.min(self.cap.saturating_sub(self.set.len()));
        self.set.reserve(extra);
        self.order.reserve(extra);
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
                self.forgot = true;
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
    /// The entries, oldest first (the order [`BoundedMap::insert`] evicts in).
    pub fn iter(&self) -> impl Iterator<Item = (&K, &V)> {
        self.order.iter().filter_map(|k| self.map.get(k).map(|v| (k, v)))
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

    /// The quantiser's rounding is `f32::round`, bit for bit: halves either side of zero,
    /// their neighbours one step away, signed zeros, large values, infinities, NaN, and a
    /// million random bit patterns.
    #[test]
    fn round_half_away_is_round() {
        let mut xs = vec![0.0f32, -0.0, f32::INFINITY, f32::NEG_INFINITY, f32::NAN, f32::MAX, f32::MIN, 8388608.5];
        for k in -300..=300 {
            let half = k as f32 + 0.5;
            xs.extend([half, half.next_up(), half.next_down(), k as f32, (k as f32).next_up(), (k as f32).next_down()]);
        }
        let mut rng = crate::synth::SplitMix64::new(5);
        xs.extend((0..1_000_000).map(|_| f32::from_bits(rng.next_u64() as u32)));
        for x in xs {
            if x.is_nan() {
                assert!(round_half_away(x).is_nan()); // (a NaN's payload is not kept either way)
            } else {
                assert_eq!(round_half_away(x).to_bits(), x.round().to_bits(), "{x:e}");
            }
        }
    }

    /// The slice conversions are the value-by-value ones, bit for bit, both ways: rounding
    /// (ties to even), subnormals, overflow to infinity, and odd lengths (the 8-lane chunks'
    /// remainder).
    #[test]
    fn f16_slice_conversion_is_value_by_value() {
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        let mut v: Vec<f32> = (0..1027)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                f32::from_bits((s >> 32) as u32)
            })
            .filter(|x| !x.is_nan())
            .collect();
        v.extend([0.0, -0.0, 1.0, 65504.0, 65520.0, 1e-8, -6.0e-5, 0.000_061_035_156, f32::INFINITY, 0.1, 0.3]);
        let encoded = Embedding::encode(&v, Precision::F16);
        let Embedding::F16(h) = &encoded else { panic!("not f16") };
        for (x, y) in v.iter().zip(h) {
            assert_eq!(f16::from_f32(*x).to_bits(), y.to_bits(), "{x}");
        }
        let mut out = vec![5.0f32];
        encoded.extend_f32(&mut out);
        assert_eq!(out[0], 5.0);
        for (y, z) in h.iter().zip(&out[1..]) {
            assert_eq!(y.to_f32().to_bits(), z.to_bits());
        }
        assert_eq!(out.len(), 1 + v.len());
    }

    /// 8-bit quantisation: the largest magnitude is +-127 steps, every value decodes to within
    /// half a step of itself, the sign is kept, and the payload is one byte a value plus the scale.
    #[test]
    fn i8_quantisation_is_within_half_a_step() {
        let mut s = 0x2545_f491_4f6c_dd1du64;
        for len in [1usize, 2, 7, 512, 1027] {
            let v: Vec<f32> = (0..len)
                .map(|_| {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.3
                })
                .collect();
            let e = Embedding::encode(&v, Precision::I8);
            let Embedding::I8 { scale, values } = &e else { panic!("not i8") };
            let max = v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
            assert_eq!(*scale, max / 127.0);
            assert!(values.iter().any(|q| q.unsigned_abs() == 127), "{len}");
            assert_eq!(e.payload_bytes(), len + 4);
            let d = e.to_f32();
            assert_eq!(d.len(), len);
            for (x, y) in v.iter().zip(&d) {
                assert!((x - y).abs() <= scale * 0.5 * (1.0 + 1e-5), "{x} -> {y} (step {scale})");
                assert!(x * y >= 0.0, "{x} -> {y}");
            }
        }
        // A vector with no finite nonzero magnitude encodes as zeros at scale 0.
        for v in [vec![0.0f32; 4], vec![f32::INFINITY, 1.0], vec![-0.0, 0.0]] {
            let e = Embedding::encode(&v, Precision::I8);
            assert_eq!(e, Embedding::I8 { scale: 0.0, values: vec![0; v.len()] });
        }
    }

    /// 4-bit vectors: two codes a byte over the padded length, eight bytes of scale and length;
    /// the decoding has the vector's length and points where it points.
    #[test]
    fn q4_vectors_cost_half_a_byte_a_value_and_keep_the_direction() {
        let mut rng = crate::synth::SplitMix64::new(11);
        for (len, codes) in [(512usize, 256usize), (256, 128), (300, 256), (3, 2)] {
            let v = rng.unit(len);
            let e = Embedding::encode(&v, Precision::Q4);
            assert_eq!(e.len(), len);
            assert_eq!(e.payload_bytes(), codes + 8);
            let d = e.to_f32();
            assert_eq!(d.len(), len);
            let cos = crate::kernels::dot(&v, &d) / crate::kernels::dot(&d, &d).sqrt();
            assert!(cos > if len >= 256 { 0.99 } else { 0.9 }, "{len}: {cos}");
        }
    }

    /// Decoding onto a buffer gives `to_sample`'s row; a bad sample leaves the buffer as it was.
    #[test]
    fn decode_onto_is_to_sample_and_refuses_in_place() {
        let mut rows = vec![7.0f32];
        let encoded = [Precision::F16, Precision::I8, Precision::Q4].map(|p| Embedding::encode(&[0.6, 0.8, 0.0], p));
        for e in [Embedding::F32(vec![3.0, 4.0, 0.0])].into_iter().chain(encoded) {
            let s = shared(e);
            let start = rows.len();
            s.decode_onto(&mut rows, 3, 17).unwrap();
            assert_eq!(&rows[start..], s.to_sample(3, 17).unwrap().embedding());
        }
        let before = rows.clone();
        let bad_i8 = [
            Embedding::encode(&[0.0; 3], Precision::I8),
            Embedding::encode(&[f32::INFINITY, 1.0, 0.0], Precision::I8),
            Embedding::I8 { scale: f32::NAN, values: vec![1, 2, 3] },
            Embedding::I8 { scale: 1.0, values: vec![1, 2, 3, 4] },
            Embedding::encode(&[0.0; 3], Precision::Q4),
            Embedding::Q4 { scale: f32::NAN, len: 3, codes: vec![0x12, 0x34] },
            // Codes for 2 values, not the 4 that 3 values pad to; a length far beyond the codes.
            Embedding::Q4 { scale: 1.0, len: 3, codes: vec![0x12] },
            Embedding::Q4 { scale: 1.0, len: u32::MAX, codes: vec![0x12, 0x34] },
            Embedding::Q4 { scale: 1.0, len: 4, codes: vec![0x12, 0x34] },
        ];
        let bad_f32 = [vec![f32::NAN, 1.0, 0.0], vec![0.0; 3], vec![1.0; 4]].map(Embedding::F32);
        for bad in bad_f32.into_iter().chain(bad_i8) {
            let s = shared(bad);
            assert_eq!(s.decode_onto(&mut rows, 3, 17).unwrap_err(), s.to_sample(3, 17).unwrap_err());
            assert_eq!(rows, before);
        }
    }
}
