//! The producers: what arrives on zenoh, decoded off the owner loop and forwarded on its one
//! bounded channel as an [`Event`]. Bad messages are counted and dropped here, so a flood of
//! them never reaches the loop; refusals are logged once per (kind, reason).

use crate::metrics::Metrics;
use std::collections::HashSet;
use std::ops::Deref;
use std::sync::Mutex;
use swarm_reid_core::Pose;
use swarm_reid_proto::{self as wire, Message, keys};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use zenoh::handlers::FifoChannelHandler;

/// Capacity of the loop's channel; producers wait (and zenoh applies back-pressure) when full.
pub const EVENT_CAPACITY: usize = 1024;

/// Everything the owner loop reacts to.
#[derive(Debug)]
pub enum Event {
    /// Lockstep: a step from the world.
    Step(wire::Step),
    Beacon(wire::Beacon),
    Exchange(wire::Exchange),
    PeerAlive(u32),
    PeerGone(u32),
    SnapshotQuery(zenoh::query::Query),
    IdentityQuery(zenoh::query::Query),
    /// Camera mode: a frame's people, from the perception thread.
    Perceived(Box<Perceived>),
    /// Camera mode: the robot's pose, from the pose key.
    Pose(Pose),
}

impl Event {
    /// A metrics label.
    pub fn kind(&self) -> &'static str {
        match self {
            Event::Step(_) => "step",
            Event::Beacon(_) => "beacon",
            Event::Exchange(_) => "exchange",
            Event::PeerAlive(_) | Event::PeerGone(_) => "liveliness",
            Event::SnapshotQuery(_) => "snapshot_query",
            Event::IdentityQuery(_) => "identity_query",
            Event::Perceived(_) => "frame",
            Event::Pose(_) => "pose",
        }
    }
}

/// A perceived camera frame.
#[derive(Debug)]
pub struct Perceived {
    pub seq: u64,
    pub people: Vec<crate::perception::Person>,
    /// Each person's confirmed track (the perception thread's tracker).
    pub tracks: Vec<Option<u64>>,
    /// The source's stamp and frame ([`crate::ingest::RawFrame::stamp`]).
    pub stamp: Option<(i64, String)>,
}

/// Refusals are counted every time and logged once per (kind, reason), so that a flood of bad
/// messages cannot flood the log.
#[derive(Debug, Default)]
pub struct LogOnce(Mutex<HashSet<(&'static str, &'static str)>>);

impl LogOnce {
    pub fn first(&self, kind: &'static str, reason: &'static str) -> bool {
        self.0.lock().map(|mut s| s.insert((kind, reason))).unwrap_or(false)
    }
}

/// Drain one zenoh receiver (a subscriber, a queryable, a liveliness subscriber) until `stop`
/// or until it closes: `on` turns each item into an event or `None` (refused, or handled on
/// the spot), and events go on `tx`, waiting when the loop is behind. The one forwarder every
/// producer uses.
pub fn spawn<R, T>(
    tasks: &TaskTracker,
    stop: &CancellationToken,
    tx: &mpsc::Sender<Event>,
    rx: R,
    mut on: impl FnMut(T) -> Option<Event> + Send + 'static,
) where
    R: Deref<Target = FifoChannelHandler<T>> + Send + 'static,
    T: Send + 'static,
{
    let (tx, stop) = (tx.clone(), stop.clone());
    tasks.spawn(async move {
        loop {
            let item = tokio::select! {
                _ = stop.cancelled() => break,
                s = rx.recv_async() => match s { Ok(s) => s, Err(_) => break },
            };
            if let Some(event) = on(item)
                && tx.send(event).await.is_err()
            {
                break;
            }
        }
    });
}

/// Decode a sample that arrived on a key that carries `kind`; count and drop what is bad.
pub fn decode_on(kind: &'static str, key: &str, bytes: &[u8], metrics: &Metrics, once: &LogOnce) -> Option<Message> {
    let refuse = |reason: &'static str, detail: String| {
        metrics.message("in", kind, reason, bytes.len());
        if once.first(kind, reason) {
            tracing::warn!(key, reason, %detail, "refused a message (counted; further ones of this kind only counted)");
        }
        None
    };
    let msg = match wire::decode(bytes) {
        Ok(m) => m,
        Err(e) => return refuse(e.reason(), e.to_string()),
    };
    if msg.kind() != kind {
        return refuse("unexpected_kind", format!("a {} message", msg.kind()));
    }
    let sender_ok = match &msg {
        Message::Beacon(b) => keys::robot_of(key) == Some(b.from),
        Message::Exchange(x) => key.rsplit('/').next().and_then(|s| s.parse().ok()) == Some(x.from),
        _ => true,
    };
    if !sender_ok {
        return refuse("sender_mismatch", "the sender in the message is not the one in the key".into());
    }
    Some(msg)
}

/// A protocol subscriber's handler: decode, drop our own beacons (echoed back), count the rest
/// as taken.
pub fn protocol(
    me: u32,
    kind: &'static str,
    metrics: std::sync::Arc<Metrics>,
    once: std::sync::Arc<LogOnce>,
) -> impl FnMut(zenoh::sample::Sample) -> Option<Event> + Send + 'static {
    move |sample| {
        let bytes = sample.payload().to_bytes();
        let event = match decode_on(kind, sample.key_expr().as_str(), &bytes, &metrics, &once)? {
            Message::Beacon(b) if b.from == me => return None,
            Message::Beacon(b) => Event::Beacon(b),
            Message::Step(s) => Event::Step(s),
            Message::Exchange(x) => Event::Exchange(x),
            _ => return None,
        };
        metrics.message("in", kind, "ok", bytes.len());
        Some(event)
    }
}
