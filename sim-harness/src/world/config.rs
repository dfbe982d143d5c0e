//! Every parameter of the simulated world, with its documented default. A world config file is
//! TOML with these fields (all optional); `validate` reports every bad value at once.

use serde::{Deserialize, Serialize};
use swarm_reid_core::config::Checker;

/// The robots' exploration behaviour (paper III-D).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Behaviour {
    /// Ballistic motion; turn away from obstacles for a random number of steps.
    #[default]
    RandomWalk,
    /// AutoMoDe-Chocolate attraction to the first peer, repulsion when more than two are near.
    NaiveAr,
    /// Steer to the closest peer within the attraction radius; a fixed-duration repulsion below
    /// the separation distance.
    ClosestAr,
}

impl Behaviour {
    pub fn as_str(self) -> &'static str {
        match self {
            Behaviour::RandomWalk => "random-walk",
            Behaviour::NaiveAr => "naive-ar",
            Behaviour::ClosestAr => "closest-ar",
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldConfig {
    // ----- arena
    /// Arena width and height (m). The paper's Unity scenes are rooms of a few hundred m^2.
    pub arena_w_m: f64,
    pub arena_h_m: f64,
    /// Place rectangular obstacles (shelves, pillars).
    pub obstacles: bool,
    pub obstacle_count: usize,
    pub obstacle_min_m: f64,
    pub obstacle_max_m: f64,
    // ----- time
    /// Simulation step (s); the camera takes one frame per step.
    pub dt_secs: f64,
    // ----- people
    pub people: usize,
    pub person_speed_min_mps: f64,
    pub person_speed_max_mps: f64,
    /// Chance, on reaching a waypoint, of pausing there.
    pub pause_prob: f64,
    pub pause_min_secs: f64,
    pub pause_max_secs: f64,
    /// Share of people who walk with a group leader (small groups).
    pub group_fraction: f64,
    /// Share of people present at the start; the others enter later (open world).
    pub present_at_start: f64,
    /// Per present person, the rate of leaving; per absent person, the rate of entering (1/s).
    pub leave_rate_per_s: f64,
    pub enter_rate_per_s: f64,
    /// Body radius (m), for occlusion.
    pub person_radius_m: f64,
    // ----- robots
    pub robots: usize,
    pub robot_speed_mps: f64,
    pub robot_turn_rate_radps: f64,
    pub behaviour: Behaviour,
    /// Random walk: look-ahead distance for obstacle avoidance, and the turn duration range.
    pub avoid_distance_m: f64,
    pub turn_min_steps: u32,
    pub turn_max_steps: u32,
    /// Attraction-repulsion: peers within this radius are sensed (range and bearing).
    pub attraction_radius_m: f64,
    /// Closest-neighbour A-R: below this distance, repel for `repulsion_secs`.
    pub separation_m: f64,
    pub repulsion_secs: f64,
    // ----- camera
    pub fov_deg: f64,
    pub range_m: f64,
    /// Detection probability at zero and at full range (linear in between), before occlusion.
    pub p_detect_near: f64,
    pub p_detect_far: f64,
    /// A detection more occluded than this is lost.
    pub max_occlusion: f64,
    /// False positives per robot per frame (probability).
    pub false_positive_prob: f64,
    // ----- appearance
    /// Embedding dimension (OSNet: 512).
    pub dim: usize,
    /// Cosine between any two people's identity vectors (a component all share).
    pub identity_common: f64,
    /// People come in look-alike groups of `lookalike_group` (similar clothes) whose own
    /// components share this cosine, on top of `identity_common`.
    pub lookalike: f64,
    pub lookalike_group: usize,
    /// Weight of the viewpoint component shared by all people (front/side/back), which can
    /// dominate identity for OSNet.
    pub shared_view_weight: f64,
    /// Norm of each person's own per-view offsets.
    pub view_offset: f64,
    /// Noise norm: base, per metre of distance, and at full occlusion.
    pub noise_base: f64,
    pub noise_per_m: f64,
    pub noise_occlusion: f64,
    /// Weight of an overlapping person's identity mixed into a detection, per unit overlap.
    pub contamination: f64,
    /// Share of people who change clothes once during the run.
    pub clothing_change_fraction: f64,
    // ----- tracker (the baseline's BoT-SORT stand-in)
    /// Per frame, the chance that a track breaks and the person gets a new track id.
    pub track_break_prob: f64,
    /// A person unseen this long gets a new track id when seen again.
    pub track_lost_secs: f64,
    /// When two people overlap in the image, the chance per frame (times the overlap) that the
    /// tracker swaps their tracks.
    pub track_switch_prob: f64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            arena_w_m: 30.0,
            arena_h_m: 20.0,
            obstacles: false,
            obstacle_count: 8,
            obstacle_min_m: 1.0,
            obstacle_max_m: 3.0,
            dt_secs: 0.2,
            people: 25,
            person_speed_min_mps: 1.0,
            person_speed_max_mps: 1.4,
            pause_prob: 0.4,
            pause_min_secs: 2.0,
            pause_max_secs: 10.0,
            group_fraction: 0.3,
            present_at_start: 0.7,
            leave_rate_per_s: 1.0 / 300.0,
            enter_rate_per_s: 1.0 / 120.0,
            person_radius_m: 0.25,
            robots: 4,
            robot_speed_mps: 0.5,
            robot_turn_rate_radps: 1.2,
            behaviour: Behaviour::RandomWalk,
            avoid_distance_m: 1.0,
            turn_min_steps: 3,
            turn_max_steps: 15,
            attraction_radius_m: 8.0,
            separation_m: 1.2,
            repulsion_secs: 6.0,
            fov_deg: 60.0,
            range_m: 8.0,
            p_detect_near: 0.95,
            p_detect_far: 0.3,
            max_occlusion: 0.8,
            false_positive_prob: 0.02,
            dim: 512,
            identity_common: 0.35,
            lookalike: 0.6,
            lookalike_group: 3,
            shared_view_weight: 0.6,
            view_offset: 0.3,
            noise_base: 0.2,
            noise_per_m: 0.04,
            noise_occlusion: 0.4,
            contamination: 0.3,
            clothing_change_fraction: 0.0,
            track_break_prob: 0.01,
            track_lost_secs: 1.0,
            track_switch_prob: 0.5,
        }
    }
}

impl WorldConfig {
    pub fn check(&self, c: &mut Checker) {
        c.range_open_low("arena_w_m", self.arena_w_m, 1.0, 1e4);
        c.range_open_low("arena_h_m", self.arena_h_m, 1.0, 1e4);
        c.range("obstacle_min_m", self.obstacle_min_m, 0.1, 1e3);
        c.range("obstacle_max_m", self.obstacle_max_m, self.obstacle_min_m, 1e3);
        c.range_open_low("dt_secs", self.dt_secs, 0.0, 10.0);
        c.at_least("people", self.people, 1);
        c.range_open_low("person_speed_min_mps", self.person_speed_min_mps, 0.0, 10.0);
        c.range("person_speed_max_mps", self.person_speed_max_mps, self.person_speed_min_mps, 10.0);
        for (f, v) in [
            ("pause_prob", self.pause_prob),
            ("group_fraction", self.group_fraction),
            ("present_at_start", self.present_at_start),
            ("p_detect_near", self.p_detect_near),
            ("p_detect_far", self.p_detect_far),
            ("max_occlusion", self.max_occlusion),
            ("false_positive_prob", self.false_positive_prob),
            ("identity_common", self.identity_common),
            ("lookalike", self.lookalike),
            ("clothing_change_fraction", self.clothing_change_fraction),
            ("track_break_prob", self.track_break_prob),
            ("track_switch_prob", self.track_switch_prob),
        ] {
            c.range(f, v, 0.0, 1.0);
        }
        c.range("pause_min_secs", self.pause_min_secs, 0.0, 1e4);
        c.range("pause_max_secs", self.pause_max_secs, self.pause_min_secs, 1e4);
        c.range("leave_rate_per_s", self.leave_rate_per_s, 0.0, 10.0);
        c.range("enter_rate_per_s", self.enter_rate_per_s, 0.0, 10.0);
        c.range_open_low("person_radius_m", self.person_radius_m, 0.0, 5.0);
        c.at_least("robots", self.robots, 1);
        c.range_open_low("robot_speed_mps", self.robot_speed_mps, 0.0, 10.0);
        c.range_open_low("robot_turn_rate_radps", self.robot_turn_rate_radps, 0.0, 20.0);
        c.range("avoid_distance_m", self.avoid_distance_m, 0.0, 100.0);
        c.check(
            self.turn_min_steps >= 1 && self.turn_max_steps >= self.turn_min_steps,
            "turn_min_steps",
            "need 1 <= turn_min_steps <= turn_max_steps",
        );
        c.range("attraction_radius_m", self.attraction_radius_m, 0.0, 1e4);
        c.range("separation_m", self.separation_m, 0.0, 1e4);
        c.range("repulsion_secs", self.repulsion_secs, 0.0, 1e4);
        c.range_open_low("fov_deg", self.fov_deg, 0.0, 360.0);
        c.range_open_low("range_m", self.range_m, 0.0, 1e3);
        c.at_least("dim", self.dim, 2);
        c.at_least("lookalike_group", self.lookalike_group, 1);
        for (f, v) in [
            ("shared_view_weight", self.shared_view_weight),
            ("view_offset", self.view_offset),
            ("noise_base", self.noise_base),
            ("noise_per_m", self.noise_per_m),
            ("noise_occlusion", self.noise_occlusion),
            ("contamination", self.contamination),
        ] {
            c.range(f, v, 0.0, 10.0);
        }
        c.range("track_lost_secs", self.track_lost_secs, 0.0, 1e4);
    }
}
