//! The autopilot's training env: discrete landers rewarded by the hover channel, each episode
//! starting either from `reset` or from a state some other pilot flew into, so that the policy
//! learns to take over anywhere. Training seeds live far from the evaluation's (0..199).

use blendlab_env::rng::Rng;
use blendlab_env::{Action, EnvError, LanderConfig, LunarLander};
use serde::{Deserialize, Serialize};

use super::handover::{PrefixPilot, fly_prefix};
use crate::a2c::{ActionSpace, Actions, EnvStep, VecEnv};

/// First lander seed used for training; evaluation uses seeds below it.
pub const TRAINING_SEED_BASE: u64 = 1 << 40;

/// Where training episodes start; the weights need not sum to 1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StartMix {
    pub reset_weight: f64,
    pub heuristic_weight: f64,
    pub random_weight: f64,
    pub idle_weight: f64,
    /// Prefix lengths are uniform in 1..=max_prefix_steps.
    pub max_prefix_steps: u32,
}

impl Default for StartMix {
    fn default() -> Self {
        Self { reset_weight: 1.0, heuristic_weight: 1.0, random_weight: 1.0, idle_weight: 0.5, max_prefix_steps: 90 }
    }
}

#[derive(Debug)]
struct Slot {
    starts: Rng,
    lander: LunarLander,
    obs: [f32; 8],
}

#[derive(Debug)]
pub struct HoverTrainEnv {
    config: LanderConfig,
    mix: StartMix,
    slots: Vec<Slot>,
    threads: usize,
}

impl HoverTrainEnv {
    /// `num_envs` landers (discrete; the time limit of `config` truncates training episodes).
    pub fn new(
        config: &LanderConfig,
        mix: StartMix,
        num_envs: usize,
        seed: u64,
        threads: usize,
    ) -> Result<Self, EnvError> {
        let config = LanderConfig { continuous: false, ..config.clone() };
        let mut slots = Vec::with_capacity(num_envs);
        for i in 0..num_envs as u64 {
            let mut starts = Rng::derived(seed, 0x5EED_0000 + i);
            let (lander, obs) = start(&config, &mix, &mut starts)?;
            slots.push(Slot { starts, lander, obs });
        }
        Ok(Self { config, mix, slots, threads })
    }
}

/// A new episode's lander and first observation, drawn from the start mix.
fn start(config: &LanderConfig, mix: &StartMix, starts: &mut Rng) -> Result<(LunarLander, [f32; 8]), EnvError> {
    loop {
        let seed = TRAINING_SEED_BASE + (starts.next_u64() >> 24);
        let weights = [mix.reset_weight, mix.heuristic_weight, mix.random_weight, mix.idle_weight];
        let total: f64 = weights.iter().sum();
        let mut pick = starts.uniform(0.0, total.max(f64::MIN_POSITIVE));
        let kind = weights.iter().position(|w| {
            pick -= w;
            pick < 0.0
        });
        let pilot = match kind {
            Some(1) => PrefixPilot::Heuristic,
            Some(2) => PrefixPilot::Random,
            Some(3) => PrefixPilot::Idle,
            _ => {
                let mut lander = LunarLander::new(config.clone())?;
                let (obs, _) = lander.reset(Some(seed));
                return Ok((lander, obs));
            }
        };
        let steps = starts.integers(1, i64::from(mix.max_prefix_steps.max(1)) + 1) as u32;
        if let Some(found) = fly_prefix(config, pilot, seed, steps)? {
            return Ok(found);
        }
    }
}

impl VecEnv for HoverTrainEnv {
    type Error = EnvError;

    fn num_envs(&self) -> usize {
        self.slots.len()
    }

    fn obs_dim(&self) -> usize {
        8
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: 4 }
    }

    fn observations(&self) -> Vec<f32> {
        self.slots.iter().flat_map(|s| s.obs).collect()
    }

    fn step(&mut self, actions: Actions<'_>) -> Result<Vec<EnvStep>, EnvError> {
        let Actions::Discrete(actions) = actions else {
            return Err(EnvError::WrongActionKind { given: "continuous", expected: "discrete" });
        };
        let (config, mix) = (&self.config, &self.mix);
        let grain = blendlab_env::parallel::LANDER_STEP_GRAIN;
        blendlab_env::parallel::map_mut_grain(&mut self.slots, self.threads, grain, |i, slot| {
            let step = slot.lander.step(Action::Discrete(actions[i]))?;
            let done = step.terminated || step.truncated;
            if done {
                (slot.lander, slot.obs) = start(config, mix, &mut slot.starts)?;
            } else {
                slot.obs = step.obs;
            }
            Ok(EnvStep {
                reward: step.info.hover_reward as f32,
                terminated: step.terminated,
                truncated: step.truncated,
                final_obs: done.then(|| step.obs.to_vec()),
            })
        })
        .into_iter()
        .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(threads: usize) -> Vec<(u32, bool, bool, Option<Vec<f32>>)> {
        let config = LanderConfig { max_episode_steps: 30, ..Default::default() };
        // Two threads' grain of landers, so that two threads do split them.
        let landers = 2 * blendlab_env::parallel::LANDER_STEP_GRAIN;
        let mut env = HoverTrainEnv::new(&config, StartMix::default(), landers, 9, threads).expect("env");
        let mut out = Vec::new();
        for t in 0..100_i64 {
            let actions: Vec<i64> = (0..landers as i64).map(|k| [t % 4, 2, 0][(k % 3) as usize]).collect();
            for s in env.step(Actions::Discrete(&actions)).expect("step") {
                out.push((s.reward.to_bits(), s.terminated, s.truncated, s.final_obs));
            }
        }
        out
    }

    #[test]
    fn episodes_restart_from_the_mix_the_same_way_whatever_the_threads() {
        let one = rollout(1);
        assert_eq!(one, rollout(2));
        let ended: Vec<_> = one.iter().filter(|s| s.1 || s.2).collect();
        assert!(ended.iter().any(|s| s.2), "the 30-step limit truncates");
        assert!(
            ended.iter().all(|s| s.3.as_ref().is_some_and(|o| o.len() == 8)),
            "an ended episode keeps its last obs"
        );
    }

    #[test]
    fn a_continuous_action_is_refused() {
        let mut env = HoverTrainEnv::new(&LanderConfig::default(), StartMix::default(), 1, 0, 1).expect("env");
        assert!(env.step(Actions::Continuous(&[0.0, 0.0])).is_err());
    }
}
