//! What a robot tells its own software: the people of every processed frame with the gallery's
//! decision for each (`swarm/<r>/people`, and a JSON twin on `swarm/<r>/people/json`), and
//! where it last saw an identity (the `swarm/<r>/identity/<swarm id>` queryable).
//!
//! A swarm id is written `r<origin>c<counter>` in keys and JSON (the class key of the robot
//! that created the identity, as the core prints it); see [`ClassKey::parse`].

use crate::{ClassKey, Pose};
use serde::{Deserialize, Serialize};

/// One processed frame (a camera frame, or a lockstep step's observations).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PeopleFrame {
    pub robot: u32,
    /// Frames published by this daemon so far, this one included (gaps in what a subscriber
    /// receives are frames it lost).
    pub seq: u64,
    /// The robot's clock when the frame was taken into the gallery.
    pub now_us: u64,
    pub pose: Pose,
    pub people: Vec<Person>,
}

/// One detected person and what the gallery made of it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Person {
    /// The sample's id, unique on this robot (in lockstep, the world's observation id).
    pub observation: u64,
    /// Pixel box `[x1, y1, x2, y2]` in the source image; `None` when the source has no image
    /// (the simulated world).
    pub bbox: Option<[f32; 4]>,
    /// Keypoints `[x, y, score]` in pixels (pose detectors), else empty.
    pub keypoints: Vec<[f32; 3]>,
    pub joints_visible: u8,
    pub track: Option<u64>,
    pub decision: PersonDecision,
}

/// The gallery's decision on one person.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum PersonDecision {
    /// Recognised: the class it joined, the identity the swarm agrees on for it, and the
    /// method's confidence in [0, 1] (Swarm-ReID: the top class's share of the two highest
    /// softmax probabilities; the baseline: the cosine similarity to the cluster).
    Accepted { class: ClassKey, swarm_id: ClassKey, confidence: f32, stored: bool },
    /// Not recognised confidently; `buffered` when it waits for clustering.
    Unknown { buffered: bool },
    /// The gallery is still initialising: the sample joined (or was refused by) a candidate.
    Initialising { taken: bool },
    /// Not a person (no joints visible).
    Filtered,
    /// Invalid input (the reason is a metrics label of the core's).
    Rejected { reason: String },
    /// Not made a sample: its track gave one within `perception.sample_every_secs` and its
    /// view has not changed. `swarm_id`: the identity the track's last accepted sample got.
    Tracked { swarm_id: Option<ClassKey> },
}

/// Where and when this robot last saw an identity: the answer of `swarm/<r>/identity/<id>`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sighting {
    pub robot: u32,
    pub swarm_id: ClassKey,
    /// The class that took the last accepted sample of this identity.
    pub class: ClassKey,
    pub seen_at_us: u64,
    /// The robot's pose then.
    pub pose: Pose,
    pub bbox: Option<[f32; 4]>,
    pub confidence: f32,
    /// Accepted samples of this identity this robot has published.
    pub sightings: u64,
    /// Samples the robot's classes of this identity hold now.
    pub class_size: u64,
}

impl ClassKey {
    /// Parse `r<origin>c<counter>`, the form used in keys and JSON.
    pub fn parse(s: &str) -> Option<ClassKey> {
        let rest = s.strip_prefix('r')?;
        let (origin, counter) = rest.split_once('c')?;
        let digits = |t: &str| !t.is_empty() && t.len() <= 10 && t.bytes().all(|b| b.is_ascii_digit());
        if !digits(origin) || !digits(counter) {
            return None;
        }
        Some(ClassKey { origin: origin.parse().ok()?, counter: counter.parse().ok()? })
    }
}

impl std::fmt::Display for ClassKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "r{}c{}", self.origin, self.counter)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn swarm_ids_print_and_parse_back() {
        let k = ClassKey { origin: 3, counter: 17 };
        assert_eq!(k.to_string(), "r3c17");
        assert_eq!(ClassKey::parse("r3c17"), Some(k));
        assert_eq!(
            ClassKey::parse(&ClassKey { origin: u32::MAX, counter: 0 }.to_string()).map(|k| k.origin),
            Some(u32::MAX)
        );
        for bad in ["", "r", "rc", "r3", "r3c", "c3", "3c17", "r-1c2", "r1c2x", "r99999999999c1", "r1c+2", "R1c2"] {
            assert_eq!(ClassKey::parse(bad), None, "{bad:?}");
        }
    }
}
