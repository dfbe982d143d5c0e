//! Inputs by volume: a seeded mutator (bit flips, truncations, length lies, interesting bytes,
//! splices of valid messages) over every decoder the network or the disk reaches, each followed
//! as far as the daemon takes what it decodes (an offer into a gallery, a beacon into a node, a
//! snapshot restored). `cargo fuzz` needs a nightly toolchain, which this machine does not
//! have; this runs on stable, in the test command (10^4 cases a target, `tests/inputs.rs`) and
//! longer from `cargo bench -p swarm-reid-e2e --bench fuzz` (10^6).

use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use swarm_reid_core::synth::SplitMix64;
use swarm_reid_core::{Node, NodeConfig, Pose, RobotId, SimTime};
use swarm_reid_daemon::ingest::{self, PoseFormat, cdr};
use swarm_reid_proto::{self as wire, Message, convert};

/// What one target made of its cases.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Outcome {
    pub cases: u64,
    /// Accepted inputs.
    pub ok: u64,
    /// Refused inputs, by reason.
    pub refused: BTreeMap<String, u64>,
    /// Inputs that made the code panic, with the first one's bytes.
    pub panics: u64,
    pub first_panic: Option<Vec<u8>>,
}

/// A decoder and what follows it: `Ok`, or the reason of the refusal.
pub type Decoder = Box<dyn Fn(&[u8]) -> Result<(), String>>;

/// One target: a decoder and valid inputs to mutate.
pub struct Target {
    pub name: &'static str,
    pub seeds: Vec<Vec<u8>>,
    pub run: Decoder,
}

impl std::fmt::Debug for Target {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Target").field("name", &self.name).field("seeds", &self.seeds.len()).finish_non_exhaustive()
    }
}

/// Every target.
pub fn targets() -> Vec<Target> {
    vec![
        Target { name: "proto::decode", seeds: message_seeds(), run: Box::new(message) },
        Target {
            name: "cdr::decode_image",
            seeds: vec![
                image(2, 2, "rgb8", 6, &[7; 12]),
                image(3, 1, "mono8", 3, &[1, 2, 3]),
                image(1, 1, "bgr8", 4, &[0; 4]),
            ],
            run: Box::new(|b| cdr::decode_image(b).map(|_| ()).map_err(|e| e.reason().to_string())),
        },
        Target {
            name: "cdr::decode_compressed_image",
            seeds: vec![
                compressed("jpeg", &tiny_jpeg()),
                compressed("rgb8; png compressed rgb8", b"\x89PNG\r\n\x1a\n"),
            ],
            run: Box::new(|b| {
                let c = cdr::decode_compressed_image(b).map_err(|e| e.reason().to_string())?;
                // As the perception thread does next.
                swarm_reid_daemon::perception::frame::Rgb::decode(&c.data)
                    .map(|_| ())
                    .map_err(|e| e.reason().to_string())
            }),
        },
        Target {
            name: "cdr::decode_pose_stamped",
            seeds: vec![pose_stamped()],
            run: Box::new(|b| {
                ingest::decode_pose(PoseFormat::Ros2PoseStamped, b).map(|_| ()).map_err(|_| "malformed".into())
            }),
        },
        Target {
            name: "pose json",
            seeds: vec![br#"{"x_m": 7.0, "y_m": 1.0, "heading_rad": 0.25}"#.to_vec()],
            run: Box::new(|b| ingest::decode_pose(PoseFormat::Json, b).map(|_| ()).map_err(|_| "malformed".into())),
        },
        Target { name: "snapshot file", seeds: vec![snapshot_seed()], run: Box::new(snapshot_file) },
        Target {
            name: "identity key",
            seeds: vec![b"r3c17".to_vec(), b"r0c0".to_vec()],
            run: Box::new(|b| {
                let s = String::from_utf8_lossy(b);
                wire::ClassKey::parse(&s).map(|_| ()).ok_or_else(|| "malformed".to_string())
            }),
        },
    ]
}

/// Run `cases` mutated inputs (and the seeds themselves) through `t`.
pub fn fuzz(t: &Target, cases: u64, seed: u64) -> Outcome {
    let mut rng = SplitMix64::new(seed);
    let mut out = Outcome::default();
    // Silence the default hook: a panic is recorded here, not printed a million times.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    for i in 0..cases + t.seeds.len() as u64 {
        let input = if (i as usize) < t.seeds.len() { t.seeds[i as usize].clone() } else { mutate(&t.seeds, &mut rng) };
        out.cases += 1;
        match std::panic::catch_unwind(AssertUnwindSafe(|| (t.run)(&input))) {
            Ok(Ok(())) => out.ok += 1,
            Ok(Err(reason)) => *out.refused.entry(reason).or_default() += 1,
            Err(_) => {
                out.panics += 1;
                out.first_panic.get_or_insert(input);
            }
        }
    }
    std::panic::set_hook(hook);
    out
}

/// One to four mutations of a seed (or of a splice of two).
pub fn mutate(seeds: &[Vec<u8>], rng: &mut SplitMix64) -> Vec<u8> {
    let mut b = seeds[rng.below(seeds.len())].clone();
    for _ in 0..1 + rng.below(4) {
        let n = b.len();
        match rng.below(8) {
            // Flip bits.
            0 | 1 if n > 0 => {
                for _ in 0..1 + rng.below(8) {
                    let i = rng.below(n);
                    b[i] ^= 1 << rng.below(8);
                }
            }
            // Truncate.
            2 if n > 0 => b.truncate(rng.below(n)),
            // An interesting byte.
            3 if n > 0 => {
                let i = rng.below(n);
                b[i] = [0x00, 0x01, 0x7f, 0x80, 0xfe, 0xff][rng.below(6)];
            }
            // A length lie: a huge varint or u32 written over (or into) the input.
            4 => {
                let lie: &[u8] =
                    [&[0xff, 0xff, 0xff, 0xff, 0x0f][..], &[0xff, 0xff, 0xff, 0x7f], &[0x80, 0x80, 0x80, 0x80, 0x01]]
                        [rng.below(3)];
                let i = rng.below(n + 1);
                if rng.below(2) == 0 {
                    b.splice(i..i, lie.iter().copied());
                } else {
                    let end = (i + lie.len()).min(n);
                    b.splice(i..end, lie.iter().copied());
                }
            }
            // Splice another seed's tail onto this one's head.
            5 => {
                let other = &seeds[rng.below(seeds.len())];
                let (cut, from) = (rng.below(n + 1), rng.below(other.len() + 1));
                b.truncate(cut);
                b.extend_from_slice(&other[from..]);
            }
            // Duplicate a chunk.
            6 if n > 0 => {
                let (i, len) = (rng.below(n), 1 + rng.below(16));
                let chunk: Vec<u8> = b[i..(i + len).min(n)].to_vec();
                b.splice(i..i, chunk);
            }
            // Random bytes appended.
            _ => {
                for _ in 0..1 + rng.below(8) {
                    b.push(rng.next_u64() as u8);
                }
            }
        }
    }
    b
}

// ----- the decoders and what follows them -------------------------------------------------

fn node(robot: u32) -> Node {
    let engine = swarm_reid_core::Method::SwarmReid.engine(
        RobotId(robot),
        4,
        &Default::default(),
        &Default::default(),
        &Default::default(),
    );
    Node::new(NodeConfig::default(), engine, Pose::default(), None)
}

/// A message from the network, taken as far as the daemon takes it.
fn message(b: &[u8]) -> Result<(), String> {
    let msg = wire::decode(b).map_err(|e| e.reason().to_string())?;
    let now = SimTime(1_000_000);
    match msg {
        Message::Exchange(x) => {
            if let Some(offer) = x.offer {
                let offer = convert::offer_from_wire(offer).ok_or("malformed_offer")?;
                let mut n = node(1);
                n.on_peer(now, RobotId(offer.from.0), None);
                n.engine_mut().merge(now, &offer);
            }
        }
        Message::Beacon(beacon) => {
            let from = beacon.from;
            node(1).on_peer(now, RobotId(from), Some(convert::beacon_from_wire(beacon)));
        }
        Message::Step(s) => {
            let obs = s.observations.into_iter().map(convert::observation_from_wire).collect();
            node(s.live.first().copied().unwrap_or(1)).on_step(now, convert::pose_from_wire(s.pose), obs);
        }
        Message::Snapshot(s) => restore(s)?,
        Message::Ack(_) | Message::People(_) | Message::Sighting(_) => {}
    }
    Ok(())
}

/// A snapshot file, as a starting daemon reads it: decode, then restore a fresh gallery.
fn snapshot_file(b: &[u8]) -> Result<(), String> {
    match wire::decode(b).map_err(|e| e.reason().to_string())? {
        Message::Snapshot(s) => restore(s),
        other => Err(format!("not_a_snapshot_{}", other.kind())),
    }
}

fn restore(s: wire::Snapshot) -> Result<(), String> {
    let robot = s.robot;
    let mut n = node(robot);
    n.restore(SimTime(0), &convert::state_from_wire(s)).map_err(|e| match e {
        swarm_reid_core::RestoreError::WrongRobot { .. } => "wrong_robot".to_string(),
        swarm_reid_core::RestoreError::WrongDim { .. } => "wrong_dim".to_string(),
        swarm_reid_core::RestoreError::BadClass { .. } => "bad_class".to_string(),
        other => other.to_string(),
    })
}

// ----- seeds: valid inputs of every kind -----------------------------------------------------

fn meta(id: u64, origin: u32) -> wire::SampleMeta {
    wire::SampleMeta { id, origin, joints_visible: 17, observed_at_us: 1_000, track: Some(2) }
}

fn message_seeds() -> Vec<Vec<u8>> {
    let key = wire::ClassKey { origin: 2, counter: 0 };
    let offer = wire::Offer {
        from: 2,
        created_at_us: 1_000,
        epoch: 9,
        chunks: vec![
            wire::Chunk {
                tier: 0,
                after: 0,
                stamp: 1,
                item: wire::Item::Class(wire::ClassSummary {
                    key,
                    swarm_id: key,
                    size: 2,
                    centroid: wire::Embedding::F32(vec![0.6, 0.8, 0.0, 0.0]),
                    members: vec![wire::SharedSample {
                        meta: meta(1, 2),
                        embedding: wire::Embedding::F16(vec![0x3c00, 0, 0, 0]),
                    }],
                }),
            },
            wire::Chunk {
                tier: 3,
                after: 0,
                stamp: 2,
                item: wire::Item::Unknown(wire::SharedSample {
                    meta: meta(5, 2),
                    embedding: wire::Embedding::F32(vec![0.0, 1.0, 0.0, 0.0]),
                }),
            },
        ],
    };
    let messages = [
        Message::Exchange(wire::Exchange { from: 2, to: 1, step: 3, offer: Some(offer) }),
        Message::Beacon(wire::Beacon {
            from: 2,
            step: 3,
            now_us: 5,
            pose: wire::Pose::default(),
            digest: vec![wire::DigestEntry { robot: 1, epoch: 4, through: [1, 2, 3, 4] }],
            no_exchange: true,
        }),
        Message::Step(wire::Step {
            step: 1,
            now_us: 200_000,
            pose: wire::Pose::default(),
            observations: vec![wire::Observation { meta: meta(3, 1), embedding: vec![1.0, 0.0, 0.0, 0.0] }],
            live: vec![1, 2],
        }),
        Message::Ack(wire::Ack {
            robot: 1,
            step: 1,
            meetings: vec![],
            traffic: Default::default(),
            peers_missed: vec![2],
        }),
    ];
    let mut seeds: Vec<Vec<u8>> = messages.iter().map(wire::encode).collect();
    seeds.push(snapshot_seed());
    seeds
}

fn snapshot_seed() -> Vec<u8> {
    let key = wire::ClassKey { origin: 1, counter: 0 };
    let members: Vec<wire::SampleMeta> = (0..3).map(|i| meta(i, 1)).collect();
    wire::encode(&Message::Snapshot(wire::Snapshot {
        robot: 1,
        dim: 4,
        step: 2,
        now_us: 9,
        classes: vec![wire::SnapshotClass {
            key,
            swarm_id: key,
            members,
            embeddings: [[1.0f32, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]].concat(),
        }],
        pending: vec![wire::Observation { meta: meta(7, 1), embedding: vec![0.0, 0.0, 0.0, 1.0] }],
        next_counter: 1,
        aliases: vec![
            wire::Alias { remote: wire::ClassKey { origin: 2, counter: 4 }, local: key, fused: 0 },
            wire::Alias {
                remote: wire::ClassKey { origin: 3, counter: 0 },
                local: wire::ClassKey { origin: 9, counter: 9 },
                fused: 0,
            },
        ],
        masses: vec![],
        seen: vec![],
    }))
}

/// CDR writer's messages: as `ingest::cdr`'s own tests build them.
fn image(w: u32, h: u32, encoding: &str, step: u32, data: &[u8]) -> Vec<u8> {
    let mut m = cdr::Writer::new(true);
    m.u32(1);
    m.u32(2);
    m.string("cam");
    m.u32(h);
    m.u32(w);
    m.string(encoding);
    m.u8(0);
    m.u32(step);
    m.bytes(data);
    m.finish()
}

fn compressed(format: &str, data: &[u8]) -> Vec<u8> {
    let mut m = cdr::Writer::new(true);
    m.u32(1);
    m.u32(2);
    m.string("cam");
    m.string(format);
    m.bytes(data);
    m.finish()
}

fn pose_stamped() -> Vec<u8> {
    let mut m = cdr::Writer::new(true);
    m.u32(1);
    m.u32(2);
    m.string("map");
    for v in [1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0] {
        m.f64(v);
    }
    m.finish()
}

/// A 2 x 2 JPEG made with the `image` crate.
fn tiny_jpeg() -> Vec<u8> {
    let mut out = Vec::new();
    let img = image::RgbImage::from_raw(2, 2, vec![200; 12]).unwrap_or_default();
    let _ = img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Jpeg);
    out
}
