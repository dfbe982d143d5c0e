//! Seeded synthetic feature streams: people as clusters of unit vectors, seen in runs of
//! consecutive frames (a robot looking at someone for a while), with a few viewpoints each.
//!
//! Used by the benchmarks, the property tests and `swarm-sim replay --demo`, so all of them see
//! the same data for a seed. The generator is a fixed SplitMix64 written here, not `rand`: a
//! stream must stay bit-identical whatever version of a random-number crate is in the lock file.

use crate::kernels;

/// SplitMix64 (Steele, Lea and Flood 2014): tiny, fast, and good enough for test data.
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Advance as `n` calls of [`Self::next_u64`] would, in O(1) (the state is a counter).
    pub fn skip(&mut self, n: u64) {
        self.0 = self.0.wrapping_add(n.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    }
    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
    /// Uniform in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }
    /// Standard normal (Box-Muller): two draws, always.
    pub fn normal(&mut self) -> f64 {
        let u1 = self.next_f64().max(f64::MIN_POSITIVE);
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
    /// A random unit vector of dimension `dim`.
    pub fn unit(&mut self, dim: usize) -> Vec<f32> {
        loop {
            let mut v: Vec<f32> = (0..dim).map(|_| self.normal() as f32).collect();
            if kernels::normalize(&mut v) {
                return v;
            }
        }
    }
}

/// Shape of a synthetic stream.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthConfig {
    pub identities: usize,
    pub dim: usize,
    /// Samples in all (gallery stream and queries).
    pub samples: usize,
    /// Cosine similarity of any two people's identity vectors: a component every person shares
    /// (real re-id embeddings of different people are far from orthogonal).
    pub common: f32,
    /// People come in look-alike groups of `group` whose own components share this much
    /// (cosine), on top of `common`.
    pub lookalike: f32,
    pub group: usize,
    /// Norm of the per-sample noise relative to the unit identity vector.
    pub noise: f32,
    /// Norm of each identity's per-view offsets.
    pub view_spread: f32,
    pub views: usize,
    /// Mean length of a run of consecutive samples of one person.
    pub run_len: usize,
    /// Share of samples withheld as queries.
    pub query_fraction: f64,
    pub seed: u64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            identities: 30,
            dim: 512,
            samples: 20_000,
            common: 0.0,
            lookalike: 0.0,
            group: 1,
            noise: 0.25,
            view_spread: 0.2,
            views: 3,
            run_len: 25,
            query_fraction: 0.1,
            seed: 7,
        }
    }
}

/// A generated stream: the gallery part in arrival order and the withheld queries.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthStream {
    pub dim: usize,
    /// `n x dim` row-major, unit rows.
    pub features: Vec<f32>,
    pub ids: Vec<i64>,
    pub joints: Vec<u8>,
    pub query_features: Vec<f32>,
    pub query_ids: Vec<i64>,
}

impl SynthStream {
    pub fn len(&self) -> usize {
        self.ids.len()
    }
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
    pub fn row(&self, i: usize) -> &[f32] {
        &self.features[i * self.dim..(i + 1) * self.dim]
    }
}

pub fn generate(cfg: &SynthConfig) -> SynthStream {
    let mut rng = SplitMix64::new(cfg.seed);
    let d = cfg.dim;
    let shared = rng.unit(d);
    let (wc, wi) = (cfg.common.clamp(0.0, 1.0).sqrt(), (1.0 - cfg.common.clamp(0.0, 1.0)).sqrt());
    let (wg, wo) = (cfg.lookalike.clamp(0.0, 1.0).sqrt(), (1.0 - cfg.lookalike.clamp(0.0, 1.0)).sqrt());
    let groups: Vec<Vec<f32>> = (0..cfg.identities.div_ceil(cfg.group.max(1))).map(|_| rng.unit(d)).collect();
    let views: Vec<Vec<Vec<f32>>> = (0..cfg.identities)
        .map(|p| {
            let mine = rng.unit(d);
            let own: Vec<f32> = groups[p / cfg.group.max(1)].iter().zip(&mine).map(|(g, m)| wg * g + wo * m).collect();
            let base: Vec<f32> = shared.iter().zip(&own).map(|(s, o)| wc * s + wi * o).collect();
            (0..cfg.views.max(1))
                .map(|_| {
                    let off = rng.unit(d);
                    let mut v: Vec<f32> = base.iter().zip(&off).map(|(b, o)| b + cfg.view_spread * o).collect();
                    kernels::normalize(&mut v);
                    v
                })
                .collect()
        })
        .collect();
    let mut out = SynthStream {
        dim: d,
        features: Vec::new(),
        ids: Vec::new(),
        joints: Vec::new(),
        query_features: Vec::new(),
        query_ids: Vec::new(),
    };
    let mut left = 0usize;
    let (mut person, mut view) = (0, 0);
    let scale = cfg.noise / (d as f32).sqrt();
    for _ in 0..cfg.samples {
        if left == 0 {
            person = rng.below(cfg.identities.max(1));
            view = rng.below(cfg.views.max(1));
            left = 1 + rng.below(2 * cfg.run_len.max(1));
        }
        left -= 1;
        let centre = &views[person][view];
        let mut x: Vec<f32> = centre.iter().map(|c| c + scale * rng.normal() as f32).collect();
        kernels::normalize(&mut x);
        // Mostly well-seen people; now and then a partly occluded one.
        let joints = if rng.next_f64() < 0.85 { 12 + rng.below(6) } else { 1 + rng.below(11) } as u8;
        if rng.next_f64() < cfg.query_fraction {
            out.query_features.extend(x);
            out.query_ids.push(person as i64);
        } else {
            out.features.extend(x);
            out.ids.push(person as i64);
            out.joints.push(joints);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skip_is_that_many_draws() {
        for n in [0u64, 1, 2, 7, 1024, 1 << 40] {
            let (mut a, mut b) = (SplitMix64::new(99), SplitMix64::new(99));
            a.skip(n);
            if n < 5000 {
                for _ in 0..n {
                    b.next_u64();
                }
            } else {
                b.skip(n / 2);
                b.skip(n - n / 2);
            }
            assert_eq!(a.next_u64(), b.next_u64(), "n = {n}");
        }
        // A normal takes two draws.
        let (mut a, mut b) = (SplitMix64::new(5), SplitMix64::new(5));
        a.normal();
        b.skip(2);
        assert_eq!(a.next_u64(), b.next_u64());
    }

    #[test]
    fn same_seed_same_stream() {
        let cfg = SynthConfig { samples: 500, dim: 16, ..SynthConfig::default() };
        assert_eq!(generate(&cfg), generate(&cfg));
        let other = generate(&SynthConfig { seed: 8, ..cfg.clone() });
        assert_ne!(generate(&cfg), other);
    }

    #[test]
    fn same_person_is_closer_than_different_people() {
        let s = generate(&SynthConfig { samples: 2000, ..SynthConfig::default() });
        let (mut same, mut diff) = (Vec::new(), Vec::new());
        for i in 0..200 {
            for j in i + 1..200 {
                let c = kernels::dot(s.row(i), s.row(j));
                if s.ids[i] == s.ids[j] { same.push(c) } else { diff.push(c) }
            }
        }
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        assert!(mean(&same) > 0.85 && mean(&diff) < 0.2, "{} {}", mean(&same), mean(&diff));
    }
}
