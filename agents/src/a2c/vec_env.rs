//! What A2C needs of an environment: N copies stepped together that reset themselves, SB3's
//! `VecEnv` contract. An episode's last observation comes back beside the next episode's first,
//! so that a time-limit truncation can still be bootstrapped from it.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ActionSpace {
    /// `n` actions, 0..n.
    Discrete { n: usize },
    /// `dim` values, each in [-1, 1] once clipped.
    Continuous { dim: usize },
}

impl ActionSpace {
    /// Values stored per action: 1 index, or `dim` components.
    pub fn width(self) -> usize {
        match self {
            Self::Discrete { .. } => 1,
            Self::Continuous { dim } => dim,
        }
    }

    /// Outputs of the policy head: one logit per action, or one mean per component.
    pub fn head_size(self) -> usize {
        match self {
            Self::Discrete { n } => n,
            Self::Continuous { dim } => dim,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Discrete { .. } => "discrete",
            Self::Continuous { .. } => "continuous",
        }
    }
}

/// One action per env, row-major.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Actions<'a> {
    Discrete(&'a [i64]),
    /// `num_envs * dim` values, already clipped to [-1, 1].
    Continuous(&'a [f32]),
}

/// What one env reports for one step.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvStep {
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    /// The ended episode's last observation when `terminated || truncated`.
    pub final_obs: Option<Vec<f32>>,
}

pub trait VecEnv {
    type Error: std::error::Error + Send + Sync + 'static;

    fn num_envs(&self) -> usize;
    fn obs_dim(&self) -> usize;
    fn action_space(&self) -> ActionSpace;
    /// The observations to act on, `num_envs * obs_dim`, row-major.
    fn observations(&self) -> Vec<f32>;
    fn step(&mut self, actions: Actions<'_>) -> Result<Vec<EnvStep>, Self::Error>;
}
