//! The `hover` reward channel, on which the autonomous agent (the paper's A2C "trained to hover")
//! learns to hold the lander still above the pad, so that it can take over from any state.
//!
//! Per step, in observation units (`s` is the observation before float32 rounding):
//!
//! ```text
//! d      = sqrt((s0 - target_x_obs)^2 + (s1 - target_y_obs)^2)   distance to the hover point
//! speed  = sqrt(s2^2 + s3^2)
//! hover  = max(per_step_floor, alive_bonus - distance_weight*d - speed_weight*speed
//!                              - attitude_weight*|s4|)
//!          - main_fuel_per_step*main_power - side_fuel_per_step*side_power
//! crash or out of bounds: hover = -terminal_penalty   (replaces the per-step value)
//! landed:                 hover = 0                   (landing is never rewarded; it ends the
//!                                                      episode and forfeits the alive bonus)
//! ```
//!
//! With the defaults, hovering motionless on target earns +1 per step, and a lander 1 unit away
//! (10 m sideways) or moving at 1 unit (5 m/s) earns nothing.
//!
//! The floor matters: without it a lander far from the hover point loses more per step than a
//! crash costs over the horizon, and A2C learns to crash at once (measured: every training run
//! collapsed onto flights about 50 steps long that end in the ground). With the floor at 0 no
//! flight is worth less than staying airborne with fuel spent, so a crash is always the worst.

use serde::{Deserialize, Serialize};

use super::outcome::Outcome;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HoverConfig {
    /// Hover point, observation units: x 0 is above the pad centre.
    pub target_x_obs: f64,
    /// Observation y 0 is the lander resting on the pad; 0.4 is about 2.7 m above it.
    pub target_y_obs: f64,
    pub alive_bonus: f64,
    pub distance_weight: f64,
    pub speed_weight: f64,
    pub attitude_weight: f64,
    /// Lower bound of the position, speed and attitude part of the per-step reward.
    pub per_step_floor: f64,
    pub main_fuel_per_step: f64,
    pub side_fuel_per_step: f64,
    pub terminal_penalty: f64,
}

impl Default for HoverConfig {
    fn default() -> Self {
        Self {
            target_x_obs: 0.0,
            target_y_obs: 0.4,
            alive_bonus: 1.0,
            distance_weight: 1.0,
            speed_weight: 1.0,
            attitude_weight: 1.0,
            per_step_floor: 0.0,
            main_fuel_per_step: 0.30,
            side_fuel_per_step: 0.03,
            terminal_penalty: 100.0,
        }
    }
}

impl HoverConfig {
    pub fn reward(&self, s: &[f64; 8], main_power: f64, side_power: f64, outcome: Option<Outcome>) -> f64 {
        match outcome {
            Some(Outcome::Crash | Outcome::OutOfBounds) => return -self.terminal_penalty,
            Some(Outcome::Landed) => return 0.0,
            Some(Outcome::TimeLimit) | None => {}
        }
        let d = ((s[0] - self.target_x_obs).powi(2) + (s[1] - self.target_y_obs).powi(2)).sqrt();
        let speed = (s[2] * s[2] + s[3] * s[3]).sqrt();
        let shaped =
            self.alive_bonus - self.distance_weight * d - self.speed_weight * speed - self.attitude_weight * s[4].abs();
        shaped.max(self.per_step_floor) - self.main_fuel_per_step * main_power - self.side_fuel_per_step * side_power
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rewards_the_hover_point_and_never_landing() {
        let c = HoverConfig::default();
        let on_target = [0.0, 0.4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let away = [0.5, 0.4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let moving = [0.0, 0.4, 0.3, 0.4, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(c.reward(&on_target, 0.0, 0.0, None), 1.0);
        assert!((c.reward(&away, 0.0, 0.0, None) - 0.5).abs() < 1e-12);
        assert!((c.reward(&moving, 0.0, 0.0, None) - 0.5).abs() < 1e-12);
        assert!((c.reward(&on_target, 1.0, 0.0, None) - 0.7).abs() < 1e-12, "fuel is charged");
        assert_eq!(c.reward(&on_target, 0.0, 0.0, Some(Outcome::Landed)), 0.0);
        let falling_far = [0.9, 1.4, 0.1, -1.2, 0.3, 0.0, 0.0, 0.0];
        assert!((c.reward(&falling_far, 1.0, 0.0, None) + 0.3).abs() < 1e-12, "floored, then fuel");
        assert_eq!(c.reward(&on_target, 0.0, 0.0, Some(Outcome::Crash)), -100.0);
        assert_eq!(c.reward(&on_target, 0.0, 0.0, Some(Outcome::OutOfBounds)), -100.0);
    }
}
