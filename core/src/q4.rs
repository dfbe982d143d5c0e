//! Four bits a value for offered vectors: a fixed random rotation, then the 16-level Lloyd-Max
//! quantiser of the normal distribution (Max 1960), two codes a byte.
//!
//! Why the rotation: the codebook fits values that are normally distributed around zero. An
//! embedding need not be (a ReLU network's features are nonnegative and sparse), but after a
//! random orthogonal rotation every coordinate is a weighted sum of all values, close to normal
//! whatever the embedding. The rotation is a randomised Walsh-Hadamard transform: fixed signs
//! (a pure function of the index, below), then the Hadamard matrix scaled to be orthonormal;
//! `d log d` additions, and its own inverse up to the signs. A length that is not a power of two
//! is padded with zeros to the next one, so the codes cover the padded length.
//!
//! Why Lloyd-Max and not a uniform grid: with 16 levels a uniform grid spanning the largest
//! magnitude (as the 8-bit encoding does) leaves most values in a few middle steps; the
//! Lloyd-Max levels minimise the mean squared error for normal values, about half the uniform
//! grid's here (tested). The scale is the least-squares gain of the chosen levels.
//!
//! The receiver normalises what it decodes, so only the direction matters: the cosine
//! similarity of a unit vector of 512 values to its decoding is about 0.995 (tested).

/// The positive half of the 16-level Lloyd-Max quantiser for the standard normal distribution
/// (J. Max, "Quantizing for minimum distortion", IRE Trans. Inf. Theory, 1960, table I); the
/// negative half mirrors it. Code `c` (0..16) is level `c - 8` counted from the middle:
/// codes 8..16 are `LEVELS[0..8]`, codes 7..=0 are `-LEVELS[0..8]`.
const LEVELS: [f32; 8] = [0.1284, 0.3881, 0.6568, 0.9424, 1.2562, 1.6180, 2.0690, 2.7326];

/// The value of code `c` (0..16) for a unit standard deviation.
#[inline(always)]
fn level(c: u8) -> f32 {
    let c = c & 0x0f;
    if c >= 8 { LEVELS[usize::from(c - 8)] } else { -LEVELS[usize::from(7 - c)] }
}

/// The 16 levels in code order (ascending).
fn table() -> [f32; 16] {
    std::array::from_fn(|c| level(c as u8))
}

/// The code whose level is nearest `x` (ties to the lower code; NaN to code 8).
#[inline(always)]
fn nearest(x: f32, table: &[f32; 16]) -> u8 {
    // The thresholds are the midpoints of neighbouring levels: count those below x.
    let mut c = 0u8;
    for i in 0..15 {
        c += u8::from(x > 0.5 * (table[i] + table[i + 1]));
    }
    if x.is_nan() { 8 } else { c }
}

/// The rotation's sign for index `i`: bit 0 of a SplitMix64 step of `i` from a fixed seed. Part
/// of the encoding: sender and receiver must agree on it.
#[inline(always)]
fn sign(i: usize) -> f32 {
    let mut z = (i as u64).wrapping_add(0x5157_4152_4d52_4551).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^= z >> 31;
    if z & 1 == 0 { 1.0 } else { -1.0 }
}

/// The padded length for `len` values: the next power of two, at least 2 (a whole byte of
/// codes); `None` if that overflows.
pub fn padded_len(len: usize) -> Option<usize> {
    len.max(2).checked_next_power_of_two()
}

/// The Walsh-Hadamard transform in place, unnormalised (`x.len()` a power of two).
fn hadamard(x: &mut [f32]) {
    let n = x.len();
    let mut h = 1;
    while h < n {
        for block in x.chunks_exact_mut(2 * h) {
            let (a, b) = block.split_at_mut(h);
            for (u, v) in a.iter_mut().zip(b.iter_mut()) {
                let (p, q) = (*u, *v);
                *u = p + q;
                *v = p - q;
            }
        }
        h *= 2;
    }
}

/// Encode `v`: `(scale, codes)`, two codes a byte (the even index in the low nibble), covering
/// `padded_len(v.len())` values. A vector with no finite nonzero energy gets scale 0 (it decodes
/// to zeros, which the receiver refuses, as it would refuse the vector itself).
pub fn encode(v: &[f32]) -> (f32, Vec<u8>) {
    let n = padded_len(v.len()).expect("an embedding's length is far below 2^63");
    let mut x = vec![0.0f32; n];
    let norm = 1.0 / (n as f32).sqrt();
    for (i, (o, &a)) in x.iter_mut().zip(v).enumerate() {
        *o = a * sign(i);
    }
    crate::kernels::wide(|| hadamard(&mut x));
    let energy: f64 = x.iter().map(|&a| f64::from(a * norm) * f64::from(a * norm)).sum();
    let sigma = (energy / n as f64).sqrt() as f32;
    if !(sigma.is_finite() && sigma > 0.0) {
        return (0.0, vec![0; n / 2]);
    }
    let table = table();
    let inv = norm / sigma;
    let mut codes = vec![0u8; n / 2];
    let (mut dot, mut sq) = (0.0f64, 0.0f64);
    for (pair, byte) in x.chunks_exact(2).zip(codes.iter_mut()) {
        let lo = nearest(pair[0] * inv, &table);
        let hi = nearest(pair[1] * inv, &table);
        for (a, c) in [(pair[0], lo), (pair[1], hi)] {
            let l = f64::from(table[usize::from(c)]);
            dot += f64::from(a * norm) * l;
            sq += l * l;
        }
        *byte = lo | (hi << 4);
    }
    // The least-squares gain of the chosen levels (positive: every level has the sign of its
    // value, and some value is nonzero).
    let scale = (dot / sq) as f32;
    if !(scale.is_finite() && scale > 0.0) {
        return (0.0, vec![0; n / 2]);
    }
    (scale, codes)
}

/// Decode `len` values from `(scale, codes)` onto the end of `out`. Codes that do not cover
/// `padded_len(len)` values append nothing (the receiver then refuses a vector of the wrong
/// length).
pub fn decode_onto(scale: f32, codes: &[u8], len: usize, out: &mut Vec<f32>) {
    let Some(n) = padded_len(len) else { return };
    if codes.len().checked_mul(2) != Some(n) {
        return;
    }
    let table = table();
    let mut x = vec![0.0f32; n];
    for (pair, &byte) in x.chunks_exact_mut(2).zip(codes) {
        pair[0] = table[usize::from(byte & 0x0f)] * scale;
        pair[1] = table[usize::from(byte >> 4)] * scale;
    }
    crate::kernels::wide(|| hadamard(&mut x));
    let norm = 1.0 / (n as f32).sqrt();
    out.extend(x[..len].iter().enumerate().map(|(i, &a)| a * norm * sign(i)));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::SplitMix64;

    /// A random unit vector, or (`relu`) one of nonnegative, sparse values.
    fn unit(rng: &mut SplitMix64, n: usize, relu: bool) -> Vec<f32> {
        if !relu {
            return rng.unit(n);
        }
        loop {
            let mut v: Vec<f32> = (0..n).map(|_| (rng.normal() as f32).max(0.0)).collect();
            if crate::kernels::normalize(&mut v) {
                return v;
            }
        }
    }

    fn cosine(a: &[f32], b: &[f32]) -> f32 {
        let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
        dot / (a.iter().map(|x| x * x).sum::<f32>().sqrt() * b.iter().map(|x| x * x).sum::<f32>().sqrt())
    }

    #[test]
    fn the_levels_ascend_and_the_nearest_code_is_nearest() {
        let t = table();
        assert!(t.windows(2).all(|w| w[0] < w[1]));
        assert!((0..16).all(|c| t[c] == -t[15 - c]));
        let mut rng = SplitMix64::new(3);
        for _ in 0..2000 {
            let x = (rng.next_f64() as f32 - 0.5) * 8.0;
            let c = nearest(x, &t);
            let best = (0..16).min_by(|&a, &b| (x - t[a]).abs().total_cmp(&(x - t[b]).abs())).unwrap();
            assert!((x - t[usize::from(c)]).abs() <= (x - t[best]).abs(), "{x}: {c} vs {best}");
        }
        assert_eq!(nearest(f32::NAN, &t), 8);
    }

    #[test]
    fn the_rotation_is_orthonormal_and_its_own_inverse() {
        let mut rng = SplitMix64::new(9);
        let v: Vec<f32> = (0..64).map(|_| rng.next_f64() as f32 - 0.5).collect();
        let mut x = v.clone();
        hadamard(&mut x);
        let e0: f32 = v.iter().map(|a| a * a).sum();
        let e1: f32 = x.iter().map(|a| a * a / 64.0).sum();
        assert!((e0 - e1).abs() < 1e-5 * e0);
        hadamard(&mut x);
        assert!(x.iter().zip(&v).all(|(a, b)| (a / 64.0 - b).abs() < 1e-6));
    }

    /// Any length (padded to a power of two), normal or nonnegative sparse (ReLU of normal)
    /// values: the decoding points where the vector points; a uniform 4-bit grid over the
    /// largest magnitude does clearly worse.
    #[test]
    fn decodings_keep_the_direction_better_than_a_uniform_grid() {
        let mut rng = SplitMix64::new(21);
        for (n, relu) in [(512, false), (512, true), (256, false), (300, true), (7, false), (1, false)] {
            let (mut worst, mut mean, mut uniform) = (1.0f32, 0.0f32, 0.0f32);
            for _ in 0..50 {
                let v = unit(&mut rng, n, relu);
                let (scale, codes) = encode(&v);
                assert_eq!(codes.len() * 2, padded_len(n).unwrap());
                let mut d = Vec::new();
                decode_onto(scale, &codes, n, &mut d);
                assert_eq!(d.len(), n);
                let c = cosine(&v, &d);
                worst = worst.min(c);
                mean += c / 50.0;
                let max = v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
                let u: Vec<f32> = v.iter().map(|x| (x / max * 7.0).round() * max / 7.0).collect();
                uniform += cosine(&v, &u) / 50.0;
            }
            if n >= 256 {
                assert!(worst > 0.99, "{n} {relu}: worst cosine {worst}");
                // Squared error (1 - cos, for unit vectors) at most 0.7 of the uniform grid's.
                assert!(1.0 - mean < 0.7 * (1.0 - uniform), "{n} {relu}: {mean} vs uniform {uniform}");
            }
        }
    }

    #[test]
    fn nothing_to_encode_and_malformed_codes_decode_to_nothing_usable() {
        for v in [vec![0.0f32; 8], vec![f32::NAN, 1.0, 0.0], vec![f32::INFINITY; 3]] {
            let (scale, codes) = encode(&v);
            assert_eq!(scale, 0.0);
            let mut d = Vec::new();
            decode_onto(scale, &codes, v.len(), &mut d);
            assert!(d.iter().all(|&x| x == 0.0));
        }
        let mut d = vec![1.0];
        decode_onto(1.0, &[0; 3], 8, &mut d); // 6 codes for 8 values
        decode_onto(1.0, &[0; 4], usize::MAX, &mut d);
        assert_eq!(d, [1.0]);
    }

    #[test]
    fn encoding_is_deterministic() {
        let mut rng = SplitMix64::new(4);
        let v = unit(&mut rng, 512, false);
        assert_eq!(encode(&v), encode(&v.clone()));
    }
}
