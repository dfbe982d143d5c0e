//! Property tests of the core's invariants (proptest).

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test

use proptest::prelude::*;
use std::collections::BTreeSet;
use swarm_reid_core::eval::{self, LabelledGallery};
use swarm_reid_core::synth::{self, SplitMix64, SynthConfig};
use swarm_reid_core::{
    ClassKey, Engine, ExchangeConfig, GalleryConfig, Node, NodeConfig, Observation, ObservationId, Offer, OfferRequest,
    Outgoing, Pose, RobotId, SampleMeta, SimTime, Strategy, SwarmReidGallery, kernels,
};

/// A class as an order-free value: key, swarm id, sorted member provenance.
type ClassView = (ClassKey, ClassKey, Vec<(RobotId, ObservationId)>);

fn feed(g: &mut SwarmReidGallery, s: &synth::SynthStream, robot: u32, id_base: u64) {
    for i in 0..s.len() {
        let meta = SampleMeta {
            id: ObservationId(id_base + i as u64),
            origin: RobotId(robot),
            joints_visible: s.joints[i],
            observed_at: SimTime(i as u64 * 100_000),
            track: None,
        };
        g.observe(meta.observed_at, Observation { embedding: s.row(i).to_vec(), meta });
    }
}

fn small(budget: usize, optimize: bool) -> GalleryConfig {
    GalleryConfig {
        min_class_size: 3,
        min_classes: 2,
        cluster_every: 5,
        memory_per_class: budget,
        max_members_unoptimized: budget,
        optimize,
        init_timeout_secs: 2.0,
        ..GalleryConfig::default()
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn classes_stay_within_budget_and_vectors_unit_norm(
        seed in any::<u64>(), identities in 2usize..7, samples in 50usize..400, budget in 2usize..12, optimize in any::<bool>(),
    ) {
        let s = synth::generate(&SynthConfig { identities, samples, dim: 16, seed, noise: 0.2, view_spread: 0.1, ..SynthConfig::default() });
        let mut g = SwarmReidGallery::new(RobotId(1), 16, small(budget, optimize), ExchangeConfig::default());
        feed(&mut g, &s, 1, 0);
        let snap = g.snapshot();
        for c in &snap.classes {
            prop_assert!(c.members.len() <= budget, "class of {} > {budget}", c.members.len());
            for row in c.embeddings.chunks_exact(16) {
                prop_assert!((kernels::dot(row, row) - 1.0).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn metrics_lie_in_unit_interval_and_cmc_is_monotone(
        seed in any::<u64>(), n in 1usize..60, nq in 1usize..30, labels in 1i64..6,
    ) {
        let mut rng = SplitMix64::new(seed);
        let dim = 8;
        let g = LabelledGallery {
            dim,
            features: (0..n).flat_map(|_| rng.unit(dim)).collect(),
            labels: (0..n).map(|_| rng.below(labels as usize) as i64).collect(),
            truths: (0..n).map(|_| rng.below(labels as usize) as i64).collect(),
            class_of: (0..n).map(|_| rng.below(4)).collect(),
            n_classes: 4,
            cams: None,
        };
        let q: Vec<f32> = (0..nq).flat_map(|_| rng.unit(dim)).collect();
        let ql: Vec<i64> = (0..nq).map(|_| rng.below(labels as usize + 1) as i64).collect();
        let s = eval::evaluate(&g, &q, &ql, None, 10);
        for v in s.cmc.iter().chain([&s.map, &s.strict_cmc1, &s.skipped_fraction]) {
            prop_assert!((0.0..=1.0).contains(v), "{v}");
        }
        prop_assert!(s.cmc.windows(2).all(|w| w[0] <= w[1]));
        prop_assert!(s.strict_cmc1 <= s.cmc_at(1) + 1e-12);
        let quality = eval::quality(&g);
        prop_assert!((0.0..=1.0).contains(&quality.purity));
    }

    #[test]
    fn evaluation_equals_a_full_sort(seed in any::<u64>(), n in 1usize..400, nq in 1usize..20, labels in 1i64..5) {
        let mut rng = SplitMix64::new(seed);
        let dim = 4;
        // Coarse vectors so that exact similarity ties happen.
        let coarse = |rng: &mut SplitMix64| {
            let mut v: Vec<f32> = (0..dim).map(|_| (rng.below(3) as f32) - 1.0).collect();
            if !kernels::normalize(&mut v) { v = vec![1.0, 0.0, 0.0, 0.0]; }
            v
        };
        let features: Vec<f32> = (0..n).flat_map(|_| coarse(&mut rng)).collect();
        let glabels: Vec<i64> = (0..n).map(|_| rng.below(labels as usize) as i64).collect();
        let g = LabelledGallery { dim, features: features.clone(), labels: glabels.clone(), truths: glabels.clone(), class_of: vec![0; n], n_classes: 1, cams: None };
        let q: Vec<f32> = (0..nq).flat_map(|_| coarse(&mut rng)).collect();
        let ql: Vec<i64> = (0..nq).map(|_| rng.below(labels as usize) as i64).collect();
        let s = eval::evaluate(&g, &q, &ql, None, 10);
        let (mut ap_sum, mut evaluated, mut top1) = (0.0, 0, 0);
        for (qi, x) in q.chunks_exact(dim).enumerate() {
            let sims: Vec<f32> = features.chunks_exact(dim).map(|f| kernels::dot(f, x)).collect();
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by(|&a, &b| sims[b].total_cmp(&sims[a]).then(a.cmp(&b)));
            let (mut hits, mut prec) = (0, 0.0);
            for (rank, &gi) in order.iter().enumerate() {
                if glabels[gi] == ql[qi] { hits += 1; prec += hits as f64 / (rank + 1) as f64; }
            }
            if hits > 0 {
                evaluated += 1;
                ap_sum += prec / hits as f64;
                if glabels[order[0]] == ql[qi] { top1 += 1; }
            }
        }
        prop_assert_eq!(s.evaluated, evaluated);
        if evaluated > 0 {
            prop_assert!((s.map - ap_sum / evaluated as f64).abs() < 1e-9);
            prop_assert!((s.cmc_at(1) - top1 as f64 / evaluated as f64).abs() < 1e-12);
        }
    }

    #[test]
    fn a_perfect_gallery_scores_one(seed in any::<u64>(), ids in 1usize..8, per in 1usize..6) {
        let mut rng = SplitMix64::new(seed);
        let dim = 16;
        let noisy = |rng: &mut SplitMix64, i: usize| {
            let mut v: Vec<f32> = (0..dim).map(|j| if j == i { 1.0 } else { 0.05 * rng.normal() as f32 }).collect();
            kernels::normalize(&mut v);
            v
        };
        let mut g = LabelledGallery { dim, features: vec![], labels: vec![], truths: vec![], class_of: vec![], n_classes: ids, cams: None };
        for i in 0..ids {
            for _ in 0..per {
                g.features.extend(noisy(&mut rng, i));
                g.labels.push(i as i64);
                g.truths.push(i as i64);
                g.class_of.push(i);
            }
        }
        let q: Vec<f32> = (0..ids).flat_map(|i| noisy(&mut rng, i)).collect();
        let ql: Vec<i64> = (0..ids as i64).collect();
        let s = eval::evaluate(&g, &q, &ql, None, 5);
        prop_assert_eq!(s.cmc_at(1), 1.0);
        prop_assert_eq!(s.map, 1.0);
        prop_assert_eq!(s.strict_cmc1, 1.0);
        prop_assert_eq!(eval::quality(&g).purity, 1.0);
    }

    #[test]
    fn merging_disjoint_offers_in_either_order_gives_the_same_classes(seed in any::<u64>()) {
        // Robots 2 and 3 see different people (disjoint halves of the axes of a 32-d space).
        let dim = 32;
        let people = |axes: std::ops::Range<usize>, robot: u32, seed: u64| {
            let mut rng = SplitMix64::new(seed);
            let mut g = SwarmReidGallery::new(RobotId(robot), dim, small(8, true), ExchangeConfig::default());
            let mut id = 0u64;
            for _ in 0..12 {
                for a in axes.clone() {
                    let mut v: Vec<f32> = (0..dim).map(|j| if j == a { 1.0 } else { 0.01 * rng.normal() as f32 }).collect();
                    kernels::normalize(&mut v);
                    let meta = SampleMeta { id: ObservationId(id), origin: RobotId(robot), joints_visible: 17, observed_at: SimTime(id), track: None };
                    g.observe(SimTime(id), Observation { embedding: v, meta });
                    id += 1;
                }
            }
            g
        };
        let mut r2 = people(0..3, 2, seed);
        let mut r3 = people(8..11, 3, seed.wrapping_add(1));
        let all = OfferRequest::all(true, false);
        let o2 = r2.offer(SimTime(1), &all);
        let o3 = r3.offer(SimTime(1), &all);
        prop_assert_eq!(o2.classes().count(), 3);
        prop_assert_eq!(o3.classes().count(), 3);
        let receiver = || people(20..22, 1, seed.wrapping_add(2));
        let mut a = receiver();
        a.merge(SimTime(5), &o2);
        a.merge(SimTime(5), &o3);
        let mut b = receiver();
        b.merge(SimTime(5), &o3);
        b.merge(SimTime(5), &o2);
        let classes = |g: &SwarmReidGallery| -> BTreeSet<ClassView> {
            g.snapshot().classes.into_iter().map(|c| {
                let mut m: Vec<_> = c.members.iter().map(|m| (m.origin, m.id)).collect();
                m.sort();
                (c.key, c.swarm_id, m)
            }).collect()
        };
        prop_assert_eq!(a.class_count(), 8);
        prop_assert_eq!(classes(&a), classes(&b));
    }

    /// Any interleaving of digests (beacons) and offers between two robots, some of them lost,
    /// ends, once the link is clean, where a lossless full exchange ends: a full offer of
    /// everything the peer holds brings nothing new, and the classes and swarm ids are those of
    /// an exchange that lost nothing. (Which members a class offers depends on when it was
    /// offered, so the member sets themselves may differ between schedules.)
    #[test]
    fn any_interleaving_of_digests_and_offers_converges(seed in any::<u64>(), ops in prop::collection::vec(0u8..6, 0..40)) {
        let lossless = exchange(seed, &[]);
        let lossy = exchange(seed, &ops);
        prop_assert_eq!(lossy, lossless);
    }
}

/// Two robots that each know three people (one in common), then the exchange schedule `ops`
/// (0/1: a beacon of robot 1/2 reaches the other; 2/3: robot 1/2 steps and its offers are
/// delivered; 4/5: the same, its offers lost), then a clean link until nothing moves. Returns
/// each robot's classes and swarm ids, once a full offer from its peer has been checked to
/// bring nothing new.
fn exchange(seed: u64, ops: &[u8]) -> Vec<(usize, BTreeSet<ClassKey>)> {
    let dim = 16;
    let mut rng = SplitMix64::new(seed);
    let cfg = GalleryConfig { optimize: false, ..small(50, false) };
    let node_cfg = NodeConfig { strategy: Strategy::Galleries, exchange_period_secs: 0.5, peer_timeout_secs: 1e6 };
    let mut nodes: Vec<Node> = (1..=2u32)
        .map(|r| {
            let g = SwarmReidGallery::new(RobotId(r), dim, cfg.clone(), ExchangeConfig::default());
            Node::new(node_cfg.clone(), Box::new(g), Pose::default(), None)
        })
        .collect();
    let mut id = 0u64;
    for (r, axes) in [(0usize, [0usize, 1, 2]), (1, [2, 3, 4])] {
        for k in 0..8 {
            let obs: Vec<Observation> = axes
                .iter()
                .map(|&a| {
                    let mut v: Vec<f32> =
                        (0..dim).map(|j| if j == a { 1.0 } else { 0.02 * rng.normal() as f32 }).collect();
                    kernels::normalize(&mut v);
                    id += 1;
                    let meta = SampleMeta {
                        id: ObservationId(id),
                        origin: RobotId(r as u32 + 1),
                        joints_visible: 17,
                        observed_at: SimTime(k),
                        track: None,
                    };
                    Observation { embedding: v, meta }
                })
                .collect();
            nodes[r].on_step(SimTime(k), Pose::default(), obs);
        }
    }
    let mut t = 10.0;
    let run = |nodes: &mut [Node], op: u8, t: f64| -> usize {
        let now = SimTime::from_secs_f64(t);
        let r = usize::from(op % 2);
        match op {
            0 | 1 => {
                let b = nodes[r].beacon();
                let from = nodes[r].robot();
                nodes[1 - r].on_peer(now, from, Some(b));
                0
            }
            _ => {
                let (_, out) = nodes[r].on_step(now, Pose::default(), vec![]);
                let offers: Vec<Offer> = out
                    .into_iter()
                    .filter_map(|o| if let Outgoing::Offer { offer, .. } = o { Some(offer) } else { None })
                    .collect();
                if op < 4 {
                    for o in &offers {
                        nodes[1 - r].on_offer(now, o);
                    }
                }
                offers.len()
            }
        }
    };
    for &op in ops {
        run(&mut nodes, op, t);
        t += 1.0;
    }
    // A clean link: beacons both ways, both step and deliver, until no offer is made twice
    // in a row.
    let mut quiet = 0;
    for _ in 0..60 {
        let mut sent = 0;
        for op in [0u8, 1, 2, 3] {
            sent += run(&mut nodes, op, t);
        }
        t += 1.0;
        quiet = if sent == 0 { quiet + 1 } else { 0 };
        if quiet == 2 {
            break;
        }
    }
    assert_eq!(quiet, 2, "the exchange never settles");
    let now = SimTime::from_secs_f64(t);
    for r in 0..2 {
        let to = nodes[r].robot();
        let full =
            nodes[1 - r].engine_mut().offer(now, &OfferRequest { to: Some(to), ..OfferRequest::all(true, false) });
        let before = nodes[r].engine().snapshot();
        let report = nodes[r].engine_mut().merge(now, &full);
        assert_eq!((report.samples_taken, report.classes_added, report.classes_merged), (0, 0, 0), "{report:?}");
        assert_eq!(nodes[r].engine().snapshot(), before);
    }
    nodes
        .iter()
        .map(|n| {
            let s = n.engine().snapshot();
            (s.classes.len(), s.classes.iter().map(|c| c.swarm_id).collect())
        })
        .collect()
}
