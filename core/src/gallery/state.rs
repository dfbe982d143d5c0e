//! What the gallery shows and keeps: snapshots for scoring and persistence, the samples still
//! waiting, and the restore of an exported state after a restart.

use super::{Phase, SwarmReidGallery};
use crate::engine::{Alias, ClassView, GallerySnapshot, GalleryState, RestoreError, SnapshotClass};
use crate::ids::SimTime;
use crate::sample::{Observation, Sample};

impl SwarmReidGallery {
    pub(super) fn snapshot_now(&self) -> GallerySnapshot {
        let mut classes: Vec<SnapshotClass> = self
            .classes
            .iter()
            .map(|c| SnapshotClass {
                key: c.key,
                swarm_id: c.swarm_id,
                members: c.metas().to_vec(),
                embeddings: c.data().to_vec(),
            })
            .collect();
        classes.sort_by_key(|c| c.key);
        GallerySnapshot {
            robot: self.robot,
            dim: self.dim,
            classes,
            pending: self.unknowns.len() + self.candidate_samples,
        }
    }

    pub(super) fn views(&self) -> Vec<ClassView<'_>> {
        let mut v: Vec<ClassView<'_>> = self
            .classes
            .iter()
            .map(|c| ClassView {
                key: c.key,
                swarm_id: c.swarm_id,
                members: std::borrow::Cow::Borrowed(c.metas()),
                embeddings: std::borrow::Cow::Borrowed(c.data()),
            })
            .collect();
        v.sort_by_key(|c| c.key);
        v
    }

    /// The unknowns and the candidates' members in arrival order, and the next own counter.
    pub(super) fn pending_now(&self) -> (Vec<Observation>, u32) {
        let mut pending: Vec<(u64, Observation)> = self
            .unknowns
            .iter()
            .map(|(x, meta, seq)| (seq, Observation { embedding: x.to_vec(), meta: *meta }))
            .chain(self.candidates.iter().flat_map(|c| {
                (0..c.class.len()).map(|m| {
                    (c.class.stamp(m), Observation { embedding: c.class.member(m).to_vec(), meta: c.class.metas()[m] })
                })
            }))
            .collect();
        // Arrival order, so that a restore re-buffers them as they came.
        pending.sort_by_key(|(seq, _)| *seq);
        (pending.into_iter().map(|(_, o)| o).collect(), self.next_counter)
    }

    /// The alias table as (remote key, local class key), oldest first.
    pub(super) fn aliases_now(&self) -> Vec<Alias> {
        self.aliases
            .iter()
            .filter_map(|(k, &i)| self.classes.get(i).map(|c| Alias { remote: *k, local: c.key, fused: 0 }))
            .collect()
    }

    pub(super) fn restore_from(&mut self, now: SimTime, state: &GalleryState) -> Result<(), RestoreError> {
        let snap = &state.snapshot;
        state.check_owner(self.robot, self.dim)?;
        if !self.classes.is_empty() || self.candidate_samples > 0 || self.unknowns.len() > 0 {
            return Err(RestoreError::NotEmpty);
        }
        // A baseline's classes carry absorbed mass, ours only members: not ours to take.
        if !state.masses.is_empty() {
            return Err(RestoreError::WrongMethod("swarm-reid"));
        }
        // Check everything before taking anything: a bad state is refused whole.
        let mut keys = std::collections::HashSet::new();
        let mut classes = Vec::with_capacity(snap.classes.len());
        for c in &snap.classes {
            let bad = |reason: String| RestoreError::BadClass { class: format!("{:?}", c.key), reason };
            if !keys.insert(c.key) {
                return Err(bad("listed twice".into()));
            }
            if c.members.is_empty() || c.embeddings.len() != c.members.len() * self.dim {
                return Err(bad(format!("{} members but {} values", c.members.len(), c.embeddings.len())));
            }
            let mut rows = Vec::with_capacity(c.embeddings.len());
            for (row, meta) in c.embeddings.chunks_exact(self.dim).zip(&c.members) {
                let s = Sample::restored(row.to_vec(), *meta, self.dim, self.cfg.joints_total)
                    .map_err(|e| bad(format!("member {:?}: {e}", meta.id)))?;
                rows.extend_from_slice(s.embedding());
            }
            classes.push((c, rows));
        }
        let mut pending = Vec::with_capacity(state.pending.len());
        for o in &state.pending {
            let s = Sample::restored(o.embedding.clone(), o.meta, self.dim, self.cfg.joints_total).map_err(|e| {
                RestoreError::BadClass { class: "pending".into(), reason: format!("sample {:?}: {e}", o.meta.id) }
            })?;
            pending.push(s);
        }
        let own_max = snap.classes.iter().filter(|c| c.key.origin == self.robot).map(|c| c.key.counter + 1).max();
        self.next_counter = state.next_counter.max(own_max.unwrap_or(0));
        for key in &state.seen {
            self.seen.insert(*key);
        }
        for (c, rows) in classes {
            let i = self.new_class(c.key, c.swarm_id);
            for meta in &c.members {
                if meta.origin != self.robot {
                    self.seen.insert((meta.origin, meta.id));
                }
            }
            self.extend_class(i, &rows, &c.members, None, false);
        }
        // Aliases of classes the state holds; others (a class since evicted) are dropped.
        for a in &state.aliases {
            if let Some(&i) = self.by_key.get(&a.local) {
                self.aliases.insert(a.remote, i);
            }
        }
        if self.classes.is_empty() {
            for s in pending {
                self.first_seen.get_or_insert(now);
                self.add_candidate(s);
            }
        } else {
            self.phase = Phase::General;
            for s in pending {
                let (x, meta) = s.into_parts();
                self.buffer_unknown(&x, &[meta]);
            }
        }
        Ok(())
    }
}
