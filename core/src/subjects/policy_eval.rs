//! A frozen blending policy flown live against a synthetic subject on the study's evaluation
//! trials, without a network: what a station's evaluation block does (the deterministic
//! action per window from the newest emotion sample, the autopilot on any step whose sample is
//! stale), for cross-subject jobs, counterfactual re-runs and the learner's tuning runs.

use blendlab_agents::a2c::A2cPolicy;
use blendlab_agents::snapshot::Policy;
use serde::Serialize;

use super::SubjectProfile;
use super::baselines::{TrialSettings, trial_seed};
use super::error::SubjectError;
use super::trial::BlendingTrial;

/// How a decider's windows split by the truth at the decision instant: what a score alone
/// cannot tell apart (too cautious in the clear, or too trusting in the fog).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct DecisionCounts {
    pub human_clear: u64,
    pub autopilot_clear: u64,
    pub human_lost: u64,
    pub autopilot_lost: u64,
}

impl DecisionCounts {
    pub fn windows(&self) -> u64 {
        self.human_clear + self.autopilot_clear + self.human_lost + self.autopilot_lost
    }

    pub fn human_fraction(&self) -> f64 {
        (self.human_clear + self.human_lost) as f64 / self.windows().max(1) as f64
    }

    /// P(human | the operator is not lost): the clear-weather windows left to the person.
    pub fn human_given_clear(&self) -> f64 {
        self.human_clear as f64 / (self.human_clear + self.autopilot_clear).max(1) as f64
    }

    /// P(human | the operator is lost): the windows a lost person kept.
    pub fn human_given_lost(&self) -> f64 {
        self.human_lost as f64 / (self.human_lost + self.autopilot_lost).max(1) as f64
    }
}

/// Every evaluation trial's standard reward per 1000 steps, and the fraction of windows that
/// gave the human control.
pub fn evaluate_policy(
    profile: &SubjectProfile,
    autopilot: &A2cPolicy,
    policy: &Policy,
    settings: &TrialSettings,
    stale_emotion_s: f64,
) -> Result<(Vec<f64>, f64), SubjectError> {
    let decide = |probs: &[f32; 7]| -> Result<bool, SubjectError> {
        let action = policy.act(probs).map_err(|e| SubjectError::Face(e.to_string()))?;
        Ok(action.first().copied().unwrap_or(0.0) > 0.0)
    };
    let (rewards, counts) = evaluate_decider(profile, autopilot, settings, stale_emotion_s, decide)?;
    Ok((rewards, counts.human_fraction()))
}

/// The evaluation block with any decider of "does the human fly this window" from the newest
/// emotion sample: every trial's standard reward per 1000 steps, and the decisions by truth.
pub fn evaluate_decider(
    profile: &SubjectProfile,
    autopilot: &A2cPolicy,
    settings: &TrialSettings,
    stale_emotion_s: f64,
    mut decide: impl FnMut(&[f32; 7]) -> Result<bool, SubjectError>,
) -> Result<(Vec<f64>, DecisionCounts), SubjectError> {
    let (mut rewards, mut counts) = (Vec::new(), DecisionCounts::default());
    for i in 0..settings.trials {
        let mut trial = BlendingTrial::with_disturbance(
            profile,
            settings.disturbance,
            settings.steps_per_s,
            settings.face_rate_hz,
            trial_seed(settings.seed, i),
        )?;
        let (mut total, mut done) = (0.0, 0);
        while done < settings.trial_steps {
            let steps = settings.decision_period_steps.min(settings.trial_steps - done);
            let human = decide(&trial.newest_probs())?;
            *match (human, trial.operator_lost()) {
                (true, false) => &mut counts.human_clear,
                (false, false) => &mut counts.autopilot_clear,
                (true, true) => &mut counts.human_lost,
                (false, true) => &mut counts.autopilot_lost,
            } += 1;
            for _ in 0..steps {
                let stale = trial.emotion_age_s() > stale_emotion_s;
                total += trial.step(!human || stale, autopilot)?.reward;
            }
            done += steps;
        }
        rewards.push(total * 1000.0 / f64::from(settings.trial_steps.max(1)));
    }
    Ok((rewards, counts))
}
