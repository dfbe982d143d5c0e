//! The three exploration behaviours of paper III-D, as (linear, angular) velocity commands.
//!
//! Robots sense peers within `attraction_radius_m` by range and bearing (as ARGoS's e-puck
//! range-and-bearing sensor does); this does not go through the re-id radio, so motion is the
//! same whatever the robots exchange.

use super::{Behaviour, World, angle_diff};
use swarm_reid_core::Pose;

#[derive(Clone, Debug, Default)]
pub(crate) struct BehaviourState {
    /// Random walk: steps left in the current avoidance turn and its direction.
    turn_left: u32,
    turn_dir: f64,
    /// Closest-neighbour A-R: repel until this time, away from this point.
    repel_until: f64,
    repel_from: (f64, f64),
}

/// Steer towards `heading`: turn at most the turn rate, slow down when facing away.
fn steer(world: &World, pose: &Pose, heading: f64, speed: f64) -> (f64, f64) {
    let cfg = world.config();
    let err = angle_diff(heading, pose.heading_rad);
    let omega = (err / cfg.dt_secs).clamp(-cfg.robot_turn_rate_radps, cfg.robot_turn_rate_radps);
    (speed * err.cos().max(0.0), omega)
}

fn blocked_ahead(world: &World, pose: &Pose, angle: f64) -> bool {
    let d = world.config().avoid_distance_m;
    let h = pose.heading_rad + angle;
    !world.free(pose.x_m + d * h.cos(), pose.y_m + d * h.sin(), 0.3)
}

/// Ballistic motion with obstacle avoidance: forward until something is ahead, then turn away
/// for a random number of steps.
fn random_walk(world: &mut World, r: usize) -> (f64, f64) {
    let cfg = world.config().clone();
    let pose = world.robots[r].pose;
    if world.robots[r].state.turn_left > 0 {
        world.robots[r].state.turn_left -= 1;
        return (0.0, world.robots[r].state.turn_dir * cfg.robot_turn_rate_radps);
    }
    if blocked_ahead(world, &pose, 0.0) {
        let left_free = !blocked_ahead(world, &pose, std::f64::consts::FRAC_PI_4);
        let right_free = !blocked_ahead(world, &pose, -std::f64::consts::FRAC_PI_4);
        let dir = match (left_free, right_free) {
            (true, false) => 1.0,
            (false, true) => -1.0,
            _ => {
                if world.motion.next_f64() < 0.5 {
                    1.0
                } else {
                    -1.0
                }
            }
        };
        let span = (cfg.turn_max_steps - cfg.turn_min_steps + 1) as usize;
        let state = &mut world.robots[r].state;
        state.turn_left = cfg.turn_min_steps + world.motion.below(span) as u32;
        state.turn_dir = dir;
        return (0.0, dir * cfg.robot_turn_rate_radps);
    }
    (cfg.robot_speed_mps, 0.0)
}

/// Peers within the attraction radius: (index, distance, bearing in the world frame).
fn neighbours(world: &World, r: usize, poses: &[Pose]) -> Vec<(usize, f64, f64)> {
    let me = poses[r];
    let radius = world.config().attraction_radius_m;
    poses
        .iter()
        .enumerate()
        .filter(|&(q, _)| q != r)
        .map(|(q, p)| (q, me.distance_m(p), (p.y_m - me.y_m).atan2(p.x_m - me.x_m)))
        .filter(|&(_, d, _)| d <= radius)
        .collect()
}

pub(crate) fn command(world: &mut World, r: usize, poses: &[Pose]) -> (f64, f64) {
    let cfg = world.config().clone();
    let pose = poses[r];
    // Obstacle avoidance wins over any social force.
    if world.robots[r].state.turn_left > 0 || blocked_ahead(world, &pose, 0.0) {
        return random_walk(world, r);
    }
    match cfg.behaviour {
        Behaviour::RandomWalk => random_walk(world, r),
        Behaviour::NaiveAr => {
            let near = neighbours(world, r, poses);
            match near.len() {
                0 => random_walk(world, r),
                // One peer: attraction, to form a temporary pair; once paired, explore again.
                1 if near[0].1 > cfg.separation_m => steer(world, &pose, near[0].2, cfg.robot_speed_mps),
                1 => random_walk(world, r),
                // More than two robots together: repel from their centre.
                _ => {
                    let (sx, sy) =
                        near.iter().fold((0.0, 0.0), |(x, y), &(q, _, _)| (x + poses[q].x_m, y + poses[q].y_m));
                    let n = near.len() as f64;
                    let away = (pose.y_m - sy / n).atan2(pose.x_m - sx / n);
                    steer(world, &pose, away, cfg.robot_speed_mps)
                }
            }
        }
        Behaviour::ClosestAr => {
            let t = world.now_secs();
            let state = &world.robots[r].state;
            if t < state.repel_until {
                let (fx, fy) = state.repel_from;
                let away = (pose.y_m - fy).atan2(pose.x_m - fx);
                return steer(world, &pose, away, cfg.robot_speed_mps);
            }
            let near = neighbours(world, r, poses);
            let Some(&(q, dist, bearing)) = near.iter().min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0))) else {
                return random_walk(world, r);
            };
            if dist < cfg.separation_m {
                let state = &mut world.robots[r].state;
                state.repel_until = t + cfg.repulsion_secs;
                state.repel_from = (poses[q].x_m, poses[q].y_m);
                let away = (pose.y_m - poses[q].y_m).atan2(pose.x_m - poses[q].x_m);
                return steer(world, &pose, away, cfg.robot_speed_mps);
            }
            steer(world, &pose, bearing, cfg.robot_speed_mps)
        }
    }
}
