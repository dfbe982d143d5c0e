//! A ByteTrack-style multi-object tracker (Zhang et al., ECCV 2022): every detection box is
//! kept, the low-score ones too, and associated with the tracks in two stages.
//!
//! Per frame:
//! 1. predict every track one frame ahead (its Kalman box, [`super::kalman`]);
//! 2. the high-score boxes against the tracked and lost tracks, by IoU weighted by the score;
//! 3. the low-score boxes against the tracked tracks left, by IoU alone: a person half hidden
//!    keeps their track instead of starting a new one later; tracks still unmatched are lost;
//! 4. the high-score boxes left against the tracks born last frame (unconfirmed); those
//!    unmatched die;
//! 5. a high-score box still left, above `new_track_score`, starts a track (confirmed at once
//!    on the first frame, else when it is matched again);
//! 6. a track lost for more than `max_lost_frames` frames dies.
//!
//! Assignments are minimum-cost ([`super::assign`]); track ids count up from 1 and are never
//! reused. Same boxes in, same ids out.
//!
//! Written here: the Rust ByteTrack crates bring a tensor and DMA stack (`edgefirst-tracker`)
//! or Python bindings (`trackforge`) along; this is the algorithm and nothing else.

use super::assign::assign;
use super::frame::BoxXyxy;
use super::kalman::BoxFilter;
use serde::{Deserialize, Serialize};
use swarm_reid_core::config::Checker;

/// The tracker's settings (`[perception.tracker]`), ByteTrack's defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackerConfig {
    /// Boxes at or above this score are high-score boxes (ByteTrack's `track_thresh`).
    pub high_score: f32,
    /// Boxes below this score are ignored.
    pub low_score: f32,
    /// A high-score box left unmatched starts a track from this score.
    pub new_track_score: f32,
    /// Largest cost `1 - IoU * score` of a high-score match (ByteTrack's `match_thresh`).
    pub match_cost: f32,
    /// Largest cost `1 - IoU` of a low-score match.
    pub low_match_cost: f32,
    /// Largest cost of a match with an unconfirmed track.
    pub unconfirmed_match_cost: f32,
    /// Frames a lost track is kept for a box to take it up again (ByteTrack's buffer: 30 frames
    /// at 30 fps).
    pub max_lost_frames: u32,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        TrackerConfig {
            high_score: 0.5,
            low_score: 0.1,
            new_track_score: 0.6,
            match_cost: 0.8,
            low_match_cost: 0.5,
            unconfirmed_match_cost: 0.7,
            max_lost_frames: 30,
        }
    }
}

impl TrackerConfig {
    pub fn check(&self, c: &mut Checker) {
        c.range("tracker.high_score", f64::from(self.high_score), 0.0, 1.0);
        c.range("tracker.low_score", f64::from(self.low_score), 0.0, 1.0);
        c.range("tracker.new_track_score", f64::from(self.new_track_score), 0.0, 1.0);
        c.range("tracker.match_cost", f64::from(self.match_cost), 0.0, 1.0);
        c.range("tracker.low_match_cost", f64::from(self.low_match_cost), 0.0, 1.0);
        c.range("tracker.unconfirmed_match_cost", f64::from(self.unconfirmed_match_cost), 0.0, 1.0);
        c.check(self.low_score <= self.high_score, "tracker.low_score", "must not exceed tracker.high_score");
        c.range("tracker.max_lost_frames", f64::from(self.max_lost_frames), 0.0, 100_000.0);
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum State {
    /// Born last frame, not yet seen twice.
    Unconfirmed,
    Tracked,
    Lost,
}

#[derive(Clone, Debug)]
struct Track {
    id: u64,
    filter: BoxFilter,
    state: State,
    last_frame: u64,
}

/// The tracker of one camera.
#[derive(Clone, Debug)]
pub struct Tracker {
    cfg: TrackerConfig,
    tracks: Vec<Track>,
    frame: u64,
    next_id: u64,
}

/// IoU of two boxes.
pub fn iou(a: &BoxXyxy, b: &BoxXyxy) -> f32 {
    let w = (a.x2.min(b.x2) - a.x1.max(b.x1)).max(0.0);
    let h = (a.y2.min(b.y2) - a.y1.max(b.y1)).max(0.0);
    let inter = w * h;
    let union = (a.x2 - a.x1) * (a.y2 - a.y1) + (b.x2 - b.x1) * (b.y2 - b.y1) - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}

impl Tracker {
    pub fn new(cfg: TrackerConfig) -> Tracker {
        Tracker { cfg, tracks: Vec::new(), frame: 0, next_id: 1 }
    }

    /// Live tracks (tracked, lost or unconfirmed).
    pub fn len(&self) -> usize {
        self.tracks.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tracks.is_empty()
    }

    /// One frame's boxes with their scores; the confirmed track of each box (`None`: ignored,
    /// or its track is not confirmed yet).
    pub fn update(&mut self, boxes: &[(BoxXyxy, f32)]) -> Vec<Option<u64>> {
        self.frame += 1;
        let frame = self.frame;
        let mut out = vec![None; boxes.len()];
        for t in &mut self.tracks {
            if t.state != State::Unconfirmed {
                t.filter.predict();
            }
        }
        let finite = |b: &BoxXyxy, s: f32| {
            [b.x1, b.y1, b.x2, b.y2, s].iter().all(|v| v.is_finite()) && b.x2 > b.x1 && b.y2 > b.y1
        };
        let (mut high, mut low) = (Vec::new(), Vec::new());
        for (i, (b, s)) in boxes.iter().enumerate() {
            if !finite(b, *s) {
                continue;
            }
            if *s >= self.cfg.high_score {
                high.push(i);
            } else if *s >= self.cfg.low_score {
                low.push(i);
            }
        }
        // Stage 1: high-score boxes against tracked and lost tracks.
        let pool: Vec<usize> = (0..self.tracks.len()).filter(|&t| self.tracks[t].state != State::Unconfirmed).collect();
        let (pool_left, high_left) = self.associate(&pool, &high, boxes, true, self.cfg.match_cost, &mut out);
        // Stage 2: low-score boxes against the tracked tracks left.
        let tracked_left: Vec<usize> =
            pool_left.iter().copied().filter(|&t| self.tracks[t].state == State::Tracked).collect();
        let (unmatched, _) = self.associate(&tracked_left, &low, boxes, false, self.cfg.low_match_cost, &mut out);
        for t in unmatched {
            self.tracks[t].state = State::Lost;
        }
        // Stage 3: the high-score boxes left against last frame's newborns.
        let newborn: Vec<usize> =
            (0..self.tracks.len()).filter(|&t| self.tracks[t].state == State::Unconfirmed).collect();
        let (stillborn, high_left) =
            self.associate(&newborn, &high_left, boxes, true, self.cfg.unconfirmed_match_cost, &mut out);
        let mut dead = vec![false; self.tracks.len()];
        for t in stillborn {
            dead[t] = true;
        }
        for (t, track) in self.tracks.iter().enumerate() {
            if track.state == State::Lost && frame - track.last_frame > u64::from(self.cfg.max_lost_frames) {
                dead[t] = true;
            }
        }
        let mut i = 0;
        self.tracks.retain(|_| {
            i += 1;
            !dead[i - 1]
        });
        // New tracks.
        for d in high_left {
            let (b, s) = &boxes[d];
            if *s < self.cfg.new_track_score {
                continue;
            }
            let id = self.next_id;
            self.next_id += 1;
            let state = if frame == 1 { State::Tracked } else { State::Unconfirmed };
            self.tracks.push(Track { id, filter: BoxFilter::new(b), state, last_frame: frame });
            if state == State::Tracked {
                out[d] = Some(id);
            }
        }
        out
    }

    /// Match `tracks` with `dets` at a cost of at most `max_cost`; the matched tracks take their
    /// box (and are tracked), `out` their ids. The tracks and boxes left.
    fn associate(
        &mut self,
        tracks: &[usize],
        dets: &[usize],
        boxes: &[(BoxXyxy, f32)],
        fuse_score: bool,
        max_cost: f32,
        out: &mut [Option<u64>],
    ) -> (Vec<usize>, Vec<usize>) {
        let mut cost = Vec::with_capacity(tracks.len() * dets.len());
        for &t in tracks {
            let predicted = self.tracks[t].filter.bbox();
            for &d in dets {
                let (b, s) = &boxes[d];
                let sim = iou(&predicted, b) * if fuse_score { *s } else { 1.0 };
                cost.push(f64::from(1.0 - sim));
            }
        }
        let pairs = assign(&cost, tracks.len(), dets.len(), f64::from(max_cost));
        let (mut track_used, mut det_used) = (vec![false; tracks.len()], vec![false; dets.len()]);
        for (ti, di) in pairs {
            // A pair with no overlap at all is never a match, whatever the gate.
            if cost[ti * dets.len() + di] >= 1.0 {
                continue;
            }
            track_used[ti] = true;
            det_used[di] = true;
            let track = &mut self.tracks[tracks[ti]];
            track.filter.update(&boxes[dets[di]].0);
            track.state = State::Tracked;
            track.last_frame = self.frame;
            out[dets[di]] = Some(track.id);
        }
        let tracks_left = tracks.iter().zip(&track_used).filter(|(_, u)| !**u).map(|(t, _)| *t).collect();
        let dets_left = dets.iter().zip(&det_used).filter(|(_, u)| !**u).map(|(d, _)| *d).collect();
        (tracks_left, dets_left)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bx(x: f32, y: f32) -> BoxXyxy {
        BoxXyxy { x1: x, y1: y, x2: x + 40.0, y2: y + 100.0 }
    }

    #[test]
    fn two_people_walking_past_each_other_keep_their_ids() {
        let mut t = Tracker::new(TrackerConfig::default());
        let mut ids = Vec::new();
        for f in 0..60 {
            let x = f as f32 * 5.0;
            // A walks right, B left, on slightly different rows; they cross at frame 30.
            let frame = [(bx(x, 100.0), 0.9), (bx(300.0 - x, 110.0), 0.9)];
            ids.push(t.update(&frame));
        }
        assert_eq!(ids[0], [Some(1), Some(2)]);
        assert!(ids.iter().all(|f| f == &ids[0]), "{ids:?}");
    }

    #[test]
    fn a_low_score_box_keeps_a_track_and_a_gap_is_bridged() {
        let mut t = Tracker::new(TrackerConfig::default());
        let mut ids = Vec::new();
        for f in 0..40 {
            let b = bx(f as f32 * 4.0, 50.0);
            let frame: Vec<(BoxXyxy, f32)> = match f {
                10..=14 => vec![(b, 0.3)], // half hidden: a low score
                20..=25 => vec![],         // fully hidden: missed
                _ => vec![(b, 0.9)],
            };
            let got = t.update(&frame);
            if let Some(id) = got.first() {
                ids.push(*id);
            }
        }
        assert!(ids.iter().all(|id| *id == Some(1)), "{ids:?}");
    }

    #[test]
    fn a_newborn_needs_a_second_frame_and_a_long_lost_track_dies() {
        let cfg = TrackerConfig { max_lost_frames: 5, ..TrackerConfig::default() };
        let mut t = Tracker::new(cfg);
        assert_eq!(t.update(&[]), []);
        // Born on frame 2: unconfirmed (no id), confirmed on frame 3.
        assert_eq!(t.update(&[(bx(0.0, 0.0), 0.9)]), [None]);
        assert_eq!(t.update(&[(bx(1.0, 0.0), 0.9)]), [Some(1)]);
        // A one-frame false positive never gets an id and is gone the frame after.
        assert_eq!(t.update(&[(bx(2.0, 0.0), 0.9), (bx(500.0, 0.0), 0.9)]), [Some(1), None]);
        assert_eq!(t.len(), 2);
        for _ in 0..7 {
            t.update(&[]);
        }
        assert!(t.is_empty(), "lost for more than 5 frames");
        // Low scores never start a track; bad boxes are ignored.
        let bad = BoxXyxy { x1: 5.0, y1: 5.0, x2: 1.0, y2: f32::NAN };
        assert_eq!(t.update(&[(bx(0.0, 0.0), 0.55), (bad, 0.9)]), [None, None]);
        assert!(t.is_empty());
    }
}
