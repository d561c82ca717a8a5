//! Soft Actor-Critic with automatic temperature, as SB3's SAC (`docs/agents.md`):
//! squashed-Gaussian actor, twin critics with target copies under Polyak averaging, log-alpha
//! optimised towards entropy -dim(A), terminated and truncated kept apart, uniform random actions
//! before `learning_starts`, `update(n)` for offline phases. Every random draw (initial weights,
//! exploration noise, random actions, batch indices) comes from the learner's own seeded
//! generator: two learners in one process do not disturb each other.

use blendlab_env::rng::Rng;
use tch::nn;
use tch::{Device, Kind, Tensor};

use crate::flat_params::FlatParams;
use crate::nets::{init_like_pytorch, normal};
use crate::optim::{Adam, AdamConfig};
use crate::replay::{ReplayBuffer, Transition};

mod binary_fused;
mod fused;
mod host_net;
mod state;

mod bootstrap;

pub use state::{ActionSpace, BINARY_TARGET_ENTROPY, Sac, SacConfig, SacError, SacLosses};
pub(crate) use state::{Actor, SacParts, SacPartsMut};
use state::{CriticEnsemble, binary_decision, binary_draw};

impl Sac {
    pub fn new(config: SacConfig, device: Device) -> Result<Self, SacError> {
        crate::numerics::ensure()?;
        if config.obs_dim == 0 || config.act_dim == 0 || config.batch_size == 0 {
            return Err(SacError::Config("obs_dim, act_dim and batch_size must be at least 1".into()));
        }
        if !(0.0..=1.0).contains(&config.gamma) || !(0.0..=1.0).contains(&config.tau) {
            return Err(SacError::Config(format!("gamma {} and tau {} must lie in [0, 1]", config.gamma, config.tau)));
        }
        if config.critics < 2 || !(1..=config.critics).contains(&config.target_critics) {
            return Err(SacError::Config(format!(
                "critics {} must be at least 2 and target_critics {} within 1..=critics",
                config.critics, config.target_critics
            )));
        }
        if config.action_space == ActionSpace::Binary && config.act_dim != 1 {
            return Err(SacError::Config(format!("a binary action space has act_dim 1, not {}", config.act_dim)));
        }
        if !(config.deviation_pessimism.is_finite() && config.deviation_pessimism >= 0.0) {
            return Err(SacError::Config(format!(
                "deviation_pessimism {} must be 0 or more",
                config.deviation_pessimism
            )));
        }
        if config.deviation_pessimism > 0.0 && (config.action_space != ActionSpace::Binary || config.critics < 3) {
            return Err(SacError::Config(
                "deviation_pessimism needs the binary action space and at least 3 critics (a spread to measure)".into(),
            ));
        }
        if config.initial_alpha <= 0.0 || config.fixed_alpha.is_some_and(|a| a.is_nan() || a < 0.0) {
            return Err(SacError::Config("initial_alpha must be positive, fixed_alpha non-negative".into()));
        }
        let (obs, act) = (config.obs_dim as i64, config.act_dim as i64);
        let mut rng = Rng::derived(config.seed, 0x5AC);
        let actor_vs = nn::VarStore::new(device);
        let actor = Actor::new(&actor_vs.root(), obs, &config.hidden, act);
        init_like_pytorch(&actor_vs, &mut rng);
        let n = config.critics as i64;
        let critic_vs = nn::VarStore::new(device);
        let critic_obs = obs + config.privileged_dim as i64;
        let critics = CriticEnsemble::new(&(critic_vs.root() / "q"), n, critic_obs, act, &config.hidden);
        init_like_pytorch(&critic_vs, &mut rng);
        let mut target_vs = nn::VarStore::new(device);
        let target = CriticEnsemble::new(&(target_vs.root() / "q"), n, critic_obs, act, &config.hidden);
        target_vs.copy(&critic_vs).map_err(|e| SacError::Config(e.to_string()))?;
        target_vs.freeze();
        let log_alpha = Tensor::from(config.initial_alpha.ln() as f32).to_device(device).set_requires_grad(true);
        let adam = AdamConfig { lr: config.learning_rate, ..Default::default() };
        let actor_flat = FlatParams::adopt_with_grads(&actor_vs.trainable_variables());
        let critic_flat = FlatParams::adopt_with_grads(&critics.parameters());
        let target_flat = FlatParams::adopt(&target.parameters());
        let (critic_values, target_values) =
            (critic_flat.values().shallow_clone(), target_flat.values().shallow_clone());
        let mut sac = Self {
            actor_opt: Adam::flat(actor_flat, adam),
            critic_opt: Adam::flat(critic_flat, adam),
            alpha_opt: Adam::new(vec![log_alpha.shallow_clone()], adam),
            replay: ReplayBuffer::new(config.obs_dim + config.privileged_dim, config.act_dim, config.buffer_capacity)?,
            config,
            device,
            actor_vs,
            actor,
            critic_vs,
            critics,
            target_vs,
            target,
            critic_values,
            target_values,
            log_alpha,
            rng,
            env_steps: 0,
            gradient_steps: 0,
            fused_step: false,
        };
        sac.fused_step = fused::supports(&sac);
        Ok(sac)
    }

    /// Gradient steps through autograd from now on, even where the fused step applies (the
    /// reference the fused step is checked and measured against).
    pub fn use_autograd_step(&mut self) {
        self.fused_step = false;
    }

    /// Whose matrix products this agent's gradient steps run on: `dense` (either fused step,
    /// on CPU) or `libtorch` (the autograd step).
    pub fn step_products(&self) -> &'static str {
        if self.fused_step { "dense" } else { "libtorch" }
    }

    pub fn config(&self) -> &SacConfig {
        &self.config
    }

    /// Number of actor parameters (the size of a policy snapshot).
    pub fn actor_parameters(&self) -> i64 {
        self.actor_vs.trainable_variables().iter().map(Tensor::numel).sum::<usize>() as i64
    }

    pub fn env_steps(&self) -> u64 {
        self.env_steps
    }

    pub fn gradient_steps(&self) -> u64 {
        self.gradient_steps
    }

    pub fn replay(&self) -> &ReplayBuffer {
        &self.replay
    }

    pub fn alpha(&self) -> f64 {
        self.config.fixed_alpha.unwrap_or_else(|| self.log_alpha.exp().double_value(&[]))
    }

    /// The actor's part of an observation: its own `obs_dim` values, or a stored observation
    /// with the privileged values after them.
    fn obs_tensor(&self, obs: &[f32]) -> Result<Tensor, SacError> {
        let want = self.config.obs_dim;
        if obs.len() != want && obs.len() != want + self.config.privileged_dim {
            return Err(SacError::Observation { got: obs.len(), want });
        }
        Ok(Tensor::from_slice(&obs[..want]).view([1, want as i64]).to_device(self.device))
    }

    /// The actor's columns of a batch of stored observations.
    fn actor_view(&self, stored: &Tensor) -> Tensor {
        if self.config.privileged_dim == 0 {
            stored.shallow_clone()
        } else {
            stored.narrow(1, 0, self.config.obs_dim as i64)
        }
    }

    /// The training action: uniform random before `learning_starts`, then a policy sample.
    pub fn act(&mut self, obs: &[f32]) -> Result<Vec<f32>, SacError> {
        let binary = self.config.action_space == ActionSpace::Binary;
        if self.env_steps < self.config.learning_starts_steps {
            if binary {
                return Ok(vec![binary_draw(0.5, &mut self.rng)]);
            }
            return Ok((0..self.config.act_dim).map(|_| self.rng.uniform(-1.0, 1.0) as f32).collect());
        }
        let obs = self.obs_tensor(obs)?;
        if binary {
            return Ok(self.actor.binary_sample(&obs, &mut self.rng));
        }
        let noise = normal(&mut self.rng, 1, self.config.act_dim as i64).to_device(self.device);
        let action = tch::no_grad(|| self.actor.sample(&obs, &noise).0);
        Ok(Vec::<f32>::try_from(action.flatten(0, -1).to_device(Device::Cpu)).unwrap_or_default())
    }

    /// The evaluation action: tanh of the mean, or the binary policy's more likely action.
    pub fn act_deterministic(&self, obs: &[f32]) -> Result<Vec<f32>, SacError> {
        let obs = self.obs_tensor(obs)?;
        let action = self.actor.decide(&obs, self.config.action_space);
        Ok(Vec::<f32>::try_from(action.flatten(0, -1).to_device(Device::Cpu)).unwrap_or_default())
    }

    /// Stores a transition and, once past `learning_starts`, takes the configured number of
    /// gradient steps; returns their losses.
    pub fn observe(&mut self, transition: Transition<'_>) -> Result<Vec<SacLosses>, SacError> {
        self.observe_from(transition, 0)
    }

    /// [`observe`](Self::observe), the replay remembering that it came from `source`.
    pub fn observe_from(&mut self, transition: Transition<'_>, source: u32) -> Result<Vec<SacLosses>, SacError> {
        let owed = self.store_from(transition, source)?;
        self.update(owed)
    }

    /// [`Self::observe_from`] without the training: stores the transition, counts the env step,
    /// and returns the gradient steps it calls for (0 before learning starts), for a caller
    /// that trains apart from taking data in.
    pub fn store_from(&mut self, transition: Transition<'_>, source: u32) -> Result<usize, SacError> {
        let decided = self.binary_choice(transition.action);
        let transition = decided.as_ref().map_or(transition, |d| Transition { action: d, ..transition });
        self.replay.push_from(transition, source)?;
        self.env_steps += 1;
        if self.env_steps < self.config.learning_starts_steps {
            return Ok(0);
        }
        Ok(self.config.gradient_steps_per_env_step)
    }

    /// Stores a transition without counting an env step or training (restoring recorded
    /// experience, benchmarks).
    pub fn replay_push(&mut self, transition: Transition<'_>) -> Result<(), SacError> {
        let decided = self.binary_choice(transition.action);
        let transition = decided.as_ref().map_or(transition, |d| Transition { action: d, ..transition });
        Ok(self.replay.push(transition)?)
    }

    /// Removes every replayed transition of `source`; the networks keep what they learnt.
    pub fn remove_replay_source(&mut self, source: u32) -> usize {
        self.replay.remove_source(source)
    }

    /// The action a binary agent stores for `action` (`None`: a continuous agent stores it as is).
    fn binary_choice(&self, action: &[f32]) -> Option<[f32; 1]> {
        (self.config.action_space == ActionSpace::Binary).then(|| binary_decision(action))
    }

    /// `n` gradient steps on the replay buffer (the offline phase of a study).
    pub fn update(&mut self, n: usize) -> Result<Vec<SacLosses>, SacError> {
        (0..n).map(|_| self.gradient_step()).collect()
    }

    fn gradient_step(&mut self) -> Result<SacLosses, SacError> {
        if self.fused_step {
            return match self.config.action_space {
                ActionSpace::Continuous => self.fused_gradient_step(),
                ActionSpace::Binary => self.binary_fused_step(),
            };
        }
        if self.config.action_space == ActionSpace::Binary {
            return self.binary_gradient_step();
        }
        let (batch_size, act_dim) = (self.config.batch_size as i64, self.config.act_dim as i64);
        let batch = self.replay.sample(self.config.batch_size, &mut self.rng, self.device)?;
        let noise = normal(&mut self.rng, batch_size, act_dim).to_device(self.device);
        let next_noise = normal(&mut self.rng, batch_size, act_dim).to_device(self.device);
        let target_entropy = self.config.target_entropy.unwrap_or(-(self.config.act_dim as f64));

        let (actor_obs, actor_next_obs) = (self.actor_view(&batch.obs), self.actor_view(&batch.next_obs));
        let (action_pi, logp_pi) = self.actor.sample(&actor_obs, &noise);

        let (alpha, alpha_loss) =
            self.temperature_step(|log_alpha| -(log_alpha * (logp_pi.detach() + target_entropy)).mean(Kind::Float));

        let subset = self.target_subset();
        let target_q: Tensor = tch::no_grad(|| {
            let (next_action, next_logp) = self.actor.sample(&actor_next_obs, &next_noise);
            let next_q = self.target_min(&batch.next_obs, &next_action, subset.as_ref()) - &alpha * next_logp;
            // Only a terminal state stops the bootstrap; a truncated episode still has a future.
            &batch.rewards + (1.0 - &batch.terminated) * self.config.gamma * next_q
        });
        let critic_loss = self.critic_step(&batch.obs, &batch.actions, &target_q);

        let q_pi = self.actor_q(self.critics.all(&batch.obs, &action_pi, true));
        let actor_loss = (&alpha * &logp_pi - q_pi).mean(Kind::Float);
        Ok(self.finish_step(&actor_loss, &critic_loss, &alpha_loss, &alpha))
    }

    /// The target critics' minimum at (`next_obs`, `action`), over `subset` when REDQ draws one.
    fn target_min(&self, next_obs: &Tensor, action: &Tensor, subset: Option<&Tensor>) -> Tensor {
        match subset {
            Some(indices) => self.target.some(next_obs, action, indices),
            None => self.target.all(next_obs, action, false),
        }
        .amin(0, false)
    }

    /// One step of the critics towards `target_q`; the loss, SB3's 0.5 * sum over critics of
    /// each critic's mean squared error.
    fn critic_step(&mut self, obs: &Tensor, actions: &Tensor, target_q: &Tensor) -> Tensor {
        self.weighted_critic_step(obs, actions, target_q, None)
    }

    /// [`critic_step`](Self::critic_step) with every critic's squared errors weighted by its own
    /// `[N, B, 1]` bootstrap counts.
    fn weighted_critic_step(
        &mut self,
        obs: &Tensor,
        actions: &Tensor,
        target_q: &Tensor,
        weights: Option<&Tensor>,
    ) -> Tensor {
        let q = self.critics.all(obs, actions, false);
        let squared = (q - target_q.unsqueeze(0)).square();
        let squared = match weights {
            Some(w) => squared * w,
            None => squared,
        };
        let critic_loss = squared.mean_dim(&[1_i64, 2][..], false, Kind::Float).sum(Kind::Float) * 0.5;
        self.critic_opt.backward_step(&critic_loss);
        critic_loss
    }

    /// The value the actor climbs, from every critic's `[N, B, 1]`: the twin minimum, or an
    /// ensemble's mean.
    fn actor_q(&self, all: Tensor) -> Tensor {
        if self.config.critics == 2 { all.amin(0, false) } else { all.mean_dim(0, false, Kind::Float) }
    }

    /// The actor's update (after the critics'), the targets' Polyak step, and the losses.
    fn finish_step(
        &mut self,
        actor_loss: &Tensor,
        critic_loss: &Tensor,
        alpha_loss: &Tensor,
        alpha: &Tensor,
    ) -> SacLosses {
        self.actor_opt.backward_step(actor_loss);
        self.polyak();
        self.gradient_steps += 1;
        SacLosses {
            critic: critic_loss.double_value(&[]),
            actor: actor_loss.double_value(&[]),
            alpha: alpha_loss.double_value(&[]),
            alpha_value: alpha.double_value(&[]),
        }
    }

    /// The discrete-action step: the same order as the continuous one (temperature, critics,
    /// then the actor against the updated critics), with every expectation over the policy
    /// summed over both actions.
    fn binary_gradient_step(&mut self) -> Result<SacLosses, SacError> {
        let rows = self.replay.sample_rows(self.config.batch_size, &mut self.rng)?;
        let weights = self.config.bootstrap_critics.then(|| {
            let counts = bootstrap::counts(&rows, self.config.critics, self.config.seed);
            Tensor::from_slice(&counts).view([self.config.critics as i64, rows.rows as i64, 1]).to_device(self.device)
        });
        let batch = rows.to_device(self.device);
        let target_entropy = self.config.target_entropy.unwrap_or(BINARY_TARGET_ENTROPY);
        let rows = batch.obs.size()[0];
        let plus = Tensor::ones([rows, 1], (Kind::Float, self.device));
        let minus = -&plus;

        let (actor_obs, actor_next_obs) = (self.actor_view(&batch.obs), self.actor_view(&batch.next_obs));
        let (logp_plus, logp_minus) = self.actor.binary_log_probs(&actor_obs);
        let (p_plus, p_minus) = (logp_plus.exp(), logp_minus.exp());
        let entropy = -(&p_plus * &logp_plus + &p_minus * &logp_minus);

        let (alpha, alpha_loss) =
            self.temperature_step(|log_alpha| (log_alpha * (entropy.detach() - target_entropy)).mean(Kind::Float));

        let subset = self.target_subset();
        let target_q: Tensor = tch::no_grad(|| {
            let (next_plus, next_minus) = self.actor.binary_log_probs(&actor_next_obs);
            let value = |action: &Tensor, logp: &Tensor| {
                logp.exp() * (self.target_min(&batch.next_obs, action, subset.as_ref()) - &alpha * logp)
            };
            let next_v = value(&plus, &next_plus) + value(&minus, &next_minus);
            &batch.rewards + (1.0 - &batch.terminated) * self.config.gamma * next_v
        });
        let critic_loss = self.weighted_critic_step(&batch.obs, &batch.actions, &target_q, weights.as_ref());

        let (q_plus, q_minus) = tch::no_grad(|| {
            let all_plus = self.critics.all(&batch.obs, &plus, false);
            let all_minus = self.critics.all(&batch.obs, &minus, false);
            let kappa = self.config.deviation_pessimism;
            if kappa > 0.0 {
                // The first action's value at its lower confidence bound against the second's.
                let spread = (&all_plus - &all_minus).std_dim(0, true, false);
                (all_plus.mean_dim(0, false, Kind::Float) - spread * kappa, all_minus.mean_dim(0, false, Kind::Float))
            } else {
                (self.actor_q(all_plus), self.actor_q(all_minus))
            }
        });
        let actor_loss =
            (&p_plus * (&alpha * &logp_plus - q_plus) + &p_minus * (&alpha * &logp_minus - q_minus)).mean(Kind::Float);
        Ok(self.finish_step(&actor_loss, &critic_loss, &alpha_loss, &alpha))
    }

    /// REDQ's random subset of critics for this step's target; `None` when the target uses all.
    fn target_subset(&mut self) -> Option<Tensor> {
        let indices: Vec<i64> = self.target_subset_indices()?.into_iter().map(|i| i as i64).collect();
        Some(Tensor::from_slice(&indices).to_device(self.device))
    }

    pub(crate) fn parts(&self) -> SacParts<'_> {
        SacParts {
            actor_vs: &self.actor_vs,
            critic_vs: &self.critic_vs,
            target_vs: &self.target_vs,
            log_alpha: &self.log_alpha,
            actor_opt: &self.actor_opt,
            critic_opt: &self.critic_opt,
            alpha_opt: &self.alpha_opt,
            rng: &self.rng,
        }
    }

    pub(crate) fn parts_mut(&mut self) -> SacPartsMut<'_> {
        SacPartsMut {
            actor_vs: &self.actor_vs,
            critic_vs: &self.critic_vs,
            target_vs: &self.target_vs,
            log_alpha: &mut self.log_alpha,
            actor_opt: &mut self.actor_opt,
            critic_opt: &mut self.critic_opt,
            alpha_opt: &mut self.alpha_opt,
            rng: &mut self.rng,
            replay: &mut self.replay,
            env_steps: &mut self.env_steps,
            gradient_steps: &mut self.gradient_steps,
        }
    }

    /// Q-values of every critic for one state-action pair (diagnostics and value probes).
    pub fn q_values(&self, obs: &[f32], action: &[f32]) -> Result<Vec<f64>, SacError> {
        let want = self.config.obs_dim + self.config.privileged_dim;
        if obs.len() != want {
            return Err(SacError::Observation { got: obs.len(), want });
        }
        let obs = Tensor::from_slice(obs).view([1, want as i64]).to_device(self.device);
        let action = Tensor::from_slice(action).view([1, action.len() as i64]).to_device(self.device);
        let q = tch::no_grad(|| self.critics.all(&obs, &action, false));
        Ok(Vec::<f64>::try_from(q.flatten(0, -1).to_kind(Kind::Double).to_device(Device::Cpu)).unwrap_or_default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::probes::IdentityTask;

    fn identity_config(seed: u64) -> SacConfig {
        SacConfig {
            obs_dim: 1,
            act_dim: 1,
            hidden: vec![64, 64],
            learning_rate: 1e-3,
            gamma: 0.95,
            seed,
            ..Default::default()
        }
    }

    /// Trains for `steps` env steps on the identity task; returns the losses seen and the
    /// deterministic mean episode reward over 5 episodes.
    fn train_identity(seed: u64, steps: u32) -> (Vec<SacLosses>, f64, Vec<u32>) {
        let mut agent = Sac::new(identity_config(seed), Device::Cpu).expect("agent");
        let mut task = IdentityTask::new(seed);
        let (losses, actions) = crate::probes::train_on_identity(&mut agent, &mut task, steps).expect("train");
        let actions = actions.iter().map(|a| a.to_bits()).collect();
        let mut eval = IdentityTask::new(seed + 1000);
        let mut total = 0.0;
        for _ in 0..5 * eval.episode_steps {
            let a = agent.act_deterministic(&[eval.obs()]).expect("act");
            total += f64::from(eval.step(a[0]).reward);
        }
        (losses, total / 5.0, actions)
    }

    #[test]
    fn learns_the_identity_task_in_400_steps_like_sb3() {
        for seed in 0..3 {
            let (losses, mean_reward, _) = train_identity(seed, 400);
            assert_eq!(losses.len(), 301, "one gradient step per env step from step 100");
            assert!(mean_reward > 90.0, "seed {seed}: mean episode reward {mean_reward}");
        }
    }

    /// The value of an 8-step reward-1 episode cut by a time limit, gamma 0.98: bootstrapping
    /// through the truncation gives 1/(1-0.98) = 50 (the observation does not show the time).
    fn value_probe(mask_truncation: bool) -> f64 {
        let config = SacConfig {
            obs_dim: 1,
            act_dim: 1,
            hidden: vec![64, 64],
            learning_rate: 1e-3,
            gamma: 0.98,
            fixed_alpha: Some(0.0),
            // A faster target than SB3's 0.005, so that the 50-step horizon is learnt within
            // the few thousand updates a unit test can afford.
            tau: 0.05,
            batch_size: 64,
            seed: 3,
            ..Default::default()
        };
        let mut agent = Sac::new(config, Device::Cpu).expect("agent");
        for step in 0..5000_u32 {
            let action = agent.act(&[0.0]).expect("act");
            let truncated = step % 8 == 7;
            let transition = Transition {
                obs: &[0.0],
                action: &action,
                reward: 1.0,
                next_obs: &[0.0],
                // The bug the probe exists to catch: a time limit taken for a terminal state.
                terminated: mask_truncation && truncated,
                truncated,
            };
            agent.observe(transition).expect("observe");
        }
        let a = agent.act_deterministic(&[0.0]).expect("act");
        agent.q_values(&[0.0], &a).expect("q").into_iter().fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn values_bootstrap_through_truncation_and_not_through_termination() {
        let wrong = std::thread::spawn(|| value_probe(true));
        let right = value_probe(false);
        assert!((right - 50.0).abs() < 1.0, "value {right}, expected 50 +- 1");
        let wrong = wrong.join().expect("probe thread");
        assert!((wrong - 50.0).abs() > 1.0, "treating truncation as termination must show: {wrong}");
    }

    #[test]
    fn same_seed_same_losses_and_actions() {
        let (la, _, aa) = train_identity(5, 150);
        let (lb, _, ab) = train_identity(5, 150);
        assert_eq!(aa, ab);
        let bits = |l: &[SacLosses]| {
            l.iter().map(|x| [x.critic.to_bits(), x.actor.to_bits(), x.alpha.to_bits()]).collect::<Vec<_>>()
        };
        assert_eq!(bits(&la), bits(&lb));
        let (lc, _, _) = train_identity(6, 150);
        assert_ne!(bits(&la), bits(&lc));
    }

    /// SAC on Pendulum-v1 with SB3 zoo's settings (lr 1e-3) for `steps` env steps; returns the
    /// mean deterministic return over 10 evaluation episodes.
    fn pendulum(seed: u64, steps: u32) -> f64 {
        use crate::probes::Pendulum;
        let config = SacConfig { obs_dim: 3, act_dim: 1, learning_rate: 1e-3, seed, ..Default::default() };
        let mut agent = Sac::new(config, Device::Cpu).expect("agent");
        let mut env = Pendulum::new(seed);
        for _ in 0..steps {
            let obs = env.obs();
            let action = agent.act(&obs).expect("act");
            let (reward, next_obs, truncated) = env.step(action[0]);
            let t =
                Transition { obs: &obs, action: &action, reward, next_obs: &next_obs, terminated: false, truncated };
            agent.observe(t).expect("observe");
        }
        let mut eval = Pendulum::new(seed + 10_000);
        let mut total = 0.0;
        for _ in 0..10 * Pendulum::EPISODE_STEPS {
            let a = agent.act_deterministic(&eval.obs()).expect("act");
            total += f64::from(eval.step(a[0]).0);
        }
        total / 10.0
    }

    /// Opt-in, minutes: `cargo test -p blendlab-agents pendulum -- --ignored --nocapture`.
    #[test]
    #[ignore = "slow (minutes): SAC on Pendulum, three seeds"]
    fn pendulum_median_of_three_seeds_reaches_minus_250_in_20k_steps() {
        // One libtorch thread per seed: the three seeds run side by side.
        tch::set_num_threads(1);
        let steps = std::env::var("BLENDLAB_PENDULUM_STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(20_000);
        let handles: Vec<_> = (0..3).map(|seed| std::thread::spawn(move || pendulum(seed, steps))).collect();
        let mut returns: Vec<f64> = handles.into_iter().map(|h| h.join().expect("seed thread")).collect();
        eprintln!("pendulum returns after {steps} steps: {returns:?}");
        returns.sort_by(f64::total_cmp);
        assert!(returns[1] >= -250.0, "median {} of {returns:?}", returns[1]);
    }

    #[test]
    fn a_redq_ensemble_learns_the_identity_task_too() {
        let config = SacConfig { critics: 10, target_critics: 2, ..identity_config(1) };
        let mut agent = Sac::new(config, Device::Cpu).expect("agent");
        let mut task = IdentityTask::new(1);
        crate::probes::train_on_identity(&mut agent, &mut task, 400).expect("train");
        let mut eval = IdentityTask::new(1001);
        let mut total = 0.0;
        for _ in 0..5 * eval.episode_steps {
            let a = agent.act_deterministic(&[eval.obs()]).expect("act");
            total += f64::from(eval.step(a[0]).reward);
        }
        assert!(total / 5.0 > 90.0, "REDQ mean episode reward {}", total / 5.0);
        assert_eq!(agent.q_values(&[0.0], &[0.0]).expect("q").len(), 10);
        assert!(Sac::new(SacConfig { critics: 2, target_critics: 3, ..Default::default() }, Device::Cpu).is_err());
    }

    /// A contextual bandit: +1 is right when the observation is positive, -1 otherwise.
    fn train_sign_task(seed: u64, steps: u32) -> Sac {
        let config =
            SacConfig { action_space: ActionSpace::Binary, learning_starts_steps: 20, ..identity_config(seed) };
        let mut agent = Sac::new(config, Device::Cpu).expect("agent");
        let mut rng = Rng::new(seed + 50);
        let mut obs = [rng.uniform(-1.0, 1.0) as f32];
        for _ in 0..steps {
            let action = agent.act(&obs).expect("act");
            assert!(action == [1.0] || action == [-1.0], "a binary action is -1 or +1: {action:?}");
            let next = [rng.uniform(-1.0, 1.0) as f32];
            let reward = if action[0] * obs[0] > 0.0 { 1.0 } else { 0.0 };
            let t =
                Transition { obs: &obs, action: &action, reward, next_obs: &next, terminated: false, truncated: false };
            agent.observe(t).expect("observe");
            obs = next;
        }
        agent
    }

    /// A bandit with a sure deviation and a doubtful one: where the observation is positive, +1
    /// pays 1 (sd 0.1) against -1's 0; where it is negative, +1 pays 0.05 (sd 1.5), better on
    /// average by less than its noise can show in a few hundred pulls.
    fn train_doubtful_task(pessimism: f64) -> Sac {
        let config = SacConfig {
            action_space: ActionSpace::Binary,
            learning_starts_steps: 20,
            critics: 6,
            target_critics: 2,
            bootstrap_critics: pessimism > 0.0,
            deviation_pessimism: pessimism,
            gamma: 0.0,
            ..identity_config(3)
        };
        let mut agent = Sac::new(config, Device::Cpu).expect("agent");
        let mut rng = Rng::new(77);
        for _ in 0..400 {
            let obs = [if rng.bernoulli(0.5) { 0.5 } else { -0.5 }];
            let action = agent.act(&obs).expect("act");
            let reward = match (action[0] > 0.0, obs[0] > 0.0) {
                (false, _) => 0.0,
                (true, true) => 1.0 + 0.1 * rng.normal(),
                (true, false) => 0.05 + 1.5 * rng.normal(),
            } as f32;
            let t =
                Transition { obs: &obs, action: &action, reward, next_obs: &obs, terminated: false, truncated: false };
            agent.observe(t).expect("observe");
        }
        agent
    }

    #[test]
    fn a_pessimistic_binary_agent_deviates_only_where_the_data_shows_it_pays() {
        let agent = train_doubtful_task(1.0);
        assert_eq!(agent.act_deterministic(&[0.5]).expect("act"), vec![1.0], "the sure deviation is taken");
        assert_eq!(agent.act_deterministic(&[-0.5]).expect("act"), vec![-1.0], "the doubtful one is not");
        let plain = train_doubtful_task(0.0);
        assert_eq!(plain.act_deterministic(&[0.5]).expect("act"), vec![1.0]);
        let bad = |c: SacConfig| Sac::new(c, Device::Cpu).expect_err("refused").to_string();
        let pessimistic = SacConfig { deviation_pessimism: 1.0, critics: 4, ..Default::default() };
        assert!(bad(pessimistic.clone()).contains("binary"), "continuous");
        let two = SacConfig { action_space: ActionSpace::Binary, critics: 2, ..pessimistic };
        assert!(bad(two).contains("at least 3 critics"));
    }

    #[test]
    fn a_binary_agent_learns_a_contextual_choice_and_keeps_exploring() {
        for seed in 0..2 {
            let agent = train_sign_task(seed, 300);
            let grid: Vec<f32> = (1..=20).flat_map(|i| [i as f32 / 20.0, -(i as f32) / 20.0]).collect();
            let right = grid.iter().filter(|&&x| agent.act_deterministic(&[x]).expect("act")[0] * x > 0.0).count();
            assert!(right >= 38, "seed {seed}: {right} of 40 right");
            // The temperature holds the entropy near its target: never a certain choice.
            let obs = Tensor::from_slice(&[0.9_f32]).view([1, 1]);
            let p = agent.actor.binary_probability(&obs)[0];
            assert!((0.5..0.999).contains(&p), "seed {seed}: P(+1 | 0.9) = {p}");
        }
    }

    #[test]
    fn binary_actions_are_stored_as_the_decision_taken() {
        let config = SacConfig { action_space: ActionSpace::Binary, learning_starts_steps: 1000, ..identity_config(0) };
        let mut agent = Sac::new(config, Device::Cpu).expect("agent");
        for a in [0.3_f32, -0.2, 0.0] {
            let t = Transition {
                obs: &[0.0],
                action: &[a],
                reward: 0.0,
                next_obs: &[0.0],
                terminated: false,
                truncated: false,
            };
            agent.observe(t).expect("observe");
        }
        let batch = agent.replay().sample(3, &mut Rng::new(1), Device::Cpu).expect("sample");
        let mut stored = Vec::<f32>::try_from(batch.actions.flatten(0, -1)).expect("actions");
        stored.sort_by(f32::total_cmp);
        assert!(stored.iter().all(|a| *a == 1.0 || *a == -1.0), "{stored:?}");
        assert!(
            Sac::new(SacConfig { act_dim: 2, action_space: ActionSpace::Binary, ..Default::default() }, Device::Cpu)
                .is_err()
        );
    }

    #[test]
    fn privileged_values_reach_the_critics_and_never_the_policy() {
        let config = SacConfig {
            obs_dim: 1,
            privileged_dim: 1,
            action_space: ActionSpace::Binary,
            learning_starts_steps: 20,
            ..identity_config(4)
        };
        let mut agent = Sac::new(config, Device::Cpu).expect("agent");
        let mut rng = Rng::new(40);
        // The privileged value is the truth; the policy's observation is a noisy copy of it.
        let draw = |rng: &mut Rng| {
            let truth = if rng.bernoulli(0.5) { 1.0_f32 } else { -1.0 };
            [truth * 0.5 + rng.uniform(-0.4, 0.4) as f32, truth]
        };
        let mut stored = draw(&mut rng);
        for _ in 0..300 {
            let action = agent.act(&stored).expect("act");
            let reward = if action[0] * stored[1] > 0.0 { 1.0 } else { 0.0 };
            let next = draw(&mut rng);
            let t = Transition {
                obs: &stored,
                action: &action,
                reward,
                next_obs: &next,
                terminated: false,
                truncated: false,
            };
            agent.observe(t).expect("observe");
            stored = next;
        }
        assert_eq!(agent.act_deterministic(&[0.5]).expect("act"), vec![1.0]);
        assert_eq!(agent.act_deterministic(&[-0.5]).expect("act"), vec![-1.0]);
        assert_eq!(
            agent.act_deterministic(&[0.5, -1.0]).expect("act"),
            vec![1.0],
            "the policy ignores the privileged value"
        );
        assert!(agent.act_deterministic(&[0.0; 3]).is_err());
        assert!(agent.q_values(&[0.5], &[1.0]).is_err(), "the critics read the privileged value too");
        let q =
            |obs: [f32; 2], a: f32| agent.q_values(&obs, &[a]).expect("q").into_iter().fold(f64::INFINITY, f64::min);
        assert!(q([0.1, 1.0], 1.0) > q([0.1, -1.0], 1.0), "the critics learnt from the truth");
        let policy =
            crate::snapshot::Policy::from_snapshot(&agent.policy_snapshot(), 1, 1, Device::Cpu).expect("snapshot");
        assert_eq!(policy.act(&[0.5]).expect("act"), vec![1.0]);
    }

    #[test]
    fn squashed_actions_stay_in_bounds_and_logp_is_finite() {
        let agent = Sac::new(SacConfig { obs_dim: 3, act_dim: 2, hidden: vec![16], ..Default::default() }, Device::Cpu)
            .expect("agent");
        let mut rng = Rng::new(1);
        let obs = normal(&mut rng, 64, 3) * 10.0;
        let noise = normal(&mut rng, 64, 2) * 5.0;
        let (a, logp) = agent.actor.sample(&obs, &noise);
        assert!(a.abs().max().double_value(&[]) <= 1.0);
        assert!(logp.isfinite().all().int64_value(&[]) == 1);
    }

    #[test]
    fn bad_configurations_and_observations_are_errors() {
        assert!(Sac::new(SacConfig { gamma: 1.5, ..Default::default() }, Device::Cpu).is_err());
        let mut agent =
            Sac::new(SacConfig { learning_starts_steps: 0, ..Default::default() }, Device::Cpu).expect("agent");
        let err = agent.act(&[0.0; 3]).expect_err("7 expected");
        assert!(err.to_string().contains("3 values"), "{err}");
    }
}
