//! Publishers of the keys addressed to one peer (lockstep beacons, exchange messages),
//! declared the first time a peer is sent to and kept.
//!
//! A `Session::put` on a key string parses the key and matches it against the routing tables
//! on every call; a declared publisher does that once. Per-peer puts are most of a lockstep
//! step's messages (a beacon to each peer in reach, an exchange message to each), and in a
//! 20-minute 8 x 50 socket run zenoh's key matching (`Resource::get_matches`, `intersects`,
//! key parsing) was 3.3% of the machine's CPU.
//!
//! The peers named here come from the world's step (who is in reach) and from the node's
//! meetings, so a forged peer id could reach this map: it holds at most [`MAX_PEERS`]
//! publishers of each kind, and a put to any peer beyond them goes through the session.

use std::collections::HashMap;
use swarm_reid_proto::keys;
use zenoh::bytes::ZBytes;
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;

/// Publishers kept per kind (well above any swarm run here, 64 robots).
pub const MAX_PEERS: usize = 1024;

/// What a per-peer key carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PeerKey {
    /// `keys::beacon_to(me, peer)`.
    Beacon,
    /// `keys::exchange(peer, me)`.
    Exchange,
}

pub struct PeerPublishers {
    session: zenoh::Session,
    me: u32,
    congestion: CongestionControl,
    kept: HashMap<(PeerKey, u32), Publisher<'static>>,
}

impl PeerPublishers {
    pub fn new(session: zenoh::Session, me: u32, congestion: CongestionControl) -> PeerPublishers {
        PeerPublishers { session, me, congestion, kept: HashMap::new() }
    }

    fn key(&self, kind: PeerKey, peer: u32) -> String {
        match kind {
            PeerKey::Beacon => keys::beacon_to(self.me, peer),
            PeerKey::Exchange => keys::exchange(peer, self.me),
        }
    }

    /// Put `bytes` on `kind`'s key for `peer`.
    pub async fn put(&mut self, kind: PeerKey, peer: u32, bytes: impl Into<ZBytes>) -> zenoh::Result<()> {
        if let Some(p) = self.kept.get(&(kind, peer)) {
            return p.put(bytes).await;
        }
        if self.kept.keys().filter(|(k, _)| *k == kind).count() >= MAX_PEERS {
            return self.session.put(self.key(kind, peer), bytes).congestion_control(self.congestion).await;
        }
        let publisher =
            self.session.declare_publisher(self.key(kind, peer)).congestion_control(self.congestion).await?;
        self.kept.entry((kind, peer)).or_insert(publisher).put(bytes).await
    }
}
