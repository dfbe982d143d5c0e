//! The lockstep step as a state machine: messages and time in, [`Action`]s out, no I/O.
//!
//! The world is the time master:
//! 1. `Step(t)` from the world: pose and observations. Publish `Beacon(t)`.
//! 2. Wait for `Beacon(t)` from every robot the world lists as live (and zenoh's liveliness
//!    still shows); then [`Action::Run`]: the node applies the beacons through its radio gate,
//!    takes the observations and makes its offers; every live peer gets one `Exchange(t)`
//!    message, with the offer or empty, so that it knows when it has everything.
//! 3. Wait for `Exchange(t)` from every live peer whose beacon did not say that none comes
//!    (`no_exchange`: its node could not offer us anything in this step, and it sends us no
//!    exchange message); then [`Action::Finish`]: merge the offers in sender order, and `Ack(t)`
//!    to the world. Between a meeting's offers (every exchange period) no exchange message
//!    crosses at all, and a step is one round of beacons, not two rounds.
//!
//! The runtime decides `no_exchange` per recipient ([`swarm_reid_core::Node::sends_nothing_to`])
//! and sends no exchange message to a peer it told so.
//!
//! This is the order the in-process swarm computes in (all beacons, all steps, all merges), so
//! both give the same galleries; every message carries its step, so arrival order across keys
//! and peers does not matter. Messages up to [`EARLY_STEPS`] ahead are kept; older ones are
//! dropped. A wait that expires goes on without the peers still missing
//! ([`Action::Late`]), and a peer whose liveliness token goes is not waited for. Step 0 is a
//! probe: beacons only, no node, repeated by the world until every robot hears every other; a
//! probe after steps means the world started a new run ([`Action::NewRun`]).

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;
use swarm_reid_proto as wire;
use tokio::time::Instant;

/// Steps ahead of the current one whose early messages are kept.
pub const EARLY_STEPS: u64 = 4;

/// How long a probe waits for its beacons.
pub const PROBE_WAIT: Duration = Duration::from_millis(300);

/// What the daemon must do, in order.
#[derive(Debug, PartialEq)]
pub enum Action {
    /// The world started a new run: forget the peers (their meetings belong to the old run).
    NewRun,
    /// Send this robot's beacon of `step` (with the digest as it stands now) to each of `to`:
    /// the peers the world lists for this step (those in reach).
    Beacon { step: u64, now_us: u64, pose: wire::Pose, to: Vec<u32> },
    /// The wait of `step` expired without these peers.
    Late { step: u64, peers: Vec<u32> },
    /// The probe is over: acknowledge step 0 with the peers not heard.
    ProbeDone { missed: Vec<u32> },
    /// Every beacon of `step` is in: set the pose, apply `beacons` (sender order), run the node's
    /// step on `observations`, and send one exchange message to each of `peers`.
    Run {
        step: u64,
        now_us: u64,
        pose: wire::Pose,
        observations: Vec<wire::Observation>,
        beacons: Vec<wire::Beacon>,
        peers: Vec<u32>,
    },
    /// Every exchange of `step` is in: merge `exchanges` (sender order), then acknowledge with
    /// the peers missed. `started` is when the step arrived.
    Finish { step: u64, now_us: u64, exchanges: Vec<wire::Exchange>, missed: Vec<u32>, started: Instant },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Beacons,
    Exchanges,
}

/// The step in progress.
#[derive(Debug)]
struct Open {
    step: u64,
    now_us: u64,
    pose: wire::Pose,
    observations: Vec<wire::Observation>,
    live: Vec<u32>,
    started: Instant,
    deadline: Instant,
    phase: Phase,
    waiting: BTreeSet<u32>,
    missed: BTreeSet<u32>,
}

/// The lockstep protocol of one robot.
#[derive(Debug)]
pub struct Lockstep {
    me: u32,
    wait: Duration,
    /// Peers whose liveliness token is up.
    alive: BTreeSet<u32>,
    last_done: u64,
    open: Option<Open>,
    beacons: BTreeMap<u64, BTreeMap<u32, wire::Beacon>>,
    exchanges: BTreeMap<u64, BTreeMap<u32, wire::Exchange>>,
}

impl Lockstep {
    /// `wait`: how long a step waits for a peer's message.
    pub fn new(me: u32, wait: Duration) -> Lockstep {
        Lockstep {
            me,
            wait,
            alive: BTreeSet::new(),
            last_done: 0,
            open: None,
            beacons: BTreeMap::new(),
            exchanges: BTreeMap::new(),
        }
    }

    /// The last step finished (0 before the first).
    pub fn last_done(&self) -> u64 {
        self.last_done
    }

    /// A step is open.
    #[cfg(test)]
    pub fn is_open(&self) -> bool {
        self.open.is_some()
    }

    /// When the open step stops waiting.
    pub fn deadline(&self) -> Option<Instant> {
        self.open.as_ref().map(|o| o.deadline)
    }

    /// A peer's liveliness token appeared.
    pub fn peer_alive(&mut self, peer: u32) {
        if peer != self.me {
            self.alive.insert(peer);
        }
    }

    /// A peer's liveliness token went: it is not waited for any more.
    pub fn peer_gone(&mut self, peer: u32, now: Instant) -> Vec<Action> {
        self.alive.remove(&peer);
        if let Some(o) = self.open.as_mut()
            && o.waiting.remove(&peer)
        {
            o.missed.insert(peer);
        }
        self.advance(now)
    }

    /// A step from the world.
    pub fn step(&mut self, s: wire::Step, now: Instant) -> Vec<Action> {
        let mut out = Vec::new();
        if s.step == 0 && self.last_done > 0 {
            // A probe after steps: the world started a new run (this daemon outlived the last
            // one, or was restarted into a new one). Its step numbers start again.
            tracing::info!(after = self.last_done, "a new run of the world begins");
            self.last_done = 0;
            self.open = None;
            self.beacons.clear();
            self.exchanges.clear();
            out.push(Action::NewRun);
        }
        let probe = s.step == 0 && self.last_done == 0;
        if !probe && s.step <= self.last_done {
            return out; // a repeat of a step already done
        }
        if let Some(o) = &self.open {
            if o.step == s.step && !probe {
                return out;
            }
            // A new step while one is open: the world gave up on this one; go on with the new.
            tracing::warn!(open = o.step, new = s.step, "a step arrived before the open one finished");
        }
        let to = s.live.iter().copied().filter(|&p| p != self.me).collect();
        out.push(Action::Beacon { step: s.step, now_us: s.now_us, pose: s.pose, to });
        let peers = s.live.iter().copied().filter(|&p| p != self.me);
        let (waiting, missed): (BTreeSet<u32>, BTreeSet<u32>) = peers.partition(|p| self.alive.contains(p));
        let wait = if probe { PROBE_WAIT } else { self.wait };
        self.open = Some(Open {
            step: s.step,
            now_us: s.now_us,
            pose: s.pose,
            observations: s.observations,
            live: s.live,
            started: now,
            deadline: now + wait,
            phase: Phase::Beacons,
            waiting,
            missed,
        });
        // A probe's beacons that arrived before this step do count: any beacon from a peer
        // proves the link (the previous round's were consumed when it finished).
        out.extend(self.advance(now));
        out
    }

    /// A peer's beacon (never our own).
    pub fn beacon(&mut self, b: wire::Beacon, now: Instant) -> Vec<Action> {
        let fresh = b.step > self.last_done && b.step <= self.last_done + EARLY_STEPS;
        let probe = b.step == 0 && self.last_done == 0;
        if (fresh || probe) && b.from != self.me {
            self.beacons.entry(b.step).or_default().insert(b.from, b);
        }
        self.advance(now)
    }

    /// A peer's exchange message addressed to this robot.
    pub fn exchange(&mut self, x: wire::Exchange, now: Instant) -> Vec<Action> {
        if x.to == self.me && x.step > self.last_done && x.step <= self.last_done + EARLY_STEPS {
            self.exchanges.entry(x.step).or_default().insert(x.from, x);
        }
        self.advance(now)
    }

    /// The deadline passed: go on without the peers still missing.
    pub fn expire(&mut self, now: Instant) -> Vec<Action> {
        let mut out = Vec::new();
        if let Some(o) = self.open.as_mut()
            && now >= o.deadline
        {
            let late = std::mem::take(&mut o.waiting);
            if !late.is_empty() {
                out.push(Action::Late { step: o.step, peers: late.iter().copied().collect() });
            }
            o.missed.extend(late);
        }
        out.extend(self.advance(now));
        out
    }

    /// Move the open step forward as far as what has arrived allows.
    fn advance(&mut self, now: Instant) -> Vec<Action> {
        let mut out = Vec::new();
        loop {
            let Some(o) = self.open.as_mut() else { return out };
            let have = match o.phase {
                Phase::Beacons => self.beacons.get(&o.step).map(|m| m.keys().copied().collect::<Vec<_>>()),
                Phase::Exchanges => self.exchanges.get(&o.step).map(|m| m.keys().copied().collect()),
            };
            for p in have.unwrap_or_default() {
                o.waiting.remove(&p);
            }
            if !o.waiting.is_empty() {
                return out;
            }
            match o.phase {
                Phase::Beacons => out.push(self.beacons_in(now)),
                Phase::Exchanges => {
                    out.push(self.exchanges_in());
                    return out;
                }
            }
        }
    }

    fn beacons_in(&mut self, now: Instant) -> Action {
        let o = self.open.as_mut().expect("called with a step open");
        let mut beacons = self.beacons.remove(&o.step).unwrap_or_default();
        // Only the peers the world lists (in reach): another's beacon, sent to everyone by an
        // older or foreign sender, is not this step's.
        beacons.retain(|p, _| o.live.contains(p));
        if o.step == 0 {
            // The probe: no node, just who was heard.
            let live = o.live.iter().copied().filter(|p| *p != self.me && !beacons.contains_key(p));
            let missed: BTreeSet<u32> = o.missed.iter().copied().chain(live).collect();
            self.open = None;
            return Action::ProbeDone { missed: missed.into_iter().collect() };
        }
        let peers: Vec<u32> = o.live.iter().copied().filter(|&p| p != self.me && self.alive.contains(&p)).collect();
        o.phase = Phase::Exchanges;
        // A peer whose beacon said no exchange comes is not waited for.
        let comes = |p: &u32| !beacons.get(p).is_some_and(|b| b.no_exchange);
        o.waiting = peers.iter().copied().filter(|p| !o.missed.contains(p) && comes(p)).collect();
        o.deadline = now + self.wait;
        Action::Run {
            step: o.step,
            now_us: o.now_us,
            pose: o.pose,
            observations: std::mem::take(&mut o.observations),
            beacons: beacons.into_values().collect(),
            peers,
        }
    }

    fn exchanges_in(&mut self) -> Action {
        let o = self.open.take().expect("called with a step open");
        let exchanges = self.exchanges.remove(&o.step).unwrap_or_default();
        // Drop what is older than the next step.
        self.beacons.retain(|&s, _| s > o.step);
        self.exchanges.retain(|&s, _| s > o.step);
        self.last_done = o.step;
        Action::Finish {
            step: o.step,
            now_us: o.now_us,
            exchanges: exchanges.into_values().collect(),
            missed: o.missed.into_iter().collect(),
            started: o.started,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const WAIT: Duration = Duration::from_secs(5);

    fn step(step: u64, live: &[u32]) -> wire::Step {
        wire::Step {
            step,
            now_us: step * 200_000,
            pose: wire::Pose::default(),
            observations: Vec::new(),
            live: live.to_vec(),
        }
    }

    fn beacon(from: u32, step: u64) -> wire::Beacon {
        wire::Beacon {
            from,
            step,
            now_us: step * 200_000,
            pose: wire::Pose::default(),
            digest: Vec::new(),
            no_exchange: false,
        }
    }

    fn exchange(from: u32, to: u32, step: u64) -> wire::Exchange {
        wire::Exchange { from, to, step, offer: None }
    }

    /// Robot 1 of {1, 2, 3}, both peers alive.
    fn machine() -> Lockstep {
        let mut m = Lockstep::new(1, WAIT);
        m.peer_alive(2);
        m.peer_alive(3);
        m.peer_alive(1); // our own token: never waited for
        m
    }

    fn kinds(actions: &[Action]) -> Vec<&'static str> {
        actions
            .iter()
            .map(|a| match a {
                Action::NewRun => "new_run",
                Action::Beacon { .. } => "beacon",
                Action::Late { .. } => "late",
                Action::ProbeDone { .. } => "probe_done",
                Action::Run { .. } => "run",
                Action::Finish { .. } => "finish",
            })
            .collect()
    }

    #[test]
    fn a_step_waits_for_every_beacon_then_every_exchange() {
        let (mut m, t) = (machine(), Instant::now());
        assert_eq!(kinds(&m.step(step(1, &[1, 2, 3]), t)), ["beacon"]);
        assert!(m.beacon(beacon(2, 1), t).is_empty());
        let run = m.beacon(beacon(3, 1), t);
        let [Action::Run { step: 1, beacons, peers, .. }] = &run[..] else { panic!("{run:?}") };
        assert_eq!(beacons.iter().map(|b| b.from).collect::<Vec<_>>(), [2, 3]);
        assert_eq!(peers, &[2, 3]);
        assert!(m.exchange(exchange(3, 1, 1), t).is_empty());
        let fin = m.exchange(exchange(2, 1, 1), t);
        let [Action::Finish { step: 1, exchanges, missed, .. }] = &fin[..] else { panic!("{fin:?}") };
        // Sender order, whatever the arrival order.
        assert_eq!(exchanges.iter().map(|x| x.from).collect::<Vec<_>>(), [2, 3]);
        assert!(missed.is_empty());
        assert_eq!(m.last_done(), 1);
        assert!(!m.is_open());
    }

    /// A peer whose beacon says no exchange comes is not waited for in the exchange round: with
    /// every peer saying so, the step finishes as its beacons are in; with one, only the other is
    /// waited for.
    #[test]
    fn a_peer_that_sends_no_exchange_is_not_waited_for() {
        let (mut m, t) = (machine(), Instant::now());
        let quiet = |from, step| wire::Beacon { no_exchange: true, ..beacon(from, step) };
        assert_eq!(kinds(&m.step(step(1, &[1, 2, 3]), t)), ["beacon"]);
        assert!(m.beacon(quiet(2, 1), t).is_empty());
        let done = m.beacon(quiet(3, 1), t);
        assert_eq!(kinds(&done), ["run", "finish"]);
        let Action::Finish { exchanges, missed, .. } = &done[1] else { panic!("{done:?}") };
        assert!(exchanges.is_empty() && missed.is_empty());
        // One of the two quiet: the step waits for the other's exchange alone.
        assert_eq!(kinds(&m.step(step(2, &[1, 2, 3]), t)), ["beacon"]);
        assert!(m.beacon(quiet(2, 2), t).is_empty());
        let run = m.beacon(beacon(3, 2), t);
        let [Action::Run { peers, .. }] = &run[..] else { panic!("{run:?}") };
        // (Whom this robot sends to is the runtime's choice, from what it told each.)
        assert_eq!(peers, &[2, 3]);
        let fin = m.exchange(exchange(3, 1, 2), t);
        assert_eq!(kinds(&fin), ["finish"]);
        assert_eq!(m.last_done(), 2);
    }

    #[test]
    fn early_messages_are_kept_and_used_when_their_step_comes() {
        let (mut m, t) = (machine(), Instant::now());
        for p in [2, 3] {
            assert!(m.beacon(beacon(p, 1), t).is_empty());
            assert!(m.exchange(exchange(p, 1, 1), t).is_empty());
        }
        // Everything of step 1 is already here: the step runs through at once.
        assert_eq!(kinds(&m.step(step(1, &[1, 2, 3]), t)), ["beacon", "run", "finish"]);
        // Too far ahead: dropped, so step 6 waits.
        assert!(m.beacon(beacon(2, 1 + EARLY_STEPS + 1), t).is_empty());
        assert!(m.beacon(beacon(3, 6), t).is_empty());
        for s in 2..6 {
            for p in [2, 3] {
                m.beacon(beacon(p, s), t);
                m.exchange(exchange(p, 1, s), t);
            }
            assert_eq!(kinds(&m.step(step(s, &[1, 2, 3]), t)), ["beacon", "run", "finish"], "step {s}");
        }
        assert_eq!(kinds(&m.step(step(6, &[1, 2, 3]), t)), ["beacon"]);
    }

    #[test]
    fn stale_repeated_and_misaddressed_messages_change_nothing() {
        let (mut m, t) = (machine(), Instant::now());
        m.step(step(1, &[1, 2, 3]), t);
        m.beacon(beacon(2, 1), t);
        m.beacon(beacon(3, 1), t);
        m.exchange(exchange(2, 1, 1), t);
        assert_eq!(kinds(&m.exchange(exchange(3, 1, 1), t)), ["finish"]);
        // A repeat of step 1, its late duplicates, and an exchange meant for robot 4.
        assert!(m.step(step(1, &[1, 2, 3]), t).is_empty());
        assert!(m.beacon(beacon(2, 1), t).is_empty());
        assert!(m.exchange(exchange(2, 1, 1), t).is_empty());
        m.step(step(2, &[1, 2, 3]), t);
        m.beacon(beacon(2, 2), t);
        m.beacon(beacon(3, 2), t);
        m.exchange(exchange(2, 4, 2), t);
        assert!(m.exchange(exchange(3, 1, 2), t).is_empty(), "robot 2's exchange to robot 4 is not robot 2's to us");
        assert_eq!(kinds(&m.exchange(exchange(2, 1, 2), t)), ["finish"]);
        // Our own beacon echoed back is not a peer's.
        let mut lone = Lockstep::new(1, WAIT);
        lone.peer_alive(2);
        lone.step(step(1, &[1, 2]), t);
        assert!(lone.beacon(beacon(1, 1), t).is_empty());
    }

    #[test]
    fn a_missing_peer_is_waited_for_until_the_deadline_then_missed() {
        let (mut m, t) = (machine(), Instant::now());
        m.step(step(1, &[1, 2, 3]), t);
        m.beacon(beacon(2, 1), t);
        assert_eq!(m.deadline(), Some(t + WAIT));
        // Before the deadline nothing moves.
        assert!(m.expire(t + WAIT / 2).is_empty());
        let late = m.expire(t + WAIT);
        assert_eq!(kinds(&late), ["late", "run"]);
        assert_eq!(late[0], Action::Late { step: 1, peers: vec![3] });
        let Action::Run { peers, .. } = &late[1] else { unreachable!() };
        // Robot 3 still gets our exchange message (it may only be slow), but is not waited for.
        assert_eq!(peers, &[2, 3]);
        let fin = m.exchange(exchange(2, 1, 1), t + WAIT);
        let [Action::Finish { missed, .. }] = &fin[..] else { panic!("{fin:?}") };
        assert_eq!(missed, &[3]);
    }

    #[test]
    fn a_dead_peer_is_not_waited_for() {
        let (mut m, t) = (machine(), Instant::now());
        m.peer_gone(3, t);
        // Listed live by the world, but its token is gone: missed from the start.
        m.step(step(1, &[1, 2, 3]), t);
        let run = m.beacon(beacon(2, 1), t);
        let [Action::Run { peers, .. }] = &run[..] else { panic!("{run:?}") };
        assert_eq!(peers, &[2]);
        // Robot 2 dies while we wait for its exchange: the step finishes without it.
        let fin = m.peer_gone(2, t);
        let [Action::Finish { missed, .. }] = &fin[..] else { panic!("{fin:?}") };
        assert_eq!(missed, &[2, 3]);
        // Back: waited for again.
        m.peer_alive(2);
        m.step(step(2, &[1, 2]), t);
        assert!(m.is_open());
        assert_eq!(kinds(&m.beacon(beacon(2, 2), t)), ["run"]);
    }

    #[test]
    fn the_probe_reports_who_was_not_heard_and_a_late_probe_starts_a_new_run() {
        let (mut m, t) = (machine(), Instant::now());
        // A beacon that arrived before the probe step counts.
        m.beacon(beacon(2, 0), t);
        assert_eq!(kinds(&m.step(step(0, &[1, 2, 3]), t)), ["beacon"]);
        assert_eq!(m.deadline(), Some(t + PROBE_WAIT));
        assert_eq!(
            m.expire(t + PROBE_WAIT),
            [Action::Late { step: 0, peers: vec![3] }, Action::ProbeDone { missed: vec![3] }]
        );
        // A repeated probe, now everyone heard.
        m.beacon(beacon(2, 0), t);
        m.beacon(beacon(3, 0), t);
        assert_eq!(m.step(step(0, &[1, 2, 3]), t)[1], Action::ProbeDone { missed: vec![] });
        for p in [2, 3] {
            m.beacon(beacon(p, 1), t);
            m.exchange(exchange(p, 1, 1), t);
        }
        m.step(step(1, &[1, 2, 3]), t);
        assert_eq!(m.last_done(), 1);
        // The world starts over: step numbers begin again.
        assert_eq!(kinds(&m.step(step(0, &[1, 2, 3]), t)), ["new_run", "beacon"]);
        assert_eq!(m.last_done(), 0);
    }

    #[test]
    fn a_new_step_replaces_an_open_one() {
        let (mut m, t) = (machine(), Instant::now());
        m.step(step(1, &[1, 2, 3]), t);
        // The world gave up on step 1 and sends step 2.
        assert_eq!(kinds(&m.step(step(2, &[1, 2]), t)), ["beacon"]);
        let run = m.beacon(beacon(2, 2), t);
        assert!(matches!(&run[..], [Action::Run { step: 2, .. }]), "{run:?}");
    }
}
