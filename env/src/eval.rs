//! Evaluating a fixed policy over seeded episodes, in the columns of the reference table
//! (`docs/lunar-lander.md` §2), so that results compare with Gymnasium by script.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::heuristic::heuristic;
use crate::lander::{Action, EnvError, LanderConfig, LunarLander, Outcome};
use blendlab_rng::Rng;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Policy {
    Heuristic,
    /// Uniform actions from a generator seeded by the episode's seed.
    Random,
    Noop,
}

impl std::str::FromStr for Policy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "heuristic" => Ok(Self::Heuristic),
            "random" => Ok(Self::Random),
            "noop" => Ok(Self::Noop),
            other => Err(format!("unknown policy `{other}` (heuristic, random or noop)")),
        }
    }
}

impl Policy {
    fn act(self, obs: &[f32; 8], continuous: bool, rng: &mut Rng) -> Action {
        match (self, continuous) {
            (Self::Heuristic, c) => heuristic(obs, c),
            (Self::Random, false) => Action::Discrete(rng.integers(0, 4)),
            (Self::Random, true) => Action::Continuous([rng.uniform(-1.0, 1.0) as f32, rng.uniform(-1.0, 1.0) as f32]),
            (Self::Noop, false) => Action::NOOP_DISCRETE,
            (Self::Noop, true) => Action::NOOP_CONTINUOUS,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Episode {
    pub seed: u64,
    pub return_: f64,
    pub length: u32,
    pub outcome: Outcome,
}

/// The JSON keys are a contract with scripts comparing against the reference.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalSummary {
    pub policy: Policy,
    pub continuous: bool,
    pub wind: bool,
    pub episodes: usize,
    pub first_seed: u64,
    pub return_mean: f64,
    pub return_std: f64,
    pub return_median: f64,
    pub return_min: f64,
    pub return_max: f64,
    pub frac_return_gt_200: f64,
    pub length_mean: f64,
    /// Fractions of episodes: `landed`, `crash`, `out_of_bounds`, `time_limit`.
    pub outcomes: BTreeMap<String, f64>,
}

/// Runs one episode with `seed`.
pub fn run_episode(policy: Policy, config: &LanderConfig, seed: u64) -> Result<Episode, EnvError> {
    let mut env = LunarLander::new(config.clone())?;
    let mut rng = Rng::derived(seed, 0xAC7);
    let (mut obs, _) = env.reset(Some(seed));
    let mut total = 0.0;
    loop {
        let step = env.step(policy.act(&obs, config.continuous, &mut rng))?;
        total += step.reward;
        obs = step.obs;
        if let Some(outcome) = step.info.outcome.filter(|_| step.terminated || step.truncated) {
            return Ok(Episode { seed, return_: total, length: step.info.episode_step, outcome });
        }
    }
}

/// Episodes with seeds `first_seed .. first_seed + episodes`; `on_episode` sees each as it ends.
pub fn evaluate(
    policy: Policy,
    config: &LanderConfig,
    episodes: usize,
    first_seed: u64,
    mut on_episode: impl FnMut(&Episode),
) -> Result<(EvalSummary, Vec<Episode>), EnvError> {
    let mut all = Vec::with_capacity(episodes);
    for i in 0..episodes as u64 {
        let episode = run_episode(policy, config, first_seed + i)?;
        on_episode(&episode);
        all.push(episode);
    }
    Ok((summarise(policy, config, first_seed, &all), all))
}

pub fn summarise(policy: Policy, config: &LanderConfig, first_seed: u64, episodes: &[Episode]) -> EvalSummary {
    let n = episodes.len().max(1) as f64;
    let mut returns: Vec<f64> = episodes.iter().map(|e| e.return_).collect();
    returns.sort_by(f64::total_cmp);
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    let median = match returns.len() {
        0 => f64::NAN,
        len if len % 2 == 1 => returns[len / 2],
        len => 0.5 * (returns[len / 2 - 1] + returns[len / 2]),
    };
    let frac = |o: Outcome| episodes.iter().filter(|e| e.outcome == o).count() as f64 / n;
    let outcomes = [
        ("landed", Outcome::Landed),
        ("crash", Outcome::Crash),
        ("out_of_bounds", Outcome::OutOfBounds),
        ("time_limit", Outcome::TimeLimit),
    ]
    .into_iter()
    .map(|(k, o)| (k.to_string(), frac(o)))
    .collect();
    EvalSummary {
        policy,
        continuous: config.continuous,
        wind: config.enable_wind,
        episodes: episodes.len(),
        first_seed,
        return_mean: mean,
        return_std: std,
        return_median: median,
        return_min: returns.first().copied().unwrap_or(f64::NAN),
        return_max: returns.last().copied().unwrap_or(f64::NAN),
        frac_return_gt_200: episodes.iter().filter(|e| e.return_ > 200.0).count() as f64 / n,
        length_mean: episodes.iter().map(|e| f64::from(e.length)).sum::<f64>() / n,
        outcomes,
    }
}
