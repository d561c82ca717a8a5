//! What the learner is paid for a decision: its learning signal, a declared choice of the study
//! file (`[learner] learning_signal`), computed by the learner from what every transition
//! carries (the window's standard reward, the steps the autopilot flew, and the lander
//! potential at the window's two ends, which the station computes from the game it runs).
//!
//! - `window_reward`: the paper's. A decision is paid the standard reward summed over its
//!   window. A trial has a fixed length, and a window the autopilot hovers through costs the
//!   progress the person would have made toward a landing, which that window's reward hardly
//!   shows (its +100 is paid only in the window that lands, about five windows of the person
//!   later). A learner paid this way hands control over at the first doubt.
//! - `time_priced`: the window's reward less `autopilot_step_price` for every step the
//!   autopilot flew: the opportunity cost of the person's time as one fixed number. It changes
//!   what is optimal: where a face says nothing, any price that tilts the choice toward the
//!   person costs the trial.
//! - `potential_shaped`: the window's reward plus Φ(s') − Φ(s), Φ the value of the lander's state
//!   to a pilot who can see it (`potential.rs`), with Φ := 0 at the trial's end. Over a trial the
//!   added terms telescope to −Φ(s₀), which no decision changes, so every policy's shaped return
//!   is its trial return less one constant: the ranking of policies, the better fixed one
//!   included, is the trial's own (Ng, Harada and Russell 1999, with the trial's discount, 1).
//!   And since Φ is close to the value of flying on, a window's shaped reward is close to the
//!   advantage of its decision over the rest of the trial: the landing streak's value arrives in
//!   the window that built it, which a learner with a short horizon can use. The actor still
//!   reads the face alone; the game state stays at the station.
//! - `autopilot_relative`: `potential_shaped` less what the same would have paid for the
//!   autopilot's window on the same noise. At each decision the station, which runs the game,
//!   flies the autopilot's window on a copy of it from the decision instant (the same landers,
//!   wind and fog draws; never the person's, whose counterfactual is unknown) and sends its
//!   reward and end potential with the transition. A window the autopilot flew is then paid
//!   exactly 0, and one the person flew their shaped difference from the autopilot there: the
//!   window's advantage of the person over the known policy, with the randomness the two share
//!   (a gust, a lander's start, the fog's timing) taken out. A control variate: its mean is the
//!   advantage `potential_shaped`'s critic has to estimate, its variance far smaller. Policies
//!   rank as under `potential_shaped` only where the next windows' values do not depend on the
//!   decision (the learner's short horizon assumes the same).
//! - `autopilot_rollout`: the person's advantage over the autopilot with no fitted potential.
//!   `autopilot_relative`'s potential is the value of a state to a seeing pilot flying on as a
//!   good blend would, so it credits a window with progress toward a landing that the windows
//!   after it, flown by the same learner, may never cash: over the training trials the paper's
//!   learners were credited 400-500 per 1000 steps more than their trials gained over the
//!   autopilot, and stoic, whose face says nothing, +21 where its trials lost about 90.
//!   Here the station flies the autopilot on from both ends (the person's window's and the
//!   autopilot's counterfactual's) for `autopilot_rollout_steps` on the same noise, and a window
//!   is paid `(reward + continuation) - (autopilot's reward + its continuation)`: the advantage
//!   of the person's window over the autopilot's when the autopilot flies on either way
//!   (truncated at the horizon, and at the trial's end). Choosing the person only where that is
//!   positive cannot do worse than the autopilot (policy improvement over the safe
//!   controller). A window the autopilot flew is paid exactly 0, with no rollout flown.
//! - `disturbance_label`: supervised, not reinforcement, learning through the same agent. The
//!   experiment software knows when the fog is on, so a real study can label its training trials:
//!   a decision is paid +1 when it gave the person a clear window or the autopilot a disturbed one
//!   (the disturbance at the decision instant), -1 otherwise. The agent then learns the reader of
//!   the face that decides at even odds, the calibrated learner: the practical upper reference for
//!   a real subject, not a learner that needs no labels.

pub mod fit;
pub mod potential;

use serde::{Deserialize, Serialize};

use crate::wire::protocol::{AutopilotWindow, TransitionBody};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LearningSignal {
    WindowReward,
    TimePriced,
    PotentialShaped,
    AutopilotRelative,
    AutopilotRollout,
    DisturbanceLabel,
}

impl LearningSignal {
    pub fn name(self) -> &'static str {
        match self {
            Self::WindowReward => "window_reward",
            Self::TimePriced => "time_priced",
            Self::PotentialShaped => "potential_shaped",
            Self::AutopilotRelative => "autopilot_relative",
            Self::AutopilotRollout => "autopilot_rollout",
            Self::DisturbanceLabel => "disturbance_label",
        }
    }

    /// The signal pays a window against the autopilot's on the same noise, which the station
    /// must fly and send (`TransitionBody::autopilot_window`).
    pub fn needs_autopilot_window(self) -> bool {
        matches!(self, Self::AutopilotRelative | Self::AutopilotRollout)
    }

    /// The station also flies the autopilot on from both windows' ends (`continuation_reward`).
    pub fn needs_rollouts(self) -> bool {
        self == Self::AutopilotRollout
    }

    /// The signal adds the lander potential, so the study must have one.
    pub fn uses_potential(self) -> bool {
        matches!(self, Self::PotentialShaped | Self::AutopilotRelative)
    }
}

/// What a transition carries for the signal, in standard reward.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowOutcome {
    /// The window's summed standard reward.
    pub reward: f64,
    /// Steps of the window the autopilot flew (its decision, or a stale face).
    pub autopilot_steps: u32,
    /// Φ at the decision instant and at the window's end.
    pub potential_start: f64,
    pub potential_end: f64,
    /// The trial's last window.
    pub trial_end: bool,
    /// The decision gave the person the window, and the disturbance was on when it was taken.
    pub human: bool,
    pub disturbed: bool,
    /// The autopilot's window from the same instant on the same noise, where the station sent it.
    pub autopilot_window: Option<AutopilotWindow>,
    /// The autopilot flying on from this window's end (`autopilot_rollout`).
    pub continuation_reward: Option<f64>,
}

impl From<&TransitionBody> for WindowOutcome {
    fn from(body: &TransitionBody) -> Self {
        Self {
            reward: f64::from(body.reward),
            autopilot_steps: body.autopilot_steps,
            potential_start: body.potential_start,
            potential_end: body.potential_end,
            trial_end: body.truncated,
            human: body.action.first().is_some_and(|a| *a > 0.0),
            disturbed: body.disturbed,
            autopilot_window: body.autopilot_window,
            continuation_reward: body.continuation_reward,
        }
    }
}

/// The signal's numbers from the study file's `[learner]` (`time_priced`'s price, the potential's
/// weight).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SignalSettings {
    pub autopilot_step_price: f64,
    pub potential_weight: f64,
}

impl Default for SignalSettings {
    fn default() -> Self {
        Self { autopilot_step_price: 0.3, potential_weight: 1.0 }
    }
}

/// The learner's reward for a window, before its `reward_scale`. `autopilot_relative` without
/// the autopilot's window is an error the caller reports ([`LearningSignal::needs_autopilot_window`]);
/// here it pays `potential_shaped`'s.
pub fn learning_reward(signal: LearningSignal, settings: SignalSettings, window: &WindowOutcome) -> f64 {
    // Each potential weighed on its own, so that weight 1 pays the unweighted bits exactly.
    let weight = settings.potential_weight;
    let shaped = |reward: f64, potential_end: f64| {
        let end = if window.trial_end { 0.0 } else { potential_end };
        reward + weight * end - weight * window.potential_start
    };
    match signal {
        LearningSignal::WindowReward => window.reward,
        LearningSignal::TimePriced => window.reward - settings.autopilot_step_price * f64::from(window.autopilot_steps),
        LearningSignal::PotentialShaped => shaped(window.reward, window.potential_end),
        LearningSignal::AutopilotRelative => {
            let own = shaped(window.reward, window.potential_end);
            window.autopilot_window.map_or(own, |a| own - shaped(a.reward, a.potential_end))
        }
        LearningSignal::AutopilotRollout => {
            let own = window.reward + window.continuation_reward.unwrap_or(0.0);
            window.autopilot_window.map_or(own, |a| own - (a.reward + a.continuation_reward.unwrap_or(0.0)))
        }
        LearningSignal::DisturbanceLabel => {
            if window.human != window.disturbed {
                1.0
            } else {
                -1.0
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn window(reward: f64, autopilot_steps: u32, start: f64, end: f64, trial_end: bool) -> WindowOutcome {
        WindowOutcome {
            reward,
            autopilot_steps,
            potential_start: start,
            potential_end: end,
            trial_end,
            human: true,
            disturbed: false,
            autopilot_window: None,
            continuation_reward: None,
        }
    }

    #[test]
    fn each_signal_pays_what_it_says() {
        let w = window(12.5, 20, 30.0, 80.0, false);
        assert_eq!(
            learning_reward(LearningSignal::WindowReward, SignalSettings::default(), &w).to_bits(),
            12.5f64.to_bits()
        );
        assert!(
            (learning_reward(LearningSignal::TimePriced, SignalSettings::default(), &w) - (12.5 - 6.0)).abs() < 1e-12
        );
        assert_eq!(learning_reward(LearningSignal::PotentialShaped, SignalSettings::default(), &w), 12.5 + 50.0);
        // The trial's end is worth nothing more: the last window pays its reward less Φ(s).
        let last = window(12.5, 0, 30.0, 80.0, true);
        assert_eq!(learning_reward(LearningSignal::PotentialShaped, SignalSettings::default(), &last), 12.5 - 30.0);
    }

    /// Shaped rewards telescope: over a trial they sum to the game's return less Φ(s₀), whatever
    /// the potentials in between.
    #[test]
    fn a_trials_shaped_return_is_its_return_less_the_first_potential() {
        let potentials = [40.0, -3.0, 120.5, 7.25, 60.0];
        let rewards = [5.0, -100.0, 18.0, 2.5];
        let shaped: f64 = rewards
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let w = window(*r, 0, potentials[i], potentials[i + 1], i + 1 == rewards.len());
                learning_reward(LearningSignal::PotentialShaped, SignalSettings::default(), &w)
            })
            .sum();
        assert!((shaped - (rewards.iter().sum::<f64>() - potentials[0])).abs() < 1e-9, "{shaped}");
    }

    /// The autopilot's own window is paid nothing; the person's, its shaped difference from the
    /// autopilot's, the trial's end worth nothing in either.
    #[test]
    fn autopilot_relative_pays_the_difference_from_the_autopilots_window() {
        let same = WindowOutcome {
            autopilot_window: Some(AutopilotWindow { reward: 12.5, potential_end: 80.0, continuation_reward: None }),
            ..window(12.5, 50, 30.0, 80.0, false)
        };
        assert_eq!(learning_reward(LearningSignal::AutopilotRelative, SignalSettings::default(), &same), 0.0);
        let person = WindowOutcome {
            autopilot_window: Some(AutopilotWindow { reward: 2.0, potential_end: 60.0, continuation_reward: None }),
            ..window(-10.0, 0, 30.0, 95.0, false)
        };
        assert_eq!(
            learning_reward(LearningSignal::AutopilotRelative, SignalSettings::default(), &person),
            (-10.0 + 95.0) - (2.0 + 60.0)
        );
        let last = WindowOutcome { trial_end: true, ..person };
        assert_eq!(learning_reward(LearningSignal::AutopilotRelative, SignalSettings::default(), &last), -10.0 - 2.0);
        assert!(LearningSignal::AutopilotRelative.needs_autopilot_window());
        assert!(!LearningSignal::PotentialShaped.needs_autopilot_window());
    }

    /// The potential's weight scales what either window's end is credited with; weight 0 pays the
    /// windows' own rewards, and a weighted potential still telescopes over a trial.
    #[test]
    fn the_potential_weight_scales_the_credit_for_a_windows_end() {
        let half = SignalSettings { potential_weight: 0.5, ..SignalSettings::default() };
        let none = SignalSettings { potential_weight: 0.0, ..SignalSettings::default() };
        let person = WindowOutcome {
            autopilot_window: Some(AutopilotWindow { reward: 2.0, potential_end: 60.0, continuation_reward: None }),
            ..window(-10.0, 0, 30.0, 95.0, false)
        };
        assert_eq!(
            learning_reward(LearningSignal::AutopilotRelative, half, &person),
            (-10.0 + 47.5 - 15.0) - (2.0 + 30.0 - 15.0)
        );
        assert_eq!(learning_reward(LearningSignal::AutopilotRelative, none, &person), -10.0 - 2.0);
        assert_eq!(learning_reward(LearningSignal::PotentialShaped, none, &person), -10.0);
        // The price is time_priced's alone.
        assert_eq!(learning_reward(LearningSignal::WindowReward, none, &person), -10.0);
        let potentials = [40.0, -3.0, 120.5, 7.25, 60.0];
        let rewards = [5.0, -100.0, 18.0, 2.5];
        let shaped: f64 = (0..rewards.len())
            .map(|i| {
                let w = window(rewards[i], 0, potentials[i], potentials[i + 1], i + 1 == rewards.len());
                learning_reward(LearningSignal::PotentialShaped, half, &w)
            })
            .sum();
        assert!((shaped - (rewards.iter().sum::<f64>() - 0.5 * potentials[0])).abs() < 1e-9, "{shaped}");
    }

    /// The rollout signal pays both windows with the autopilot flying on after them, and no
    /// potential: the person's gentle approach is worth only what the autopilot makes of it.
    #[test]
    fn autopilot_rollout_pays_the_windows_with_the_autopilot_flying_on() {
        let person = WindowOutcome {
            autopilot_window: Some(AutopilotWindow {
                reward: 2.0,
                potential_end: 60.0,
                continuation_reward: Some(-4.0),
            }),
            continuation_reward: Some(-100.5),
            ..window(15.0, 0, 30.0, 95.0, false)
        };
        assert_eq!(
            learning_reward(LearningSignal::AutopilotRollout, SignalSettings::default(), &person),
            (15.0 - 100.5) - (2.0 - 4.0)
        );
        let same = WindowOutcome {
            autopilot_window: Some(AutopilotWindow { reward: 7.0, potential_end: 0.0, continuation_reward: Some(0.0) }),
            continuation_reward: Some(0.0),
            ..window(7.0, 50, 30.0, 80.0, true)
        };
        assert_eq!(learning_reward(LearningSignal::AutopilotRollout, SignalSettings::default(), &same), 0.0);
        assert!(
            LearningSignal::AutopilotRollout.needs_autopilot_window()
                && LearningSignal::AutopilotRollout.needs_rollouts()
        );
        assert!(
            !LearningSignal::AutopilotRollout.uses_potential() && !LearningSignal::AutopilotRelative.needs_rollouts()
        );
    }

    #[test]
    fn the_calibrated_signal_pays_a_decision_by_the_disturbance_it_was_taken_in() {
        let paid = |human, disturbed| {
            let w = WindowOutcome { human, disturbed, ..window(-80.0, 0, 0.0, 0.0, false) };
            learning_reward(LearningSignal::DisturbanceLabel, SignalSettings::default(), &w)
        };
        assert_eq!((paid(true, false), paid(false, true)), (1.0, 1.0));
        assert_eq!((paid(true, true), paid(false, false)), (-1.0, -1.0));
    }

    #[test]
    fn names_are_the_study_files() {
        for s in [
            LearningSignal::WindowReward,
            LearningSignal::TimePriced,
            LearningSignal::PotentialShaped,
            LearningSignal::AutopilotRelative,
            LearningSignal::AutopilotRollout,
            LearningSignal::DisturbanceLabel,
        ] {
            assert_eq!(serde_json::to_value(s).expect("json"), serde_json::json!(s.name()));
        }
    }
}
