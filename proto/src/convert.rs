//! Conversions between the core's types and the wire's (feature `core`): the one boundary the
//! daemon and the harness both cross. Nothing here validates vectors: the core does, when the
//! samples reach a gallery.

use crate as wire;
use swarm_reid_core as core;

pub fn pose_to_wire(p: core::Pose) -> wire::Pose {
    wire::Pose { x_m: p.x_m, y_m: p.y_m, heading_rad: p.heading_rad }
}

pub fn pose_from_wire(p: wire::Pose) -> core::Pose {
    core::Pose { x_m: p.x_m, y_m: p.y_m, heading_rad: p.heading_rad }
}

pub fn meta_to_wire(m: &core::SampleMeta) -> wire::SampleMeta {
    wire::SampleMeta {
        id: m.id.0,
        origin: m.origin.0,
        joints_visible: m.joints_visible,
        observed_at_us: m.observed_at.0,
        track: m.track.map(|t| t.0),
    }
}

pub fn meta_from_wire(m: &wire::SampleMeta) -> core::SampleMeta {
    core::SampleMeta {
        id: core::ObservationId(m.id),
        origin: core::RobotId(m.origin),
        joints_visible: m.joints_visible,
        observed_at: core::SimTime(m.observed_at_us),
        track: m.track.map(core::TrackId),
    }
}

pub fn observation_to_wire(o: &core::Observation) -> wire::Observation {
    wire::Observation { meta: meta_to_wire(&o.meta), embedding: o.embedding.clone() }
}

pub fn observation_from_wire(o: wire::Observation) -> core::Observation {
    core::Observation { meta: meta_from_wire(&o.meta), embedding: o.embedding }
}

pub fn key_to_wire(k: core::ClassKey) -> wire::ClassKey {
    wire::ClassKey { origin: k.origin.0, counter: k.counter }
}

pub fn key_from_wire(k: wire::ClassKey) -> core::ClassKey {
    core::ClassKey { origin: core::RobotId(k.origin), counter: k.counter }
}

fn embedding_to_wire(e: &core::Embedding) -> wire::Embedding {
    match e {
        core::Embedding::F32(v) => wire::Embedding::F32(v.clone()),
        core::Embedding::F16(v) => wire::Embedding::F16(v.iter().map(|x| x.to_bits()).collect()),
        core::Embedding::I8 { scale, values } => wire::Embedding::I8 { scale: *scale, values: values.clone() },
        core::Embedding::Q4 { scale, len, codes } => {
            wire::Embedding::Q4 { scale: *scale, len: *len, codes: codes.clone() }
        }
    }
}

fn embedding_from_wire(e: wire::Embedding) -> core::Embedding {
    match e {
        wire::Embedding::F32(v) => core::Embedding::F32(v),
        wire::Embedding::F16(v) => core::Embedding::F16(v.into_iter().map(half::f16::from_bits).collect()),
        wire::Embedding::I8 { scale, values } => core::Embedding::I8 { scale, values },
        wire::Embedding::Q4 { scale, len, codes } => core::Embedding::Q4 { scale, len, codes },
    }
}

fn shared_to_wire(s: &core::SharedSample) -> wire::SharedSample {
    wire::SharedSample { meta: meta_to_wire(&s.meta), embedding: embedding_to_wire(&s.embedding) }
}

fn shared_from_wire(s: wire::SharedSample) -> core::SharedSample {
    core::SharedSample { meta: meta_from_wire(&s.meta), embedding: embedding_from_wire(s.embedding) }
}

fn summary_to_wire(c: &core::ClassSummary) -> wire::ClassSummary {
    wire::ClassSummary {
        key: key_to_wire(c.key),
        swarm_id: key_to_wire(c.swarm_id),
        size: c.size,
        centroid: embedding_to_wire(&c.centroid),
        members: c.members.iter().map(shared_to_wire).collect(),
    }
}

fn summary_from_wire(c: wire::ClassSummary) -> core::ClassSummary {
    core::ClassSummary {
        key: key_from_wire(c.key),
        swarm_id: key_from_wire(c.swarm_id),
        size: c.size,
        centroid: embedding_from_wire(c.centroid),
        members: c.members.into_iter().map(shared_from_wire).collect(),
        held: Vec::new(),
    }
}

/// A gallery decision as the robot's software sees it.
pub fn decision_to_wire(d: &core::Decision) -> wire::PersonDecision {
    match *d {
        core::Decision::Accepted { class, swarm_id, confidence, stored } => wire::PersonDecision::Accepted {
            class: key_to_wire(class),
            swarm_id: key_to_wire(swarm_id),
            confidence,
            stored,
        },
        core::Decision::Unknown { buffered } => wire::PersonDecision::Unknown { buffered },
        core::Decision::Candidate => wire::PersonDecision::Initialising { taken: true },
        core::Decision::CandidateRefused => wire::PersonDecision::Initialising { taken: false },
        core::Decision::Filtered => wire::PersonDecision::Filtered,
        core::Decision::Rejected(r) => wire::PersonDecision::Rejected { reason: r.as_str().to_string() },
    }
}

pub fn offer_to_wire(o: &core::Offer) -> wire::Offer {
    wire::Offer {
        from: o.from.0,
        created_at_us: o.created_at.0,
        epoch: o.epoch,
        chunks: o
            .chunks
            .iter()
            .map(|c| wire::Chunk {
                tier: c.tier as u8,
                after: c.after,
                stamp: c.stamp,
                item: match &c.item {
                    core::Item::Class(s) if s.held.is_empty() => wire::Item::Class(summary_to_wire(s)),
                    core::Item::Class(s) => wire::Item::ClassWithHeld {
                        class: summary_to_wire(s),
                        held: s.held.iter().map(|&(o, id)| wire::SampleRef { origin: o.0, id: id.0 }).collect(),
                    },
                    core::Item::Unknown(s) => wire::Item::Unknown(shared_to_wire(s)),
                },
            })
            .collect(),
    }
}

/// The core's offer, or `None` if a chunk names a tier that does not exist (the message is
/// malformed: the caller counts and drops it whole).
pub fn offer_from_wire(o: wire::Offer) -> Option<core::Offer> {
    let chunks = o
        .chunks
        .into_iter()
        .map(|c| {
            Some(core::Chunk {
                tier: core::Tier::from_index(usize::from(c.tier))?,
                after: c.after,
                stamp: c.stamp,
                item: match c.item {
                    wire::Item::Class(s) => core::Item::Class(summary_from_wire(s)),
                    wire::Item::ClassWithHeld { class, held } => core::Item::Class(core::ClassSummary {
                        held: held.iter().map(|r| (core::RobotId(r.origin), core::ObservationId(r.id))).collect(),
                        ..summary_from_wire(class)
                    }),
                    wire::Item::Unknown(s) => core::Item::Unknown(shared_from_wire(s)),
                },
            })
        })
        .collect::<Option<Vec<_>>>()?;
    Some(core::Offer {
        from: core::RobotId(o.from),
        created_at: core::SimTime(o.created_at_us),
        epoch: o.epoch,
        chunks,
    })
}

pub fn digest_to_wire(d: &core::Digest) -> Vec<wire::DigestEntry> {
    d.entries.iter().map(|e| wire::DigestEntry { robot: e.robot.0, epoch: e.epoch, through: e.through }).collect()
}

/// At most [`core::node::MAX_DIGEST_ENTRIES`] entries are read (the node reads no more).
pub fn digest_from_wire(d: Vec<wire::DigestEntry>) -> core::Digest {
    core::Digest {
        entries: d
            .into_iter()
            .take(core::node::MAX_DIGEST_ENTRIES)
            .map(|e| core::DigestEntry { robot: core::RobotId(e.robot), epoch: e.epoch, through: e.through })
            .collect(),
    }
}

/// A peer's beacon as the node takes it.
pub fn beacon_from_wire(b: wire::Beacon) -> core::Beacon {
    core::Beacon { pose: pose_from_wire(b.pose), digest: digest_from_wire(b.digest) }
}

/// The snapshot as the core's state (the harness scores the `snapshot` part).
pub fn state_from_wire(s: wire::Snapshot) -> core::GalleryState {
    let pending_count = s.pending.len();
    core::GalleryState {
        snapshot: core::GallerySnapshot {
            robot: core::RobotId(s.robot),
            dim: s.dim as usize,
            classes: s
                .classes
                .into_iter()
                .map(|c| core::SnapshotClass {
                    key: key_from_wire(c.key),
                    swarm_id: key_from_wire(c.swarm_id),
                    members: c.members.iter().map(meta_from_wire).collect(),
                    embeddings: c.embeddings,
                })
                .collect(),
            pending: pending_count,
        },
        pending: s.pending.into_iter().map(observation_from_wire).collect(),
        next_counter: s.next_counter,
        aliases: s
            .aliases
            .into_iter()
            .map(|a| core::Alias { remote: key_from_wire(a.remote), local: key_from_wire(a.local), fused: a.fused })
            .collect(),
        masses: s.masses.into_iter().map(mass_from_wire).collect(),
        seen: s.seen.into_iter().map(|(r, id)| (core::RobotId(r), core::ObservationId(id))).collect(),
    }
}

fn mass_from_wire(m: wire::ClassMass) -> core::ClassMass {
    core::ClassMass {
        key: key_from_wire(m.key),
        swarm_id: key_from_wire(m.swarm_id),
        sum: m.sum,
        absorbed: m.absorbed,
        from_peers: m
            .from_peers
            .into_iter()
            .map(|p| core::PeerMass { peer: core::RobotId(p.peer), sum: p.sum, absorbed: p.absorbed })
            .collect(),
    }
}

fn mass_to_wire(m: core::ClassMass) -> wire::ClassMass {
    wire::ClassMass {
        key: key_to_wire(m.key),
        swarm_id: key_to_wire(m.swarm_id),
        sum: m.sum,
        absorbed: m.absorbed,
        from_peers: m
            .from_peers
            .into_iter()
            .map(|p| wire::PeerMass { peer: p.peer.0, sum: p.sum, absorbed: p.absorbed })
            .collect(),
    }
}

/// The engine's classes and waiting samples as a borrowed wire snapshot (see
/// [`wire::encode_snapshot`]).
pub fn engine_snapshot_ref<'a>(
    e: &'a dyn core::Engine,
    views: &'a [core::ClassView<'a>],
    step: u64,
    now: core::SimTime,
) -> wire::SnapshotRef<'a> {
    let (pending, next_counter) = e.pending_and_counter();
    wire::SnapshotRef {
        robot: e.robot().0,
        dim: e.dim() as u32,
        step,
        now_us: now.0,
        classes: views
            .iter()
            .map(|c| wire::SnapshotClassRef {
                key: key_to_wire(c.key),
                swarm_id: key_to_wire(c.swarm_id),
                members: c.members.iter().map(meta_to_wire).collect(),
                embeddings: &c.embeddings,
            })
            .collect(),
        pending: pending
            .into_iter()
            .map(|o| wire::Observation { meta: meta_to_wire(&o.meta), embedding: o.embedding })
            .collect(),
        next_counter,
        aliases: e
            .aliases()
            .into_iter()
            .map(|a| wire::Alias { remote: key_to_wire(a.remote), local: key_to_wire(a.local), fused: a.fused })
            .collect(),
        masses: e.masses().into_iter().map(mass_to_wire).collect(),
        seen: e.seen().into_iter().map(|(r, id)| (r.0, id.0)).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An offer survives the round trip; a chunk of a tier that does not exist makes the whole
    /// message malformed (`None`), and a digest is read only to the node's bound.
    #[test]
    fn offers_and_digests_cross_the_boundary() {
        let meta = core::SampleMeta {
            id: core::ObservationId(4),
            origin: core::RobotId(2),
            joints_visible: 17,
            observed_at: core::SimTime(9),
            track: None,
        };
        let sample = core::SharedSample { meta, embedding: core::Embedding::F32(vec![1.0, 0.0]) };
        let quantised =
            core::SharedSample { meta, embedding: core::Embedding::I8 { scale: 0.25, values: vec![-3, 4] } };
        let four_bit =
            core::SharedSample { meta, embedding: core::Embedding::Q4 { scale: 0.5, len: 2, codes: vec![0x3c] } };
        let unknown = |stamp, sample| core::Chunk {
            tier: core::Tier::Unknowns,
            after: stamp - 1,
            stamp,
            item: core::Item::Unknown(sample),
        };
        let offer = core::Offer {
            from: core::RobotId(2),
            created_at: core::SimTime(9),
            epoch: 5,
            chunks: vec![unknown(2, sample.clone()), unknown(3, quantised), unknown(4, four_bit)],
        };
        assert_eq!(offer_from_wire(offer_to_wire(&offer)), Some(offer.clone()));
        // A class that names members the receiver holds travels as the appended variant; one
        // that names none as the plain class.
        let key = core::ClassKey { origin: core::RobotId(2), counter: 1 };
        let class = |held: Vec<core::SampleKey>| core::Chunk {
            tier: core::Tier::NewClass,
            after: 0,
            stamp: 1,
            item: core::Item::Class(core::ClassSummary {
                key,
                swarm_id: key,
                size: 3,
                centroid: core::Embedding::F32(Vec::new()),
                members: vec![sample.clone()],
                held,
            }),
        };
        let named =
            core::Offer { chunks: vec![class(vec![(core::RobotId(7), core::ObservationId(300))])], ..offer.clone() };
        let wire_named = offer_to_wire(&named);
        assert!(matches!(&wire_named.chunks[0].item, wire::Item::ClassWithHeld { held, .. } if held.len() == 1));
        assert_eq!(offer_from_wire(wire_named), Some(named));
        let plain = core::Offer { chunks: vec![class(Vec::new())], ..offer.clone() };
        assert!(matches!(offer_to_wire(&plain).chunks[0].item, wire::Item::Class(_)));
        let mut bad = offer_to_wire(&offer);
        bad.chunks[0].tier = 9;
        assert_eq!(offer_from_wire(bad), None);
        let many = (0..1000).map(|r| wire::DigestEntry { robot: r, epoch: 1, through: [1; 4] }).collect();
        assert_eq!(digest_from_wire(many).entries.len(), core::node::MAX_DIGEST_ENTRIES);
    }
}
