//! `swarm-sim calibrate`: the similarity statistics the appearance model produces, to set them
//! against a real embedder's (same-person and different-person cosine distributions, and how
//! often a sample's nearest neighbour is the same person).

use crate::world::{World, WorldConfig};
use swarm_reid_core::kernels;
use swarm_reid_core::synth::SplitMix64;

/// The statistics of one calibration run.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Calibration {
    pub samples: usize,
    pub identities: usize,
    /// 5th, 25th, 50th, 75th, 95th percentiles of the cosine similarity.
    pub same_person: [f64; 5],
    pub different_people: [f64; 5],
    /// Share of samples whose nearest other sample shows the same person.
    pub nn_same_identity: f64,
    /// Share of samples with a same-person neighbour within cosine distance 0.1 (the default
    /// `eps_init` and DBSCAN radius).
    pub neighbour_within_0_1: f64,
    /// Histogram of cosine similarity in 24 bins over [-0.2, 1.0]: (bin start, same, different),
    /// each normalised to sum to 1.
    pub histogram: Vec<(f64, f64, f64)>,
}

fn percentiles(mut v: Vec<f32>) -> [f64; 5] {
    if v.is_empty() {
        return [f64::NAN; 5];
    }
    v.sort_by(f32::total_cmp);
    [0.05, 0.25, 0.5, 0.75, 0.95].map(|q| f64::from(v[((v.len() - 1) as f64 * q).round() as usize]))
}

/// Run the world for `duration_secs` and measure up to `max_samples` true detections.
pub fn calibrate(cfg: &WorldConfig, seed: u64, duration_secs: f64, max_samples: usize) -> Calibration {
    let mut world = World::new(cfg.clone(), seed);
    let steps = (duration_secs / cfg.dt_secs).round() as u64;
    let mut all: Vec<(Vec<f32>, i64)> = Vec::new();
    for _ in 0..steps {
        for f in world.step() {
            for d in f.detections.into_iter().filter(|d| d.person >= 0) {
                let mut e = d.observation.embedding;
                if kernels::normalize(&mut e) {
                    all.push((e, d.person));
                }
            }
        }
    }
    // A deterministic subsample spread over the run.
    let stride = all.len().div_ceil(max_samples.max(1)).max(1);
    let picked: Vec<&(Vec<f32>, i64)> = all.iter().step_by(stride).collect();
    let n = picked.len();
    let d = cfg.dim;
    let data: Vec<f32> = picked.iter().flat_map(|(e, _)| e.iter().copied()).collect();
    let mut gram = vec![0.0f32; n * n];
    kernels::gemm_nt(&data, &data, d, &mut gram);
    let (mut same, mut diff) = (Vec::new(), Vec::new());
    let mut rng = SplitMix64::new(seed);
    let (mut nn_same, mut close) = (0usize, 0usize);
    for i in 0..n {
        let mut best = (f32::NEG_INFINITY, 0usize);
        let mut near_same = false;
        for j in 0..n {
            if i == j {
                continue;
            }
            let s = gram[i * n + j];
            if s > best.0 {
                best = (s, j);
            }
            let same_person = picked[i].1 == picked[j].1;
            if same_person && 1.0 - s <= 0.1 {
                near_same = true;
            }
            // Keep a bounded random share of the pairs for the distributions.
            if j > i && rng.next_f64() < 0.2 {
                if same_person { same.push(s) } else { diff.push(s) }
            }
        }
        if n > 1 && picked[best.1].1 == picked[i].1 {
            nn_same += 1;
        }
        if near_same {
            close += 1;
        }
    }
    let bins = 24;
    let mut histogram: Vec<(f64, f64, f64)> =
        (0..bins).map(|b| (-0.2 + 1.2 * b as f64 / bins as f64, 0.0, 0.0)).collect();
    let bin = |s: f32| (((f64::from(s) + 0.2) / 1.2 * bins as f64) as usize).min(bins - 1);
    for &s in &same {
        histogram[bin(s)].1 += 1.0 / same.len() as f64;
    }
    for &s in &diff {
        histogram[bin(s)].2 += 1.0 / diff.len() as f64;
    }
    let identities = picked.iter().map(|p| p.1).collect::<std::collections::BTreeSet<_>>().len();
    Calibration {
        samples: n,
        identities,
        same_person: percentiles(same),
        different_people: percentiles(diff),
        nn_same_identity: if n > 0 { nn_same as f64 / n as f64 } else { 0.0 },
        neighbour_within_0_1: if n > 0 { close as f64 / n as f64 } else { 0.0 },
        histogram,
    }
}
