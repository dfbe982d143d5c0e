//! `swarm-reid-proto`: the wire contract between the world and the robots and among robots.
//!
//! - [`encode`] / [`decode`] are the only entry points: call sites never name the codec
//!   (`postcard` over serde; swapping it is a change to this file alone).
//! - Every message travels in an envelope that starts with [`WIRE_VERSION`]; a message of another
//!   version is refused as [`DecodeError::WrongVersion`] before its body is read.
//! - [`decode`] checks the size limit before decoding and refuses trailing bytes.
//! - Field and variant order *are* the protocol: `tests::golden_bytes` pins them. Appending a
//!   variant is compatible; reordering or changing a field is a new `WIRE_VERSION`.
//! - The key expressions live in [`keys`], built in one place.
//!
//! These types mirror the core's but are not the core's: by default this crate depends on
//! nothing of ours, and the conversions (module `convert`, feature `core`) sit at the boundary,
//! so the gallery's internals never become a wire format by accident.

use serde::{Deserialize, Serialize};

pub mod contract;
#[cfg(feature = "core")]
pub mod convert;
pub mod people;

pub use people::{PeopleFrame, Person, PersonDecision, Sighting};

/// Bumped on any change that an older peer would decode wrongly.
pub const WIRE_VERSION: u16 = 5;

/// The oldest wire version whose snapshot this build reads ([`decode_snapshot`]): the
/// snapshot's body, every type in it and its place among the messages are the same from this
/// version on, so a robot's persisted gallery outlives an upgrade that changed other messages
/// only (version 5 added the beacon's `no_exchange`).
pub const SNAPSHOT_SINCE: u16 = 4;

/// Largest encoded message accepted by [`decode`]: a full gallery snapshot of 50 classes of 50
/// 512-d members is ~5 MB; offers are bounded far below this by the exchange config.
pub const MAX_MESSAGE_BYTES: usize = 32 * 1024 * 1024;

/// A robot's pose in the world frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub x_m: f64,
    pub y_m: f64,
    pub heading_rad: f64,
}

/// Where a sample comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SampleMeta {
    pub id: u64,
    pub origin: u32,
    pub joints_visible: u8,
    pub observed_at_us: u64,
    pub track: Option<u64>,
}

/// A raw observation (the receiver validates and normalises it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    pub meta: SampleMeta,
    pub embedding: Vec<f32>,
}

/// An offered vector: full precision, IEEE half precision as raw bits, or one signed byte a
/// value times a scale (appended after the others: a compatible change).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Embedding {
    F32(Vec<f32>),
    F16(Vec<u16>),
    I8 {
        scale: f32,
        values: Vec<i8>,
    },
    /// Four bits a value of a rotated vector (`len` values; two codes a byte, covering the next
    /// power of two of `len`): the fourth variant, appended, a compatible change.
    Q4 {
        scale: f32,
        len: u32,
        codes: Vec<u8>,
    },
}

/// A class id: the robot that created it and its counter there.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct ClassKey {
    pub origin: u32,
    pub counter: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SharedSample {
    pub meta: SampleMeta,
    pub embedding: Embedding,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassSummary {
    pub key: ClassKey,
    pub swarm_id: ClassKey,
    pub size: u32,
    pub centroid: Embedding,
    pub members: Vec<SharedSample>,
}

/// A sample named rather than sent: the robot that observed it and its id there.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SampleRef {
    pub origin: u32,
    pub id: u64,
}

/// What one chunk of an offer carries.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Item {
    Class(ClassSummary),
    Unknown(SharedSample),
    /// A class with members the receiver holds already, named rather than sent (appended: a
    /// compatible change; a class with none travels as `Class`).
    ClassWithHeld {
        class: ClassSummary,
        held: Vec<SampleRef>,
    },
}

/// One piece of an offer: its tier (0 new class, 1 header, 2 members, 3 unknowns), the stamp
/// it continues from and its own (`docs/algorithm.md`, "Exchange").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Chunk {
    pub tier: u8,
    pub after: u64,
    pub stamp: u64,
    pub item: Item,
}

/// What one robot sends one peer in one message: chunks of an offer (paper III-C).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Offer {
    pub from: u32,
    pub created_at_us: u64,
    pub epoch: u64,
    pub chunks: Vec<Chunk>,
}

/// What a robot holds of one sender's offers: per tier, the stamp through which it has all.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct DigestEntry {
    pub robot: u32,
    pub epoch: u64,
    pub through: [u64; 4],
}

/// World -> robot: one lockstep step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub step: u64,
    pub now_us: u64,
    pub pose: Pose,
    pub observations: Vec<Observation>,
    /// The robots the world believes alive, ascending: whose beacons and exchange messages this
    /// robot waits for in this step.
    pub live: Vec<u32>,
}

/// A meeting as the robot's node saw it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum MeetingEvent {
    Started { peer: u32, at_us: u64 },
    Ended { peer: u32, started_us: u64, at_us: u64 },
}

/// Cumulative radio counters of one robot: the core's own type, on the wire as it is.
pub use swarm_reid_core::Traffic;

/// Robot -> world: the step is done (observations ingested, exchanges of the step merged).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ack {
    pub robot: u32,
    pub step: u64,
    pub meetings: Vec<MeetingEvent>,
    pub traffic: Traffic,
    /// Peers that did not answer within the step's wait and were skipped.
    pub peers_missed: Vec<u32>,
}

/// Robot -> robots: presence, pose and digest, once per step (or per period outside the
/// lockstep).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Beacon {
    pub from: u32,
    pub step: u64,
    pub now_us: u64,
    pub pose: Pose,
    /// What the sender holds of each robot's offers (anti-entropy).
    pub digest: Vec<DigestEntry>,
    /// Lockstep: the sender sends this recipient no exchange message in this step (no offer
    /// can be due to it), so the recipient does not wait for one. Always `false` outside the
    /// lockstep. (Added in wire version 5.)
    pub no_exchange: bool,
}

/// Robot -> one peer: this step's exchange, an offer or nothing (the empty message tells the
/// peer that nothing more comes from us in this step).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Exchange {
    pub from: u32,
    pub to: u32,
    pub step: u64,
    pub offer: Option<Offer>,
}

/// One class of a gallery snapshot.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SnapshotClass {
    pub key: ClassKey,
    pub swarm_id: ClassKey,
    pub members: Vec<SampleMeta>,
    /// `members.len() x dim`, row-major.
    pub embeddings: Vec<f32>,
}

/// A robot's gallery: the reply to a snapshot query and the file a daemon persists.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    pub robot: u32,
    pub dim: u32,
    /// The last step processed (0 outside a lockstep run).
    pub step: u64,
    pub now_us: u64,
    pub classes: Vec<SnapshotClass>,
    /// Samples waiting in the unknown buffer (or initialisation candidates), with vectors.
    pub pending: Vec<Observation>,
    /// The next own class counter, so that a resumed gallery never reuses a class id.
    pub next_counter: u32,
    /// Remote class keys and the local class each was placed in: a resumed gallery places a
    /// re-sent class by its key (wire version 3; with the size fused, version 4).
    pub aliases: Vec<Alias>,
    /// The baseline's absorbed mass per class, in its class order (empty for Swarm-ReID;
    /// wire version 4).
    pub masses: Vec<ClassMass>,
    /// Peers' samples (origin, id) taken so far, oldest first (wire version 4).
    pub seen: Vec<(u32, u64)>,
}

/// A remote class placed in a local one, and how many of its samples are fused there.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Alias {
    pub remote: ClassKey,
    pub local: ClassKey,
    pub fused: u32,
}

/// A baseline class's absorbed mass: the f64 sum of every embedding folded into its centroid,
/// how many, and the part fused from each peer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassMass {
    pub key: ClassKey,
    pub swarm_id: ClassKey,
    pub sum: Vec<f64>,
    pub absorbed: u64,
    pub from_peers: Vec<PeerMass>,
}

/// The part of a [`ClassMass`] fused from one peer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PeerMass {
    pub peer: u32,
    pub sum: Vec<f64>,
    pub absorbed: u64,
}

/// Everything that crosses a socket.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Message {
    Step(Step),
    Ack(Ack),
    Beacon(Beacon),
    Exchange(Exchange),
    Snapshot(Snapshot),
    /// Robot -> its own software: one processed frame's people and decisions.
    People(PeopleFrame),
    /// Robot -> its own software: the answer of an identity query.
    Sighting(Sighting),
}

impl Message {
    /// The kind, as a metrics label.
    pub fn kind(&self) -> &'static str {
        match self {
            Message::Step(_) => "step",
            Message::Ack(_) => "ack",
            Message::Beacon(_) => "beacon",
            Message::Exchange(_) => "exchange",
            Message::Snapshot(_) => "snapshot",
            Message::People(_) => "people",
            Message::Sighting(_) => "sighting",
        }
    }
}

/// A [`Snapshot`] that borrows its vectors; [`encode_snapshot`] writes exactly the bytes of
/// `encode(&Message::Snapshot(..))`, without first copying a whole gallery into owned vectors.
#[derive(Clone, Debug, Serialize)]
pub struct SnapshotRef<'a> {
    pub robot: u32,
    pub dim: u32,
    pub step: u64,
    pub now_us: u64,
    pub classes: Vec<SnapshotClassRef<'a>>,
    pub pending: Vec<Observation>,
    pub next_counter: u32,
    pub aliases: Vec<Alias>,
    pub masses: Vec<ClassMass>,
    pub seen: Vec<(u32, u64)>,
}

/// One class of a [`SnapshotRef`].
#[derive(Clone, Debug, Serialize)]
pub struct SnapshotClassRef<'a> {
    pub key: ClassKey,
    pub swarm_id: ClassKey,
    pub members: Vec<SampleMeta>,
    pub embeddings: &'a [f32],
}

/// [`Message`]'s layout with only the snapshot variant filled: serde numbers variants by
/// position, so the placeholders keep `Snapshot` at the same index.
#[derive(Serialize)]
enum MessageRef<'a> {
    #[allow(dead_code)]
    Step(()),
    #[allow(dead_code)]
    Ack(()),
    #[allow(dead_code)]
    Beacon(()),
    #[allow(dead_code)]
    Exchange(()),
    Snapshot(&'a SnapshotRef<'a>),
}

#[derive(Serialize)]
struct EnvelopeOf<'a> {
    version: u16,
    body: MessageRef<'a>,
}

/// `encode(&Message::Snapshot(..))` of a borrowed snapshot.
pub fn encode_snapshot(s: &SnapshotRef<'_>) -> Vec<u8> {
    exact(&EnvelopeOf { version: WIRE_VERSION, body: MessageRef::Snapshot(s) })
}

/// [`encode_snapshot`] straight into a writer (a snapshot file), with no buffer of its size.
pub fn encode_snapshot_to<W: std::io::Write>(s: &SnapshotRef<'_>, w: W) -> std::io::Result<W> {
    postcard::to_io(&EnvelopeOf { version: WIRE_VERSION, body: MessageRef::Snapshot(s) }, w)
        .map_err(|e| std::io::Error::other(e.to_string()))
}

/// Why bytes were not a message.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("message of {len} bytes exceeds the limit of {limit}")]
    Oversized { len: usize, limit: usize },
    #[error("wire version {got}, this build speaks {want}")]
    WrongVersion { got: u16, want: u16 },
    #[error("malformed message: {0}")]
    Malformed(String),
    #[error("{0} trailing bytes after the message")]
    Trailing(usize),
}

impl DecodeError {
    /// A metrics label.
    pub fn reason(&self) -> &'static str {
        match self {
            DecodeError::Oversized { .. } => "oversized",
            DecodeError::WrongVersion { .. } => "wrong_version",
            DecodeError::Malformed(_) => "malformed",
            DecodeError::Trailing(_) => "trailing",
        }
    }
}

#[derive(Serialize)]
struct EnvelopeRef<'a> {
    version: u16,
    body: &'a Message,
}

/// The envelope: the version first, then the body.
pub fn encode(msg: &Message) -> Vec<u8> {
    // Serialising these plain structs into a Vec cannot fail (no maps with non-string keys, no
    // custom serialisers); an error here would be a bug in this crate.
    exact(&EnvelopeRef { version: WIRE_VERSION, body: msg })
}

/// Serialise into a buffer of exactly the right size: a growing buffer would, at its last
/// doubling, briefly hold twice a multi-megabyte snapshot.
fn exact<T: Serialize>(v: &T) -> Vec<u8> {
    let n = postcard::experimental::serialized_size(v).expect("wire types always serialise");
    postcard::to_extend(v, Vec::with_capacity(n)).expect("wire types always serialise")
}

/// [`decode_with_limit`] with [`MAX_MESSAGE_BYTES`].
pub fn decode(bytes: &[u8]) -> Result<Message, DecodeError> {
    decode_with_limit(bytes, MAX_MESSAGE_BYTES)
}

/// Size first, then the version, then the body; no byte may be left over.
pub fn decode_with_limit(bytes: &[u8], limit: usize) -> Result<Message, DecodeError> {
    decode_versions(bytes, limit, WIRE_VERSION..=WIRE_VERSION).map(|(_, m)| m)
}

/// [`decode`] of a snapshot file: a snapshot of this version or an older one back to
/// [`SNAPSHOT_SINCE`] (the same body); any other message of an older version is refused as
/// [`decode`] refuses it.
pub fn decode_snapshot(bytes: &[u8]) -> Result<Message, DecodeError> {
    match decode_versions(bytes, MAX_MESSAGE_BYTES, SNAPSHOT_SINCE..=WIRE_VERSION)? {
        (version, m) if version == WIRE_VERSION || matches!(m, Message::Snapshot(_)) => Ok(m),
        (version, _) => Err(DecodeError::WrongVersion { got: version, want: WIRE_VERSION }),
    }
}

/// The envelope's version within `accept`, then the body; the version and the message.
fn decode_versions(
    bytes: &[u8],
    limit: usize,
    accept: std::ops::RangeInclusive<u16>,
) -> Result<(u16, Message), DecodeError> {
    if bytes.len() > limit {
        return Err(DecodeError::Oversized { len: bytes.len(), limit });
    }
    let (version, rest) =
        postcard::take_from_bytes::<u16>(bytes).map_err(|e| DecodeError::Malformed(format!("envelope: {e}")))?;
    if !accept.contains(&version) {
        return Err(DecodeError::WrongVersion { got: version, want: WIRE_VERSION });
    }
    let (msg, rest) = postcard::take_from_bytes::<Message>(rest).map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if !rest.is_empty() {
        return Err(DecodeError::Trailing(rest.len()));
    }
    Ok((version, msg))
}

/// The key expressions of the protocol, all under `swarm/`.
pub mod keys {
    /// The root every key lives under (access-control rules allow `swarm/**` only).
    pub const ROOT: &str = "swarm";

    /// World -> robot steps.
    pub fn step(robot: u32) -> String {
        format!("{ROOT}/{robot}/step")
    }
    /// Robot -> world acks.
    pub fn ack(robot: u32) -> String {
        format!("{ROOT}/{robot}/ack")
    }
    pub const ACK_ALL: &str = "swarm/*/ack";
    /// A robot's beacons.
    pub fn beacon(robot: u32) -> String {
        format!("{ROOT}/{robot}/beacon")
    }
    pub const BEACON_ALL: &str = "swarm/*/beacon";
    /// `from`'s beacon to `to` alone (lockstep: only to the robots in reach, as a radio would).
    pub fn beacon_to(from: u32, to: u32) -> String {
        format!("{ROOT}/{from}/beacon/{to}")
    }
    /// Every beacon addressed to `to`.
    pub fn beacons_to(to: u32) -> String {
        format!("{ROOT}/*/beacon/{to}")
    }
    /// `from`'s exchange message to `to`.
    pub fn exchange(to: u32, from: u32) -> String {
        format!("{ROOT}/{to}/exchange/{from}")
    }
    /// Everything addressed to `to`.
    pub fn exchange_to(to: u32) -> String {
        format!("{ROOT}/{to}/exchange/*")
    }
    /// The gallery snapshot queryable.
    pub fn snapshot(robot: u32) -> String {
        format!("{ROOT}/{robot}/snapshot")
    }
    /// The liveliness token of a robot.
    pub fn alive(robot: u32) -> String {
        format!("{ROOT}/{robot}/alive")
    }
    pub const ALIVE_ALL: &str = "swarm/*/alive";
    /// A robot's people frames (postcard).
    pub fn people(robot: u32) -> String {
        format!("{ROOT}/{robot}/people")
    }
    /// The JSON twin of [`people`].
    pub fn people_json(robot: u32) -> String {
        format!("{ROOT}/{robot}/people/json")
    }
    pub const PEOPLE_ALL: &str = "swarm/*/people";
    /// Where `robot` last saw identity `swarm_id` (`r<origin>c<counter>`).
    pub fn identity(robot: u32, swarm_id: crate::ClassKey) -> String {
        format!("{ROOT}/{robot}/identity/{swarm_id}")
    }
    /// Every identity query addressed to `robot`.
    pub fn identity_all(robot: u32) -> String {
        format!("{ROOT}/{robot}/identity/*")
    }

    /// The robot id in `swarm/<robot>/...`.
    pub fn robot_of(key: &str) -> Option<u32> {
        let mut parts = key.split('/');
        (parts.next()? == ROOT).then_some(())?;
        parts.next()?.parse().ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_offer() -> Message {
        let meta = SampleMeta { id: 7, origin: 2, joints_visible: 17, observed_at_us: 1_000_000, track: Some(3) };
        Message::Exchange(Exchange {
            from: 2,
            to: 1,
            step: 5,
            offer: Some(Offer {
                from: 2,
                created_at_us: 1_000_000,
                epoch: 11,
                chunks: vec![
                    Chunk {
                        tier: 0,
                        after: 3,
                        stamp: 4,
                        item: Item::Class(ClassSummary {
                            key: ClassKey { origin: 2, counter: 1 },
                            swarm_id: ClassKey { origin: 0, counter: 4 },
                            size: 1,
                            centroid: Embedding::F16(vec![0x3c00, 0]),
                            members: vec![SharedSample { meta, embedding: Embedding::F32(vec![1.0, 0.0]) }],
                        }),
                    },
                    Chunk {
                        tier: 3,
                        after: 8,
                        stamp: 9,
                        item: Item::Unknown(SharedSample { meta, embedding: Embedding::F32(vec![0.0, 1.0]) }),
                    },
                ],
            }),
        })
    }

    #[test]
    fn round_trip() {
        let msgs = vec![
            sample_offer(),
            Message::Beacon(Beacon {
                from: 1,
                step: 2,
                now_us: 400_000,
                pose: Pose { x_m: 1.5, y_m: -2.0, heading_rad: 0.1 },
                digest: vec![DigestEntry { robot: 2, epoch: 11, through: [4, 0, 7, 9] }],
                no_exchange: true,
            }),
            Message::Ack(Ack {
                robot: 1,
                step: 2,
                meetings: vec![MeetingEvent::Ended { peer: 3, started_us: 1, at_us: 2 }],
                traffic: Traffic { offers_delivered: 1, ..Traffic::default() },
                peers_missed: vec![4],
            }),
        ];
        for m in msgs {
            assert_eq!(decode(&encode(&m)), Ok(m));
        }
    }

    /// The 8-bit vector is the third variant: its tag, the scale's four bytes, the length, then
    /// one byte a value (two's complement); an old peer refuses it as a malformed message.
    #[test]
    fn i8_embeddings_have_golden_bytes_and_round_trip() {
        let e = Embedding::I8 { scale: 0.5, values: vec![1, -1, 127, -127] };
        let bytes = postcard::to_allocvec(&e).unwrap();
        assert_eq!(bytes, [2, 0, 0, 0, 0x3f, 4, 0x01, 0xff, 0x7f, 0x81]);
        assert_eq!(postcard::from_bytes::<Embedding>(&bytes).unwrap(), e);
        let mut short = bytes.clone();
        short.pop();
        assert!(postcard::from_bytes::<Embedding>(&short).is_err());
    }

    /// The 4-bit vector is the fourth variant: its tag, the scale's four bytes, the length (a
    /// varint), then the codes with their own length; an old peer refuses it as malformed.
    #[test]
    fn q4_embeddings_have_golden_bytes_and_round_trip() {
        let e = Embedding::Q4 { scale: 0.5, len: 3, codes: vec![0x1f, 0x80] };
        let bytes = postcard::to_allocvec(&e).unwrap();
        assert_eq!(bytes, [3, 0, 0, 0, 0x3f, 3, 2, 0x1f, 0x80]);
        assert_eq!(postcard::from_bytes::<Embedding>(&bytes).unwrap(), e);
        let mut short = bytes.clone();
        short.pop();
        assert!(postcard::from_bytes::<Embedding>(&short).is_err());
    }

    /// Field and variant order are the protocol: these bytes change only with WIRE_VERSION.
    #[test]
    fn golden_bytes() {
        let beacon = Message::Beacon(Beacon {
            from: 3,
            step: 2,
            now_us: 400,
            pose: Pose::default(),
            digest: vec![],
            no_exchange: true,
        });
        let bytes = encode(&beacon);
        let mut want = vec![WIRE_VERSION as u8, 2, 3, 2, 0x90, 0x03];
        want.extend([0u8; 24]);
        want.push(0); // the empty digest
        want.push(1); // no exchange follows
        assert_eq!(bytes, want);
        let offer = encode(&sample_offer());
        assert_eq!(
            offer,
            [
                // version, Exchange, from, to, step, Some, from, created_at, epoch, 2 chunks
                5, 3, 2, 1, 5, 1, 2, 0xc0, 0x84, 0x3d, 11, 2,
                // tier 0, after 3, stamp 4, Class: key, swarm id, size, f16 centroid, 1 member
                0, 3, 4, 0, 2, 1, 0, 4, 1, 1, 2, 0x80, 0x78, 0, 1, 7, 2, 17, 0xc0, 0x84, 0x3d, 1, 3, 0, 2, 0, 0, 0x80,
                0x3f, 0, 0, 0, 0, // tier 3, after 8, stamp 9, Unknown
                3, 8, 9, 1, 7, 2, 17, 0xc0, 0x84, 0x3d, 1, 3, 0, 2, 0, 0, 0, 0, 0, 0, 0x80, 0x3f
            ]
        );
    }

    /// A class naming held members: the third `Item` variant, its names after the class.
    #[test]
    fn named_members_have_golden_bytes() {
        let key = ClassKey { origin: 2, counter: 1 };
        let class = ClassSummary { key, swarm_id: key, size: 1, centroid: Embedding::F32(vec![]), members: vec![] };
        let item = Item::ClassWithHeld { class, held: vec![SampleRef { origin: 3, id: 300 }] };
        let bytes = postcard::to_allocvec(&item).unwrap();
        // variant 2; key, swarm id, size, empty f32 centroid, no members; 1 name: 3, 300
        assert_eq!(bytes, [2, 2, 1, 2, 1, 1, 0, 0, 0, 1, 3, 0xac, 0x02]);
        assert_eq!(postcard::from_bytes::<Item>(&bytes).unwrap(), item);
    }

    #[test]
    fn people_frames_have_golden_bytes_and_round_trip() {
        let frame = Message::People(PeopleFrame {
            robot: 2,
            seq: 1,
            now_us: 300,
            pose: Pose::default(),
            people: vec![Person {
                observation: 9,
                bbox: Some([0.0, 0.0, 2.0, 4.0]),
                keypoints: vec![],
                joints_visible: 3,
                track: Some(5),
                decision: PersonDecision::Accepted {
                    class: ClassKey { origin: 2, counter: 1 },
                    swarm_id: ClassKey { origin: 1, counter: 0 },
                    confidence: 1.0,
                    stored: true,
                },
            }],
        });
        let bytes = encode(&frame);
        let mut want = vec![WIRE_VERSION as u8, 5, 2, 1, 0xac, 0x02];
        want.extend([0u8; 24]); // the pose
        want.extend([1, 9, 1]); // one person, observation 9, Some(bbox)
        want.extend([0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x40, 0, 0, 0x80, 0x40]);
        want.extend([0, 3, 1, 5]); // no keypoints, 3 joints, Some(track 5)
        want.extend([0, 2, 1, 1, 0, 0, 0, 0x80, 0x3f, 1]); // Accepted r2c1 as r1c0, 1.0, stored
        assert_eq!(bytes, want);
        assert_eq!(decode(&bytes), Ok(frame));
        let sighting = Message::Sighting(Sighting {
            robot: 1,
            swarm_id: ClassKey { origin: 1, counter: 0 },
            class: ClassKey { origin: 1, counter: 0 },
            seen_at_us: 5,
            pose: Pose::default(),
            bbox: None,
            confidence: 0.5,
            sightings: 2,
            class_size: 3,
        });
        assert_eq!(decode(&encode(&sighting)), Ok(sighting));
    }

    #[test]
    fn a_borrowed_snapshot_encodes_like_the_owned_one() {
        let meta = SampleMeta { id: 7, origin: 2, joints_visible: 17, observed_at_us: 5, track: None };
        let key = ClassKey { origin: 2, counter: 1 };
        let data = vec![0.6f32, 0.8];
        let pending = vec![Observation { meta, embedding: vec![1.0, 0.0] }];
        let owned = Message::Snapshot(Snapshot {
            robot: 2,
            dim: 2,
            step: 3,
            now_us: 9,
            classes: vec![SnapshotClass { key, swarm_id: key, members: vec![meta], embeddings: data.clone() }],
            pending: pending.clone(),
            next_counter: 4,
            aliases: vec![Alias { remote: ClassKey { origin: 5, counter: 0 }, local: key, fused: 3 }],
            masses: vec![ClassMass {
                key,
                swarm_id: key,
                sum: vec![1.5, 2.0],
                absorbed: 4,
                from_peers: vec![PeerMass { peer: 5, sum: vec![0.5, 0.0], absorbed: 1 }],
            }],
            seen: vec![(5, 11), (6, 2)],
        });
        let borrowed = SnapshotRef {
            robot: 2,
            dim: 2,
            step: 3,
            now_us: 9,
            classes: vec![SnapshotClassRef { key, swarm_id: key, members: vec![meta], embeddings: &data }],
            pending,
            next_counter: 4,
            aliases: vec![Alias { remote: ClassKey { origin: 5, counter: 0 }, local: key, fused: 3 }],
            masses: vec![ClassMass {
                key,
                swarm_id: key,
                sum: vec![1.5, 2.0],
                absorbed: 4,
                from_peers: vec![PeerMass { peer: 5, sum: vec![0.5, 0.0], absorbed: 1 }],
            }],
            seen: vec![(5, 11), (6, 2)],
        };
        assert_eq!(encode_snapshot(&borrowed), encode(&owned));
        assert_eq!(encode_snapshot_to(&borrowed, Vec::new()).unwrap(), encode(&owned));
    }

    /// A snapshot's bytes are pinned from [`SNAPSHOT_SINCE`] on: only the version before them
    /// moves. A change to these bytes must raise `SNAPSHOT_SINCE` to the new version. A
    /// snapshot of an older version within it is read; any other message of that version is
    /// not.
    #[test]
    fn snapshots_read_back_to_snapshot_since_and_nothing_else_does() {
        let meta = SampleMeta { id: 7, origin: 2, joints_visible: 17, observed_at_us: 5, track: None };
        let key = ClassKey { origin: 2, counter: 1 };
        let snapshot = Message::Snapshot(Snapshot {
            robot: 2,
            dim: 1,
            step: 3,
            now_us: 9,
            classes: vec![SnapshotClass { key, swarm_id: key, members: vec![meta], embeddings: vec![1.0] }],
            pending: vec![],
            next_counter: 4,
            aliases: vec![Alias { remote: ClassKey { origin: 5, counter: 0 }, local: key, fused: 3 }],
            masses: vec![],
            seen: vec![(5, 11)],
        });
        let bytes = encode(&snapshot);
        assert_eq!(bytes[0] as u16, WIRE_VERSION);
        assert_eq!(&bytes[1..], SNAPSHOT_BODY);
        for version in SNAPSHOT_SINCE..=WIRE_VERSION {
            let mut old = bytes.clone();
            old[0] = version as u8;
            assert_eq!(decode_snapshot(&old), Ok(snapshot.clone()), "version {version}");
        }
        let mut older = bytes.clone();
        older[0] = SNAPSHOT_SINCE as u8 - 1;
        assert_eq!(
            decode_snapshot(&older),
            Err(DecodeError::WrongVersion { got: older[0].into(), want: WIRE_VERSION })
        );
        // Another message of an older version: refused, as `decode` refuses it.
        let mut offer = encode(&sample_offer());
        offer[0] = SNAPSHOT_SINCE as u8;
        assert_eq!(decode_snapshot(&offer), decode(&offer));
        assert!(matches!(decode_snapshot(&offer), Err(DecodeError::WrongVersion { .. })));
        // And this version's other messages read as ever.
        assert_eq!(decode_snapshot(&encode(&sample_offer())), Ok(sample_offer()));
    }

    /// [`snapshots_read_back_to_snapshot_since_and_nothing_else_does`]'s snapshot after its
    /// version: Snapshot, robot, dim, step, now_us, one class (key, swarm id, one member, one
    /// value), no pending, next counter, one alias, no masses, one seen pair.
    const SNAPSHOT_BODY: &[u8] =
        &[4, 2, 1, 3, 9, 1, 2, 1, 2, 1, 1, 7, 2, 17, 5, 0, 1, 0, 0, 0x80, 0x3f, 0, 4, 1, 5, 0, 2, 1, 3, 0, 1, 5, 11];

    #[test]
    fn refusals() {
        let good = encode(&sample_offer());
        let mut trailing = good.clone();
        trailing.push(0);
        assert_eq!(decode(&trailing), Err(DecodeError::Trailing(1)));
        assert!(matches!(decode(&good[..good.len() - 3]), Err(DecodeError::Malformed(_))));
        assert!(matches!(decode(&[]), Err(DecodeError::Malformed(_))));
        let mut other = good.clone();
        other[0] = 9;
        assert_eq!(decode(&other), Err(DecodeError::WrongVersion { got: 9, want: WIRE_VERSION }));
        assert_eq!(decode_with_limit(&good, 10), Err(DecodeError::Oversized { len: good.len(), limit: 10 }));
        // A variant index past the end and a huge length prefix are malformed, not a panic or
        // an allocation of the claimed size.
        assert!(matches!(decode(&[WIRE_VERSION as u8, 200]), Err(DecodeError::Malformed(_))));
        assert!(matches!(
            decode(&[WIRE_VERSION as u8, 0, 0, 0, 0xff, 0xff, 0xff, 0xff, 0x0f]),
            Err(DecodeError::Malformed(_))
        ));
    }

    #[test]
    fn keys_are_built_in_one_place() {
        assert_eq!(keys::exchange(1, 2), "swarm/1/exchange/2");
        assert_eq!(keys::robot_of(&keys::beacon(12)), Some(12));
        assert_eq!(keys::robot_of("other/1/beacon"), None);
        assert_eq!(keys::robot_of("swarm/x/beacon"), None);
    }
}
