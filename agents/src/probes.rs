//! Probe tasks that public RL libraries test their algorithms on (`docs/agents.md`).

use blendlab_env::rng::Rng;

use crate::a2c::{ActionSpace, Actions, EnvStep, VecEnv};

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

/// Gymnasium's Pendulum-v1: swing a pendulum up and hold it, torque in [-2, 2], 200-step
/// episodes ended by truncation. Observation `[cos θ, sin θ, θ']`; the action here is in [-1, 1]
/// and scaled to the torque range, as SB3's squashed policies see it.
#[derive(Debug, Clone)]
pub struct Pendulum {
    rng: Rng,
    theta: f64,
    theta_dot: f64,
    step: u32,
}

impl Pendulum {
    pub const MAX_SPEED: f64 = 8.0;
    pub const MAX_TORQUE: f64 = 2.0;
    pub const DT_S: f64 = 0.05;
    pub const G: f64 = 10.0;
    pub const EPISODE_STEPS: u32 = 200;

    pub fn new(seed: u64) -> Self {
        let mut p = Self { rng: Rng::derived(seed, 0x9E4D), theta: 0.0, theta_dot: 0.0, step: 0 };
        p.reset();
        p
    }

    fn reset(&mut self) {
        self.theta = self.rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
        self.theta_dot = self.rng.uniform(-1.0, 1.0);
        self.step = 0;
    }

    pub fn obs(&self) -> [f32; 3] {
        [self.theta.cos() as f32, self.theta.sin() as f32, self.theta_dot as f32]
    }

    /// One step; after an episode's last step the pendulum restarts at once (the returned
    /// `next_obs` is the final one of the episode, `obs()` then shows the new episode).
    pub fn step(&mut self, action: f32) -> (f32, [f32; 3], bool) {
        let u = (f64::from(action) * Self::MAX_TORQUE).clamp(-Self::MAX_TORQUE, Self::MAX_TORQUE);
        let angle = (self.theta + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        let cost = angle * angle + 0.1 * self.theta_dot * self.theta_dot + 0.001 * u * u;
        // m = l = 1, as in Gymnasium.
        self.theta_dot = (self.theta_dot + (3.0 * Self::G / 2.0 * self.theta.sin() + 3.0 * u) * Self::DT_S)
            .clamp(-Self::MAX_SPEED, Self::MAX_SPEED);
        self.theta += self.theta_dot * Self::DT_S;
        self.step += 1;
        let next_obs = self.obs();
        let truncated = self.step >= Self::EPISODE_STEPS;
        if truncated {
            self.reset();
        }
        (-cost as f32, next_obs, truncated)
    }
}

/// Trains `agent` on `task` for `steps` env steps; returns the losses of its gradient steps and
/// the actions it took.
pub fn train_on_identity(
    agent: &mut crate::sac::Sac,
    task: &mut IdentityTask,
    steps: u32,
) -> Result<(Vec<crate::sac::SacLosses>, Vec<f32>), crate::sac::SacError> {
    let mut losses = Vec::new();
    let mut actions = Vec::new();
    for _ in 0..steps {
        let obs = [task.obs()];
        let action = agent.act(&obs)?;
        actions.push(action[0]);
        let s = task.step(action[0]);
        losses.extend(agent.observe(crate::replay::Transition {
            obs: &obs,
            action: &action,
            reward: s.reward,
            next_obs: &[s.next_obs],
            terminated: s.terminated,
            truncated: s.truncated,
        })?);
    }
    Ok((losses, actions))
}

/// SB3's `IdentityEnv` / `IdentityEnvBox` as an A2C vector env: the observation is the state
/// (one-hot of `n` for the discrete kind, a value in [-1, 1] for the continuous one), the reward
/// 1 when the action matches it (within `eps` for the continuous kind); 100-step episodes end by
/// truncation.
#[derive(Debug, Clone)]
pub struct IdentityVecEnv {
    envs: Vec<(Rng, f32, u32)>,
    pub space: ActionSpace,
    pub eps: f32,
    pub episode_steps: u32,
}

impl IdentityVecEnv {
    pub fn discrete(n: usize, num_envs: usize, seed: u64) -> Self {
        Self::new(ActionSpace::Discrete { n }, num_envs, seed)
    }

    pub fn continuous(num_envs: usize, seed: u64) -> Self {
        Self::new(ActionSpace::Continuous { dim: 1 }, num_envs, seed)
    }

    fn new(space: ActionSpace, num_envs: usize, seed: u64) -> Self {
        let mut env = Self { envs: Vec::new(), space, eps: 0.5, episode_steps: 100 };
        env.envs = (0..num_envs as u64)
            .map(|i| {
                let mut rng = Rng::derived(seed, 0x1D0 + i);
                let state = env.draw(&mut rng);
                (rng, state, 0)
            })
            .collect();
        env
    }

    fn draw(&self, rng: &mut Rng) -> f32 {
        match self.space {
            ActionSpace::Discrete { n } => rng.integers(0, n as i64) as f32,
            ActionSpace::Continuous { .. } => rng.uniform(-1.0, 1.0) as f32,
        }
    }

    fn encode(&self, state: f32) -> Vec<f32> {
        match self.space {
            ActionSpace::Discrete { n } => (0..n).map(|i| if i as f32 == state { 1.0 } else { 0.0 }).collect(),
            ActionSpace::Continuous { .. } => vec![state],
        }
    }
}

impl VecEnv for IdentityVecEnv {
    type Error = std::convert::Infallible;

    fn num_envs(&self) -> usize {
        self.envs.len()
    }

    fn obs_dim(&self) -> usize {
        match self.space {
            ActionSpace::Discrete { n } => n,
            ActionSpace::Continuous { .. } => 1,
        }
    }

    fn action_space(&self) -> ActionSpace {
        self.space
    }

    fn observations(&self) -> Vec<f32> {
        self.envs.iter().flat_map(|(_, s, _)| self.encode(*s)).collect()
    }

    fn step(&mut self, actions: Actions<'_>) -> Result<Vec<EnvStep>, Self::Error> {
        let actions: Vec<f32> = match actions {
            Actions::Discrete(a) => a.iter().map(|&a| a as f32).collect(),
            Actions::Continuous(a) => a.to_vec(),
        };
        let mut envs = std::mem::take(&mut self.envs);
        let steps = envs
            .iter_mut()
            .zip(actions)
            .map(|((rng, state, step), action)| {
                let hit = match self.space {
                    ActionSpace::Discrete { .. } => action == *state,
                    ActionSpace::Continuous { .. } => (action - *state).abs() <= self.eps,
                };
                *step += 1;
                *state = self.draw(rng);
                let truncated = *step >= self.episode_steps;
                let final_obs = truncated.then(|| self.encode(*state));
                if truncated {
                    *step = 0;
                    *state = self.draw(rng);
                }
                EnvStep { reward: if hit { 1.0 } else { 0.0 }, terminated: false, truncated, final_obs }
            })
            .collect();
        self.envs = envs;
        Ok(steps)
    }
}
