//! A physics self-check: a ball dropped onto fixed ground, compared with the closed form.
//!
//! It proves rapier2d is linked and integrating (not a stand-in), and that two runs give the
//! same trajectory bit for bit, the property every seeded simulation here depends on.

use rapier2d::prelude::*;
use serde::Serialize;

/// Outcome of [`free_fall`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FreeFall {
    pub drop_height_m: f32,
    pub gravity_m_s2: f32,
    pub step_s: f32,
    /// Time until the ball first touched the ground, in simulated seconds.
    pub measured_fall_s: f32,
    /// `sqrt(2 h / g)`.
    pub expected_fall_s: f32,
    /// Height of the ball's centre above its resting height after `settle_s`.
    pub rest_height_m: f32,
    /// Every position along the way, as raw bits: equal vectors mean bit-identical runs.
    pub trajectory_bits: Vec<u32>,
}

impl FreeFall {
    /// Relative error of the fall time against the closed form.
    pub fn fall_time_error(&self) -> f32 {
        (self.measured_fall_s - self.expected_fall_s).abs() / self.expected_fall_s
    }
}

/// Drops a ball of radius 0.5 m from `drop_height_m` (gap between ball and ground) and lets it
/// settle for `settle_s` after touching down.
pub fn free_fall(drop_height_m: f32, gravity_m_s2: f32, step_s: f32, settle_s: f32) -> FreeFall {
    const RADIUS_M: f32 = 0.5;
    const GROUND_HALF_HEIGHT_M: f32 = 0.1;
    let mut world = PhysicsWorld {
        gravity: Vector::new(0.0, -gravity_m_s2),
        integration_parameters: IntegrationParameters { dt: step_s, ..Default::default() },
        ..Default::default()
    };
    world.insert(
        RigidBodyBuilder::fixed().translation(Vector::new(0.0, -GROUND_HALF_HEIGHT_M)),
        ColliderBuilder::cuboid(20.0, GROUND_HALF_HEIGHT_M).restitution(0.0),
    );
    let (ball, _) = world.insert(
        RigidBodyBuilder::dynamic().translation(Vector::new(0.0, RADIUS_M + drop_height_m)),
        ColliderBuilder::ball(RADIUS_M).restitution(0.0),
    );

    let mut trajectory_bits = Vec::new();
    let mut touched_at_s = None;
    let mut time_s = 0.0_f32;
    let max_steps = ((expected_fall(drop_height_m, gravity_m_s2) + settle_s) / step_s).ceil() as usize * 2;
    for _ in 0..max_steps {
        world.step();
        time_s += step_s;
        let y = world.bodies[ball].translation().y;
        trajectory_bits.push(y.to_bits());
        // Contact within a hundredth of the radius counts as touching down.
        if touched_at_s.is_none() && y - RADIUS_M <= 0.005 * RADIUS_M {
            touched_at_s = Some(time_s);
        }
        if let Some(t) = touched_at_s
            && time_s - t >= settle_s
        {
            break;
        }
    }
    FreeFall {
        drop_height_m,
        gravity_m_s2,
        step_s,
        measured_fall_s: touched_at_s.unwrap_or(f32::INFINITY),
        expected_fall_s: expected_fall(drop_height_m, gravity_m_s2),
        rest_height_m: world.bodies[ball].translation().y - RADIUS_M,
        trajectory_bits,
    }
}

fn expected_fall(height_m: f32, gravity_m_s2: f32) -> f32 {
    (2.0 * height_m / gravity_m_s2).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_closed_form_and_rests_on_the_ground() {
        let run = free_fall(5.0, 10.0, 1.0 / 50.0, 1.0);
        assert!(run.fall_time_error() < 0.05, "fall time {run:?}");
        assert!(run.rest_height_m.abs() < 0.02, "rest height {}", run.rest_height_m);
    }

    #[test]
    fn two_runs_are_bit_identical_and_a_change_shows() {
        let a = free_fall(5.0, 10.0, 1.0 / 50.0, 0.5);
        let b = free_fall(5.0, 10.0, 1.0 / 50.0, 0.5);
        assert_eq!(a.trajectory_bits, b.trajectory_bits);
        let c = free_fall(5.0, 10.0 + 1e-3, 1.0 / 50.0, 0.5);
        assert_ne!(a.trajectory_bits, c.trajectory_bits);
    }
}
