//! The learner's state and what every gradient step shares: settings, networks, optimisers,
//! replay and generator, with the temperature step, REDQ's target subset and the Polyak step.
//! `sac` builds, acts and steps through autograd; `fused` steps on hand-written gradients; both
//! reach the state here, and neither reaches the other's arithmetic.

use blendlab_env::rng::Rng;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::nets::Mlp;
use crate::optim::Adam;
use crate::replay::{ReplayBuffer, ReplayError};

/// What the actor's output means.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionSpace {
    /// SB3's squashed Gaussian on [-1, 1]^act_dim.
    #[default]
    Continuous,
    /// One choice between -1 and +1 (SAC for discrete actions, Christodoulou 2019): a Bernoulli
    /// whose logit is the actor's mean head, and critics read at both actions, so that the
    /// target's value, the actor's loss and the entropy are exact sums over the two actions
    /// instead of one-sample estimates.
    Binary,
}

/// The binary policy's default entropy target, in nats: half of the most a coin can have
/// (ln 2), so that the temperature keeps it exploring without holding it at a fair coin.
pub const BINARY_TARGET_ENTROPY: f64 = 0.5 * std::f64::consts::LN_2;

/// SAC's settings; the defaults are SB3's (with its 1e6 buffer cut to what a study holds).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SacConfig {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: Vec<i64>,
    pub learning_rate: f64,
    pub batch_size: usize,
    pub tau: f64,
    pub gamma: f64,
    pub learning_starts_steps: u64,
    /// Gradient steps per environment step (the update-to-data ratio).
    pub gradient_steps_per_env_step: usize,
    /// `None`: -act_dim.
    pub target_entropy: Option<f64>,
    pub initial_alpha: f64,
    /// A fixed temperature instead of the automatic one (SB3's `ent_coef=<float>`).
    pub fixed_alpha: Option<f64>,
    /// Critics in the ensemble: 2 is SB3's twin critics, REDQ uses 10.
    pub critics: usize,
    /// The target takes the minimum over this many critics, drawn at random each step when fewer
    /// than `critics` (REDQ: 2 of 10). With more than two critics the actor maximises their mean.
    pub target_critics: usize,
    pub buffer_capacity: usize,
    pub seed: u64,
    pub action_space: ActionSpace,
    /// Values after the actor's `obs_dim` in every stored observation that only the critics
    /// read (an asymmetric actor-critic: the critics learn from state known while training,
    /// the policy acts from its own observation alone). 0: the critics see what the actor sees.
    pub privileged_dim: usize,
    /// Each critic fits its own bootstrap resample of the replay: every transition counts a
    /// Poisson(1) number of times, drawn from its contents and the critic's index (the online
    /// bootstrap of Oza and Russell 2001, as in Osband et al. 2016's bootstrapped DQN), so that
    /// the critics' spread measures how well the data pins a value down, not only how they were
    /// initialised.
    pub bootstrap_critics: bool,
    /// Binary: the actor weighs the first action (+1) by the critics' mean value less this many
    /// standard deviations over the critics of its advantage over the second (-1), which keeps
    /// its mean: the agent leaves the second action, the safe one, only where the data says the
    /// first is better (safe policy improvement over a baseline, Thomas et al. 2015; Laroche et
    /// al. 2019). 0: SAC's own rule.
    pub deviation_pessimism: f64,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            obs_dim: 7,
            act_dim: 1,
            hidden: vec![256, 256],
            learning_rate: 3e-4,
            batch_size: 256,
            tau: 0.005,
            gamma: 0.99,
            learning_starts_steps: 100,
            gradient_steps_per_env_step: 1,
            target_entropy: None,
            initial_alpha: 1.0,
            fixed_alpha: None,
            critics: 2,
            target_critics: 2,
            buffer_capacity: 100_000,
            seed: 0,
            action_space: ActionSpace::Continuous,
            privileged_dim: 0,
            bootstrap_critics: false,
            deviation_pessimism: 0.0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SacError {
    #[error("SAC configuration: {0}")]
    Config(String),
    #[error("observation has {got} values, the agent takes {want}")]
    Observation { got: usize, want: usize },
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Numerics(#[from] crate::numerics::NumericsError),
}

/// The losses of one gradient step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SacLosses {
    pub critic: f64,
    pub actor: f64,
    pub alpha: f64,
    pub alpha_value: f64,
}

pub(super) const LOG_STD_MIN: f64 = -20.0;
pub(super) const LOG_STD_MAX: f64 = 2.0;

#[derive(Debug)]
pub(crate) struct Actor {
    pub(super) body: Mlp,
    pub(super) mean: nn::Linear,
    pub(super) log_std: nn::Linear,
}

impl Actor {
    pub(crate) fn new(path: &nn::Path, obs_dim: i64, hidden: &[i64], act_dim: i64) -> Self {
        let mut sizes = vec![obs_dim];
        sizes.extend_from_slice(hidden);
        let last = *sizes.last().unwrap_or(&obs_dim);
        // The body's last layer is hidden: ReLU after it, then the two heads.
        let body = Mlp::new(&(path / "body"), &sizes);
        Self {
            body,
            mean: nn::linear(path / "mean", last, act_dim, Default::default()),
            log_std: nn::linear(path / "log_std", last, act_dim, Default::default()),
        }
    }

    pub(super) fn heads(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let h = self.body.forward(obs).relu();
        (self.mean.forward(&h), self.log_std.forward(&h).clamp(LOG_STD_MIN, LOG_STD_MAX))
    }

    /// A reparameterised squashed sample and its log-probability (`noise` is N(0, 1)).
    pub(crate) fn sample(&self, obs: &Tensor, noise: &Tensor) -> (Tensor, Tensor) {
        let (mean, log_std) = self.heads(obs);
        let std = log_std.exp();
        let u = &mean + &std * noise;
        let action = u.tanh();
        let gaussian = (noise.square() * -0.5 - &log_std - 0.5 * (2.0 * std::f64::consts::PI).ln()).sum_dim_intlist(
            1,
            true,
            Kind::Float,
        );
        // log(1 - tanh(u)^2) in its stable form 2 (log 2 - u - softplus(-2u)).
        let squash = ((-&u * 2.0).softplus() + &u - std::f64::consts::LN_2).sum_dim_intlist(1, true, Kind::Float) * 2.0;
        (action, gaussian + squash)
    }

    pub(crate) fn deterministic(&self, obs: &Tensor) -> Tensor {
        self.heads(obs).0.tanh()
    }

    /// The binary policy's log-probabilities of +1 and of -1, each `[B, 1]`.
    pub(crate) fn binary_log_probs(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let logit = self.heads(obs).0;
        (logit.log_sigmoid(), (-logit).log_sigmoid())
    }

    /// The binary policy's more likely action, +1 or -1.
    pub(crate) fn binary_mode(&self, obs: &Tensor) -> Tensor {
        self.heads(obs).0.gt(0.0).to_kind(Kind::Float) * 2.0 - 1.0
    }

    /// The binary policy's probability of +1, one value per row.
    pub(crate) fn binary_probability(&self, obs: &Tensor) -> Vec<f64> {
        let p = self.heads(obs).0.sigmoid().to_kind(Kind::Double).flatten(0, -1).to_device(Device::Cpu);
        Vec::<f64>::try_from(p).unwrap_or_default()
    }

    /// A binary training action for one observation, its coin from `rng`.
    pub(crate) fn binary_sample(&self, obs: &Tensor, rng: &mut Rng) -> Vec<f32> {
        let p = tch::no_grad(|| self.binary_probability(obs));
        vec![binary_draw(p.first().copied().unwrap_or(0.5), rng)]
    }

    /// The evaluation action in `space`: tanh of the mean, or the more likely binary action.
    pub(crate) fn decide(&self, obs: &Tensor, space: ActionSpace) -> Tensor {
        tch::no_grad(|| match space {
            ActionSpace::Continuous => self.deterministic(obs),
            ActionSpace::Binary => self.binary_mode(obs),
        })
    }
}

/// The binary choice a stored action stands for: a station acts on the sign (a warm-up draw
/// from [-1, 1], a continuous policy's sample), so +1 above zero and -1 otherwise.
pub(super) fn binary_decision(action: &[f32]) -> [f32; 1] {
    [if action.first().copied().unwrap_or(0.0) > 0.0 { 1.0 } else { -1.0 }]
}

/// +1 with probability `p`, else -1.
pub(super) fn binary_draw(p: f64, rng: &mut Rng) -> f32 {
    if rng.unit() < p { 1.0 } else { -1.0 }
}

/// N critics as one network: layer weights `[N, in, out]`, so that every layer of every critic
/// is a single batched matrix product (N = 2 is SB3's twin critics; REDQ uses 10).
#[derive(Debug)]
pub(super) struct CriticEnsemble {
    pub(super) weights: Vec<Tensor>,
    pub(super) biases: Vec<Tensor>,
}

impl CriticEnsemble {
    pub(super) fn new(path: &nn::Path, n: i64, obs_dim: i64, act_dim: i64, hidden: &[i64]) -> Self {
        let mut sizes = vec![obs_dim + act_dim];
        sizes.extend_from_slice(hidden);
        sizes.push(1);
        let (mut weights, mut biases) = (Vec::new(), Vec::new());
        for (i, io) in sizes.windows(2).enumerate() {
            // `init_like_pytorch` reads fan-in from dimension 1 of the weight: `in` here too.
            let layer = path / format!("l{i}");
            weights.push(layer.zeros("weight", &[n, io[0], io[1]]));
            biases.push(layer.zeros("bias", &[n, 1, io[1]]));
        }
        Self { weights, biases }
    }

    /// Every weight and bias, layer by layer: the order the `VarStore` created them in, which
    /// is the order the optimiser's checkpointed state is numbered in.
    pub(super) fn parameters(&self) -> Vec<Tensor> {
        self.weights.iter().zip(&self.biases).flat_map(|(w, b)| [w.shallow_clone(), b.shallow_clone()]).collect()
    }

    /// Q of every critic, `[N, B, 1]`. With `detached_weights` the graph reaches the inputs
    /// only: the actor's loss needs dQ/da, not gradients for the critics' weights.
    pub(super) fn all(&self, obs: &Tensor, action: &Tensor, detached_weights: bool) -> Tensor {
        self.forward(obs, action, detached_weights, None)
    }

    /// Q of the critics `subset` only, `[subset, B, 1]` (REDQ's target: the others' values would
    /// be computed to be thrown away).
    pub(super) fn some(&self, obs: &Tensor, action: &Tensor, subset: &Tensor) -> Tensor {
        self.forward(obs, action, false, Some(subset))
    }

    fn forward(&self, obs: &Tensor, action: &Tensor, detached_weights: bool, subset: Option<&Tensor>) -> Tensor {
        let mut h = Tensor::cat(&[obs, action], 1);
        let last = self.weights.len() - 1;
        for (i, (w, b)) in self.weights.iter().zip(&self.biases).enumerate() {
            let (w, b) = match subset {
                Some(indices) => (w.index_select(0, indices), b.index_select(0, indices)),
                None if detached_weights => (w.detach(), b.detach()),
                None => (w.shallow_clone(), b.shallow_clone()),
            };
            if i == 0 {
                // The input, shared by every critic, as a stride-0 batch: `matmul`'s broadcast
                // would fold it and copy the output and its gradient back into shape.
                let n = w.size()[0];
                h = h.unsqueeze(0).expand([n, -1, -1], false);
            }
            h = b.baddbmm(&h, &w, 1.0, 1.0);
            if i < last {
                // In place: ReLU's backward needs only its output.
                let _ = h.relu_();
            }
        }
        h
    }
}

/// Borrowed internals for the checkpoint module.
pub(crate) struct SacParts<'a> {
    pub actor_vs: &'a nn::VarStore,
    pub critic_vs: &'a nn::VarStore,
    pub target_vs: &'a nn::VarStore,
    pub log_alpha: &'a Tensor,
    pub actor_opt: &'a Adam,
    pub critic_opt: &'a Adam,
    pub alpha_opt: &'a Adam,
    pub rng: &'a Rng,
}

pub(crate) struct SacPartsMut<'a> {
    pub actor_vs: &'a nn::VarStore,
    pub critic_vs: &'a nn::VarStore,
    pub target_vs: &'a nn::VarStore,
    pub log_alpha: &'a mut Tensor,
    pub actor_opt: &'a mut Adam,
    pub critic_opt: &'a mut Adam,
    pub alpha_opt: &'a mut Adam,
    pub rng: &'a mut Rng,
    pub replay: &'a mut ReplayBuffer,
    pub env_steps: &'a mut u64,
    pub gradient_steps: &'a mut u64,
}

#[derive(Debug)]
pub struct Sac {
    pub(super) config: SacConfig,
    pub(super) device: Device,
    pub(super) actor_vs: nn::VarStore,
    pub(super) actor: Actor,
    pub(super) critic_vs: nn::VarStore,
    pub(super) critics: CriticEnsemble,
    pub(super) target_vs: nn::VarStore,
    pub(super) target: CriticEnsemble,
    /// The critics' and the targets' parameters, each set one flat buffer of the same layout,
    /// so that the Polyak step is one operation.
    pub(super) critic_values: Tensor,
    pub(super) target_values: Tensor,
    pub(super) log_alpha: Tensor,
    pub(super) actor_opt: Adam,
    pub(super) critic_opt: Adam,
    pub(super) alpha_opt: Adam,
    pub(super) replay: ReplayBuffer,
    pub(super) rng: Rng,
    pub(super) env_steps: u64,
    pub(super) gradient_steps: u64,
    /// Whether gradient steps take `fused`'s hand-written gradients instead of autograd.
    pub(super) fused_step: bool,
}

impl Sac {
    /// The temperature and its loss: the fixed one, or one step of the automatic one on
    /// `loss(log_alpha)`.
    pub(super) fn temperature_step(&mut self, loss: impl FnOnce(&Tensor) -> Tensor) -> (Tensor, Tensor) {
        match self.config.fixed_alpha {
            Some(fixed) => (Tensor::from(fixed as f32).to_device(self.device), Tensor::from(0.0_f32)),
            None => {
                let alpha_loss = loss(&self.log_alpha);
                self.alpha_opt.backward_step(&alpha_loss);
                (self.log_alpha.exp().detach(), alpha_loss)
            }
        }
    }

    pub(super) fn target_subset_indices(&mut self) -> Option<Vec<usize>> {
        let (n, m) = (self.config.critics, self.config.target_critics);
        if m >= n {
            return None;
        }
        let mut indices: Vec<usize> = (0..n).collect();
        for i in 0..m {
            let j = self.rng.integers(i as i64, n as i64) as usize;
            indices.swap(i, j);
        }
        indices.truncate(m);
        Some(indices)
    }

    pub(super) fn polyak(&mut self) {
        tch::no_grad(|| {
            let _ = self.target_values.lerp_(&self.critic_values, self.config.tau);
        });
    }
}
