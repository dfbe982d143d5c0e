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
        let inv = 1.0 / norm;
        for v in embedding.iter_mut() {
            *v = (f64::from(*v) * inv) as f32;
        }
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
