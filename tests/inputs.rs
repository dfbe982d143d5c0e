//! Inputs by volume (`fuzz_targets.rs`): 10^4 mutated inputs per decoder the network or the
//! disk reaches, each taken as far as the daemon takes it. None may panic; every refusal has a
//! reason, and some inputs of each target must still be accepted (or the mutator only tests
//! the first check).

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test

use swarm_reid_e2e::fuzz::{fuzz, targets};

#[test]
fn ten_thousand_mutated_inputs_per_decoder_never_panic() {
    for t in targets() {
        let o = fuzz(&t, 10_000, 0x5eed);
        println!("{:<30} {} cases, {} accepted, refused {:?}", t.name, o.cases, o.ok, o.refused);
        assert_eq!(o.panics, 0, "{}: {} panics, the first on {:?}", t.name, o.panics, o.first_panic);
        assert!(o.ok >= t.seeds.len() as u64, "{}: the seeds themselves are accepted: {o:?}", t.name);
        assert!(o.refused.values().sum::<u64>() > 1_000, "{}: the mutations are refused: {o:?}", t.name);
        assert!(o.refused.keys().all(|r| !r.is_empty()), "{}: {o:?}", t.name);
    }
}

/// The same seed gives the same inputs and the same outcomes.
#[test]
fn the_mutator_is_deterministic() {
    let t = &targets()[0];
    assert_eq!(fuzz(t, 500, 3), fuzz(t, 500, 3));
    assert_ne!(fuzz(t, 500, 3).refused, fuzz(t, 500, 4).refused);
}
