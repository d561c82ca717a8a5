//! The states in which a human hands the lander to the autopilot. The evaluation's hand-over
//! set is fixed: the states at steps 20, 40 and 60 of heuristic and of random flights with seeds
//! 0..199, skipping flights already over by then. A case is stored as (pilot, seed, step) and
//! rebuilt by flying the prefix again, which the env's determinism makes exact.

use blendlab_env::heuristic::heuristic;
use blendlab_env::rng::Rng;
use blendlab_env::{Action, EnvError, LanderConfig, LunarLander};
use serde::{Deserialize, Serialize};

pub const HANDOVER_SEEDS: std::ops::Range<u64> = 0..200;
pub const HANDOVER_STEPS: [u32; 3] = [20, 40, 60];

/// Who flew the lander before the hand-over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrefixPilot {
    /// Gymnasium's heuristic lander.
    Heuristic,
    /// Uniformly random keys, from a generator seeded by the flight's seed.
    Random,
    /// No key pressed (a free fall).
    Idle,
}

impl PrefixPilot {
    pub fn name(self) -> &'static str {
        match self {
            Self::Heuristic => "heuristic",
            Self::Random => "random",
            Self::Idle => "idle",
        }
    }

    fn action(self, obs: &[f32; 8], keys: &mut Rng) -> Action {
        match self {
            Self::Heuristic => heuristic(obs, false),
            Self::Random => Action::Discrete(keys.integers(0, 4)),
            Self::Idle => Action::NOOP_DISCRETE,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct HandoverCase {
    pub pilot: PrefixPilot,
    pub seed: u64,
    pub step: u32,
}

/// A lander `steps` steps into a flight by `pilot` from `reset(seed)`, and the observation to act
/// on; `None` when the flight ended before. `config` must be a discrete lander.
pub fn fly_prefix(
    config: &LanderConfig,
    pilot: PrefixPilot,
    seed: u64,
    steps: u32,
) -> Result<Option<(LunarLander, [f32; 8])>, EnvError> {
    let mut lander = LunarLander::new(config.clone())?;
    let (mut obs, _) = lander.reset(Some(seed));
    let mut keys = Rng::derived(seed, 0x4E75);
    for _ in 0..steps {
        let step = lander.step(pilot.action(&obs, &mut keys))?;
        if step.terminated || step.truncated {
            return Ok(None);
        }
        obs = step.obs;
    }
    Ok(Some((lander, obs)))
}

/// The evaluation's hand-over set, in (pilot, seed, step) order.
pub fn handover_set(config: &LanderConfig) -> Result<Vec<HandoverCase>, EnvError> {
    let mut cases = Vec::new();
    for pilot in [PrefixPilot::Heuristic, PrefixPilot::Random] {
        for seed in HANDOVER_SEEDS {
            for step in HANDOVER_STEPS {
                if fly_prefix(config, pilot, seed, step)?.is_none() {
                    break;
                }
                cases.push(HandoverCase { pilot, seed, step });
            }
        }
    }
    Ok(cases)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_set_is_fixed_and_skips_flights_already_over() {
        let config = LanderConfig { max_episode_steps: u32::MAX, ..Default::default() };
        let set = handover_set(&config).expect("set");
        assert_eq!(set, handover_set(&config).expect("set"));
        let heuristic = set.iter().filter(|c| c.pilot == PrefixPilot::Heuristic).count();
        let random = set.len() - heuristic;
        // Heuristic flights last hundreds of steps; random ones often crash within 60.
        assert_eq!(heuristic, 600, "{set:?}");
        assert!(random > 300 && random < 600, "{random} random cases");
        for case in set.iter().filter(|c| c.pilot == PrefixPilot::Random).take(20) {
            assert!(fly_prefix(&config, case.pilot, case.seed, case.step).expect("fly").is_some());
        }
        let first_missing = set.iter().position(|c| c.pilot == PrefixPilot::Random && c.step == 20);
        assert!(first_missing.is_some());
    }
}
