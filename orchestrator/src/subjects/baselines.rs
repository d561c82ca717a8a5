//! The floors and ceilings every learning result is reported between: the blending decided every
//! 50 steps over 1000-step trials of continuous play under the default fog schedule, by an oracle
//! (the autopilot when fog is on as the window starts: the best a 50-step decider can do), by
//! always the human, always the autopilot, and a coin.

use blendlab_agents::a2c::A2cPolicy;
use blendlab_env::DisturbanceKind;
use blendlab_env::rng::Rng;
use serde::Serialize;

use super::SubjectProfile;
use super::trial::BlendingTrial;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Strategy {
    Oracle,
    AlwaysHuman,
    AlwaysAutopilot,
    Random,
}

impl Strategy {
    pub const ALL: [Strategy; 4] =
        [Strategy::Oracle, Strategy::AlwaysHuman, Strategy::AlwaysAutopilot, Strategy::Random];
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrialSettings {
    pub trial_steps: u32,
    pub decision_period_steps: u32,
    pub steps_per_s: f64,
    pub trials: u32,
    pub seed: u64,
    /// The synthetic face's sample rate (the face does not change these baselines).
    pub face_rate_hz: f64,
    pub disturbance: DisturbanceKind,
}

impl Default for TrialSettings {
    fn default() -> Self {
        Self {
            trial_steps: 1000,
            decision_period_steps: 50,
            steps_per_s: 50.0,
            trials: 10,
            seed: 0,
            face_rate_hz: 3.0,
            disturbance: DisturbanceKind::Fog,
        }
    }
}

/// Mean with a 95% confidence interval (Student's t) over trials.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct Estimate {
    pub mean: f64,
    /// Half-width of the 95% interval.
    pub ci95: f64,
    pub n: usize,
}

/// Two-sided 95% quantiles of Student's t for 1..=30 degrees of freedom.
const T95: [f64; 30] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131, 2.120,
    2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
];

pub fn estimate(values: &[f64]) -> Estimate {
    let n = values.len();
    let mean = values.iter().sum::<f64>() / n.max(1) as f64;
    if n < 2 {
        return Estimate { mean, ci95: f64::INFINITY, n };
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let t = T95.get(n - 2).copied().unwrap_or(1.96);
    Estimate { mean, ci95: t * (var / n as f64).sqrt(), n }
}

#[derive(Debug, thiserror::Error)]
pub enum BaselineError {
    #[error(transparent)]
    Env(#[from] blendlab_env::EnvError),
    #[error(transparent)]
    Disturbance(#[from] blendlab_env::disturbance::DisturbanceError),
    #[error(transparent)]
    Pilot(#[from] blendlab_agents::pilot::PilotError),
    #[error("autopilot: {0}")]
    Autopilot(String),
    #[error("face: {0}")]
    Face(String),
}

/// The seed of trial `trial` of a block seeded `seed` (baselines and evaluations share it, so
/// that they fly the same trials).
pub fn trial_seed(seed: u64, trial: u32) -> u64 {
    Rng::derived(seed, u64::from(trial)).next_u64()
}

/// One trial's standard reward per 1000 steps: `strategy` blends `profile`'s pilot with `autopilot`.
pub fn run_trial(
    profile: &SubjectProfile,
    autopilot: &A2cPolicy,
    strategy: Strategy,
    settings: &TrialSettings,
    trial: u32,
) -> Result<f64, BaselineError> {
    let trial_seed = trial_seed(settings.seed, trial);
    let mut play = BlendingTrial::with_disturbance(
        profile,
        settings.disturbance,
        settings.steps_per_s,
        settings.face_rate_hz,
        trial_seed,
    )?;
    let mut coin = Rng::derived(trial_seed, 0xC017);
    let period = settings.decision_period_steps.max(1);
    let mut total = 0.0;
    let mut done = 0;
    while done < settings.trial_steps {
        let steps = period.min(settings.trial_steps - done);
        let autopilot_flies = match strategy {
            Strategy::Oracle => play.disturbed(),
            Strategy::AlwaysHuman => false,
            Strategy::AlwaysAutopilot => true,
            Strategy::Random => coin.bernoulli(0.5),
        };
        total += play.window(steps, autopilot_flies, autopilot)?;
        done += steps;
    }
    Ok(total * 1000.0 / f64::from(settings.trial_steps.max(1)))
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProfileBaselines {
    pub name: String,
    pub separability_auc: f64,
    pub oracle: Estimate,
    pub always_human: Estimate,
    pub always_autopilot: Estimate,
    pub random: Estimate,
    /// Every trial's reward per strategy, in trial order (for paired comparisons).
    #[serde(skip)]
    pub per_trial: Vec<(Strategy, Vec<f64>)>,
}

/// Every strategy's reward per 1000-step trial for `profile`.
pub fn profile_baselines(
    profile: &SubjectProfile,
    autopilot: &A2cPolicy,
    settings: &TrialSettings,
    separability_auc: f64,
) -> Result<ProfileBaselines, BaselineError> {
    let per_trial: Vec<(Strategy, Vec<f64>)> = Strategy::ALL
        .iter()
        .map(|&strategy| {
            let rewards = (0..settings.trials)
                .map(|i| run_trial(profile, autopilot, strategy, settings, i))
                .collect::<Result<Vec<f64>, _>>()?;
            Ok((strategy, rewards))
        })
        .collect::<Result<_, BaselineError>>()?;
    let of =
        |strategy| per_trial.iter().find(|(s, _)| *s == strategy).map_or_else(|| estimate(&[]), |(_, r)| estimate(r));
    Ok(ProfileBaselines {
        name: profile.name.clone(),
        separability_auc,
        oracle: of(Strategy::Oracle),
        always_human: of(Strategy::AlwaysHuman),
        always_autopilot: of(Strategy::AlwaysAutopilot),
        random: of(Strategy::Random),
        per_trial,
    })
}

impl ProfileBaselines {
    pub fn trials(&self, strategy: Strategy) -> &[f64] {
        self.per_trial.iter().find(|(s, _)| *s == strategy).map_or(&[], |(_, r)| r.as_slice())
    }

    /// The oracle's headroom over the better floor, trial by trial (a paired estimate: the
    /// trials' own luck cancels).
    pub fn oracle_headroom(&self) -> Estimate {
        let floor = if self.always_human.mean >= self.always_autopilot.mean {
            Strategy::AlwaysHuman
        } else {
            Strategy::AlwaysAutopilot
        };
        let diffs: Vec<f64> =
            self.trials(Strategy::Oracle).iter().zip(self.trials(floor)).map(|(o, f)| o - f).collect();
        estimate(&diffs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use blendlab_agents::autopilot::builtin_policy;

    #[test]
    fn intervals_use_student_t() {
        let e = estimate(&[1.0, 2.0, 3.0]);
        assert!((e.mean - 2.0).abs() < 1e-12);
        assert!((e.ci95 - 4.303 * (1.0 / 3.0_f64).sqrt()).abs() < 1e-9, "{e:?}");
        assert!(estimate(&[5.0]).ci95.is_infinite());
    }

    #[test]
    fn a_trial_is_a_function_of_its_seed_and_the_strategies_differ() {
        let profiles = crate::subjects::builtin_profiles().expect("profiles");
        let autopilot = builtin_policy(tch::Device::Cpu).expect("autopilot");
        let settings = TrialSettings { trial_steps: 400, ..TrialSettings::default() };
        let run = |s| run_trial(&profiles[0], &autopilot, s, &settings, 3).expect("trial");
        assert_eq!(run(Strategy::AlwaysHuman).to_bits(), run(Strategy::AlwaysHuman).to_bits());
        assert_ne!(run(Strategy::AlwaysHuman), run(Strategy::AlwaysAutopilot));
    }
}
