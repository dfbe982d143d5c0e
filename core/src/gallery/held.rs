//! What each peer is known to hold of this robot's own samples, so that an offer names those
//! rather than sending them again (`ClassSummary::held`).
//!
//! A belief is formed only from what the peer's digest proves, never from having sent:
//! - **An own unknown** still in our buffer whose stamp the digest covers. A chain of unknowns
//!   is a prefix, in stamp order, of the own unknowns buffered when it was built; every chain
//!   that covers this stamp was built while the unknown was buffered (it still is), so every
//!   one carried it.
//! - **The own members of a class sent whole**, once the digest covers the class's birth stamp.
//!   If the class went out whole more than once before that (a stale digest, a lost message),
//!   any one of those sends may be the one that arrived, so only the members every send
//!   carried are believed.
//!
//! A digest that goes backwards (the peer restarted, or forgot us) drops every belief about that
//! peer. Samples the peer observed itself need no belief: their origin names it.
//!
//! Bounded: `MAX_PEERS` peers, `per_peer` samples each (the oldest forgotten first), and
//! `MAX_PENDING` classes sent whole and not yet confirmed per peer. A forgotten belief only costs
//! bytes: the sample is sent again.

use crate::ids::{ClassKey, ObservationId, RobotId};
use crate::offer::{BoundedSet, Tier};
use std::collections::HashMap;

const MAX_PEERS: usize = 256;
const MAX_PENDING: usize = 256;

#[derive(Clone, Debug)]
pub(super) struct PeerHeld {
    peers: HashMap<RobotId, PeerRecord>,
    per_peer: usize,
}

#[derive(Clone, Debug)]
struct PeerRecord {
    /// The peer's digest of our tiers at the last offer built for it.
    after: [u64; 4],
    held: BoundedSet<ObservationId>,
    /// Classes sent whole whose birth the digest did not cover yet: key, birth stamp, and the
    /// own members every such send carried.
    pending: Vec<(ClassKey, u64, Vec<ObservationId>)>,
}

impl PeerHeld {
    pub fn new(per_peer: usize) -> PeerHeld {
        PeerHeld { peers: HashMap::new(), per_peer }
    }

    /// Take in peer `to`'s digest of our tiers before an offer is built for it: confirm what it
    /// covers, and forget everything if it went backwards. `buffered` lists our own unknowns
    /// still in the buffer (id, stamp). False when `to` is one peer too many to track.
    pub fn confirm(
        &mut self,
        to: RobotId,
        after: &[u64; 4],
        buffered: impl Iterator<Item = (ObservationId, u64)>,
    ) -> bool {
        if !self.peers.contains_key(&to) && self.peers.len() >= MAX_PEERS {
            return false;
        }
        let per_peer = self.per_peer;
        let fresh = || PeerRecord { after: [0; 4], held: BoundedSet::new(per_peer), pending: Vec::new() };
        let rec = self.peers.entry(to).or_insert_with(fresh);
        if after.iter().zip(&rec.after).any(|(now, before)| now < before) {
            *rec = fresh();
        }
        rec.after = *after;
        let through = after[Tier::Unknowns.index()];
        for (id, stamp) in buffered {
            if stamp <= through {
                rec.held.insert(id);
            }
        }
        let born_through = after[Tier::NewClass.index()];
        let mut k = 0;
        while k < rec.pending.len() {
            if rec.pending[k].1 <= born_through {
                let (_, _, ids) = rec.pending.swap_remove(k);
                for id in ids {
                    rec.held.insert(id);
                }
            } else {
                k += 1;
            }
        }
        true
    }

    /// Whether peer `to` is known to hold our own sample `id`.
    pub fn holds(&self, to: RobotId, id: ObservationId) -> bool {
        self.peers.get(&to).is_some_and(|r| r.held.contains(&id))
    }

    /// Class `key` (birth stamp `born`) goes to `to` whole, carrying our own samples `ids`.
    pub fn sent_whole(&mut self, to: RobotId, key: ClassKey, born: u64, ids: Vec<ObservationId>) {
        let Some(rec) = self.peers.get_mut(&to) else { return };
        if let Some(p) = rec.pending.iter_mut().find(|p| p.0 == key && p.1 == born) {
            p.2.retain(|id| ids.contains(id));
            return;
        }
        if rec.pending.len() >= MAX_PENDING {
            rec.pending.remove(0);
        }
        rec.pending.push((key, born, ids));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: RobotId = RobotId(7);
    const KEY: ClassKey = ClassKey { origin: RobotId(1), counter: 0 };

    fn ids(v: &[u64]) -> Vec<ObservationId> {
        v.iter().map(|&i| ObservationId(i)).collect()
    }

    #[test]
    fn a_buffered_unknown_is_held_once_the_digest_covers_it() {
        let mut h = PeerHeld::new(100);
        let buffered = || [(ObservationId(1), 3), (ObservationId(2), 5)].into_iter();
        assert!(h.confirm(P, &[0, 0, 0, 4], buffered()));
        assert!(h.holds(P, ObservationId(1)));
        assert!(!h.holds(P, ObservationId(2)), "stamp 5 is beyond the digest");
        assert!(!h.holds(RobotId(8), ObservationId(1)), "beliefs are per peer");
        // Once out of the buffer, an unknown is not confirmed by a later digest.
        assert!(h.confirm(P, &[0, 0, 0, 9], std::iter::empty()));
        assert!(!h.holds(P, ObservationId(2)));
    }

    #[test]
    fn a_class_sent_whole_is_held_once_its_birth_is_covered() {
        let mut h = PeerHeld::new(100);
        h.confirm(P, &[0; 4], std::iter::empty());
        h.sent_whole(P, KEY, 6, ids(&[1, 2, 3]));
        h.confirm(P, &[5, 0, 0, 0], std::iter::empty());
        assert!(!h.holds(P, ObservationId(1)), "not covered yet");
        // Sent again before the digest showed it: only what both sends carried.
        h.sent_whole(P, KEY, 6, ids(&[2, 3, 4]));
        h.confirm(P, &[6, 0, 0, 0], std::iter::empty());
        let held: Vec<bool> = (1..=4).map(|i| h.holds(P, ObservationId(i))).collect();
        assert_eq!(held, [false, true, true, false]);
    }

    #[test]
    fn a_digest_that_goes_backwards_forgets_everything() {
        let mut h = PeerHeld::new(100);
        h.confirm(P, &[0, 0, 0, 4], [(ObservationId(1), 3)].into_iter());
        assert!(h.holds(P, ObservationId(1)));
        h.confirm(P, &[0; 4], std::iter::empty());
        assert!(!h.holds(P, ObservationId(1)), "the peer restarted");
    }

    #[test]
    fn beliefs_are_bounded() {
        let mut h = PeerHeld::new(2);
        h.confirm(P, &[0, 0, 0, 10], (1..=3).map(|i| (ObservationId(i), i)));
        assert!(!h.holds(P, ObservationId(1)), "the oldest forgotten");
        assert!(h.holds(P, ObservationId(3)));
        for p in 0..MAX_PEERS as u32 {
            h.confirm(RobotId(100 + p), &[0; 4], std::iter::empty());
        }
        assert!(!h.confirm(RobotId(9999), &[0; 4], std::iter::empty()), "one peer too many");
        h.sent_whole(RobotId(9999), KEY, 1, ids(&[1]));
        assert!(!h.holds(RobotId(9999), ObservationId(1)));
    }
}
