//! Stage 2, classification (paper III-B, Eq. 2-3): `p_i(x) = softmax_i(cos(c_i, x) / nu)` over
//! the weighted class centroids; the top class is accepted when `p_top1 / p_top2 >= tau`, which
//! is `(s_1 - s_2) / nu >= ln tau` in similarities. With one class only, the sample is accepted
//! when its centroid is within `eps_init` (*chosen*: the reference has no one-class case).
//! Under the default profile `accept_max_distance` (*chosen*, 0.12) also bounds the top class's
//! distance: the ratio test alone absorbs newcomers that look like a known person.

use super::SwarmReidGallery;
use crate::ids::SimTime;
use crate::kernels;

/// What classification decided.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Verdict {
    /// Accepted into the class at this index, with the top class's share of the two highest
    /// softmax probabilities (1 with a single class).
    Accept(usize, f32),
    Unknown,
}

impl SwarmReidGallery {
    /// Classify a unit vector. Leaves its similarity to every centroid in `self.sims` (the
    /// optimisation seeds its eviction cache with them).
    pub(super) fn classify(&mut self, x: &[f32], _now: SimTime) -> Verdict {
        let n = self.classes.len();
        self.sims.clear();
        self.sims.resize(n, 0.0);
        if n == 0 {
            return Verdict::Unknown;
        }
        kernels::dots_rows(&self.centroids, x, &mut self.sims);
        let sims = &self.sims;
        let (top, accept, share) = if n == 1 {
            (0, 1.0 - sims[0] <= self.cfg.eps_init, 1.0)
        } else {
            let (mut t1, mut t2) = (0, 1);
            if sims[t2] > sims[t1] {
                std::mem::swap(&mut t1, &mut t2);
            }
            for (k, &s) in sims.iter().enumerate().skip(2) {
                if s > sims[t1] {
                    t2 = t1;
                    t1 = k;
                } else if s > sims[t2] {
                    t2 = k;
                }
            }
            let log_ratio = f64::from(sims[t1] - sims[t2]) / f64::from(self.cfg.nu);
            if let Some(t) = self.trace.as_mut() {
                t.row.top = Some((self.classes[t1].key, self.classes[t2].key, log_ratio.exp()));
            }
            // r / (1 + r) = 1 / (1 + exp(-ln r)): bounded, and finite for any gap.
            let share = 1.0 / (1.0 + (-log_ratio).exp());
            (t1, log_ratio >= f64::from(self.cfg.tau).ln(), share as f32)
        };
        let distance = f64::from(1.0 - sims[top]);
        let near_enough = self.cfg.accept_gate().is_none_or(|m| distance <= m);
        if accept && near_enough { Verdict::Accept(top, share) } else { Verdict::Unknown }
    }
}
