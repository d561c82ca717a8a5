//! A2C with SB3's semantics (`docs/agents.md`): n-step returns (GAE, lambda 1 by
//! default), one gradient step per rollout on policy loss + `vf_coef` value loss - `ent_coef`
//! entropy, RMSprop(alpha 0.99, eps 1e-5), global-norm clipping at 0.5, separate [64, 64] Tanh
//! networks with orthogonal init, truncated episodes bootstrapped from V(last observation).
//! Every random draw (weights, action samples) comes from the agent's own seeded generator.

mod host_policy;
pub mod policy;
pub mod rollout;
pub mod vec_env;

use blendlab_env::rng::Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn};

use crate::optim::{RmsProp, RmsPropConfig, clip_grad_norm};
use crate::snapshot::{
    SnapshotError, SnapshotHeader, check_dimensions, decode_snapshot, encode_snapshot, load_into, named_variables,
};
use policy::{ActorCritic, VALUE_PREFIXES};
use rollout::Rollout;
pub use vec_env::{ActionSpace, Actions, EnvStep, VecEnv};

pub const A2C_SNAPSHOT_KIND: &str = "a2c-policy";

/// libtorch's intra-op threads while A2C trains or flies: one. Its networks (two hidden layers
/// of 64, a few dozen rows) are below libtorch's parallel grain, so more threads compute
/// nothing in parallel and only spin in OpenMP's wait, on the cores the landers are stepped on
/// (measured: 16 landers on 2 threads ran at 0.84x of 1 with torch on 2, see `agents bench`).
/// The threads a caller gives go to the landers (`env::parallel`).
pub const TORCH_THREADS: i32 = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LearningRateSchedule {
    Constant,
    /// From `learning_rate` at the start to 0 at the end of `learn`'s budget (zoo's `lin_`).
    Linear,
}

/// A2C's settings; the defaults are SB3's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct A2cConfig {
    pub obs_dim: usize,
    pub action_space: ActionSpace,
    pub hidden: Vec<i64>,
    pub learning_rate: f64,
    pub learning_rate_schedule: LearningRateSchedule,
    /// Steps per env per update.
    pub n_steps: usize,
    pub gamma: f64,
    pub gae_lambda: f64,
    pub ent_coef: f64,
    pub vf_coef: f64,
    pub max_grad_norm: f64,
    pub rmsprop_alpha: f64,
    pub rmsprop_eps: f64,
    pub normalize_advantage: bool,
    /// Initial log standard deviation of a continuous head.
    pub log_std_init: f64,
    pub seed: u64,
}

impl Default for A2cConfig {
    fn default() -> Self {
        Self {
            obs_dim: 8,
            action_space: ActionSpace::Discrete { n: 4 },
            hidden: vec![64, 64],
            learning_rate: 7e-4,
            learning_rate_schedule: LearningRateSchedule::Constant,
            n_steps: 5,
            gamma: 0.99,
            gae_lambda: 1.0,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            rmsprop_alpha: 0.99,
            rmsprop_eps: 1e-5,
            normalize_advantage: false,
            log_std_init: 0.0,
            seed: 0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum A2cError {
    #[error("A2C configuration: {0}")]
    Config(String),
    #[error("the env has {env}, the agent was built for {agent}")]
    EnvMismatch { env: String, agent: String },
    #[error("env step: {0}")]
    Env(Box<dyn std::error::Error + Send + Sync>),
    #[error("observation batch of {got} values is not a multiple of {obs_dim}")]
    Observation { got: usize, obs_dim: usize },
    #[error(transparent)]
    Snapshot(#[from] SnapshotError),
}

/// What one update did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UpdateReport {
    pub env_steps: u64,
    pub updates: u64,
    pub learning_rate: f64,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Undiscounted returns of the episodes that ended during this rollout.
    pub finished_episode_returns: Vec<f64>,
    pub finished_episode_lengths: Vec<u64>,
}

#[derive(Debug)]
pub struct A2c {
    config: A2cConfig,
    device: Device,
    vs: nn::VarStore,
    net: ActorCritic,
    opt: RmsProp,
    rng: Rng,
    env_steps: u64,
    updates: u64,
    running_returns: Vec<f64>,
    running_lengths: Vec<u64>,
}

impl A2c {
    pub fn new(config: A2cConfig, device: Device) -> Result<Self, A2cError> {
        crate::numerics::ensure().map_err(SnapshotError::from)?;
        let bad = |m: &str| Err(A2cError::Config(m.into()));
        if config.obs_dim == 0 || config.action_space.head_size() == 0 || config.n_steps == 0 {
            return bad("obs_dim, the action space and n_steps must be at least 1");
        }
        if !(0.0..=1.0).contains(&config.gamma) || !(0.0..=1.0).contains(&config.gae_lambda) {
            return bad("gamma and gae_lambda must lie in [0, 1]");
        }
        if !(config.learning_rate > 0.0 && config.max_grad_norm > 0.0 && config.rmsprop_eps > 0.0) {
            return bad("learning_rate, max_grad_norm and rmsprop_eps must be positive");
        }
        let vs = nn::VarStore::new(device);
        let net = ActorCritic::new(
            &vs.root(),
            config.obs_dim as i64,
            &config.hidden,
            config.action_space,
            config.log_std_init,
        );
        let mut rng = Rng::derived(config.seed, 0xA2C);
        net.init(&mut rng);
        let opt = RmsProp::new(
            named_variables(&vs, |_| true).into_iter().map(|(_, t)| t).collect(),
            RmsPropConfig { lr: config.learning_rate, alpha: config.rmsprop_alpha, eps: config.rmsprop_eps },
        );
        Ok(Self {
            config,
            device,
            vs,
            net,
            opt,
            rng,
            env_steps: 0,
            updates: 0,
            running_returns: Vec::new(),
            running_lengths: Vec::new(),
        })
    }

    pub fn config(&self) -> &A2cConfig {
        &self.config
    }

    pub fn env_steps(&self) -> u64 {
        self.env_steps
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    fn obs_tensor(&self, obs: &[f32]) -> Result<Tensor, A2cError> {
        obs_batch(obs, self.config.obs_dim, self.device)
    }

    /// The deterministic (most likely) action for each observation row: `width` values per row.
    pub fn act_deterministic(&self, obs: &[f32]) -> Result<Vec<f32>, A2cError> {
        let obs = self.obs_tensor(obs)?;
        Ok(to_vec(&tch::no_grad(|| self.net.dist(&obs).mode())))
    }

    /// Value estimates for each observation row.
    pub fn values(&self, obs: &[f32]) -> Result<Vec<f32>, A2cError> {
        let obs = self.obs_tensor(obs)?;
        Ok(to_vec(&tch::no_grad(|| self.net.value(&obs))))
    }

    /// Trains until `total_env_steps` more env steps have been taken; `on_update` sees every
    /// update's report.
    pub fn learn<E: VecEnv>(
        &mut self,
        env: &mut E,
        total_env_steps: u64,
        mut on_update: impl FnMut(&UpdateReport),
    ) -> Result<(), A2cError> {
        let start = self.env_steps;
        let mut last_dones = vec![false; env.num_envs()];
        while self.env_steps - start < total_env_steps {
            let progress_remaining = 1.0 - (self.env_steps - start) as f64 / total_env_steps as f64;
            let report = self.update(env, progress_remaining, &mut last_dones)?;
            on_update(&report);
        }
        Ok(())
    }

    /// Collects one rollout of `n_steps` per env and takes one gradient step on it.
    /// `episode_starts` carries SB3's `_last_episode_starts` between calls.
    pub fn update<E: VecEnv>(
        &mut self,
        env: &mut E,
        progress_remaining: f64,
        episode_starts: &mut Vec<bool>,
    ) -> Result<UpdateReport, A2cError> {
        let n_envs = env.num_envs();
        let space = self.config.action_space;
        if env.obs_dim() != self.config.obs_dim || env.action_space() != space {
            return Err(A2cError::EnvMismatch {
                env: format!("{} observations and {:?}", env.obs_dim(), env.action_space()),
                agent: format!("{} observations and {space:?}", self.config.obs_dim),
            });
        }
        if episode_starts.len() != n_envs {
            *episode_starts = vec![true; n_envs];
        }
        if self.running_returns.len() != n_envs {
            self.running_returns = vec![0.0; n_envs];
            self.running_lengths = vec![0; n_envs];
        }
        let gamma = self.config.gamma as f32;
        let mut rollout = Rollout::new(n_envs);
        let mut finished_returns = Vec::new();
        let mut finished_lengths = Vec::new();
        let mut obs = env.observations();
        for _ in 0..self.config.n_steps {
            let obs_t = self.obs_tensor(&obs)?;
            let (actions, values, log_probs) = tch::no_grad(|| {
                let dist = self.net.dist(&obs_t);
                let actions = dist.sample(&mut self.rng);
                let log_probs = dist.log_prob(&actions);
                (actions, self.net.value(&obs_t), log_probs)
            });
            let actions = to_vec(&actions);
            let steps = match space {
                ActionSpace::Discrete { .. } => {
                    let indices: Vec<i64> = actions.iter().map(|&a| a as i64).collect();
                    env.step(Actions::Discrete(&indices))
                }
                ActionSpace::Continuous { .. } => {
                    let clipped: Vec<f32> = actions.iter().map(|a| a.clamp(-1.0, 1.0)).collect();
                    env.step(Actions::Continuous(&clipped))
                }
            }
            .map_err(|e| A2cError::Env(Box::new(e)))?;
            self.env_steps += n_envs as u64;
            let mut rewards: Vec<f32> = steps.iter().map(|s| s.reward).collect();
            // A time limit is not a terminal state: bootstrap from the episode's last observation.
            let truncated: Vec<(usize, &Vec<f32>)> = steps
                .iter()
                .enumerate()
                .filter(|(_, s)| s.truncated && !s.terminated)
                .filter_map(|(i, s)| s.final_obs.as_ref().map(|o| (i, o)))
                .collect();
            if !truncated.is_empty() {
                let flat: Vec<f32> = truncated.iter().flat_map(|(_, o)| o.iter().copied()).collect();
                let final_obs = self.obs_tensor(&flat)?;
                let values = to_vec(&tch::no_grad(|| self.net.value(&final_obs)));
                for ((i, _), v) in truncated.iter().zip(values) {
                    rewards[*i] += gamma * v;
                }
            }
            for (i, s) in steps.iter().enumerate() {
                self.running_returns[i] += f64::from(s.reward);
                self.running_lengths[i] += 1;
                if s.terminated || s.truncated {
                    finished_returns.push(std::mem::take(&mut self.running_returns[i]));
                    finished_lengths.push(std::mem::take(&mut self.running_lengths[i]));
                }
            }
            rollout.obs.extend_from_slice(&obs);
            rollout.actions.extend_from_slice(&actions);
            rollout.rewards.extend_from_slice(&rewards);
            rollout.episode_starts.extend_from_slice(episode_starts);
            rollout.values.extend(to_vec(&values));
            rollout.log_probs.extend(to_vec(&log_probs));
            *episode_starts = steps.iter().map(|s| s.terminated || s.truncated).collect();
            obs = env.observations();
        }
        let last_obs = self.obs_tensor(&obs)?;
        let last_values = to_vec(&tch::no_grad(|| self.net.value(&last_obs)));
        let (advantages, returns) =
            rollout.returns_and_advantages(&last_values, episode_starts, gamma, self.config.gae_lambda as f32);
        let learning_rate = match self.config.learning_rate_schedule {
            LearningRateSchedule::Constant => self.config.learning_rate,
            LearningRateSchedule::Linear => self.config.learning_rate * progress_remaining,
        };
        let mut report = self.train(&rollout, &advantages, &returns, learning_rate)?;
        report.finished_episode_returns = finished_returns;
        report.finished_episode_lengths = finished_lengths;
        Ok(report)
    }

    fn train(
        &mut self,
        rollout: &Rollout,
        advantages: &[f32],
        returns: &[f32],
        learning_rate: f64,
    ) -> Result<UpdateReport, A2cError> {
        let rows = rollout.rewards.len() as i64;
        let width = self.config.action_space.width() as i64;
        let obs = self.obs_tensor(&rollout.obs)?;
        let actions = Tensor::from_slice(&rollout.actions).view([rows, width]).to_device(self.device);
        let mut advantages = Tensor::from_slice(advantages).to_device(self.device);
        if self.config.normalize_advantage && rows > 1 {
            advantages = (&advantages - advantages.mean(Kind::Float)) / (advantages.std(true) + 1e-8);
        }
        let returns = Tensor::from_slice(returns).to_device(self.device);
        let dist = self.net.dist(&obs);
        let log_prob = dist.log_prob(&actions);
        let entropy = dist.entropy();
        let values = self.net.value(&obs);
        let policy_loss = -(&advantages * &log_prob).mean(Kind::Float);
        let value_loss = returns.mse_loss(&values, tch::Reduction::Mean);
        let entropy_loss = -entropy.mean(Kind::Float);
        let loss = &policy_loss + &entropy_loss * self.config.ent_coef + &value_loss * self.config.vf_coef;
        self.opt.config.lr = learning_rate;
        self.opt.zero_grad();
        loss.backward();
        let grad_norm = clip_grad_norm(self.opt.params(), self.config.max_grad_norm);
        self.opt.step();
        self.updates += 1;
        Ok(UpdateReport {
            env_steps: self.env_steps,
            updates: self.updates,
            learning_rate,
            policy_loss: policy_loss.double_value(&[]),
            value_loss: value_loss.double_value(&[]),
            entropy: -entropy_loss.double_value(&[]),
            grad_norm,
            finished_episode_returns: Vec::new(),
            finished_episode_lengths: Vec::new(),
        })
    }

    /// The policy network (no value function) as a snapshot for deployment.
    pub fn policy_snapshot(&self) -> Vec<u8> {
        let c = &self.config;
        let mut header =
            SnapshotHeader::new(A2C_SNAPSHOT_KIND, c.obs_dim, c.action_space.head_size(), &c.hidden, self.updates);
        header.action_space = Some(c.action_space.name().into());
        encode_snapshot(header, &named_variables(&self.vs, is_policy_variable))
    }
}

fn is_policy_variable(name: &str) -> bool {
    !VALUE_PREFIXES.iter().any(|p| name.starts_with(p))
}

/// A batch of whole observation rows, at least one.
fn check_obs(obs: &[f32], obs_dim: usize) -> Result<(), A2cError> {
    if obs.is_empty() || !obs.len().is_multiple_of(obs_dim) {
        return Err(A2cError::Observation { got: obs.len(), obs_dim });
    }
    Ok(())
}

fn obs_batch(obs: &[f32], obs_dim: usize, device: Device) -> Result<Tensor, A2cError> {
    check_obs(obs, obs_dim)?;
    Ok(Tensor::from_slice(obs).view([(obs.len() / obs_dim) as i64, obs_dim as i64]).to_device(device))
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1)).unwrap_or_default()
}

/// A deployed A2C policy (from a snapshot): deterministic actions for batches of observations.
#[derive(Debug)]
pub struct A2cPolicy {
    header: SnapshotHeader,
    space: ActionSpace,
    _vs: nn::VarStore,
    net: ActorCritic,
    device: Device,
    /// A discrete policy on CPU flies through its host forward (see `host_policy`).
    host: Option<host_policy::HostPolicy>,
}

impl A2cPolicy {
    pub fn from_snapshot(bytes: &[u8], obs_dim: usize, space: ActionSpace, device: Device) -> Result<Self, A2cError> {
        let (header, tensors) = decode_snapshot(bytes, A2C_SNAPSHOT_KIND)?;
        check_dimensions(&header, obs_dim, space.head_size())?;
        if header.action_space.as_deref() != Some(space.name()) {
            return Err(SnapshotError::Malformed(format!(
                "a {:?} policy, a {} one was expected",
                header.action_space,
                space.name()
            ))
            .into());
        }
        let vs = nn::VarStore::new(device);
        let net = ActorCritic::new(&vs.root(), obs_dim as i64, &header.hidden, space, 0.0);
        load_into(&named_variables(&vs, is_policy_variable), &tensors)?;
        let host =
            (device == Device::Cpu && matches!(space, ActionSpace::Discrete { .. })).then(|| net.host_policy(obs_dim));
        Ok(Self { header, space, _vs: vs, net, device, host })
    }

    pub fn header(&self) -> &SnapshotHeader {
        &self.header
    }

    pub fn action_space(&self) -> ActionSpace {
        self.space
    }

    /// The most likely action for each observation row (`width` values per row).
    pub fn act(&self, obs: &[f32]) -> Result<Vec<f32>, A2cError> {
        match &self.host {
            Some(host) => check_obs(obs, self.header.obs_dim).map(|()| host.act(obs)),
            None => self.act_libtorch(obs),
        }
    }

    /// The most likely actions through libtorch (a continuous policy, a GPU's; the reference the
    /// host forward is checked against).
    fn act_libtorch(&self, obs: &[f32]) -> Result<Vec<f32>, A2cError> {
        let obs = obs_batch(obs, self.header.obs_dim, self.device)?;
        Ok(to_vec(&tch::no_grad(|| self.net.dist(&obs).mode())))
    }
}

#[cfg(test)]
mod tests;
