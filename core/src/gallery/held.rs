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
    /// Through which stamp our buffered unknowns are all in `held` (while it has forgotten
    /// nothing): the digest's, as far as we had published then.
    unknowns_held_through: u64,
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
    /// covers, and forget everything if it went backwards. `buffered_after(s)` lists our own
    /// unknowns still in the buffer (id, stamp) with a stamp above `s`, and `published` is the
    /// highest unknown stamp we have given out. False when `to` is one peer too many to track.
    ///
    /// An own unknown buffered now whose stamp is no later than both the last digest's and what
    /// we had published then was buffered then too (a stamp is given as a sample is buffered,
    /// and it never comes back), so it was taken in then: only the later ones need a look, as
    /// long as the set has forgotten nothing. The same samples are held as after a look at all.
    pub fn confirm<I: Iterator<Item = (ObservationId, u64)>>(
        &mut self,
        to: RobotId,
        after: &[u64; 4],
        published: u64,
        buffered_after: impl FnOnce(u64) -> I,
    ) -> bool {
        if !self.peers.contains_key(&to) && self.peers.len() >= MAX_PEERS {
            return false;
        }
        let per_peer = self.per_peer;
        let fresh = || PeerRecord {
            after: [0; 4],
            unknowns_held_through: 0,
            held: BoundedSet::new(per_peer),
            pending: Vec::new(),
        };
        let rec = self.peers.entry(to).or_insert_with(fresh);
        if after.iter().zip(&rec.after).any(|(now, before)| now < before) {
            *rec = fresh();
        }
        rec.after = *after;
        let through = after[Tier::Unknowns.index()];
        let from = if rec.held.has_forgotten() { 0 } else { rec.unknowns_held_through };
        for (id, stamp) in buffered_after(from) {
            if stamp <= through {
                rec.held.insert(id);
            }
        }
        rec.unknowns_held_through = through.min(published);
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
    use crate::synth::SplitMix64;

    const P: RobotId = RobotId(7);
    const KEY: ClassKey = ClassKey { origin: RobotId(1), counter: 0 };

    fn ids(v: &[u64]) -> Vec<ObservationId> {
        v.iter().map(|&i| ObservationId(i)).collect()
    }

    /// `confirm` of a buffer listing (id, stamp), stamps at most `published`.
    fn confirm(h: &mut PeerHeld, to: RobotId, after: [u64; 4], published: u64, buffered: &[(u64, u64)]) -> bool {
        let listed = |from: u64| buffered.iter().filter(move |e| e.1 > from).map(|&(i, s)| (ObservationId(i), s));
        h.confirm(to, &after, published, listed)
    }

    const NONE: &[(u64, u64)] = &[];

    #[test]
    fn a_buffered_unknown_is_held_once_the_digest_covers_it() {
        let mut h = PeerHeld::new(100);
        let buffered = [(1, 3), (2, 5)];
        assert!(confirm(&mut h, P, [0, 0, 0, 4], 5, &buffered));
        assert!(h.holds(P, ObservationId(1)));
        assert!(!h.holds(P, ObservationId(2)), "stamp 5 is beyond the digest");
        assert!(!h.holds(RobotId(8), ObservationId(1)), "beliefs are per peer");
        // Once out of the buffer, an unknown is not confirmed by a later digest.
        assert!(confirm(&mut h, P, [0, 0, 0, 9], 9, NONE));
        assert!(!h.holds(P, ObservationId(2)));
    }

    #[test]
    fn a_class_sent_whole_is_held_once_its_birth_is_covered() {
        let mut h = PeerHeld::new(100);
        confirm(&mut h, P, [0; 4], 0, NONE);
        h.sent_whole(P, KEY, 6, ids(&[1, 2, 3]));
        confirm(&mut h, P, [5, 0, 0, 0], 0, NONE);
        assert!(!h.holds(P, ObservationId(1)), "not covered yet");
        // Sent again before the digest showed it: only what both sends carried.
        h.sent_whole(P, KEY, 6, ids(&[2, 3, 4]));
        confirm(&mut h, P, [6, 0, 0, 0], 0, NONE);
        let held: Vec<bool> = (1..=4).map(|i| h.holds(P, ObservationId(i))).collect();
        assert_eq!(held, [false, true, true, false]);
    }

    #[test]
    fn a_digest_that_goes_backwards_forgets_everything() {
        let mut h = PeerHeld::new(100);
        confirm(&mut h, P, [0, 0, 0, 4], 3, &[(1, 3)]);
        assert!(h.holds(P, ObservationId(1)));
        confirm(&mut h, P, [0; 4], 3, &[(1, 3)]);
        assert!(!h.holds(P, ObservationId(1)), "the peer restarted");
        confirm(&mut h, P, [0, 0, 0, 3], 3, &[(1, 3)]);
        assert!(h.holds(P, ObservationId(1)), "covered again after the restart");
    }

    #[test]
    fn beliefs_are_bounded() {
        let mut h = PeerHeld::new(2);
        confirm(&mut h, P, [0, 0, 0, 10], 10, &[(1, 1), (2, 2), (3, 3)]);
        assert!(!h.holds(P, ObservationId(1)), "the oldest forgotten");
        assert!(h.holds(P, ObservationId(3)));
        for p in 0..MAX_PEERS as u32 {
            confirm(&mut h, RobotId(100 + p), [0; 4], 0, NONE);
        }
        assert!(!confirm(&mut h, RobotId(9999), [0; 4], 0, NONE), "one peer too many");
        h.sent_whole(RobotId(9999), KEY, 1, ids(&[1]));
        assert!(!h.holds(RobotId(9999), ObservationId(1)));
    }

    /// Looking only at the unknowns after the last digest holds what a look at every buffered
    /// one holds, through pushes, removals, digests that go forwards, stand still, run ahead of
    /// what was published or go backwards, classes sent whole, and a bound that forgets.
    #[test]
    fn a_look_after_the_last_digest_holds_what_a_look_at_all_holds() {
        let mut rng = SplitMix64::new(11);
        for case in 0..200 {
            let per_peer = if case % 3 == 0 { 1 + rng.below(12) } else { 1000 };
            let (mut after_last, mut every) = (PeerHeld::new(per_peer), PeerHeld::new(per_peer));
            let mut buffer: Vec<(u64, u64)> = Vec::new();
            let (mut next_id, mut published, mut digest) = (0u64, 0u64, 0u64);
            for step in 0..60 {
                for _ in 0..rng.below(4) {
                    published += 1;
                    next_id += 1;
                    buffer.push((next_id, published));
                }
                if rng.below(3) == 0 && !buffer.is_empty() {
                    buffer.remove(rng.below(buffer.len()));
                }
                digest = match rng.below(8) {
                    0 => digest.saturating_sub(1 + rng.below(4) as u64),
                    1 => published + 1 + rng.below(3) as u64,
                    2 => digest,
                    _ => (digest + rng.below(4) as u64).min(published),
                };
                if rng.below(5) == 0 {
                    let members: Vec<u64> = (0..3).map(|_| 1 + rng.below(next_id.max(1) as usize) as u64).collect();
                    after_last.sent_whole(P, KEY, step, ids(&members));
                    every.sent_whole(P, KEY, step, ids(&members));
                }
                let tiers = [step.min(digest), 0, 0, digest];
                confirm(&mut after_last, P, tiers, published, &buffer);
                let all = buffer.iter().map(|&(i, s)| (ObservationId(i), s));
                every.confirm(P, &tiers, published, |_| all);
                for id in 1..=next_id {
                    let o = ObservationId(id);
                    assert_eq!(after_last.holds(P, o), every.holds(P, o), "case {case}, step {step}, id {id}");
                }
            }
        }
    }
}
