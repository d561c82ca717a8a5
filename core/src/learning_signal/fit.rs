//! Fitting the lander potential in simulation: states as a study reaches them, each valued by
//! a seeing pilot's flight from it.
//!
//! - **States**: the decision instants of trials as a learner's first windows fly them (the
//!   study's fog and rate, a fair coin per window between the pilot and the autopilot), so that
//!   hovering landers, lost pilots' tumbles and fresh landers are all in the data, and the
//!   states of the pilot's flights from them.
//! - **Values**: from each decision instant, a copy of the game in clear weather flown by a fresh
//!   seeing pilot of the same profile to the end of the lander's flight; every state on the way
//!   gets its differential return-to-go, `sum (r - ρ)`. One Monte Carlo return per state: the
//!   regression averages their noise.
//! - **ρ**: each profile's pilot flying alone in clear continuous play, pooled.
//!
//! The network is fitted by mean squared error (Φ is an expectation) on all but the held-out
//! trials, and scored on those.

use blendlab_agents::a2c::A2cPolicy;
use blendlab_agents::determinism::with_torch_seed;
use blendlab_agents::nets::{Mlp, init_like_pytorch};
use blendlab_agents::optim::{Adam, AdamConfig};
use blendlab_agents::pilot::SyntheticPilot;
use blendlab_env::continuous::ContinuousPlay;
use blendlab_env::rng::Rng;
use blendlab_env::{LanderConfig, LunarLander};
use serde::Serialize;
use tch::nn::Module;
use tch::{Kind, Tensor, nn};

pub use super::potential::Continuation;
use super::potential::{
    DenseLayer, FittedFor, LANDER_OBS_DIM, LanderPotential, POTENTIAL_FORMAT_VERSION, PotentialProvenance,
};
use crate::subjects::SubjectProfile;
use crate::subjects::baselines::trial_seed;
use crate::subjects::error::SubjectError;
use crate::subjects::trial::BlendingTrial;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitSettings {
    pub continuation: Continuation,
    pub steps_per_s: f64,
    pub face_rate_hz: f64,
    /// Behaviour trials per profile, and the last of them held out for scoring.
    pub trials_per_profile: u32,
    pub held_out_trials_per_profile: u32,
    pub trial_steps: u32,
    pub decision_period_steps: u32,
    /// Every this many steps of a rollout is a sample (its decision instant always is).
    pub sample_every_steps: usize,
    /// A rollout that has not ended within this many steps is dropped (its return is unknown).
    pub rollout_cap_steps: usize,
    /// Steps each pilot flies alone for ρ.
    pub reward_rate_steps: u64,
    pub hidden: Vec<i64>,
    pub gradient_steps: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    /// Targets are divided by this for the fit (and outputs multiplied back).
    pub output_scale: f64,
    pub seed: u64,
}

impl Default for FitSettings {
    fn default() -> Self {
        Self {
            continuation: Continuation::Oracle,
            steps_per_s: 10.0,
            face_rate_hz: 3.0,
            trials_per_profile: 60,
            held_out_trials_per_profile: 10,
            trial_steps: 1000,
            decision_period_steps: 50,
            sample_every_steps: 5,
            rollout_cap_steps: 1500,
            reward_rate_steps: 200_000,
            hidden: vec![64, 64],
            gradient_steps: 6000,
            batch_size: 512,
            learning_rate: 1e-3,
            output_scale: 100.0,
            seed: 0x907E_0001,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error("{0}")]
    Subject(#[from] SubjectError),
    #[error("the lander: {0}")]
    Env(#[from] blendlab_env::EnvError),
    #[error("{0}")]
    Invalid(String),
}

/// One state with its differential return-to-go; `decision`: a decision instant.
#[derive(Debug, Clone, Copy)]
struct Sample {
    obs: [f32; LANDER_OBS_DIM],
    target: f64,
    decision: bool,
}

fn pilot_for(profile: &SubjectProfile, steps_per_s: f64, seed: u64) -> Result<SyntheticPilot, FitError> {
    SyntheticPilot::new(profile.pilot.clone(), steps_per_s, seed).map_err(|e| FitError::Invalid(e.to_string()))
}

/// ρ: the profile's pilot alone in clear continuous play, standard reward summed over `steps`.
fn reward_sum_alone(profile: &SubjectProfile, settings: &FitSettings, seed: u64) -> Result<f64, FitError> {
    let (mut play, _) = ContinuousPlay::new(LunarLander::new(LanderConfig::default())?, seed);
    let mut pilot = pilot_for(profile, settings.steps_per_s, seed)?;
    let mut total = 0.0;
    for _ in 0..settings.reward_rate_steps {
        let step = play.step(pilot.act(&play.obs(), true))?;
        total += step.step.reward;
        if step.step.terminated || step.step.truncated {
            pilot.new_episode();
        }
    }
    Ok(total)
}

/// A flight's `(obs, reward)` per step.
type Flight = Vec<([f32; LANDER_OBS_DIM], f64)>;

/// A seeing pilot's flight from `play` (already cleared of disturbances) to the lander's end:
/// `(obs, reward)` per step, or `None` when it outlasts the cap.
fn rollout(mut play: ContinuousPlay, mut pilot: SyntheticPilot, cap: usize) -> Result<Option<Flight>, FitError> {
    let mut steps = Vec::new();
    while steps.len() < cap {
        let obs = play.obs();
        let step = play.step(pilot.act(&obs, true))?;
        steps.push((obs, step.step.reward));
        if step.step.terminated || step.step.truncated {
            return Ok(Some(steps));
        }
    }
    Ok(None)
}

/// The oracle flying on from `trial` (a copy) to the end of the current lander's flight:
/// `(obs, reward)` per step, or `None` when it outlasts the cap. Decisions fall where the
/// trial's own would, every `period` game steps.
fn oracle_rollout(
    mut trial: BlendingTrial,
    autopilot: &A2cPolicy,
    period: u32,
    cap: usize,
) -> Result<Option<Flight>, FitError> {
    let mut steps = Vec::new();
    let mut autopilot_flies = trial.operator_lost();
    while steps.len() < cap {
        if trial.game_step().is_multiple_of(u64::from(period.max(1))) {
            autopilot_flies = trial.operator_lost();
        }
        let obs = trial.lander_obs();
        let step = trial.step(autopilot_flies, autopilot)?;
        steps.push((obs, step.reward));
        if step.outcome.is_some() {
            return Ok(Some(steps));
        }
    }
    Ok(None)
}

/// ρ of the oracle continuation: the oracle's standard reward per step over `trials` trials.
fn oracle_reward_sum(
    profile: &SubjectProfile,
    autopilot: &A2cPolicy,
    settings: &FitSettings,
    seed: u64,
) -> Result<f64, FitError> {
    let mut trial = BlendingTrial::new(profile, settings.steps_per_s, settings.face_rate_hz, seed)?;
    let mut total = 0.0;
    let period = u64::from(settings.decision_period_steps.max(1));
    let mut autopilot_flies = false;
    for step in 0..settings.reward_rate_steps {
        if step % period == 0 {
            autopilot_flies = trial.operator_lost();
        }
        total += trial.step(autopilot_flies, autopilot)?.reward;
    }
    Ok(total)
}

/// Every sample of one behaviour trial of `profile`.
fn trial_samples(
    profile: &SubjectProfile,
    autopilot: &A2cPolicy,
    settings: &FitSettings,
    rho: f64,
    seed: u64,
) -> Result<Vec<Sample>, FitError> {
    let mut trial = BlendingTrial::new(profile, settings.steps_per_s, settings.face_rate_hz, seed)?;
    let mut coin = Rng::derived(seed, 0xF17C);
    let mut samples = Vec::new();
    let windows = settings.trial_steps / settings.decision_period_steps.max(1);
    for w in 0..windows {
        let flight = match settings.continuation {
            Continuation::SeeingPilot => {
                let mut copy = trial.play().clone();
                copy.clear_disturbances();
                let pilot = pilot_for(profile, settings.steps_per_s, Rng::derived(seed, u64::from(w)).next_u64())?;
                rollout(copy, pilot, settings.rollout_cap_steps)?
            }
            Continuation::Oracle => {
                let copy = trial.fork().ok_or(SubjectError::NotForkable)?;
                oracle_rollout(copy, autopilot, settings.decision_period_steps, settings.rollout_cap_steps)?
            }
        };
        if let Some(flight) = flight {
            let mut to_go = 0.0;
            for (i, (obs, reward)) in flight.iter().enumerate().rev() {
                to_go += reward - rho;
                if i % settings.sample_every_steps.max(1) == 0 {
                    samples.push(Sample { obs: *obs, target: to_go, decision: i == 0 });
                }
            }
        }
        trial.window(settings.decision_period_steps, coin.bernoulli(0.5), autopilot)?;
    }
    Ok(samples)
}

/// Held-out states in tenths by predicted Φ: each tenth's mean prediction beside its mean
/// return. A fit whose returns are noisy has a low R² and still follows this diagonal.
fn calibration(potential: &LanderPotential, held_out: &[Sample]) -> Vec<[f64; 2]> {
    let mut pairs: Vec<[f64; 2]> = held_out.iter().map(|s| [potential.value(&s.obs), s.target]).collect();
    pairs.sort_by(|a, b| a[0].total_cmp(&b[0]));
    let tenth = pairs.len().div_ceil(10).max(1);
    pairs
        .chunks(tenth)
        .map(|c| {
            let n = c.len() as f64;
            [c.iter().map(|p| p[0]).sum::<f64>() / n, c.iter().map(|p| p[1]).sum::<f64>() / n]
        })
        .collect()
}

fn r_squared(predicted: &[f64], actual: &[f64]) -> f64 {
    let n = actual.len().max(1) as f64;
    let mean = actual.iter().sum::<f64>() / n;
    let total: f64 = actual.iter().map(|y| (y - mean).powi(2)).sum();
    let residual: f64 = predicted.iter().zip(actual).map(|(p, y)| (y - p).powi(2)).sum();
    1.0 - residual / total.max(f64::MIN_POSITIVE)
}

fn to_tensor(samples: &[Sample], scale: f64) -> (Tensor, Tensor) {
    let xs: Vec<f32> = samples.iter().flat_map(|s| s.obs).collect();
    let ys: Vec<f32> = samples.iter().map(|s| (s.target / scale) as f32).collect();
    (
        Tensor::from_slice(&xs).view([samples.len() as i64, LANDER_OBS_DIM as i64]),
        Tensor::from_slice(&ys).view([samples.len() as i64, 1]),
    )
}

/// The fitted network's layers as plain numbers.
fn export(net: &Mlp) -> Vec<DenseLayer> {
    net.layers()
        .iter()
        .map(|layer| {
            let w = layer.ws.to_kind(Kind::Double);
            let (outputs, inputs) = (w.size()[0], w.size()[1]);
            let flat = Vec::<f64>::try_from(w.flatten(0, -1)).unwrap_or_default();
            let weight =
                (0..outputs as usize).map(|o| flat[o * inputs as usize..(o + 1) * inputs as usize].to_vec()).collect();
            let bias = layer
                .bs
                .as_ref()
                .map(|b| Vec::<f64>::try_from(b.to_kind(Kind::Double)).unwrap_or_default())
                .unwrap_or_else(|| vec![0.0; outputs as usize]);
            DenseLayer { weight, bias }
        })
        .collect()
}

impl FitSettings {
    /// The settings of `blendlab subjects fit-potential` (a tenth of the trials held out), the
    /// continuation named as on its command line (`oracle` | `seeing-pilot`).
    pub fn for_command(
        continuation: &str,
        steps_per_s: f64,
        trials_per_profile: u32,
        gradient_steps: usize,
        seed: u64,
    ) -> Result<Self, FitError> {
        let continuation = match continuation {
            "oracle" => Continuation::Oracle,
            "seeing-pilot" => Continuation::SeeingPilot,
            other => return Err(FitError::Invalid(format!("--continuation {other}: oracle or seeing-pilot"))),
        };
        Ok(FitSettings {
            continuation,
            steps_per_s,
            trials_per_profile,
            held_out_trials_per_profile: (trials_per_profile / 10).max(1),
            gradient_steps,
            seed,
            ..FitSettings::default()
        })
    }

    /// The command line that fits with these settings on `profiles_file`, for the provenance.
    pub fn command(&self, profiles_file: &str) -> String {
        let continuation = match self.continuation {
            Continuation::Oracle => "oracle",
            Continuation::SeeingPilot => "seeing-pilot",
        };
        format!(
            "blendlab subjects fit-potential --profiles {profiles_file} --steps-per-s {} --trials {} --gradient-steps {} \
             --continuation {continuation} --seed {}",
            self.steps_per_s, self.trials_per_profile, self.gradient_steps, self.seed
        )
    }
}

/// Fits the potential on `profiles`' pilots (the tuning set: never a reported subject).
pub fn fit_potential(
    profiles: &[SubjectProfile],
    autopilot: &A2cPolicy,
    settings: &FitSettings,
    profiles_file: &str,
    command: &str,
) -> Result<LanderPotential, FitError> {
    if profiles.is_empty() || settings.held_out_trials_per_profile >= settings.trials_per_profile {
        return Err(FitError::Invalid("fitting needs profiles and more trials than are held out".into()));
    }
    let mut rate_total = 0.0;
    for (k, profile) in profiles.iter().enumerate() {
        let seed = Rng::derived(settings.seed, 0x0A7E + k as u64).next_u64();
        rate_total += match settings.continuation {
            Continuation::SeeingPilot => reward_sum_alone(profile, settings, seed)?,
            Continuation::Oracle => oracle_reward_sum(profile, autopilot, settings, seed)?,
        };
    }
    let rho = rate_total / (settings.reward_rate_steps as f64 * profiles.len() as f64);
    let (mut fit, mut held_out) = (Vec::new(), Vec::new());
    for (k, profile) in profiles.iter().enumerate() {
        let block = Rng::derived(settings.seed, k as u64).next_u64();
        for t in 0..settings.trials_per_profile {
            let samples = trial_samples(profile, autopilot, settings, rho, trial_seed(block, t))?;
            let held = t >= settings.trials_per_profile - settings.held_out_trials_per_profile;
            if held { &mut held_out } else { &mut fit }.extend(samples);
        }
    }
    let layers = train(&fit, settings);
    let mut potential = LanderPotential {
        format_version: POTENTIAL_FORMAT_VERSION,
        fitted_for: FittedFor {
            steps_per_s: settings.steps_per_s,
            disturbance: blendlab_env::DisturbanceKind::Fog,
            decision_period_steps: settings.decision_period_steps,
            continuation: settings.continuation,
        },
        output_scale: settings.output_scale,
        layers,
        provenance: PotentialProvenance {
            command: command.into(),
            profiles: profiles.iter().map(|p| p.name.clone()).collect(),
            profiles_file: profiles_file.into(),
            seed: settings.seed,
            reward_rate_per_step: rho,
            samples: fit.len(),
            held_out_samples: held_out.len(),
            held_out_r2: 0.0,
            held_out_r2_decision_states: 0.0,
            held_out_calibration: Vec::new(),
            settings: serde_json::to_value(settings).unwrap_or_default(),
        },
    };
    let score = |samples: Vec<&Sample>| {
        let predicted: Vec<f64> = samples.iter().map(|s| potential.value(&s.obs)).collect();
        let actual: Vec<f64> = samples.iter().map(|s| s.target).collect();
        r_squared(&predicted, &actual)
    };
    let all = score(held_out.iter().collect());
    let at_decisions = score(held_out.iter().filter(|s| s.decision).collect());
    potential.provenance.held_out_r2 = all;
    potential.provenance.held_out_r2_decision_states = at_decisions;
    potential.provenance.held_out_calibration = calibration(&potential, &held_out);
    Ok(potential)
}

/// Mean squared error by Adam on minibatches drawn with replacement from our generator; the
/// network initialised as PyTorch's `nn.Linear` from the same generator.
fn train(samples: &[Sample], settings: &FitSettings) -> Vec<DenseLayer> {
    with_torch_seed(settings.seed as i64, || {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let sizes: Vec<i64> =
            std::iter::once(LANDER_OBS_DIM as i64).chain(settings.hidden.iter().copied()).chain([1]).collect();
        let net = Mlp::new(&vs.root(), &sizes);
        let mut rng = Rng::derived(settings.seed, 0x1417);
        init_like_pytorch(&vs, &mut rng);
        let mut adam =
            Adam::new(vs.trainable_variables(), AdamConfig { lr: settings.learning_rate, ..Default::default() });
        let (xs, ys) = to_tensor(samples, settings.output_scale);
        let n = samples.len() as u64;
        for _ in 0..settings.gradient_steps {
            let index: Vec<i64> = (0..settings.batch_size).map(|_| rng.integers(0, n as i64)).collect();
            let index = Tensor::from_slice(&index);
            let loss =
                (net.forward(&xs.index_select(0, &index)) - ys.index_select(0, &index)).square().mean(Kind::Float);
            adam.backward_step(&loss);
        }
        export(&net)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> FitSettings {
        FitSettings {
            trials_per_profile: 3,
            held_out_trials_per_profile: 1,
            trial_steps: 300,
            reward_rate_steps: 2000,
            hidden: vec![8],
            gradient_steps: 40,
            batch_size: 64,
            ..FitSettings::default()
        }
    }

    #[test]
    fn a_fit_is_a_function_of_its_settings_and_scores_what_it_held_out() {
        let profiles = crate::subjects::load_profiles(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/profiles/tuning.json"
        )))
        .expect("tuning profiles");
        let autopilot = blendlab_agents::autopilot::builtin_policy(tch::Device::Cpu).expect("autopilot");
        let fit = |settings: &FitSettings| {
            fit_potential(&profiles[..1], &autopilot, settings, "tuning.json", "test").expect("fit")
        };
        let a = fit(&small());
        assert_eq!(a.fingerprint(), fit(&small()).fingerprint(), "same settings, same network");
        assert_ne!(a.fingerprint(), fit(&FitSettings { seed: 1, ..small() }).fingerprint());
        let p = &a.provenance;
        assert!(p.samples > 0 && p.held_out_samples > 0 && p.held_out_r2.is_finite(), "{p:?}");
        assert_eq!(p.held_out_calibration.len(), 10);
        assert!(p.reward_rate_per_step.is_finite());
        let text = serde_json::to_string(&a).expect("json");
        assert_eq!(LanderPotential::parse(&text, "fit").expect("a fit reads back"), a);
        let err = fit_potential(
            &profiles[..1],
            &autopilot,
            &FitSettings { held_out_trials_per_profile: 3, ..small() },
            "",
            "",
        )
        .expect_err("nothing left to fit on");
        assert!(err.to_string().contains("more trials than are held out"), "{err}");
    }
}
