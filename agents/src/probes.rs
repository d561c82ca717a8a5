//! Probe tasks that public RL libraries test their algorithms on (`shared/reference/agents.md`).

use blendlab_env::rng::Rng;

/// SB3's `IdentityEnvBox`: the state is uniform in [-1, 1], the reward is 1 when the action is
/// within `eps` of it; episodes last `episode_steps` and end by truncation.
#[derive(Debug, Clone)]
pub struct IdentityTask {
    rng: Rng,
    state: f32,
    step: u32,
    pub eps: f32,
    pub episode_steps: u32,
}

/// One step of a probe: reward, next observation, and how the episode stands.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProbeStep {
    pub reward: f32,
    pub next_obs: f32,
    pub terminated: bool,
    pub truncated: bool,
}

impl IdentityTask {
    pub fn new(seed: u64) -> Self {
        let mut rng = Rng::derived(seed, 0x1D);
        let state = rng.uniform(-1.0, 1.0) as f32;
        Self { rng, state, step: 0, eps: 0.5, episode_steps: 100 }
    }

    pub fn obs(&self) -> f32 {
        self.state
    }

    pub fn step(&mut self, action: f32) -> ProbeStep {
        let reward = if (action - self.state).abs() <= self.eps { 1.0 } else { 0.0 };
        self.step += 1;
        self.state = self.rng.uniform(-1.0, 1.0) as f32;
        let truncated = self.step >= self.episode_steps;
        if truncated {
            self.step = 0;
        }
        ProbeStep { reward, next_obs: self.state, terminated: false, truncated }
    }
}
