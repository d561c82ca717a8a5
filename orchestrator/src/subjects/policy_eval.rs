//! A frozen blending policy flown live against a synthetic subject on the study's evaluation
//! trials, without a network: what a station's evaluation block does (the deterministic
//! action per window from the newest emotion sample, the autopilot on any step whose sample is
//! stale), for cross-subject jobs and counterfactual re-runs.

use blendlab_agents::a2c::A2cPolicy;
use blendlab_agents::snapshot::Policy;

use super::SubjectProfile;
use super::baselines::{BaselineError, TrialSettings, trial_seed};
use super::trial::BlendingTrial;

/// Every evaluation trial's standard reward per 1000 steps, and the fraction of windows that
/// gave the human control.
pub fn evaluate_policy(
    profile: &SubjectProfile,
    autopilot: &A2cPolicy,
    policy: &Policy,
    settings: &TrialSettings,
    stale_emotion_s: f64,
) -> Result<(Vec<f64>, f64), BaselineError> {
    let (mut rewards, mut windows, mut human_windows) = (Vec::new(), 0u64, 0u64);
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
            let action = policy.act(&trial.newest_probs()).map_err(|e| BaselineError::Face(e.to_string()))?;
            let human = action.first().copied().unwrap_or(0.0) > 0.0;
            windows += 1;
            human_windows += u64::from(human);
            for _ in 0..steps {
                let stale = trial.emotion_age_s() > stale_emotion_s;
                total += trial.step(!human || stale, autopilot)?.reward;
            }
            done += steps;
        }
        rewards.push(total * 1000.0 / f64::from(settings.trial_steps.max(1)));
    }
    Ok((rewards, human_windows as f64 / windows.max(1) as f64))
}
