//! Criterion benchmarks of the core's hot paths:
//! - `kernels/*`: plain slices, the SIMD kernels and nalgebra's blocked product for the shapes
//!   of similarity work (one vector against 50 rows, a thin 51 x 50 product as the eviction
//!   cache makes, a 1,000 x 1,000 Gram matrix);
//! - `gallery/observe_*`: one sample's classify + optimise against 50 classes x 50 members x
//!   512-d, on a stream that jumps between people at random and on one that dwells on a person
//!   for a run of frames;
//! - `dbscan/1000x512`;
//! - `merge/*`: a 50-class offer, first contact and repeated (the merged gallery is returned, so
//!   its drop falls outside the timed region).
//!
//! Run: `cargo bench -p swarm-reid-core`; `scripts/bench-core.sh` runs it beside the previous
//! main's build and prints the ratios.

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use swarm_reid_core::synth::{self, SplitMix64, SynthConfig};
use swarm_reid_core::{
    Engine, ExchangeConfig, GalleryConfig, Observation, ObservationId, OfferRequest, RobotId, SampleMeta, SimTime,
    SwarmReidGallery, dbscan, kernels,
};

const D: usize = 512;

fn obs(x: &[f32], id: u64, robot: u32) -> Observation {
    Observation {
        embedding: x.to_vec(),
        meta: SampleMeta {
            id: ObservationId(id),
            origin: RobotId(robot),
            joints_visible: 15,
            observed_at: SimTime(id * 33_000),
            track: None,
        },
    }
}

/// A sample of person `p`: its centre plus noise (cosine ~0.94 to other samples of `p`).
fn sample_of(rng: &mut SplitMix64, centres: &[Vec<f32>], p: usize) -> Vec<f32> {
    let scale = 0.25 / (D as f32).sqrt();
    let mut x: Vec<f32> = centres[p].iter().map(|c| c + scale * rng.normal() as f32).collect();
    kernels::normalize(&mut x);
    x
}

/// A gallery of 50 classes x 50 members (checked), built through the public API.
fn full_gallery(robot: u32, seed: u64) -> (SwarmReidGallery, Vec<Vec<f32>>, SplitMix64) {
    let mut rng = SplitMix64::new(seed);
    let centres: Vec<Vec<f32>> = (0..50).map(|_| rng.unit(D)).collect();
    let cfg = GalleryConfig { min_classes: 50, ..GalleryConfig::default() };
    let mut g = SwarmReidGallery::new(RobotId(robot), D, cfg, ExchangeConfig::default());
    let mut id = 0;
    for round in 0..120 {
        for p in 0..50 {
            let x = sample_of(&mut rng, &centres, p);
            g.observe(SimTime(id), obs(&x, id, robot));
            id += 1;
        }
        if round == 20 {
            assert!(g.initialised());
        }
    }
    let sizes = g.class_summaries();
    assert_eq!(sizes.len(), 50, "classes");
    assert!(sizes.iter().all(|c| c.2 == 50), "class sizes {sizes:?}");
    (g, centres, rng)
}

fn bench_kernels(c: &mut Criterion) {
    let mut rng = SplitMix64::new(1);
    let rows: Vec<f32> = (0..50).flat_map(|_| rng.unit(D)).collect();
    let x = rng.unit(D);
    let mut out = vec![0.0f32; 50];
    let mut group = c.benchmark_group("kernels");
    group.bench_function("dots_50x512/slices", |b| {
        b.iter(|| kernels::dots_rows_slices(black_box(&rows), black_box(&x), &mut out))
    });
    group.bench_function("dots_50x512/simd", |b| {
        b.iter(|| kernels::dots_rows(black_box(&rows), black_box(&x), &mut out))
    });
    let members: Vec<f32> = (0..51).flat_map(|_| rng.unit(D)).collect();
    let mut thin = vec![0.0f32; 51 * 50];
    group.bench_function("thin_51x50x512/blocked", |b| {
        b.iter(|| kernels::gemm_nt_blocked(black_box(&members), &rows, D, &mut thin))
    });
    group.bench_function("thin_51x50x512/simd", |b| {
        b.iter(|| kernels::gemm_nt(black_box(&members), &rows, D, &mut thin))
    });
    let a: Vec<f32> = (0..1000).flat_map(|_| rng.unit(D)).collect();
    let mut gram = vec![0.0f32; 1000 * 1000];
    group.bench_function("gram_1000x512/slices", |b| {
        b.iter(|| kernels::gemm_nt_slices(black_box(&a), &a, D, &mut gram))
    });
    group.bench_function("gram_1000x512/nalgebra", |b| b.iter(|| kernels::gemm_nt(black_box(&a), &a, D, &mut gram)));
    group.finish();
}

fn bench_observe(c: &mut Criterion) {
    let (g, centres, mut rng) = full_gallery(1, 2);
    let random: Vec<Vec<f32>> = (0..4096)
        .map(|_| {
            let p = rng.below(50);
            sample_of(&mut rng, &centres, p)
        })
        .collect();
    let dwell: Vec<Vec<f32>> = (0..4096).map(|i| sample_of(&mut rng, &centres, (i / 25) % 50)).collect();
    let mut group = c.benchmark_group("gallery");
    for (name, stream) in [("observe_random_person", &random), ("observe_dwell_25", &dwell)] {
        let mut g = g.clone();
        let mut i = 0usize;
        let mut id = 1_000_000u64;
        group.bench_function(name, |b| {
            b.iter(|| {
                let x = &stream[i % stream.len()];
                i += 1;
                id += 1;
                black_box(g.observe(SimTime(id * 33_000), obs(x, id, 1)))
            })
        });
        let s = g.stats();
        eprintln!(
            "{name}: accepted {} stored {} gate-refused {} unknown {} evictions {}",
            s.accepted, s.stored, s.gate_refused, s.unknown, s.evictions
        );
    }
    group.finish();
}

fn bench_dbscan(c: &mut Criterion) {
    let s =
        synth::generate(&SynthConfig { identities: 50, samples: 1000, query_fraction: 0.0, ..SynthConfig::default() });
    assert_eq!(s.len(), 1000);
    let labels = dbscan::dbscan(&s.features, D, 0.1, 2);
    eprintln!("dbscan 1000x512: {} clusters", labels.n_clusters);
    c.bench_function("dbscan/1000x512", |b| b.iter(|| dbscan::dbscan(black_box(&s.features), D, 0.1, 2)));
}

fn bench_merge(c: &mut Criterion) {
    let (mut a, _, _) = full_gallery(1, 3);
    let offer = a.offer(SimTime(1), &OfferRequest::all(true, true));
    assert_eq!(offer.classes().count(), 50);
    // The receiver knows other people: every remote class is a new class on first contact.
    let (b, _, _) = full_gallery(2, 4);
    let mut group = c.benchmark_group("merge");
    group.bench_function("offer_50_classes/first_contact", |bch| {
        bch.iter_batched(
            || b.clone(),
            |mut b| {
                let r = b.merge(SimTime(2), &offer);
                (b, black_box(r))
            },
            BatchSize::LargeInput,
        )
    });
    let mut merged = b.clone();
    let r = merged.merge(SimTime(2), &offer);
    assert_eq!(r.classes_added, 50);
    group.bench_function("offer_50_classes/repeat", |bch| {
        bch.iter_batched(
            || merged.clone(),
            |mut b| {
                let r = b.merge(SimTime(3), &offer);
                (b, black_box(r))
            },
            BatchSize::LargeInput,
        )
    });
    group.finish();
}

criterion_group!(benches, bench_kernels, bench_observe, bench_dbscan, bench_merge);
criterion_main!(benches);
