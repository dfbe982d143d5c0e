//! The unknown buffer of the Unknown Data Manager, with its DBSCAN neighbourhood graph kept up
//! to date as samples come and go.
//!
//! DBSCAN runs every `cluster_every` new unknowns on the whole buffer (up to 2,000 samples of
//! 512-d): recomputing its Gram matrix each time costs ~2 GMAC, while keeping the eps-graph
//! costs one pass of dot products (the new sample against the buffer) per arrival. The graph
//! is exactly the one the Gram matrix would give, so the clusters are the same.
//!
//! Storage is slot-based (a slot is reused after its sample leaves) so removal never moves
//! vectors; `order` keeps the live slots oldest first, which is the order DBSCAN and offers see.

use crate::dbscan::{self, Labels};
use crate::kernels;
use crate::sample::SampleMeta;
use std::collections::VecDeque;

#[derive(Clone, Debug)]
struct Slot {
    meta: SampleMeta,
    seq: u64,
    /// Live slots within eps.
    neighbours: Vec<u32>,
}

#[derive(Clone, Debug)]
pub(crate) struct UnknownBuffer {
    dim: usize,
    min_sim: f32,
    capacity: usize,
    /// `slots.len() x dim`, row-major; rows of free slots are stale.
    data: Vec<f32>,
    slots: Vec<Option<Slot>>,
    free: Vec<u32>,
    order: VecDeque<u32>,
    scratch: Vec<f32>,
}

impl UnknownBuffer {
    pub fn new(dim: usize, eps: f32, capacity: usize) -> UnknownBuffer {
        UnknownBuffer {
            dim,
            min_sim: 1.0 - eps,
            capacity: capacity.max(1),
            data: Vec::new(),
            slots: Vec::new(),
            free: Vec::new(),
            order: VecDeque::new(),
            scratch: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.order.len()
    }

    /// Add a sample (unit norm); returns how many of the oldest were dropped to make room.
    pub fn push(&mut self, x: &[f32], meta: SampleMeta, seq: u64) -> usize {
        let mut dropped = 0;
        while self.order.len() >= self.capacity {
            if let Some(old) = self.order.pop_front() {
                self.release(old);
                dropped += 1;
            }
        }
        self.scratch.clear();
        self.scratch.resize(self.slots.len(), 0.0);
        kernels::dots_rows(&self.data, x, &mut self.scratch);
        let slot = match self.free.pop() {
            Some(s) => s,
            None => {
                self.slots.push(None);
                self.data.resize(self.slots.len() * self.dim, 0.0);
                (self.slots.len() - 1) as u32
            }
        };
        let mut neighbours = Vec::new();
        for (other, &sim) in self.scratch.iter().enumerate() {
            if sim >= self.min_sim
                && let Some(o) = self.slots[other].as_mut()
            {
                o.neighbours.push(slot);
                neighbours.push(other as u32);
            }
        }
        let d = self.dim;
        self.data[slot as usize * d..(slot as usize + 1) * d].copy_from_slice(x);
        self.slots[slot as usize] = Some(Slot { meta, seq, neighbours });
        self.order.push_back(slot);
        dropped
    }

    fn release(&mut self, slot: u32) {
        if let Some(s) = self.slots[slot as usize].take() {
            for n in s.neighbours {
                if let Some(o) = self.slots[n as usize].as_mut() {
                    o.neighbours.retain(|&m| m != slot);
                }
            }
            self.free.push(slot);
        }
    }

    /// The live samples, oldest first: (vector, provenance, sequence number).
    pub fn iter(&self) -> impl Iterator<Item = (&[f32], &SampleMeta, u64)> {
        self.order.iter().filter_map(|&s| {
            let slot = self.slots[s as usize].as_ref()?;
            Some((&self.data[s as usize * self.dim..(s as usize + 1) * self.dim], &slot.meta, slot.seq))
        })
    }

    /// DBSCAN over the buffer; labels index the samples in [`Self::iter`] order.
    pub fn dbscan(&self, min_samples: usize) -> Labels {
        let mut position = vec![usize::MAX; self.slots.len()];
        for (i, &s) in self.order.iter().enumerate() {
            position[s as usize] = i;
        }
        let graph: Vec<Vec<usize>> = self
            .order
            .iter()
            .map(|&s| {
                let mut nb: Vec<usize> = self.slots[s as usize]
                    .as_ref()
                    .map(|slot| slot.neighbours.iter().map(|&n| position[n as usize]).collect())
                    .unwrap_or_default();
                nb.sort_unstable();
                nb
            })
            .collect();
        dbscan::dbscan_graph(&graph, min_samples)
    }

    /// Keep the samples whose flag (in [`Self::iter`] order) is true.
    pub fn retain(&mut self, keep: &[bool]) {
        let order: Vec<u32> = self.order.iter().copied().collect();
        self.order.clear();
        for (i, s) in order.into_iter().enumerate() {
            if keep.get(i).copied().unwrap_or(true) {
                self.order.push_back(s);
            } else {
                self.release(s);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ids::{ObservationId, RobotId, SimTime};
    use crate::synth::SplitMix64;

    fn meta(i: u64) -> SampleMeta {
        SampleMeta {
            id: ObservationId(i),
            origin: RobotId(0),
            joints_visible: 17,
            observed_at: SimTime(i),
            track: None,
        }
    }

    /// The incremental graph gives the clusters that DBSCAN on the buffer's rows gives, through
    /// arrivals, evictions of the oldest and removals.
    #[test]
    fn incremental_graph_matches_dbscan_from_scratch() {
        let dim = 8;
        let mut rng = SplitMix64::new(4);
        let centres: Vec<Vec<f32>> = (0..5).map(|_| rng.unit(dim)).collect();
        let mut buf = UnknownBuffer::new(dim, 0.1, 60);
        for i in 0..400u64 {
            let c = &centres[rng.below(5)];
            let mut x: Vec<f32> = c.iter().map(|v| v + 0.12 * rng.normal() as f32 / (dim as f32).sqrt()).collect();
            kernels::normalize(&mut x);
            buf.push(&x, meta(i), i);
            if i % 37 == 0 {
                let keep: Vec<bool> = (0..buf.len()).map(|k| k % 3 != 0).collect();
                buf.retain(&keep);
            }
            if i % 10 == 0 {
                let rows: Vec<f32> = buf.iter().flat_map(|(r, _, _)| r.iter().copied()).collect();
                let scratch = dbscan::dbscan(&rows, dim, 0.1, 2);
                assert_eq!(buf.dbscan(2), scratch, "after {i} arrivals");
            }
        }
        assert_eq!(buf.len(), 60);
    }
}
