//! The simulated world: a 2-D arena with optional rectangular obstacles, people who walk, pause,
//! walk in small groups and enter and leave (open world), and robots with unicycle kinematics,
//! each with one camera. Per step it yields, for every robot, its pose and the detections its
//! camera made: an embedding from the appearance model, the visible joints, a tracker id, and the
//! true identity (which only the harness keeps).
//!
//! It is 2-D and simple by design (the paper used Unity + ARGoS3): people are discs, the camera
//! is a wedge with occlusion by obstacles and by nearer people, and appearance is a vector model
//! (identity, viewpoint shared by all people, per-person view offsets, noise that grows with
//! distance and occlusion, contamination by overlapping people, optional clothing change).
//! The world's evolution depends only on its config and seed, never on what the robots
//! communicate, so every method and strategy sees the same observations for a seed.

pub mod behaviour;
pub mod config;
pub mod recording;

use behaviour::BehaviourState;
pub use config::{Behaviour, WorldConfig};
pub use recording::Recording;
use std::collections::BTreeMap;
use swarm_reid_core::synth::SplitMix64;
use swarm_reid_core::{Observation, ObservationId, Pose, RobotId, SampleMeta, SimTime, TrackId, kernels};

/// An axis-aligned rectangle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rect {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
}

impl Rect {
    pub fn contains(&self, x: f64, y: f64, margin: f64) -> bool {
        x >= self.x0 - margin && x <= self.x1 + margin && y >= self.y0 - margin && y <= self.y1 + margin
    }

    /// Does the segment (ax, ay) -> (bx, by) cross the rectangle? (Liang-Barsky clipping.)
    pub fn blocks(&self, ax: f64, ay: f64, bx: f64, by: f64) -> bool {
        let (dx, dy) = (bx - ax, by - ay);
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for (p, q) in [(-dx, ax - self.x0), (dx, self.x1 - ax), (-dy, ay - self.y0), (dy, self.y1 - ay)] {
            if p == 0.0 {
                if q < 0.0 {
                    return false;
                }
            } else {
                let r = q / p;
                if p < 0.0 {
                    t0 = t0.max(r);
                } else {
                    t1 = t1.min(r);
                }
                if t0 > t1 {
                    return false;
                }
            }
        }
        true
    }
}

#[derive(Clone, Debug)]
struct Person {
    x: f64,
    y: f64,
    heading: f64,
    speed: f64,
    tx: f64,
    ty: f64,
    pause_left: f64,
    present: bool,
    leader: Option<usize>,
    /// Unit identity vector (common component included).
    identity: Vec<f32>,
    /// Own per-view offsets (front, side, back), norm `view_offset`.
    views: [Vec<f32>; 3],
    /// When set, the time at which the person changes clothes.
    change_at: Option<f64>,
}

/// A robot's state in the world.
#[derive(Clone, Debug)]
pub struct Robot {
    pub pose: Pose,
    pub(crate) state: BehaviourState,
}

/// One detection as the harness sees it: the observation for the robot and the truth for the
/// scorer (`-1`: a false positive).
#[derive(Clone, Debug)]
pub struct Detection {
    pub observation: Observation,
    pub person: i64,
}

/// One robot's step: its pose and what its camera saw.
#[derive(Clone, Debug)]
pub struct Frame {
    pub robot: RobotId,
    pub pose: Pose,
    pub detections: Vec<Detection>,
}

/// The world.
#[derive(Debug)]
pub struct World {
    cfg: WorldConfig,
    pub obstacles: Vec<Rect>,
    people: Vec<Person>,
    pub robots: Vec<Robot>,
    shared_views: [Vec<f32>; 3],
    motion: SplitMix64,
    camera: SplitMix64,
    step: u64,
    next_obs: Vec<u64>,
    next_track: Vec<u64>,
    /// Per robot: person -> (track, last seen time).
    tracks: Vec<BTreeMap<usize, (u64, f64)>>,
    /// Whether true detections carry their embeddings ([`World::counting`] leaves them empty).
    embeddings: bool,
}

impl World {
    /// A new world. `cfg` must have passed its checks.
    pub fn new(cfg: WorldConfig, seed: u64) -> World {
        let mut setup = SplitMix64::new(seed ^ 0x5EED_0001);
        let d = cfg.dim;
        let mut obstacles = Vec::new();
        if cfg.obstacles {
            let mut tries = 0;
            while obstacles.len() < cfg.obstacle_count && tries < 1000 {
                tries += 1;
                let w = cfg.obstacle_min_m + setup.next_f64() * (cfg.obstacle_max_m - cfg.obstacle_min_m);
                let h = cfg.obstacle_min_m + setup.next_f64() * (cfg.obstacle_max_m - cfg.obstacle_min_m);
                let x0 = 1.5 + setup.next_f64() * (cfg.arena_w_m - w - 3.0).max(0.0);
                let y0 = 1.5 + setup.next_f64() * (cfg.arena_h_m - h - 3.0).max(0.0);
                let r = Rect { x0, y0, x1: x0 + w, y1: y0 + h };
                if !obstacles.iter().any(|o: &Rect| o.contains(r.x0, r.y0, 1.5) || r.contains(o.x0, o.y0, 1.5)) {
                    obstacles.push(r);
                }
            }
        }
        let common = setup.unit(d);
        let shared_views = [setup.unit(d), setup.unit(d), setup.unit(d)];
        let (wc, wi) = (cfg.identity_common.sqrt() as f32, (1.0 - cfg.identity_common).sqrt() as f32);
        let mut people = Vec::with_capacity(cfg.people);
        let (wg, wo) = (cfg.lookalike.sqrt() as f32, (1.0 - cfg.lookalike).sqrt() as f32);
        let groups: Vec<Vec<f32>> = (0..cfg.people.div_ceil(cfg.lookalike_group)).map(|_| setup.unit(d)).collect();
        for p in 0..cfg.people {
            let mine = setup.unit(d);
            let own: Vec<f32> =
                groups[p / cfg.lookalike_group].iter().zip(&mine).map(|(g, m)| wg * g + wo * m).collect();
            let mut identity: Vec<f32> = common.iter().zip(&own).map(|(c, o)| wc * c + wi * o).collect();
            kernels::normalize(&mut identity);
            let views = [0, 1, 2].map(|_| setup.unit(d).into_iter().map(|v| v * cfg.view_offset as f32).collect());
            let leader = (p > 0 && setup.next_f64() < cfg.group_fraction).then(|| setup.below(p));
            let change_at = (setup.next_f64() < cfg.clothing_change_fraction).then(|| 60.0 + setup.next_f64() * 1000.0);
            people.push(Person {
                x: 0.0,
                y: 0.0,
                heading: 0.0,
                speed: cfg.person_speed_min_mps
                    + setup.next_f64() * (cfg.person_speed_max_mps - cfg.person_speed_min_mps),
                tx: 0.0,
                ty: 0.0,
                pause_left: 0.0,
                present: setup.next_f64() < cfg.present_at_start,
                leader,
                identity,
                views,
                change_at,
            });
        }
        let mut world = World {
            obstacles,
            people,
            robots: Vec::new(),
            shared_views,
            motion: SplitMix64::new(seed ^ 0x5EED_0002),
            camera: SplitMix64::new(seed ^ 0x5EED_0003),
            step: 0,
            next_obs: vec![0; cfg.robots],
            next_track: vec![0; cfg.robots],
            tracks: vec![BTreeMap::new(); cfg.robots],
            embeddings: true,
            cfg,
        };
        for p in 0..world.people.len() {
            let (x, y) = free_point(&world.cfg, &world.obstacles, &mut setup);
            let (tx, ty) = free_point(&world.cfg, &world.obstacles, &mut setup);
            let person = &mut world.people[p];
            (person.x, person.y, person.tx, person.ty) = (x, y, tx, ty);
        }
        for _ in 0..world.cfg.robots {
            let (x, y) = free_point(&world.cfg, &world.obstacles, &mut setup);
            let heading = setup.next_f64() * std::f64::consts::TAU;
            world
                .robots
                .push(Robot { pose: Pose { x_m: x, y_m: y, heading_rad: heading }, state: BehaviourState::default() });
        }
        world
    }

    /// The same world whose true detections carry no embedding (empty vectors): every
    /// detection, pose, track and id is the same, since the camera's draws for the noise are
    /// skipped, not left out. For counting the detections of a run (`score::QueryPlan`), which
    /// otherwise cost as much as the run's own world, most of it the embeddings' noise.
    pub fn counting(cfg: WorldConfig, seed: u64) -> World {
        World { embeddings: false, ..World::new(cfg, seed) }
    }

    pub fn config(&self) -> &WorldConfig {
        &self.cfg
    }

    /// Simulated time of the current step.
    pub fn now(&self) -> SimTime {
        SimTime::from_secs_f64(self.step as f64 * self.cfg.dt_secs)
    }

    pub fn now_secs(&self) -> f64 {
        self.step as f64 * self.cfg.dt_secs
    }

    /// Is (x, y) inside the arena and clear of obstacles by `margin`?
    pub fn free(&self, x: f64, y: f64, margin: f64) -> bool {
        is_free(&self.cfg, &self.obstacles, x, y, margin)
    }

    /// Advance one step: people move, robots act on their behaviour, cameras take a frame.
    pub fn step(&mut self) -> Vec<Frame> {
        self.step += 1;
        self.move_people();
        self.move_robots();
        (0..self.robots.len()).map(|r| self.frame(r)).collect()
    }

    fn move_people(&mut self) {
        let dt = self.cfg.dt_secs;
        let t = self.now_secs();
        for p in 0..self.people.len() {
            let person = &self.people[p];
            if !person.present {
                if self.motion.next_f64() < self.cfg.enter_rate_per_s * dt {
                    let (x, y) = free_point(&self.cfg, &self.obstacles, &mut self.motion);
                    let person = &mut self.people[p];
                    (person.x, person.y, person.present) = (x, y, true);
                }
                continue;
            }
            if self.motion.next_f64() < self.cfg.leave_rate_per_s * dt {
                self.people[p].present = false;
                continue;
            }
            if let Some(at) = person.change_at
                && t >= at
            {
                let d = self.cfg.dim;
                let fresh = self.motion.unit(d);
                let person = &mut self.people[p];
                for (v, f) in person.identity.iter_mut().zip(fresh) {
                    *v = 0.5 * *v + 0.5 * f;
                }
                kernels::normalize(&mut person.identity);
                person.change_at = None;
            }
            if self.people[p].pause_left > 0.0 {
                self.people[p].pause_left -= dt;
                continue;
            }
            // Followers head for a point beside their leader, if the leader is around.
            let (tx, ty) = match self.people[p].leader.map(|l| &self.people[l]) {
                Some(l) if l.present => (l.x + 0.6, l.y + 0.6),
                _ => (self.people[p].tx, self.people[p].ty),
            };
            let person = &self.people[p];
            let (dx, dy) = (tx - person.x, ty - person.y);
            let dist = dx.hypot(dy);
            if dist < 0.3 {
                if person.leader.is_none() || self.motion.next_f64() < 0.1 {
                    let pause = self.motion.next_f64() < self.cfg.pause_prob;
                    let pause_secs = self.cfg.pause_min_secs
                        + self.motion.next_f64() * (self.cfg.pause_max_secs - self.cfg.pause_min_secs);
                    let (nx, ny) = free_point(&self.cfg, &self.obstacles, &mut self.motion);
                    let person = &mut self.people[p];
                    (person.tx, person.ty) = (nx, ny);
                    if pause {
                        person.pause_left = pause_secs;
                    }
                }
                continue;
            }
            let step = (person.speed * dt).min(dist);
            let (nx, ny) = (person.x + dx / dist * step, person.y + dy / dist * step);
            if self.free(nx, ny, self.cfg.person_radius_m) {
                let person = &mut self.people[p];
                (person.x, person.y, person.heading) = (nx, ny, dy.atan2(dx));
            } else {
                let (qx, qy) = free_point(&self.cfg, &self.obstacles, &mut self.motion);
                let person = &mut self.people[p];
                (person.tx, person.ty) = (qx, qy);
            }
        }
    }

    fn move_robots(&mut self) {
        let poses: Vec<Pose> = self.robots.iter().map(|r| r.pose).collect();
        let dt = self.cfg.dt_secs;
        for r in 0..self.robots.len() {
            let (v, omega) = behaviour::command(self, r, &poses);
            let robot = &mut self.robots[r];
            let heading = (robot.pose.heading_rad + omega * dt).rem_euclid(std::f64::consts::TAU);
            let (nx, ny) = (robot.pose.x_m + v * dt * heading.cos(), robot.pose.y_m + v * dt * heading.sin());
            robot.pose.heading_rad = heading;
            if self.free(nx, ny, 0.3) {
                let robot = &mut self.robots[r];
                (robot.pose.x_m, robot.pose.y_m) = (nx, ny);
            }
        }
    }

    /// What robot r's camera sees this step.
    fn frame(&mut self, r: usize) -> Frame {
        let cfg = self.cfg.clone();
        let cfg = &cfg;
        let pose = self.robots[r].pose;
        let half_fov = cfg.fov_deg.to_radians() / 2.0;
        // Candidates in the wedge, unobstructed by obstacles: (person, distance, bearing, half width).
        let mut cands: Vec<(usize, f64, f64, f64)> = Vec::new();
        for (p, person) in self.people.iter().enumerate() {
            if !person.present {
                continue;
            }
            let (dx, dy) = (person.x - pose.x_m, person.y - pose.y_m);
            let dist = dx.hypot(dy);
            if dist > cfg.range_m || dist < 0.3 {
                continue;
            }
            let bearing = angle_diff(dy.atan2(dx), pose.heading_rad);
            let width = (cfg.person_radius_m / dist).atan();
            if bearing.abs() > half_fov + width {
                continue;
            }
            if self.obstacles.iter().any(|o| o.blocks(pose.x_m, pose.y_m, person.x, person.y)) {
                continue;
            }
            cands.push((p, dist, bearing, width));
        }
        let now = self.now();
        let t = self.now_secs();
        let mut detections = Vec::new();
        for &(p, dist, bearing, width) in &cands {
            // Occlusion by nearer people: the overlapping share of this person's angular width.
            let mut occlusion: f64 = 0.0;
            let mut overlapping: Option<(usize, f64)> = None;
            for &(q, dq, bq, wq) in &cands {
                if q == p {
                    continue;
                }
                let overlap = ((width + wq - (bearing - bq).abs()) / (2.0 * width)).clamp(0.0, 1.0);
                if overlap > 0.0 && dq < dist {
                    occlusion = occlusion.max(overlap);
                }
                if overlap > 0.0 && overlapping.is_none_or(|(_, o)| overlap > o) {
                    overlapping = Some((q, overlap));
                }
            }
            let truncation = ((bearing.abs() + width - half_fov) / (2.0 * width)).clamp(0.0, 1.0);
            let hidden = occlusion.max(truncation);
            if hidden > cfg.max_occlusion {
                continue;
            }
            let p_detect =
                (cfg.p_detect_near + (cfg.p_detect_far - cfg.p_detect_near) * dist / cfg.range_m) * (1.0 - hidden);
            if self.camera.next_f64() >= p_detect {
                continue;
            }
            let far = dist / cfg.range_m;
            let joints = (17.0 * (1.0 - hidden) * (1.0 - 0.35 * far)).round().clamp(0.0, 17.0) as u8;
            let person = &self.people[p];
            // Viewpoint: the angle between where the person faces and where the robot is.
            let to_robot = (pose.y_m - person.y).atan2(pose.x_m - person.x);
            let rel = angle_diff(to_robot, person.heading).abs();
            let view = if rel < std::f64::consts::FRAC_PI_4 {
                0
            } else if rel > 3.0 * std::f64::consts::FRAC_PI_4 {
                2
            } else {
                1
            };
            let x = if self.embeddings {
                let sigma = (cfg.noise_base + cfg.noise_per_m * dist + cfg.noise_occlusion * hidden) as f32;
                let scale = sigma / (cfg.dim as f32).sqrt();
                let w_view = cfg.shared_view_weight as f32;
                let contam = overlapping.map(|(q, o)| (q, (cfg.contamination * o) as f32));
                let mut x: Vec<f32> = (0..cfg.dim)
                    .map(|j| {
                        person.identity[j]
                            + w_view * self.shared_views[view][j]
                            + person.views[view][j]
                            + contam.map_or(0.0, |(q, w)| w * self.people[q].identity[j])
                    })
                    .collect();
                for v in &mut x {
                    *v += scale * self.camera.normal() as f32;
                }
                x
            } else {
                // One normal per value, two draws each.
                self.camera.skip(2 * cfg.dim as u64);
                Vec::new()
            };
            let track = self.track(r, p, t, overlapping);
            let observation = self.observation(r, x, joints, now, Some(track));
            detections.push(Detection { observation, person: p as i64 });
        }
        if self.camera.next_f64() < cfg.false_positive_prob {
            let x = self.camera.unit(cfg.dim);
            let joints = 1 + self.camera.below(6) as u8;
            self.next_track[r] += 1;
            let track = TrackId(self.next_track[r]);
            let observation = self.observation(r, x, joints, now, Some(track));
            detections.push(Detection { observation, person: -1 });
        }
        Frame { robot: RobotId(r as u32), pose, detections }
    }

    /// The tracker: keeps a person's track id from frame to frame, breaks it now and then
    /// (fragmentation), and, when two people overlap, may swap their tracks (an identity switch,
    /// BoT-SORT's typical failure in crowds).
    fn track(&mut self, r: usize, p: usize, t: f64, overlapping: Option<(usize, f64)>) -> TrackId {
        let lost = self.cfg.track_lost_secs;
        if let Some((q, overlap)) = overlapping
            && self.camera.next_f64() < self.cfg.track_switch_prob * overlap
            && let (Some(&a), Some(&b)) = (self.tracks[r].get(&p), self.tracks[r].get(&q))
        {
            self.tracks[r].insert(p, b);
            self.tracks[r].insert(q, a);
        }
        let broke = self.camera.next_f64() < self.cfg.track_break_prob;
        let entry = self.tracks[r].get(&p).copied();
        let id = match entry {
            Some((id, seen)) if t - seen <= lost + 1e-9 && !broke => id,
            _ => {
                self.next_track[r] += 1;
                self.next_track[r]
            }
        };
        self.tracks[r].insert(p, (id, t));
        TrackId(id)
    }

    fn observation(
        &mut self,
        r: usize,
        embedding: Vec<f32>,
        joints: u8,
        now: SimTime,
        track: Option<TrackId>,
    ) -> Observation {
        self.next_obs[r] += 1;
        Observation {
            embedding,
            meta: SampleMeta {
                id: ObservationId(self.next_obs[r]),
                origin: RobotId(r as u32),
                joints_visible: joints,
                observed_at: now,
                track,
            },
        }
    }
}

/// `a - b` wrapped to (-pi, pi].
pub fn angle_diff(a: f64, b: f64) -> f64 {
    let mut d = (a - b).rem_euclid(std::f64::consts::TAU);
    if d > std::f64::consts::PI {
        d -= std::f64::consts::TAU;
    }
    d
}

fn is_free(cfg: &WorldConfig, obstacles: &[Rect], x: f64, y: f64, margin: f64) -> bool {
    x >= margin
        && y >= margin
        && x <= cfg.arena_w_m - margin
        && y <= cfg.arena_h_m - margin
        && !obstacles.iter().any(|o| o.contains(x, y, margin))
}

/// A uniformly drawn free point (the arena's centre if none is found).
fn free_point(cfg: &WorldConfig, obstacles: &[Rect], rng: &mut SplitMix64) -> (f64, f64) {
    for _ in 0..1000 {
        let x = rng.next_f64() * cfg.arena_w_m;
        let y = rng.next_f64() * cfg.arena_h_m;
        if is_free(cfg, obstacles, x, y, 0.5) {
            return (x, y);
        }
    }
    (cfg.arena_w_m / 2.0, cfg.arena_h_m / 2.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A counting world is the world: the same frames, detection for detection (provenance,
    /// joints, track, truth, pose), with the true detections' embeddings left empty.
    #[test]
    fn a_counting_world_sees_what_the_world_sees() {
        for (seed, obstacles) in [(1, false), (7, true)] {
            let cfg = WorldConfig { robots: 4, people: 25, obstacles, ..WorldConfig::default() };
            let (mut full, mut count) = (World::new(cfg.clone(), seed), World::counting(cfg, seed));
            let (mut seen, mut false_positives) = (0, 0);
            for _ in 0..1200 {
                let (a, b) = (full.step(), count.step());
                assert_eq!(a.len(), b.len());
                for (fa, fb) in a.iter().zip(&b) {
                    assert_eq!((fa.robot, fa.pose, fa.detections.len()), (fb.robot, fb.pose, fb.detections.len()));
                    for (da, db) in fa.detections.iter().zip(&fb.detections) {
                        assert_eq!((da.person, da.observation.meta), (db.person, db.observation.meta));
                        if da.person >= 0 {
                            seen += 1;
                            assert!(db.observation.embedding.is_empty() && da.observation.embedding.len() == 512);
                        } else {
                            false_positives += 1;
                            assert_eq!(da.observation.embedding, db.observation.embedding);
                        }
                    }
                }
            }
            assert!(seen > 1000 && false_positives > 0, "{seen} detections, {false_positives} false");
        }
    }
}
