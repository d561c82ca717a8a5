//! The hover autopilot: A2C trained on the env's hover reward from reset and in-flight states,
//! so that it can take over from a human anywhere; its fixed evaluation; the committed policy.

pub mod eval;
pub mod handover;
pub mod train_env;

use blendlab_env::{EnvError, LanderConfig};
use serde::{Deserialize, Serialize};
use tch::Device;

use crate::a2c::{A2c, A2cConfig, A2cError, A2cPolicy, ActionSpace, LearningRateSchedule, UpdateReport};
use train_env::{HoverTrainEnv, StartMix};

/// How the committed autopilot was trained; `blendlab autopilot train` starts from these.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AutopilotTrainConfig {
    pub seed: u64,
    pub total_env_steps: u64,
    pub num_envs: usize,
    /// Training episodes are truncated here (and bootstrapped); evaluation has no time limit.
    pub max_episode_steps: u32,
    pub start_mix: StartMix,
    pub a2c: A2cConfig,
}

impl Default for AutopilotTrainConfig {
    /// The committed autopilot's settings. Departures from SB3's A2C defaults, each measured
    /// (`examples/hover_tune.rs`): normalised advantages and `ent_coef` 0.01 (without them every
    /// run collapsed onto a deterministic policy within 0.3M steps), gamma 0.995, and a start mix
    /// weighted towards random-flight states, the hardest hand-overs.
    fn default() -> Self {
        Self {
            seed: 0,
            total_env_steps: 8_000_000,
            num_envs: 16,
            max_episode_steps: 1000,
            start_mix: StartMix { random_weight: 3.0, ..StartMix::default() },
            a2c: A2cConfig {
                obs_dim: 8,
                action_space: ActionSpace::Discrete { n: 4 },
                learning_rate: 7e-4,
                learning_rate_schedule: LearningRateSchedule::Linear,
                gamma: 0.995,
                ent_coef: 0.01,
                normalize_advantage: true,
                ..A2cConfig::default()
            },
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum AutopilotError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    A2c(#[from] A2cError),
    #[error("autopilot configuration: {0}")]
    Config(String),
}

/// Trains a fresh A2C on the hover task; `on_update` sees every update.
pub fn train(
    config: &AutopilotTrainConfig,
    threads: usize,
    device: Device,
    on_update: impl FnMut(&UpdateReport),
) -> Result<A2c, AutopilotError> {
    if config.a2c.obs_dim != 8 || config.a2c.action_space != (ActionSpace::Discrete { n: 4 }) {
        return Err(AutopilotError::Config(
            "the autopilot flies the discrete lander: 8 observations, 4 actions".into(),
        ));
    }
    let lander = LanderConfig { max_episode_steps: config.max_episode_steps, ..Default::default() };
    let mut env = HoverTrainEnv::new(&lander, config.start_mix.clone(), config.num_envs, config.seed, threads)?;
    let mut agent = A2c::new(A2cConfig { seed: config.seed, ..config.a2c.clone() }, device)?;
    agent.learn(&mut env, config.total_env_steps, on_update)?;
    Ok(agent)
}

/// The committed policy's sidecar: how it was made and what it measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub command: String,
    pub config: AutopilotTrainConfig,
    pub training_wall_s: f64,
    pub training_threads: usize,
    pub env_steps: u64,
    pub updates: u64,
    /// The evaluation right after training (`blendlab autopilot eval` figures).
    pub evaluation: serde_json::Value,
}

/// Reads a policy written by `blendlab autopilot train`.
pub fn load_policy(bytes: &[u8], device: Device) -> Result<A2cPolicy, A2cError> {
    A2cPolicy::from_snapshot(bytes, 8, ActionSpace::Discrete { n: 4 }, device)
}

/// The deterministic discrete actions of `policy` for rows of 8 observations.
pub fn discrete_actions(policy: &A2cPolicy, obs: &[f32]) -> Result<Vec<i64>, A2cError> {
    Ok(policy.act(obs)?.into_iter().map(|a| a as i64).collect())
}

/// The committed autopilot (`agents/autopilot/hover-a2c.blps`; provenance beside it).
pub const BUILTIN_POLICY: &[u8] = include_bytes!("../../autopilot/hover-a2c.blps");

/// The committed autopilot, ready to fly.
pub fn builtin_policy(device: Device) -> Result<A2cPolicy, A2cError> {
    load_policy(BUILTIN_POLICY, device)
}
