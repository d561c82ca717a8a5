//! SB3's `RolloutBuffer` for A2C: `n_steps` steps of `n_envs` envs, then returns and advantages
//! by GAE (with SB3's A2C default lambda 1 this is the n-step return bootstrapped from the value
//! of the last observation).

#[derive(Debug, Clone, Default)]
pub struct Rollout {
    pub n_envs: usize,
    pub obs: Vec<f32>,
    /// Discrete indices as f32, or continuous components (unclipped, as sampled).
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    /// Whether step t of env e began a new episode (SB3's `episode_starts`).
    pub episode_starts: Vec<bool>,
    pub values: Vec<f32>,
    pub log_probs: Vec<f32>,
}

impl Rollout {
    pub fn new(n_envs: usize) -> Self {
        Self { n_envs, ..Default::default() }
    }

    pub fn steps(&self) -> usize {
        self.rewards.len().checked_div(self.n_envs).unwrap_or(0)
    }

    pub fn clear(&mut self) {
        let n_envs = self.n_envs;
        *self = Self::new(n_envs);
    }

    /// Advantages and returns, each `steps * n_envs` in the buffer's order. `last_values` are
    /// V of the observations after the last step, `last_dones` whether that step ended an episode.
    pub fn returns_and_advantages(
        &self,
        last_values: &[f32],
        last_dones: &[bool],
        gamma: f32,
        gae_lambda: f32,
    ) -> (Vec<f32>, Vec<f32>) {
        let (n, steps) = (self.n_envs, self.steps());
        let mut advantages = vec![0.0_f32; steps * n];
        for e in 0..n {
            let mut last_gae = 0.0_f32;
            for t in (0..steps).rev() {
                let (next_non_terminal, next_value) = if t + 1 == steps {
                    (if last_dones[e] { 0.0 } else { 1.0 }, last_values[e])
                } else {
                    (if self.episode_starts[(t + 1) * n + e] { 0.0 } else { 1.0 }, self.values[(t + 1) * n + e])
                };
                let i = t * n + e;
                let delta = self.rewards[i] + gamma * next_value * next_non_terminal - self.values[i];
                last_gae = delta + gamma * gae_lambda * next_non_terminal * last_gae;
                advantages[i] = last_gae;
            }
        }
        let returns = advantages.iter().zip(&self.values).map(|(a, v)| a + v).collect();
        (advantages, returns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lambda_one_gives_the_n_step_return_cut_at_episode_ends() {
        // One env, 3 steps; the episode ends after step 1 (step 2 starts a new one).
        let r = Rollout {
            n_envs: 1,
            obs: vec![0.0; 3],
            actions: vec![0.0; 3],
            rewards: vec![1.0, 2.0, 4.0],
            episode_starts: vec![false, false, true],
            values: vec![0.5, 0.25, 0.125],
            log_probs: vec![0.0; 3],
        };
        let g = 0.9_f32;
        let (adv, ret) = r.returns_and_advantages(&[8.0], &[false], g, 1.0);
        let expected = [1.0 + g * 2.0, 2.0, 4.0 + g * 8.0];
        for (got, want) in ret.iter().zip(expected) {
            assert!((got - want).abs() < 1e-6, "{ret:?} vs {expected:?}");
        }
        assert!((adv[0] - (expected[0] - 0.5)).abs() < 1e-6);
        let (_, ret) = r.returns_and_advantages(&[8.0], &[true], g, 1.0);
        assert!((ret[2] - 4.0).abs() < 1e-6, "a terminal last step does not bootstrap");
    }

    #[test]
    fn lambda_zero_is_the_one_step_td_target() {
        let r = Rollout {
            n_envs: 2,
            obs: vec![0.0; 4],
            actions: vec![0.0; 4],
            rewards: vec![1.0, 1.0, 1.0, 1.0],
            episode_starts: vec![false; 4],
            values: vec![1.0, 2.0, 3.0, 4.0],
            log_probs: vec![0.0; 4],
        };
        let (_, ret) = r.returns_and_advantages(&[10.0, 20.0], &[false, false], 0.5, 0.0);
        assert_eq!(ret, vec![1.0 + 0.5 * 3.0, 1.0 + 0.5 * 4.0, 1.0 + 0.5 * 10.0, 1.0 + 0.5 * 20.0]);
    }
}
