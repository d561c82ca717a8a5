//! Gymnasium's `heuristic(env, s)` (reference §1.17), for discrete and continuous landers.

use crate::lander::Action;

/// The action the heuristic takes on observation `s`.
pub fn heuristic(s: &[f32; 8], continuous: bool) -> Action {
    let s = s.map(f64::from);
    let angle_targ = (s[0] * 0.5 + s[2] * 1.0).clamp(-0.4, 0.4);
    let hover_targ = 0.55 * s[0].abs();
    let mut angle_todo = (angle_targ - s[4]) * 0.5 - s[5] * 1.0;
    let mut hover_todo = (hover_targ - s[1]) * 0.5 - s[3] * 0.5;
    if s[6] != 0.0 || s[7] != 0.0 {
        angle_todo = 0.0;
        hover_todo = -s[3] * 0.5;
    }
    if continuous {
        return Action::Continuous([
            (hover_todo * 20.0 - 1.0).clamp(-1.0, 1.0) as f32,
            (-angle_todo * 20.0).clamp(-1.0, 1.0) as f32,
        ]);
    }
    let a = if hover_todo > angle_todo.abs() && hover_todo > 0.05 {
        2
    } else if angle_todo < -0.05 {
        3
    } else if angle_todo > 0.05 {
        1
    } else {
        0
    };
    Action::Discrete(a)
}

/// The heuristic's controller held at a hover point instead of descending (discrete keys): a
/// hand-written baseline for the hover autopilot. `target_y_obs` is the observation height held.
pub fn hover_heuristic(s: &[f32; 8], target_x_obs: f64, target_y_obs: f64) -> Action {
    let s = s.map(f64::from);
    let angle_targ = ((s[0] - target_x_obs) * 0.5 + s[2] * 1.0).clamp(-0.4, 0.4);
    let angle_todo = (angle_targ - s[4]) * 0.5 - s[5] * 1.0;
    let hover_todo = (target_y_obs - s[1]) * 0.5 - s[3] * 0.5;
    let a = if hover_todo > angle_todo.abs() && hover_todo > 0.05 {
        2
    } else if angle_todo < -0.05 {
        3
    } else if angle_todo > 0.05 {
        1
    } else {
        0
    };
    Action::Discrete(a)
}
