//! The floors and references every learning result is reported between: the blending decided
//! every 50 steps over 1000-step trials of continuous play under the default fog schedule, all
//! flown on the same paired trials:
//!
//! - `always_human`, `always_autopilot`: the two fixed policies (the better is the floor, 0 of
//!   the normalised score);
//! - `random`: a fair coin per window;
//! - `oracle`: knows the truth at the decision instant (the pilot is lost now: the disturbance is
//!   on, or the pilot has not found the lander again) and gives the autopilot the window then.
//!   1 of the normalised score. It cannot see a fog that starts inside the window it hands over;
//! - `hindsight`: the oracle improved by rollout: at each window both arms are flown on exact
//!   copies of the trial, each followed by the oracle to the trial's end, and the better arm is
//!   kept. On a deterministic trial that is never worse than the oracle, trial by trial (rollout's
//!   improvement property). A reference, not a bound;
//! - `face_ceiling`: what the face can tell at all: a logistic reader of the newest emotion
//!   sample, trained on the true labels of tuning trials (seeds never evaluated on), deciding at
//!   the decision instant. A learner from the same sample is not expected to beat it.

use blendlab_agents::a2c::A2cPolicy;
use blendlab_env::DisturbanceKind;
use blendlab_env::rng::Rng;
use serde::Serialize;

use blendlab_faces::separability::{Logistic, auc};

use super::SubjectProfile;
use super::error::SubjectError;
use super::trial::{BlendingTrial, OutcomeCounts};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Strategy {
    Oracle,
    AlwaysHuman,
    AlwaysAutopilot,
    Random,
    Hindsight,
    FaceCeiling,
}

impl Strategy {
    pub const ALL: [Strategy; 6] = [
        Strategy::Oracle,
        Strategy::AlwaysHuman,
        Strategy::AlwaysAutopilot,
        Strategy::Random,
        Strategy::Hindsight,
        Strategy::FaceCeiling,
    ];

    /// The JSON key of the strategy's estimate.
    pub fn key(self) -> &'static str {
        match self {
            Self::Oracle => "oracle",
            Self::AlwaysHuman => "always_human",
            Self::AlwaysAutopilot => "always_autopilot",
            Self::Random => "random",
            Self::Hindsight => "hindsight",
            Self::FaceCeiling => "face_ceiling",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrialSettings {
    pub trial_steps: u32,
    pub decision_period_steps: u32,
    pub steps_per_s: f64,
    pub trials: u32,
    pub seed: u64,
    /// The face reader of `face_ceiling` is trained on this many trials seeded from
    /// `tuning_seed` (never the evaluation's seed).
    pub tuning_trials: u32,
    pub tuning_seed: u64,
    /// The synthetic face's sample rate (only `face_ceiling` reads the face).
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
            tuning_trials: 20,
            tuning_seed: 0x7E57,
            face_rate_hz: 3.0,
            disturbance: DisturbanceKind::Fog,
        }
    }
}

pub use crate::stats::{Estimate, estimate, over_trials, t95};

/// The seed of trial `trial` of a block seeded `seed` (baselines and evaluations share it, so
/// that they fly the same trials).
pub fn trial_seed(seed: u64, trial: u32) -> u64 {
    Rng::derived(seed, u64::from(trial)).next_u64()
}

/// The lengths of a trial's decision windows: `period` steps each, the last one what is left.
fn windows(trial_steps: u32, period: u32) -> impl Iterator<Item = u32> {
    let period = period.max(1);
    (0..trial_steps.div_ceil(period)).map(move |i| period.min(trial_steps - i * period))
}

/// The face's newest sample as the reader's features (log-probabilities, as `separability.rs`).
fn face_features(probs: &[f32; 7]) -> Vec<f64> {
    probs.iter().map(|p| f64::from(p.max(1e-7)).ln()).collect()
}

/// The `face_ceiling` reference's reader: a logistic classifier of "the operator is lost now"
/// from the newest emotion sample, fitted on tuning trials only.
#[derive(Debug, Clone)]
pub struct FaceReader {
    model: Logistic,
    in_play_auc: f64,
}

impl FaceReader {
    /// Flies `settings.tuning_trials` trials of `profile` seeded from `settings.tuning_seed`,
    /// a coin deciding each window (so that the face is seen both flying and watching), and fits
    /// the reader on every step's newest sample against the truth after that step. The in-play
    /// AUC comes from a second reader fitted on the first half of those trials and scored on the
    /// second half.
    pub fn train(
        profile: &SubjectProfile,
        autopilot: &A2cPolicy,
        settings: &TrialSettings,
    ) -> Result<Self, SubjectError> {
        let (mut features, mut labels) = (Vec::new(), Vec::new());
        // The first sample of the second half of the trials (the in-play AUC's held-out part).
        let mut half = 0;
        for trial in 0..settings.tuning_trials {
            if trial == settings.tuning_trials / 2 {
                half = features.len();
            }
            let seed = trial_seed(settings.tuning_seed, trial);
            let mut play = new_trial(profile, settings, seed)?;
            let mut coin = Rng::derived(seed, 0xC017);
            for steps in windows(settings.trial_steps, settings.decision_period_steps) {
                let autopilot_flies = coin.bernoulli(0.5);
                for _ in 0..steps {
                    play.step(autopilot_flies, autopilot)?;
                    features.push(face_features(&play.newest_probs()));
                    labels.push(play.operator_lost());
                }
            }
        }
        let held_out = Logistic::fit(&features[..half], &labels[..half]);
        let scores: Vec<f64> = features[half..].iter().map(|f| held_out.probability(f)).collect();
        Ok(Self { model: Logistic::fit(&features, &labels), in_play_auc: auc(&scores, &labels[half..]) })
    }

    /// How well a face tells "lost" from "not lost" in play (held-out AUC of the reader over the
    /// steps of whole trials): unlike `separability_auc`, which shows the face fog and clear
    /// alone, it counts everything else the face shows (crashes, landings, near misses,
    /// habituation, watching the autopilot) against it.
    pub fn in_play_auc(&self) -> f64 {
        self.in_play_auc
    }

    /// The reader's probability that the operator is lost, from one sample.
    pub fn lost_probability(&self, probs: &[f32; 7]) -> f64 {
        self.model.probability(&face_features(probs))
    }
}

fn new_trial(profile: &SubjectProfile, settings: &TrialSettings, seed: u64) -> Result<BlendingTrial, SubjectError> {
    BlendingTrial::with_disturbance(profile, settings.disturbance, settings.steps_per_s, settings.face_rate_hz, seed)
}

/// What the references need besides the trial: the autopilot, and `face_ceiling`'s reader.
#[derive(Debug, Clone, Copy)]
pub struct Deciders<'a> {
    pub autopilot: &'a A2cPolicy,
    pub face_reader: Option<&'a FaceReader>,
}

/// The oracle flies the last `remaining_steps` of a trial from `play`, a decision every `period`
/// steps; the reward summed.
fn oracle_to_end(
    play: &mut BlendingTrial,
    remaining_steps: u32,
    period: u32,
    autopilot: &A2cPolicy,
) -> Result<f64, SubjectError> {
    let mut total = 0.0;
    for steps in windows(remaining_steps, period) {
        total += play.window(steps, play.operator_lost(), autopilot)?;
    }
    Ok(total)
}

/// Hindsight's choice for the window starting now: both arms flown on copies, each followed by
/// the oracle to the end; the oracle's own arm wins ties.
fn hindsight_choice(
    play: &BlendingTrial,
    steps: u32,
    remaining_steps: u32,
    period: u32,
    autopilot: &A2cPolicy,
) -> Result<bool, SubjectError> {
    let oracle_arm = play.operator_lost();
    let value = |autopilot_flies: bool| -> Result<f64, SubjectError> {
        let mut copy = play.fork().ok_or(SubjectError::NotForkable)?;
        let window = copy.window(steps, autopilot_flies, autopilot)?;
        Ok(window + oracle_to_end(&mut copy, remaining_steps - steps, period, autopilot)?)
    };
    let (keep, other) = (value(oracle_arm)?, value(!oracle_arm)?);
    Ok(if other > keep { !oracle_arm } else { oracle_arm })
}

/// One trial's standard reward per 1000 steps: `strategy` blends `profile`'s pilot with the
/// autopilot.
pub fn run_trial(
    profile: &SubjectProfile,
    deciders: Deciders<'_>,
    strategy: Strategy,
    settings: &TrialSettings,
    trial: u32,
) -> Result<f64, SubjectError> {
    Ok(run_trial_counted(profile, deciders, strategy, settings, trial)?.0)
}

/// [`run_trial`], with how the trial's landers ended.
pub fn run_trial_counted(
    profile: &SubjectProfile,
    deciders: Deciders<'_>,
    strategy: Strategy,
    settings: &TrialSettings,
    trial: u32,
) -> Result<(f64, OutcomeCounts), SubjectError> {
    let trial_seed = trial_seed(settings.seed, trial);
    let mut play = new_trial(profile, settings, trial_seed)?;
    let autopilot = deciders.autopilot;
    let mut coin = Rng::derived(trial_seed, 0xC017);
    let period = settings.decision_period_steps.max(1);
    let mut total = 0.0;
    let mut done = 0;
    for steps in windows(settings.trial_steps, period) {
        let autopilot_flies = match strategy {
            Strategy::Oracle => play.operator_lost(),
            Strategy::AlwaysHuman => false,
            Strategy::AlwaysAutopilot => true,
            Strategy::Random => coin.bernoulli(0.5),
            Strategy::Hindsight => hindsight_choice(&play, steps, settings.trial_steps - done, period, autopilot)?,
            Strategy::FaceCeiling => {
                let reader = deciders.face_reader.ok_or(SubjectError::NoFaceReader)?;
                reader.lost_probability(&play.newest_probs()) > 0.5
            }
        };
        total += play.window(steps, autopilot_flies, autopilot)?;
        done += steps;
    }
    Ok((total * 1000.0 / f64::from(settings.trial_steps.max(1)), play.outcomes()))
}

/// The autopilot judged where the study uses it: from every state the oracle hands it over in
/// (the pilot lost at a decision instant, mid-trial), a copy of the trial flown by the
/// autopilot alone; rescued when no lander crashes or leaves within `RESCUE_STEPS`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RescueRate {
    pub handovers: u32,
    pub rescued: u32,
    pub rescue_rate: f64,
}

/// Steps the autopilot must keep a handed-over lander up to count as a rescue.
pub const RESCUE_STEPS: u32 = 1000;

pub fn rescue_rate(
    profile: &SubjectProfile,
    autopilot: &A2cPolicy,
    settings: &TrialSettings,
) -> Result<RescueRate, SubjectError> {
    let (mut handovers, mut rescued) = (0, 0);
    for trial in 0..settings.trials {
        let mut play = new_trial(profile, settings, trial_seed(settings.seed, trial))?;
        let mut was_lost = false;
        for steps in windows(settings.trial_steps, settings.decision_period_steps) {
            let lost = play.operator_lost();
            // A hand-over: the first window of a loss, from the pilot's own flying.
            if lost && !was_lost {
                let mut copy = play.fork().ok_or(SubjectError::NotForkable)?;
                let before = copy.outcomes().crashed;
                copy.window(RESCUE_STEPS, true, autopilot)?;
                handovers += 1;
                rescued += u32::from(copy.outcomes().crashed == before);
            }
            was_lost = lost;
            play.window(steps, lost, autopilot)?;
        }
    }
    Ok(RescueRate { handovers, rescued, rescue_rate: f64::from(rescued) / f64::from(handovers.max(1)) })
}

/// A strategy's landers per trial, on average over the trials.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OutcomeRates {
    pub landed_per_trial: f64,
    pub crashed_per_trial: f64,
    /// Crashes (and flights out of bounds) while the disturbance was on.
    pub crashed_disturbed_per_trial: f64,
    pub disturbances_per_trial: f64,
    pub time_limit_per_trial: f64,
}

impl OutcomeRates {
    fn of(counts: &[OutcomeCounts]) -> Self {
        let n = counts.len().max(1) as f64;
        let mean = |f: fn(&OutcomeCounts) -> u32| counts.iter().map(|c| f64::from(f(c))).sum::<f64>() / n;
        Self {
            landed_per_trial: mean(|c| c.landed),
            crashed_per_trial: mean(|c| c.crashed),
            crashed_disturbed_per_trial: mean(|c| c.crashed_disturbed),
            disturbances_per_trial: mean(|c| c.disturbances),
            time_limit_per_trial: mean(|c| c.time_limit),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProfileBaselines {
    pub name: String,
    pub separability_auc: f64,
    /// The face's AUC in play, confounders included ([`FaceReader::in_play_auc`]).
    pub in_play_auc: f64,
    pub oracle: Estimate,
    pub always_human: Estimate,
    pub always_autopilot: Estimate,
    pub random: Estimate,
    pub hindsight: Estimate,
    pub face_ceiling: Estimate,
    /// How each strategy's landers ended, per trial (keys as above).
    pub outcomes: std::collections::BTreeMap<String, OutcomeRates>,
    /// Every trial's reward per strategy, in trial order (for paired comparisons).
    #[serde(skip)]
    pub per_trial: Vec<(Strategy, Vec<f64>)>,
}

/// Every strategy's reward per 1000-step trial for `profile` (the face reader of `face_ceiling`
/// trained first, on the tuning trials).
pub fn profile_baselines(
    profile: &SubjectProfile,
    autopilot: &A2cPolicy,
    settings: &TrialSettings,
    separability_auc: f64,
) -> Result<ProfileBaselines, SubjectError> {
    let reader = FaceReader::train(profile, autopilot, settings)?;
    let deciders = Deciders { autopilot, face_reader: Some(&reader) };
    let mut outcomes = std::collections::BTreeMap::new();
    let per_trial: Vec<(Strategy, Vec<f64>)> = Strategy::ALL
        .iter()
        .map(|&strategy| {
            let (rewards, counts): (Vec<f64>, Vec<OutcomeCounts>) = (0..settings.trials)
                .map(|i| run_trial_counted(profile, deciders, strategy, settings, i))
                .collect::<Result<Vec<_>, _>>()?
                .into_iter()
                .unzip();
            outcomes.insert(strategy.key().to_string(), OutcomeRates::of(&counts));
            Ok((strategy, rewards))
        })
        .collect::<Result<_, SubjectError>>()?;
    let of = |strategy| {
        per_trial.iter().find(|(s, _)| *s == strategy).map_or_else(|| over_trials(&[]), |(_, r)| over_trials(r))
    };
    Ok(ProfileBaselines {
        name: profile.name.clone(),
        separability_auc,
        in_play_auc: reader.in_play_auc(),
        oracle: of(Strategy::Oracle),
        always_human: of(Strategy::AlwaysHuman),
        always_autopilot: of(Strategy::AlwaysAutopilot),
        random: of(Strategy::Random),
        hindsight: of(Strategy::Hindsight),
        face_ceiling: of(Strategy::FaceCeiling),
        outcomes,
        per_trial,
    })
}

impl ProfileBaselines {
    pub fn trials(&self, strategy: Strategy) -> &[f64] {
        self.per_trial.iter().find(|(s, _)| *s == strategy).map_or(&[], |(_, r)| r.as_slice())
    }

    /// The better of the two fixed policies (0 of the normalised score).
    pub fn better_floor(&self) -> Strategy {
        if self.always_human.mean >= self.always_autopilot.mean {
            Strategy::AlwaysHuman
        } else {
            Strategy::AlwaysAutopilot
        }
    }

    /// The oracle's headroom over the better floor, trial by trial (a paired estimate: the
    /// trials' own luck cancels).
    pub fn oracle_headroom(&self) -> Estimate {
        let diffs: Vec<f64> =
            self.trials(Strategy::Oracle).iter().zip(self.trials(self.better_floor())).map(|(o, f)| o - f).collect();
        over_trials(&diffs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use blendlab_agents::autopilot::builtin_policy;

    #[test]
    fn a_trial_is_a_function_of_its_seed_and_the_strategies_differ() {
        let profiles = crate::subjects::builtin_profiles().expect("profiles");
        let autopilot = builtin_policy(tch::Device::Cpu).expect("autopilot");
        let settings = TrialSettings { trial_steps: 400, ..TrialSettings::default() };
        let deciders = Deciders { autopilot: &autopilot, face_reader: None };
        let run = |s| run_trial(&profiles[0], deciders, s, &settings, 3).expect("trial");
        assert_eq!(run(Strategy::AlwaysHuman).to_bits(), run(Strategy::AlwaysHuman).to_bits());
        assert_ne!(run(Strategy::AlwaysHuman), run(Strategy::AlwaysAutopilot));
    }

    /// Rollout never loses to its base policy on a deterministic trial: hindsight is at least
    /// the oracle on every trial, so on average too.
    #[test]
    fn hindsight_is_at_least_the_oracle_and_the_face_ceiling_reads_the_face() {
        let profiles = crate::subjects::builtin_profiles().expect("profiles");
        let autopilot = builtin_policy(tch::Device::Cpu).expect("autopilot");
        let settings = TrialSettings {
            trial_steps: 300,
            steps_per_s: 10.0,
            trials: 4,
            tuning_trials: 4,
            ..TrialSettings::default()
        };
        let b = profile_baselines(&profiles[0], &autopilot, &settings, 0.9).expect("baselines");
        for (h, o) in b.trials(Strategy::Hindsight).iter().zip(b.trials(Strategy::Oracle)) {
            assert!(h + 1e-6 >= *o, "hindsight {h} below the oracle {o}");
        }
        assert!(b.hindsight.mean >= b.oracle.mean, "{b:?}");
        let deciders = Deciders { autopilot: &autopilot, face_reader: None };
        let err = run_trial(&profiles[0], deciders, Strategy::FaceCeiling, &settings, 0).expect_err("no reader");
        assert!(matches!(err, SubjectError::NoFaceReader), "{err}");
    }

    #[test]
    fn the_in_play_auc_sees_a_face_that_shows_the_fog_and_not_one_that_shows_nothing() {
        let profiles = crate::subjects::builtin_profiles().expect("profiles");
        let autopilot = builtin_policy(tch::Device::Cpu).expect("autopilot");
        let settings = TrialSettings { steps_per_s: 10.0, tuning_trials: 4, ..TrialSettings::default() };
        let expressive = profiles.iter().find(|p| p.name == "expressive").expect("expressive");
        let shown = FaceReader::train(expressive, &autopilot, &settings).expect("reader").in_play_auc();
        let mut blank = expressive.clone();
        let face = &mut blank.face;
        for shift in
            [&mut face.lost_in_fog, &mut face.just_crashed, &mut face.just_landed, &mut face.watching_autopilot]
        {
            *shift = [0.0; 7];
        }
        let hidden = FaceReader::train(&blank, &autopilot, &settings).expect("reader").in_play_auc();
        assert!(shown > 0.85, "an expressive face in play: AUC {shown}");
        assert!((0.35..0.65).contains(&hidden), "a blank face in play: AUC {hidden}");
    }
}
