//! Stage-by-stage tests of the Swarm-ReID gallery on small hand-built cases.

#![allow(clippy::explicit_counter_loop)] // ids counted by hand read clearer here

use super::*;
use crate::config::Precision;
use crate::kernels;
use crate::offer::{Chunk, ClassSummary, Embedding, Item, SharedSample, Tier};
use crate::sample::RejectReason;

pub(crate) fn meta(id: u64, origin: u32, joints: u8) -> SampleMeta {
    SampleMeta {
        id: ObservationId(id),
        origin: RobotId(origin),
        joints_visible: joints,
        observed_at: SimTime(id),
        track: None,
    }
}

fn obs(v: Vec<f32>, id: u64) -> Observation {
    Observation { embedding: v, meta: meta(id, 1, 17) }
}

/// A unit vector at `deg` degrees in the plane of axes `a` and `b` of a `dim`-d space.
fn at(dim: usize, a: usize, b: usize, deg: f32) -> Vec<f32> {
    let mut v = vec![0.0; dim];
    let r = deg.to_radians();
    v[a] = r.cos();
    v[b] += r.sin();
    v
}

fn small_cfg() -> GalleryConfig {
    GalleryConfig { min_class_size: 3, min_classes: 2, cluster_every: 4, ..GalleryConfig::default() }
}

fn gallery(cfg: GalleryConfig) -> SwarmReidGallery {
    cfg.validate().unwrap();
    SwarmReidGallery::new(RobotId(1), 4, cfg, ExchangeConfig::default())
}

/// Feed two people (axes 0 and 1, a few degrees of jitter) until initialisation ends.
fn two_people(g: &mut SwarmReidGallery) -> u64 {
    let mut id = 0;
    for k in 0..3 {
        for axis in [0, 1] {
            g.observe(SimTime(id), obs(at(4, axis, 2, k as f32 * 2.0), id));
            id += 1;
        }
    }
    id
}

/// Robot 2's gallery of the two people of [`two_people`], seen from its own angle.
fn robot_two_with_the_same_two_people() -> SwarmReidGallery {
    let mut b = SwarmReidGallery::new(RobotId(2), 4, small_cfg(), ExchangeConfig::default());
    let mut id = 1000;
    for k in 0..3 {
        for axis in [0, 1] {
            b.observe(SimTime(id), Observation { embedding: at(4, axis, 3, 1.0 + k as f32), meta: meta(id, 2, 17) });
            id += 1;
        }
    }
    b
}

#[test]
fn two_well_separated_people_become_two_classes() {
    let mut g = gallery(small_cfg());
    two_people(&mut g);
    assert!(g.initialised());
    assert_eq!(g.class_count(), 2);
    let snap = g.snapshot();
    assert_eq!(snap.classes[0].members.len(), 3);
    // Observation ids alternate between the people: even ids are person 0.
    assert!(snap.classes[0].members.iter().all(|m| m.id.0 % 2 == 0));
    assert!(snap.classes[1].members.iter().all(|m| m.id.0 % 2 == 1));
    // A new sample of person 1 is classified into its class.
    let d = g.observe(SimTime(100), obs(at(4, 1, 3, 3.0), 100));
    assert!(matches!(d, Decision::Accepted { class, .. } if class == snap.classes[1].key), "{d:?}");
}

#[test]
fn a_sample_halfway_between_two_classes_goes_to_the_unknowns() {
    let mut g = gallery(small_cfg());
    two_people(&mut g);
    let mut half = vec![1.0, 1.0, 0.0, 0.0];
    kernels::normalize(&mut half);
    let d = g.observe(SimTime(50), obs(half, 50));
    assert_eq!(d, Decision::Unknown { buffered: true });
    assert_eq!(g.unknown_len(), 1);
}

#[test]
fn a_low_quality_unknown_is_classified_but_not_buffered() {
    let mut g = gallery(small_cfg());
    two_people(&mut g);
    let mut half = vec![1.0, 1.0, 0.0, 0.0];
    kernels::normalize(&mut half);
    let d = g.observe(SimTime(50), Observation { embedding: half, meta: meta(50, 1, 5) });
    assert_eq!(d, Decision::Unknown { buffered: false });
    assert_eq!(g.unknown_len(), 0);
    let d = g.observe(SimTime(51), Observation { embedding: at(4, 0, 2, 1.0), meta: meta(51, 1, 0) });
    assert_eq!(d, Decision::Filtered);
}

#[test]
fn unknowns_cluster_into_a_new_class() {
    let mut g = gallery(small_cfg());
    let mut id = two_people(&mut g);
    // A third person on axis 3: four close samples trigger clustering (cluster_every = 4).
    for k in 0..4 {
        let d = g.observe(SimTime(id), obs(at(4, 3, 2, k as f32), id));
        assert!(matches!(d, Decision::Unknown { buffered: true }), "{d:?}");
        id += 1;
    }
    assert_eq!(g.class_count(), 3);
    assert_eq!(g.unknown_len(), 0);
    assert_eq!(g.stats().classes_created, 3);
}

#[test]
fn a_cluster_close_to_a_class_is_merged_into_it() {
    let mut g = gallery(GalleryConfig { tau: 1e6, alpha_merge: 0.1, ..small_cfg() });
    let mut id = two_people(&mut g);
    // tau is huge, so nothing is accepted: samples near person 0 go to the unknowns, cluster,
    // and Eq. 5 finds them within alpha of class 0.
    for k in 0..4 {
        g.observe(SimTime(id), obs(at(4, 0, 3, 1.0 + k as f32), id));
        id += 1;
    }
    assert_eq!(g.class_count(), 2);
    assert_eq!(g.stats().clusters_merged, 1);
    assert_eq!(g.snapshot().classes[0].members.len(), 7);
}

#[test]
fn dbscan_noise_is_deleted_small_clusters_wait() {
    let cfg = GalleryConfig { min_class_size: 3, min_classes: 2, cluster_every: 3, ..GalleryConfig::default() };
    let mut g = gallery(cfg);
    let mut id = two_people(&mut g);
    // Two close samples on axis 3 (a cluster of 2 < min_class_size) and one lone sample
    // between axes 2 and 3 (noise).
    let mut lone = vec![0.0, 0.0, 1.0, 1.0];
    kernels::normalize(&mut lone);
    for v in [at(4, 3, 2, -30.0), at(4, 3, 2, -31.0), lone] {
        g.observe(SimTime(id), obs(v, id));
        id += 1;
    }
    assert_eq!(g.stats().clustering_runs, 1);
    assert_eq!(g.stats().noise_deleted, 1);
    assert_eq!(g.unknown_len(), 2);
}

#[test]
fn initialisation_times_out_for_a_lone_person() {
    let cfg = GalleryConfig { min_class_size: 3, min_classes: 20, init_timeout_secs: 10.0, ..GalleryConfig::default() };
    let mut g = gallery(cfg);
    for k in 0..5u64 {
        g.observe(SimTime::from_secs_f64(k as f64), obs(at(4, 0, 1, k as f32), k));
    }
    assert!(!g.initialised());
    g.observe(SimTime::from_secs_f64(11.0), obs(at(4, 0, 1, 0.5), 5));
    assert!(g.initialised());
    assert_eq!(g.class_count(), 1);
}

#[test]
fn invalid_samples_are_rejected_and_counted() {
    let mut g = gallery(small_cfg());
    let cases = [
        (vec![1.0, 0.0, 0.0], 17, RejectReason::WrongDimension),
        (vec![f32::NAN, 0.0, 0.0, 0.0], 17, RejectReason::NonFinite),
        (vec![f32::INFINITY, 0.0, 0.0, 0.0], 17, RejectReason::NonFinite),
        (vec![0.0; 4], 17, RejectReason::ZeroNorm),
        (vec![1.0, 0.0, 0.0, 0.0], 18, RejectReason::JointsOutOfRange),
    ];
    for (i, (v, joints, reason)) in cases.into_iter().enumerate() {
        let d = g.observe(SimTime(0), Observation { embedding: v, meta: meta(i as u64, 1, joints) });
        assert_eq!(d, Decision::Rejected(reason));
    }
    assert_eq!(g.stats().rejected.total(), 5);
    assert_eq!(g.stats().rejected.get(RejectReason::NonFinite), 2);
    // Huge finite values are normalised, not overflowed.
    let d = g.observe(SimTime(0), Observation { embedding: vec![f32::MAX, f32::MAX, 0.0, 0.0], meta: meta(9, 1, 17) });
    assert_eq!(d, Decision::Candidate);
}

/// One class only: the entropy term and the diversity term's weight (ln 1) vanish, every
/// score is 0, and the reference takes the first: the oldest member. Members at 0, 30, 33 and
/// 90 degrees arrive in that order; the 0-degree one goes, though the 30/33 pair is the most
/// redundant.
#[test]
fn eviction_with_one_class_drops_the_oldest_member() {
    let mut g = gallery(GalleryConfig { memory_per_class: 3, ..small_cfg() });
    let i = g.new_class(ClassKey { origin: RobotId(1), counter: 0 }, ClassKey { origin: RobotId(1), counter: 0 });
    let mut data = Vec::new();
    let mut metas = Vec::new();
    for (k, deg) in [0.0, 30.0, 33.0, 90.0].into_iter().enumerate() {
        data.extend(at(4, 0, 1, deg));
        metas.push(meta(k as u64, 1, 17));
    }
    g.extend_class(i, &data, &metas, None, false);
    let mut kept: Vec<u64> = g.snapshot().classes[0].members.iter().map(|m| m.id.0).collect();
    kept.sort();
    assert_eq!(kept, vec![1, 2, 3]);
    assert_eq!(g.stats().evictions, 1);
}

/// The reference rule computed the slow, literal way: for each candidate, rebuild the class
/// without it, recompute its centroid and sum the entropies of the other members.
fn oracle_victim(g: &SwarmReidGallery, i: usize) -> usize {
    let d = g.dim;
    let nu = f64::from(g.cfg.nu);
    let gamma = f64::from(g.cfg.gamma);
    let class = &g.classes[i];
    let n = class.len();
    let ln_n = (g.classes.len() as f64).ln();
    let dotf = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| f64::from(*x) * f64::from(*y)).sum::<f64>();
    let mut best = (f64::INFINITY, 0);
    for x in 0..n {
        let mut c = vec![0.0f64; d];
        for m in (0..n).filter(|&m| m != x) {
            for (cj, &v) in c.iter_mut().zip(class.member(m)) {
                *cj += f64::from(class.weight(m)) * f64::from(v);
            }
        }
        let norm = c.iter().map(|v| v * v).sum::<f64>().sqrt();
        let c: Vec<f32> = c.iter().map(|v| (v / norm) as f32).collect();
        let mut h = 0.0;
        for m in (0..n).filter(|&m| m != x) {
            let xm = class.member(m);
            let logits: Vec<f64> = (0..g.classes.len())
                .map(|k| if k == i { dotf(&c, xm) / nu } else { dotf(g.classes[k].centroid(), xm) / nu })
                .collect();
            let z: f64 = logits.iter().map(|l| l.exp()).sum();
            h -= logits.iter().map(|l| (l.exp() / z) * (l.exp() / z).ln()).sum::<f64>();
        }
        let div = (0..n)
            .filter(|&j| j != x)
            .map(|j| 1.0 - dotf(class.member(x), class.member(j)))
            .fold(f64::INFINITY, f64::min);
        let score = gamma * h + (1.0 - gamma) * ln_n * div;
        if score < best.0 {
            best = (score, x);
        }
    }
    best.1
}

#[test]
fn eviction_matches_the_literal_rule() {
    let dim = 8;
    let cfg = GalleryConfig { memory_per_class: 50, ..GalleryConfig::default() };
    let mut g = SwarmReidGallery::new(RobotId(1), dim, cfg, ExchangeConfig::default());
    let mut state = 12345u32;
    let mut rnd = || {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        state as f32 / u32::MAX as f32 - 0.5
    };
    for c in 0..3 {
        let key = ClassKey { origin: RobotId(1), counter: c };
        let i = g.new_class(key, key);
        let mut data = Vec::new();
        let mut metas = Vec::new();
        for m in 0..7u64 {
            let mut v: Vec<f32> = (0..dim).map(|j| if j == c as usize { 1.0 } else { 0.0 } + 0.6 * rnd()).collect();
            kernels::normalize(&mut v);
            data.extend(v);
            metas.push(meta(u64::from(c) * 100 + m, 1, 9 + (m as u8)));
        }
        g.extend_class(i, &data, &metas, None, false);
    }
    for i in 0..3 {
        assert_eq!(g.eviction_victim(i), oracle_victim(&g, i), "class {i}");
    }
}

/// A class keeps no eviction cache until its first eviction; from then on a row per member,
/// each entry its similarity to the other centroid (and the shifted exponential of it), the
/// own column's exponential 0; a member pushed without a seed is filled at the next refresh.
#[test]
fn the_eviction_cache_is_kept_from_a_class_s_first_eviction() {
    let dim = 8;
    let cfg = GalleryConfig { memory_per_class: 50, ..GalleryConfig::default() };
    let mut g = SwarmReidGallery::new(RobotId(1), dim, cfg, ExchangeConfig::default());
    let member = |c: usize, m: u64| {
        let mut v: Vec<f32> = (0..dim).map(|j| if j == c { 1.0 } else { 0.1 * ((j as u64 + m) % 5) as f32 }).collect();
        kernels::normalize(&mut v);
        v
    };
    for c in 0..3u32 {
        let key = ClassKey { origin: RobotId(1), counter: c };
        let i = g.new_class(key, key);
        let data: Vec<f32> = (0..6).flat_map(|m| member(c as usize, m)).collect();
        let metas: Vec<SampleMeta> = (0..6).map(|m| meta(u64::from(c) * 100 + m, 1, 17)).collect();
        g.extend_class(i, &data, &metas, None, false);
    }
    assert!(g.classes.iter().all(|c| !c.cache.active && c.cache.sims.is_empty() && c.cache.row_valid.is_empty()));
    let check = |g: &SwarmReidGallery| {
        let (class, inv_nu) = (&g.classes[1], 1.0 / f64::from(g.cfg.nu));
        let cache = &class.cache;
        assert!(cache.active);
        assert_eq!(cache.row_valid, vec![true; class.len()]);
        for m in 0..class.len() {
            for k in 0..3 {
                let (s, e) = (cache.sims[m * cache.stride + k], cache.exps[m * cache.stride + k]);
                if k == 1 {
                    assert_eq!(e, 0.0);
                } else {
                    assert_eq!(s, kernels::dot(class.member(m), g.classes[k].centroid()), "member {m}, class {k}");
                    assert_eq!(e, super::class::shifted_exp(s, inv_nu));
                }
            }
        }
    };
    g.eviction_victim(1);
    check(&g);
    assert!(!g.classes[0].cache.active && !g.classes[2].cache.active);
    // A member pushed without a seed (as merges push them): its row waits for the next refresh.
    g.extend_class(1, &member(1, 9), &[meta(999, 2, 17)], None, false);
    assert_eq!(g.classes[1].cache.row_valid.last(), Some(&false));
    g.eviction_victim(1);
    check(&g);
}

fn offer_all(g: &mut SwarmReidGallery) -> Offer {
    g.offer(SimTime(1000), &OfferRequest::all(true, true))
}

/// The k-th class summary of an offer, to spoil it.
fn class_mut(o: &mut Offer, k: usize) -> &mut ClassSummary {
    o.chunks
        .iter_mut()
        .filter_map(|c| match &mut c.item {
            Item::Class(s) => Some(s),
            Item::Unknown(_) => None,
        })
        .nth(k)
        .unwrap()
}

#[test]
fn merging_the_same_offer_twice_changes_nothing() {
    let mut a = gallery(small_cfg());
    two_people(&mut a);
    let mut half = vec![1.0, 1.0, 0.0, 0.0];
    kernels::normalize(&mut half);
    a.observe(SimTime(60), obs(half, 60));
    let offer = offer_all(&mut a);
    assert_eq!(offer.classes().count(), 2);
    assert_eq!(offer.unknowns().count(), 1);

    let mut b = SwarmReidGallery::new(RobotId(2), 4, small_cfg(), ExchangeConfig::default());
    let first = b.merge(SimTime(2000), &offer);
    assert_eq!(first.classes_added, 2);
    let snap = b.snapshot();
    let unknowns = b.unknown_len();
    let again = b.merge(SimTime(3000), &offer);
    assert!(!again.changed(), "{again:?}");
    assert_eq!(again.classes_updated, 2);
    assert_eq!(b.snapshot(), snap);
    assert_eq!(b.unknown_len(), unknowns);
}

#[test]
fn swarm_ids_converge_to_the_smallest_key() {
    // Robot 2 and robot 1 each see the same two people and exchange: both end with the same
    // swarm id per person, robot 1's keys (the smaller robot id).
    let mut a = gallery(small_cfg());
    two_people(&mut a);
    let mut b = robot_two_with_the_same_two_people();
    assert_eq!(b.class_count(), 2);
    let to_a = offer_all(&mut b);
    let to_b = offer_all(&mut a);
    b.merge(SimTime(2000), &to_b);
    a.merge(SimTime(2000), &to_a);
    assert_eq!(a.class_count(), 2, "the remote classes merge into the local ones");
    assert_eq!(b.class_count(), 2);
    let ids = |g: &SwarmReidGallery| g.class_summaries().iter().map(|c| c.1).collect::<Vec<_>>();
    assert_eq!(ids(&a), ids(&b));
    assert!(ids(&a).iter().all(|k| k.origin == RobotId(1)));
}

#[test]
fn invalid_remote_samples_are_refused_and_counted() {
    let mut a = gallery(small_cfg());
    two_people(&mut a);
    let mut offer = offer_all(&mut a);
    class_mut(&mut offer, 0).members[0].embedding = Embedding::F32(vec![f32::NAN; 4]);
    class_mut(&mut offer, 1).members[0].embedding = Embedding::F32(vec![1.0; 3]);
    class_mut(&mut offer, 1).centroid = Embedding::F32(vec![0.0; 4]);
    let mut b = SwarmReidGallery::new(RobotId(2), 4, small_cfg(), ExchangeConfig::default());
    let r = b.merge(SimTime(1), &offer);
    assert_eq!(r.samples_rejected, 2);
    assert_eq!(b.snapshot().samples(), 4);
}

/// A new class travels as its most diverse members, without its centroid (the receiver places
/// it by the members' rows); a receiver that holds every member already still places it.
#[test]
fn new_classes_travel_without_their_centroid() {
    let mut a = gallery(small_cfg());
    two_people(&mut a);
    let offer = offer_all(&mut a);
    assert_eq!(offer.classes().count(), 2);
    assert!(offer.classes().all(|c| c.centroid.is_empty() && !c.members.is_empty()));
    let mut b = SwarmReidGallery::new(RobotId(2), 4, small_cfg(), ExchangeConfig::default());
    b.merge(SimTime(1), &offer);
    assert_eq!(b.class_count(), 2);
    // The same classes under new keys, every member a duplicate: placed into b's own classes.
    let mut again = offer.clone();
    for c in again.chunks.iter_mut() {
        if let Item::Class(s) = &mut c.item {
            s.key.counter += 100;
        }
    }
    let r = b.merge(SimTime(2), &again);
    assert_eq!((r.classes_merged, r.classes_added, b.class_count()), (2, 0, 2));
}

/// What each tier of `offer` continues through, as the receiver's digest would hold it (an
/// offer built against a digest of zeros is one chain per tier).
fn through(offer: &Offer) -> [u64; 4] {
    let mut t = [0; 4];
    for c in &offer.chunks {
        t[c.tier.index()] = t[c.tier.index()].max(c.stamp);
    }
    t
}

fn to_robot_two(after: [u64; 4]) -> OfferRequest {
    OfferRequest { to: Some(RobotId(2)), after, ..OfferRequest::all(true, true) }
}

/// Members sorted by key, per class key: what a gallery holds, for comparing two of them.
fn holdings(g: &SwarmReidGallery) -> Vec<(ClassKey, Vec<(RobotId, ObservationId)>)> {
    let mut v: Vec<_> = g
        .snapshot()
        .classes
        .iter()
        .map(|c| {
            let mut m: Vec<_> = c.members.iter().map(|m| (m.origin, m.id)).collect();
            m.sort();
            (c.key, m)
        })
        .collect();
    v.sort();
    v
}

/// A class new to the peer names the members the peer observed itself instead of sending
/// them; the peer places it with its own rows, exactly as it places the class sent whole.
#[test]
fn members_the_peer_observed_are_named_and_placed_by_its_own_rows() {
    let plain = GalleryConfig { optimize: false, ..small_cfg() };
    let mut a = gallery(plain.clone());
    two_people(&mut a);
    let mut b = SwarmReidGallery::new(RobotId(2), 4, plain, ExchangeConfig::default());
    let mut id = 1000;
    for k in 0..3 {
        for axis in [0, 1] {
            b.observe(SimTime(id), Observation { embedding: at(4, axis, 3, 1.0 + k as f32), meta: meta(id, 2, 17) });
            id += 1;
        }
    }
    // a takes b's members into its own classes (not yet offered to b)...
    let r = a.merge(SimTime(10), &b.offer(SimTime(10), &OfferRequest::all(true, true)));
    assert_eq!(r.classes_merged, 2);
    // ...and offers its classes to b: b's own members are named, not sent.
    let mut whole = a.clone();
    let named = a.offer(SimTime(20), &to_robot_two([0; 4]));
    let full = whole.offer(SimTime(20), &OfferRequest::all(true, true));
    let held: usize = named.classes().map(|c| c.held.len()).sum();
    assert!(held > 0 && named.classes().all(|c| c.held.iter().all(|k| k.0 == RobotId(2))));
    assert_eq!(
        named.classes().map(|c| c.members.len() + c.held.len()).collect::<Vec<_>>(),
        full.classes().map(|c| c.members.len()).collect::<Vec<_>>()
    );
    assert!(named.payload_bytes() < full.payload_bytes());
    let mut b_full = b.clone();
    let r = b.merge(SimTime(21), &named);
    let r_full = b_full.merge(SimTime(21), &full);
    assert_eq!((r.samples_referenced as usize, r.references_missing), (held, 0));
    assert_eq!((r.classes_merged, r.samples_taken), (r_full.classes_merged, r_full.samples_taken));
    assert_eq!(holdings(&b), holdings(&b_full));
}

/// Own unknowns the peer's digest shows it holds, still buffered, are named once they form a
/// class new to the peer; one it no longer holds is counted and the class placed without it.
#[test]
fn unknowns_the_peer_holds_are_named_when_they_become_a_class() {
    let mut a = gallery(small_cfg());
    let mut id = two_people(&mut a);
    let third = |k: u64| at(4, 3, 2, k as f32);
    for k in 0..3 {
        a.observe(SimTime(id), obs(third(k), id));
        id += 1;
    }
    assert_eq!(a.unknown_len(), 3);
    let mut b = robot_two_with_the_same_two_people();
    let o1 = a.offer(SimTime(30), &to_robot_two([0; 4]));
    assert_eq!(o1.unknowns().count(), 3);
    b.merge(SimTime(30), &o1);
    // The digest covering them arrives while they are still buffered: a believes b holds them.
    let after = through(&o1);
    assert!(a.offer(SimTime(31), &to_robot_two(after)).is_empty());
    // A fourth sample: the four cluster into a class new to b, three of them named.
    a.observe(SimTime(id), obs(third(3), id));
    assert_eq!(a.class_count(), 3);
    let mut whole = a.clone();
    let named = a.offer(SimTime(32), &to_robot_two(after));
    let new = named.classes().next().unwrap();
    assert_eq!((new.members.len(), new.held.len()), (1, 3), "{new:?}");
    assert!(new.held.iter().all(|k| k.0 == RobotId(1)));
    // Any other peer, or a digest that went backwards, gets them sent.
    let other = whole.offer(SimTime(32), &OfferRequest { to: Some(RobotId(3)), ..to_robot_two(after) });
    assert!(other.classes().all(|c| c.held.is_empty()));
    let mut b_full = b.clone();
    let r = b.merge(SimTime(33), &named);
    b_full.merge(SimTime(33), &other);
    assert_eq!((r.samples_referenced, r.references_missing), (3, 0));
    assert_eq!(holdings(&b), holdings(&b_full));
    // A receiver that no longer holds a named row places the class without it.
    let mut forgetful = robot_two_with_the_same_two_people();
    let r = forgetful.merge(SimTime(33), &named);
    assert_eq!((r.samples_referenced, r.references_missing), (3, 3));
    // A peer that names far more members than a class holds: read up to the bound, the rest
    // counted as truncated.
    let mut flood = named.clone();
    let names = (0..100_000).map(|i| (RobotId(2), ObservationId(i)));
    class_mut(&mut flood, 0).held.extend(names);
    let cap = small_cfg().memory_per_class.max(ExchangeConfig::default().k_share);
    let r = b_full.merge(SimTime(34), &flood);
    assert_eq!(r.samples_referenced as usize + 1, cap, "one member sent, the rest of the bound named");
    assert_eq!(r.truncated as usize, 100_003 + 1 - cap);
}

/// Quantised offers decode close to the sender's rows: within half a step after the receiver's
/// normalisation (f16: 2^-11 relative; i8: the vector's largest magnitude / 254, here <= 0.004).
#[test]
fn quantised_offers_round_trip_closely() {
    // (Four values: the 4-bit rotation mixes only four, so the error is far above 512 values'.)
    for (precision, tol) in [(Precision::F16, 1e-3f32), (Precision::I8, 5e-3), (Precision::Q4, 0.15)] {
        let mut a = SwarmReidGallery::new(
            RobotId(1),
            4,
            small_cfg(),
            ExchangeConfig { precision, ..ExchangeConfig::default() },
        );
        two_people(&mut a);
        let offer = offer_all(&mut a);
        let member = &offer.classes().next().unwrap().members[0].embedding;
        match precision {
            Precision::F16 => assert!(matches!(member, Embedding::F16(_))),
            Precision::I8 => assert!(matches!(member, Embedding::I8 { .. })),
            _ => assert!(matches!(member, Embedding::Q4 { .. })),
        }
        // Without the optimisation every member is taken (no diversity gate).
        let plain = GalleryConfig { optimize: false, ..small_cfg() };
        let mut b = SwarmReidGallery::new(RobotId(2), 4, plain, ExchangeConfig::default());
        b.merge(SimTime(1), &offer);
        let sa = a.snapshot();
        let sb = b.snapshot();
        assert_eq!(sb.samples(), sa.samples(), "{precision:?}");
        let mut worst = 0.0f32;
        for (ca, cb) in sa.classes.iter().zip(&sb.classes) {
            for (mb, yb) in cb.members.iter().zip(cb.embeddings.chunks_exact(4)) {
                let ma = ca.members.iter().position(|m| m.id == mb.id).unwrap();
                let xa = &ca.embeddings[ma * 4..ma * 4 + 4];
                worst = xa.iter().zip(yb).fold(worst, |w, (x, y)| w.max((x - y).abs()));
            }
        }
        assert!(worst < tol && worst > 0.0, "{precision:?}: {worst}");
    }
}

#[test]
fn unknowns_are_offered_once_per_high_water_mark() {
    let mut a = gallery(small_cfg());
    two_people(&mut a);
    let mut half = vec![1.0, 1.0, 0.0, 0.0];
    kernels::normalize(&mut half);
    a.observe(SimTime(60), obs(half.clone(), 60));
    let o1 = a.offer(SimTime(61), &OfferRequest::all(false, true));
    assert_eq!(o1.unknowns().count(), 1);
    let last = o1.chunks.last().unwrap();
    assert_eq!((last.tier, last.after), (Tier::Unknowns, 0));
    let mut after = [0; 4];
    after[Tier::Unknowns.index()] = last.stamp;
    let o2 = a.offer(SimTime(62), &OfferRequest { after, ..OfferRequest::all(false, true) });
    assert!(o2.is_empty());
    // A peer holding an earlier stamp gets it again.
    after[Tier::Unknowns.index()] = last.stamp - 1;
    let o3 = a.offer(SimTime(63), &OfferRequest { after, ..OfferRequest::all(false, true) });
    assert_eq!(o3.unknowns().count(), 1);
}

/// Eq. 5 without pruning: every pair of every candidate class.
fn brute_placement(g: &SwarmReidGallery, data: &[f32]) -> Placement {
    let d = g.dim;
    let n_classes = g.classes.len();
    let mut votes = vec![0u32; n_classes];
    for x in data.chunks_exact(d) {
        let mut order: Vec<usize> = (0..n_classes).collect();
        order.sort_by(|&a, &b| {
            kernels::dot(g.classes[b].centroid(), x)
                .total_cmp(&kernels::dot(g.classes[a].centroid(), x))
                .then(a.cmp(&b))
        });
        for &k in order.iter().take(3) {
            votes[k] += 1;
        }
    }
    let mut cands: Vec<usize> = (0..n_classes).filter(|&k| votes[k] > 0).collect();
    // Most votes first, ties to the later class; then evaluated in gallery order.
    cands.sort_by(|&a, &b| votes[b].cmp(&votes[a]).then(b.cmp(&a)));
    cands.truncate(g.cfg.merge_candidates);
    cands.sort();
    let mut best: Option<(f32, usize)> = None;
    for k in cands {
        let c = &g.classes[k];
        let dist = data
            .chunks_exact(d)
            .flat_map(|x| (0..c.len()).map(move |m| 1.0 - kernels::dot(x, c.member(m))))
            .fold(f32::INFINITY, f32::min);
        if best.is_none_or(|(b, _)| dist < b) {
            best = Some((dist, k));
        }
    }
    match best {
        Some((dist, k)) if dist < g.cfg.alpha_merge => Placement::Into(k),
        _ => Placement::New,
    }
}

#[test]
fn pruned_placement_equals_brute_force() {
    let dim = 24;
    let mut rng = crate::synth::SplitMix64::new(99);
    let mut g = SwarmReidGallery::new(RobotId(1), dim, GalleryConfig::default(), ExchangeConfig::default());
    let centres: Vec<Vec<f32>> = (0..12).map(|_| rng.unit(dim)).collect();
    let noisy = |rng: &mut crate::synth::SplitMix64, c: &[f32], s: f32| {
        let mut v: Vec<f32> = c.iter().map(|x| x + s * rng.normal() as f32 / (dim as f32).sqrt()).collect();
        kernels::normalize(&mut v);
        v
    };
    for (c, centre) in centres.iter().enumerate() {
        let key = ClassKey { origin: RobotId(1), counter: c as u32 };
        let i = g.new_class(key, key);
        let data: Vec<f32> = (0..10).flat_map(|_| noisy(&mut rng, centre, 0.35)).collect();
        let metas: Vec<SampleMeta> = (0..10).map(|m| meta(c as u64 * 100 + m, 1, 17)).collect();
        g.extend_class(i, &data, &metas, None, false);
    }
    let mut placed = [0, 0];
    for trial in 0..200 {
        // Clusters near a class (at varying noise) and clusters of new people.
        let centre = if trial % 2 == 0 { centres[trial % 12].clone() } else { rng.unit(dim) };
        let spread = 0.1 + 0.5 * rng.next_f64() as f32;
        let data: Vec<f32> = (0..5).flat_map(|_| noisy(&mut rng, &centre, spread)).collect();
        let expect = brute_placement(&g, &data);
        assert_eq!(g.place_cluster(&data).0, expect, "trial {trial}");
        placed[usize::from(expect == Placement::New)] += 1;
    }
    assert!(placed[0] > 10 && placed[1] > 10, "both outcomes exercised: {placed:?}");
}

/// Two summaries of one person in one offer: the second must merge into the class the first
/// created during the same merge (the batched similarities are patched for new classes).
#[test]
fn a_later_summary_sees_classes_added_earlier_in_the_same_offer() {
    let summary = |counter: u32, ids: std::ops::Range<u64>, deg: f32| ClassSummary {
        key: ClassKey { origin: RobotId(3), counter },
        swarm_id: ClassKey { origin: RobotId(3), counter },
        size: 3,
        centroid: Embedding::F32(at(4, 0, 1, deg)),
        members: ids
            .map(|i| SharedSample {
                meta: meta(i, 3, 17),
                embedding: Embedding::F32(at(4, 0, 1, deg + i as f32 % 3.0)),
            })
            .collect(),
        held: Vec::new(),
    };
    let chunk =
        |stamp: u64, s: ClassSummary| Chunk { tier: Tier::NewClass, after: stamp - 1, stamp, item: Item::Class(s) };
    let offer = Offer {
        from: RobotId(3),
        created_at: SimTime(0),
        epoch: 0,
        chunks: vec![chunk(1, summary(0, 0..3, 0.0)), chunk(2, summary(1, 3..6, 1.0))],
    };
    let mut g = gallery(GalleryConfig { optimize: false, ..small_cfg() });
    let r = g.merge(SimTime(1), &offer);
    assert_eq!((r.classes_added, r.classes_merged), (1, 1), "{r:?}");
    assert_eq!(g.class_count(), 1);
    assert_eq!(g.snapshot().classes[0].members.len(), 6);
    // With the optimisation, the second summary's members pass the receiver's diversity gate
    // like local samples: those adding no diversity are refused, and counted.
    let mut g = gallery(small_cfg());
    let r = g.merge(SimTime(1), &offer);
    assert_eq!((r.classes_added, r.classes_merged), (1, 1), "{r:?}");
    assert!(r.samples_not_diverse > 0, "{r:?}");
    assert_eq!(r.samples_taken + r.samples_not_diverse, 6, "{r:?}");
    assert_eq!(g.snapshot().classes[0].members.len() as u32, r.samples_taken);
}

#[test]
fn an_offer_to_a_peer_leaves_out_what_came_only_from_it() {
    let mut a = gallery(small_cfg());
    two_people(&mut a);
    let offer = offer_all(&mut a);
    let mut b = SwarmReidGallery::new(RobotId(2), 4, small_cfg(), ExchangeConfig::default());
    b.merge(SimTime(2000), &offer);
    let all = |to| OfferRequest { to, ..OfferRequest::all(true, false) };
    // Everything b holds came from robot 1: nothing is news to robot 1, all of it to robot 3.
    assert!(b.offer(SimTime(2100), &all(Some(RobotId(1)))).is_empty());
    assert_eq!(b.offer(SimTime(2100), &all(Some(RobotId(3)))).classes().count(), 2);
    assert_eq!(b.offer(SimTime(2100), &all(None)).classes().count(), 2);
}

#[test]
fn a_restored_gallery_has_the_same_classes_and_waiting_samples() {
    let mut g = gallery(small_cfg());
    let id = two_people(&mut g);
    let mut half = vec![1.0, 1.0, 0.0, 0.0];
    kernels::normalize(&mut half);
    g.observe(SimTime(id), obs(half, id));
    let state = g.export();
    assert_eq!(state.pending.len(), 1);
    let mut back = gallery(small_cfg());
    back.restore(SimTime(id + 1), &state).unwrap();
    assert_eq!(back.snapshot(), g.snapshot());
    assert!(back.initialised());
    assert_eq!(back.export().pending, state.pending);
    // New classes never reuse an id of the restored ones.
    assert_eq!(back.export().next_counter, state.next_counter);
    // A restore into a non-empty gallery, or of another robot's state, is refused whole.
    assert_eq!(back.restore(SimTime(0), &state), Err(RestoreError::NotEmpty));
    let mut other = SwarmReidGallery::new(RobotId(2), 4, small_cfg(), ExchangeConfig::default());
    assert_eq!(other.restore(SimTime(0), &state), Err(RestoreError::WrongRobot { found: 1, want: 2 }));
    let mut bad = state.clone();
    bad.snapshot.classes[1].embeddings.pop();
    let mut fresh = gallery(small_cfg());
    assert!(matches!(fresh.restore(SimTime(0), &bad), Err(RestoreError::BadClass { .. })));
    assert_eq!(fresh.class_count(), 0);
}

#[test]
fn a_gallery_restored_during_initialisation_keeps_its_candidates() {
    let mut g = gallery(small_cfg());
    g.observe(SimTime(0), obs(at(4, 0, 2, 0.0), 0));
    g.observe(SimTime(1), obs(at(4, 1, 2, 0.0), 1));
    let state = g.export();
    let mut back = gallery(small_cfg());
    back.restore(SimTime(2), &state).unwrap();
    assert!(!back.initialised());
    assert_eq!(back.export().pending, state.pending);
}

/// The default profile's absolute gate: a sample that passes the ratio test but lies farther
/// than `accept_max_distance` from the top centroid goes to the unknowns; the reference
/// profile, which has only the ratio test, accepts it.
#[test]
fn the_default_profile_refuses_a_confident_but_distant_sample() {
    // 30 degrees from person 0's axis, away from person 1: the ratio test passes easily.
    let far = || at(4, 0, 3, 30.0);
    let mut d = gallery(GalleryConfig { accept_max_distance: Some(0.12), ..small_cfg() });
    two_people(&mut d);
    // 1 - cos 30 deg = 0.134 > 0.12 from class 0's centroid (which is within 4 degrees of axis 0).
    assert_eq!(d.observe(SimTime(60), obs(far(), 60)), Decision::Unknown { buffered: true });
    let mut r = gallery(GalleryConfig {
        profile: crate::config::Profile::Reference,
        accept_max_distance: GalleryConfig::default().accept_max_distance,
        init_timeout_secs: GalleryConfig::default().init_timeout_secs,
        unknown_capacity: GalleryConfig::default().unknown_capacity,
        ..small_cfg()
    });
    two_people(&mut r);
    assert!(matches!(r.observe(SimTime(60), obs(far(), 60)), Decision::Accepted { .. }));
}

#[test]
fn a_restored_gallery_places_a_re_sent_class_by_its_key() {
    // Robot 1 fused robot 2's two classes into its own: robot 2's keys are aliases.
    let mut a = gallery(small_cfg());
    two_people(&mut a);
    let mut b = robot_two_with_the_same_two_people();
    let to_a = offer_all(&mut b);
    assert_eq!(a.merge(SimTime(2000), &to_a).classes_merged, 2);
    let state = a.export();
    assert_eq!(state.aliases.len(), 2, "{:?}", state.aliases);
    assert!(
        state.aliases.iter().all(|a| a.remote.origin == RobotId(2) && a.local.origin == RobotId(1) && a.fused == 0)
    );
    // After a restart, robot 2's re-sent classes are known by key: updated, not placed anew.
    let mut back = gallery(small_cfg());
    back.restore(SimTime(2001), &state).unwrap();
    assert_eq!(back.export().aliases, state.aliases);
    assert_eq!(back.export().seen, state.seen);
    assert!(!state.seen.is_empty());
    let again = back.merge(SimTime(3000), &to_a);
    assert_eq!((again.classes_updated, again.classes_merged, again.classes_added), (2, 0, 0), "{again:?}");
    // Without the aliases they would be placed again by similarity.
    let mut forgot = gallery(small_cfg());
    forgot.restore(SimTime(2001), &GalleryState { aliases: Vec::new(), ..state.clone() }).unwrap();
    assert_eq!(forgot.merge(SimTime(3000), &to_a).classes_merged, 2);
    // An alias of a class the state does not hold is dropped.
    let mut stale = state.clone();
    stale.aliases.push(crate::engine::Alias {
        remote: ClassKey { origin: RobotId(3), counter: 0 },
        local: ClassKey { origin: RobotId(1), counter: 99 },
        fused: 0,
    });
    let mut s = gallery(small_cfg());
    s.restore(SimTime(2001), &stale).unwrap();
    assert_eq!(s.export().aliases, state.aliases);
}
