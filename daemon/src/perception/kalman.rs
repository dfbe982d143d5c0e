//! The constant-velocity Kalman filter of a box, as SORT, DeepSORT and ByteTrack keep it: state
//! `[cx, cy, a, h, vcx, vcy, va, vh]` (centre, aspect ratio w/h, height, and their velocities
//! per frame), noise proportional to the box's height.

use super::frame::BoxXyxy;
use nalgebra::{SMatrix, SVector};

type State = SVector<f64, 8>;
type Cov = SMatrix<f64, 8, 8>;

const STD_POSITION: f64 = 1.0 / 20.0;
const STD_VELOCITY: f64 = 1.0 / 160.0;

/// One box's filter.
#[derive(Clone, Debug, PartialEq)]
pub struct BoxFilter {
    mean: State,
    cov: Cov,
}

/// `[cx, cy, a, h]` of a box.
fn measure(b: &BoxXyxy) -> SVector<f64, 4> {
    let (w, h) = (f64::from(b.x2 - b.x1), f64::from(b.y2 - b.y1).max(1e-3));
    SVector::<f64, 4>::new(f64::from(b.x1) + w / 2.0, f64::from(b.y1) + h / 2.0, w / h, h)
}

impl BoxFilter {
    /// A new track at `b`, not moving, with a wide velocity uncertainty.
    pub fn new(b: &BoxXyxy) -> BoxFilter {
        let z = measure(b);
        let h = z[3];
        let mut mean = State::zeros();
        mean.fixed_rows_mut::<4>(0).copy_from(&z);
        let std = [
            2.0 * STD_POSITION * h,
            2.0 * STD_POSITION * h,
            1e-2,
            2.0 * STD_POSITION * h,
            10.0 * STD_VELOCITY * h,
            10.0 * STD_VELOCITY * h,
            1e-5,
            10.0 * STD_VELOCITY * h,
        ];
        BoxFilter { mean, cov: Cov::from_diagonal(&State::from_iterator(std.iter().map(|s| s * s))) }
    }

    /// One frame ahead.
    pub fn predict(&mut self) {
        let h = self.mean[3];
        let mut f = Cov::identity();
        for i in 0..4 {
            f[(i, i + 4)] = 1.0;
        }
        let std = [
            STD_POSITION * h,
            STD_POSITION * h,
            1e-2,
            STD_POSITION * h,
            STD_VELOCITY * h,
            STD_VELOCITY * h,
            1e-5,
            STD_VELOCITY * h,
        ];
        let q = Cov::from_diagonal(&State::from_iterator(std.iter().map(|s| s * s)));
        self.mean = f * self.mean;
        self.cov = f * self.cov * f.transpose() + q;
    }

    /// Correct with a measured box.
    pub fn update(&mut self, b: &BoxXyxy) {
        let z = measure(b);
        let h = self.mean[3];
        let r = SMatrix::<f64, 4, 4>::from_diagonal(&SVector::<f64, 4>::from_iterator(
            [STD_POSITION * h, STD_POSITION * h, 1e-1, STD_POSITION * h].iter().map(|s| s * s),
        ));
        let p_ht = self.cov.fixed_columns::<4>(0).into_owned(); // P H^T (H selects the first 4)
        let s = p_ht.fixed_rows::<4>(0).into_owned() + r; // H P H^T + R
        // S is symmetric positive definite (R is); a failure would mean a non-finite state.
        let Some(s_inv) = s.try_inverse() else { return };
        let k = p_ht * s_inv;
        let innovation = z - self.mean.fixed_rows::<4>(0);
        self.mean += k * innovation;
        self.cov -= k * p_ht.transpose();
    }

    /// The box the state stands for.
    pub fn bbox(&self) -> BoxXyxy {
        let (cx, cy, a, h) = (self.mean[0], self.mean[1], self.mean[2], self.mean[3].max(1e-3));
        let w = (a * h).max(1e-3);
        BoxXyxy {
            x1: (cx - w / 2.0) as f32,
            y1: (cy - h / 2.0) as f32,
            x2: (cx + w / 2.0) as f32,
            y2: (cy + h / 2.0) as f32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_box_moving_at_constant_speed_is_followed_and_predicted() {
        let at = |t: f32| BoxXyxy { x1: 10.0 + 3.0 * t, y1: 20.0, x2: 40.0 + 3.0 * t, y2: 100.0 };
        let mut f = BoxFilter::new(&at(0.0));
        for t in 1..30 {
            f.predict();
            f.update(&at(t as f32));
        }
        // Three frames with no measurement: the velocity carries it.
        for _ in 0..3 {
            f.predict();
        }
        let p = f.bbox();
        let want = at(32.0);
        for (got, want) in [(p.x1, want.x1), (p.y1, want.y1), (p.x2, want.x2), (p.y2, want.y2)] {
            assert!((got - want).abs() < 1.0, "{p:?} vs {want:?}");
        }
    }
}
