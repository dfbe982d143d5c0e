//! Samples: one validated, L2-normalised appearance embedding with its skeleton evidence.
//!
//! Everything that enters a gallery (a local detection or a sample a peer offered) passes
//! [`Sample::new`], so the rest of the core may assume unit-norm, finite vectors of the gallery's
//! dimension. Invalid input is a [`SampleError`], never a panic.

use crate::ids::{ObservationId, RobotId, SimTime, TrackId};
use crate::kernels;

/// Why an input sample was refused. The variants are the `reason` label of the rejection counter.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SampleError {
    #[error("embedding has dimension {got}, the gallery expects {expected}")]
    WrongDimension { expected: usize, got: usize },
    #[error("embedding holds a NaN or infinite value at index {index}")]
    NonFinite { index: usize },
    #[error("embedding has zero norm")]
    ZeroNorm,
    #[error("{got} joints visible, at most {max} exist")]
    JointsOutOfRange { got: u8, max: u8 },
}

/// The rejection reasons as a closed set, for counting.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum RejectReason {
    WrongDimension,
    NonFinite,
    ZeroNorm,
    JointsOutOfRange,
}

impl RejectReason {
    pub const ALL: [RejectReason; 4] =
        [RejectReason::WrongDimension, RejectReason::NonFinite, RejectReason::ZeroNorm, RejectReason::JointsOutOfRange];

    /// Stable snake_case name, used as a metrics label.
    pub fn as_str(self) -> &'static str {
        match self {
            RejectReason::WrongDimension => "wrong_dimension",
            RejectReason::NonFinite => "non_finite",
            RejectReason::ZeroNorm => "zero_norm",
            RejectReason::JointsOutOfRange => "joints_out_of_range",
        }
    }
}

impl SampleError {
    pub fn reason(&self) -> RejectReason {
        match self {
            SampleError::WrongDimension { .. } => RejectReason::WrongDimension,
            SampleError::NonFinite { .. } => RejectReason::NonFinite,
            SampleError::ZeroNorm => RejectReason::ZeroNorm,
            SampleError::JointsOutOfRange { .. } => RejectReason::JointsOutOfRange,
        }
    }
}

/// Counts of refused samples, by reason.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Rejections {
    counts: [u64; 4],
}

impl Rejections {
    pub fn count(&mut self, reason: RejectReason) {
        self.counts[reason as usize] += 1;
    }
    pub fn get(&self, reason: RejectReason) -> u64 {
        self.counts[reason as usize]
    }
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }
}

/// Where a sample came from and what a perception stack measured about it, without the vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SampleMeta {
    pub id: ObservationId,
    pub origin: RobotId,
    pub joints_visible: u8,
    pub observed_at: SimTime,
    pub track: Option<TrackId>,
}

/// A raw observation as a driver hands it in: the embedding is not yet checked or normalised.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    pub embedding: Vec<f32>,
    pub meta: SampleMeta,
}

/// How far from 1 the norm of a restored row may be for it to be kept as it was (a row
/// normalised in f32 is within a few 1e-8).
pub const RESTORED_NORM_SLACK: f64 = 1e-6;

/// A validated sample: finite, unit L2 norm, of the gallery's dimension.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    embedding: Vec<f32>,
    pub meta: SampleMeta,
}

impl Sample {
    /// Validate and L2-normalise. `dim` is the gallery's embedding dimension and `joints_total`
    /// the skeleton's joint count J (17 for COCO keypoints).
    pub fn new(mut embedding: Vec<f32>, meta: SampleMeta, dim: usize, joints_total: u8) -> Result<Sample, SampleError> {
        Sample::validate_in_place(&mut embedding, &meta, dim, joints_total)?;
        Ok(Sample { embedding, meta })
    }

    /// A row read back from a snapshot: [`Sample::new`]'s checks, but a row that is unit norm
    /// already (within [`RESTORED_NORM_SLACK`]) is kept bit for bit. Normalising is not
    /// idempotent in floating point: a stored row normalised again can move by an ulp (rows
    /// decoded from 8-bit offers, multiples of one step, often do), and a resumed robot must
    /// hold what it wrote. Any other row is normalised.
    pub fn restored(
        mut embedding: Vec<f32>,
        meta: SampleMeta,
        dim: usize,
        joints_total: u8,
    ) -> Result<Sample, SampleError> {
        let unit = embedding.len() == dim && (kernels::norm_f64(&embedding) - 1.0).abs() <= RESTORED_NORM_SLACK;
        if unit && meta.joints_visible <= joints_total {
            return Ok(Sample { embedding, meta });
        }
        Sample::validate_in_place(&mut embedding, &meta, dim, joints_total)?;
        Ok(Sample { embedding, meta })
    }

    /// [`Sample::new`]'s checks and normalisation on a row held elsewhere (a buffer of
    /// decoded rows), without an allocation of its own; on error the row is left as it was.
    pub fn validate_in_place(
        embedding: &mut [f32],
        meta: &SampleMeta,
        dim: usize,
        joints_total: u8,
    ) -> Result<(), SampleError> {
        if embedding.len() != dim {
            return Err(SampleError::WrongDimension { expected: dim, got: embedding.len() });
        }
        // Norm in f64: a vector of huge finite values must not overflow to inf in f32, and a NaN
        // or an infinity makes it non-finite, so one pass checks both (the index is looked for
        // only then).
        let norm = kernels::norm_f64(embedding);
        if !norm.is_finite() {
            let index = embedding.iter().position(|v| !v.is_finite()).unwrap_or(0);
            return Err(SampleError::NonFinite { index });
        }
        if meta.joints_visible > joints_total {
            return Err(SampleError::JointsOutOfRange { got: meta.joints_visible, max: joints_total });
        }
        if norm <= 0.0 || (norm as f32) < f32::MIN_POSITIVE {
            return Err(SampleError::ZeroNorm);
        }
        kernels::scale_f64(embedding, 1.0 / norm);
        debug_assert!((kernels::dot(embedding, embedding) - 1.0).abs() < 1e-4);
        Ok(())
    }

    pub fn from_observation(obs: Observation, dim: usize, joints_total: u8) -> Result<Sample, SampleError> {
        Sample::new(obs.embedding, obs.meta, dim, joints_total)
    }

    pub fn embedding(&self) -> &[f32] {
        &self.embedding
    }

    pub fn into_parts(self) -> (Vec<f32>, SampleMeta) {
        (self.embedding, self.meta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Precision;
    use crate::offer::Embedding;

    fn meta(joints: u8) -> SampleMeta {
        SampleMeta {
            id: ObservationId(1),
            origin: RobotId(0),
            joints_visible: joints,
            observed_at: SimTime(0),
            track: None,
        }
    }

    /// A stored row comes back bit for bit, where normalising it again would move some
    /// (rows decoded from 8-bit offers); any other row is checked and normalised as `new` does.
    #[test]
    fn a_restored_row_is_kept_as_stored() {
        let mut s = 0x853c_49e6_748f_ea9bu64;
        let mut moved = 0;
        // Short rows move more often (3 in 200 at 8 values): the test takes both lengths.
        for dim in [8usize, 512] {
            for _ in 0..200 {
                let raw: Vec<f32> = (0..dim)
                    .map(|_| {
                        s ^= s << 13;
                        s ^= s >> 7;
                        s ^= s << 17;
                        (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5
                    })
                    .collect();
                let decoded = Embedding::encode(&raw, Precision::I8).to_f32();
                let stored = Sample::new(decoded, meta(17), dim, 17).unwrap().into_parts().0;
                let back = Sample::restored(stored.clone(), meta(17), dim, 17).unwrap();
                assert_eq!(back.embedding(), &stored[..]);
                moved +=
                    usize::from(Sample::new(stored.clone(), meta(17), dim, 17).unwrap().embedding() != &stored[..]);
            }
        }
        assert!(moved > 0, "normalising twice moved no row: the case this guards against is gone");
        let long = vec![3.0f32, 4.0];
        let want = Sample::new(long.clone(), meta(9), 2, 17).unwrap();
        assert_eq!(Sample::restored(long, meta(9), 2, 17).unwrap().embedding(), want.embedding());
        for (bad, joints) in
            [(vec![f32::NAN, 1.0], 9), (vec![0.0, 0.0], 9), (vec![1.0, 0.0, 0.0], 9), (vec![1.0, 0.0], 18)]
        {
            assert_eq!(
                Sample::restored(bad.clone(), meta(joints), 2, 17).unwrap_err(),
                Sample::new(bad, meta(joints), 2, 17).unwrap_err()
            );
        }
    }
}
