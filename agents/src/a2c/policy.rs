//! SB3's `ActorCriticPolicy` for A2C: separate Tanh policy and value networks, a categorical or
//! diagonal-Gaussian head (state-independent log std), orthogonal init with SB3's gains.

use blendlab_env::rng::Rng;
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::vec_env::ActionSpace;
use crate::nets::{Activation, Mlp, normal, orthogonal_init};

/// Variable names under these prefixes belong to the value function, not the policy.
pub(crate) const VALUE_PREFIXES: [&str; 2] = ["vf.", "value."];

#[derive(Debug)]
pub(crate) struct ActorCritic {
    pi: Mlp,
    action: nn::Linear,
    vf: Mlp,
    value: nn::Linear,
    log_std: Option<Tensor>,
    space: ActionSpace,
}

/// The action distribution for a batch of observations.
#[derive(Debug)]
pub(crate) enum Dist {
    Categorical { log_probs: Tensor },
    Gaussian { mean: Tensor, log_std: Tensor },
}

impl ActorCritic {
    pub(crate) fn new(path: &nn::Path, obs_dim: i64, hidden: &[i64], space: ActionSpace, log_std_init: f64) -> Self {
        let mut sizes = vec![obs_dim];
        sizes.extend_from_slice(hidden);
        let last = *sizes.last().unwrap_or(&obs_dim);
        let head = space.head_size() as i64;
        let log_std = match space {
            ActionSpace::Discrete { .. } => None,
            ActionSpace::Continuous { dim } => Some(path.var("log_std", &[dim as i64], nn::Init::Const(log_std_init))),
        };
        Self {
            pi: Mlp::with_activation(&(path / "pi"), &sizes, Activation::Tanh),
            action: nn::linear(path / "action", last, head, Default::default()),
            vf: Mlp::with_activation(&(path / "vf"), &sizes, Activation::Tanh),
            value: nn::linear(path / "value", last, 1, Default::default()),
            log_std,
            space,
        }
    }

    /// SB3's gains: sqrt(2) for hidden layers, 0.01 for the policy head, 1 for the value head.
    pub(crate) fn init(&self, rng: &mut Rng) {
        let hidden_gain = std::f64::consts::SQRT_2;
        for layer in self.pi.layers() {
            orthogonal_init(layer, hidden_gain, rng);
        }
        for layer in self.vf.layers() {
            orthogonal_init(layer, hidden_gain, rng);
        }
        orthogonal_init(&self.action, 0.01, rng);
        orthogonal_init(&self.value, 1.0, rng);
    }

    /// The policy network and head on host memory (`host_policy`), for flying on CPU.
    pub(crate) fn host_policy(&self, obs_dim: usize) -> super::host_policy::HostPolicy {
        super::host_policy::HostPolicy::new(self.pi.layers(), &self.action, obs_dim)
    }

    /// Every hidden layer, the last included, is followed by tanh (SB3's `mlp_extractor`).
    pub(crate) fn value(&self, obs: &Tensor) -> Tensor {
        self.value.forward(&self.vf.forward(obs).tanh()).squeeze_dim(1)
    }

    pub(crate) fn dist(&self, obs: &Tensor) -> Dist {
        let head = self.action.forward(&self.pi.forward(obs).tanh());
        match (&self.log_std, self.space) {
            (Some(log_std), ActionSpace::Continuous { .. }) => {
                Dist::Gaussian { log_std: log_std.expand_as(&head), mean: head }
            }
            _ => Dist::Categorical { log_probs: head.log_softmax(1, Kind::Float) },
        }
    }
}

const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_8;

impl Dist {
    /// Log-probability of each row's action (`actions`: [n, width], indices as floats).
    pub(crate) fn log_prob(&self, actions: &Tensor) -> Tensor {
        match self {
            Dist::Categorical { log_probs } => log_probs.gather(1, &actions.to_kind(Kind::Int64), false).squeeze_dim(1),
            Dist::Gaussian { mean, log_std } => {
                let z = (actions - mean) / log_std.exp();
                (z.square() * -0.5 - log_std - LN_SQRT_2PI).sum_dim_intlist(1, false, Kind::Float)
            }
        }
    }

    pub(crate) fn entropy(&self) -> Tensor {
        match self {
            Dist::Categorical { log_probs } => -(log_probs.exp() * log_probs).sum_dim_intlist(1, false, Kind::Float),
            Dist::Gaussian { log_std, .. } => (log_std + 0.5 + LN_SQRT_2PI).sum_dim_intlist(1, false, Kind::Float),
        }
    }

    /// The most likely action, [n, width].
    pub(crate) fn mode(&self) -> Tensor {
        match self {
            Dist::Categorical { log_probs } => log_probs.argmax(1, true).to_kind(Kind::Float),
            Dist::Gaussian { mean, .. } => mean.shallow_clone(),
        }
    }

    /// One draw per row from `rng`, [n, width] on the distribution's device.
    pub(crate) fn sample(&self, rng: &mut Rng) -> Tensor {
        match self {
            Dist::Categorical { log_probs } => {
                let (rows, cols) = (log_probs.size()[0], log_probs.size()[1] as usize);
                let probs = Vec::<f32>::try_from(log_probs.exp().to_device(tch::Device::Cpu).flatten(0, -1))
                    .unwrap_or_default();
                let picks: Vec<f32> = probs
                    .chunks_exact(cols)
                    .map(|p| {
                        let u = rng.unit() as f32;
                        let mut cumulative = 0.0;
                        // The last action takes whatever rounding leaves above the final sum.
                        p.iter()
                            .position(|&q| {
                                cumulative += q;
                                u < cumulative
                            })
                            .unwrap_or(cols - 1) as f32
                    })
                    .collect();
                Tensor::from_slice(&picks).view([rows, 1]).to_device(log_probs.device())
            }
            Dist::Gaussian { mean, log_std } => {
                let size = mean.size();
                let noise = normal(rng, size[0], size[1]).to_device(mean.device());
                mean + log_std.exp() * noise
            }
        }
    }
}
