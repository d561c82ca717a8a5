//! The binary SAC gradient step on host memory: every product through `dense`, every gradient
//! written out by hand, libtorch left only the optimisers' updates of the flat buffers.
//!
//! Why: at the study's shapes (ten critics of [64, 64], batch 128) the autograd step spent about
//! 70% of its time in MKL's COMPATIBLE GEMM (SSE2 code, the one MKL branch pinned to agree on
//! every CPU) and most of the rest dispatching some 200 operations on tensors of a few thousand
//! values. `dense`'s products give one sequence of f32 operations per output on every CPU, so
//! this step's numbers depend on the study file alone, whichever kernels the CPU runs them on.
//!
//! The formulas are the ones autograd differentiates in `binary_gradient_step`, in its order of
//! updates (temperature, critics, then the actor against the updated critics) and with its random
//! draws in their order, so the two agree to rounding: `the_binary_step_matches_autograd` checks
//! losses and gradients.

use super::bootstrap;
use super::host_net::{
    LayerGradient, leading_columns, read_actor, read_ensemble, read_members, side_by_side, write_actor_gradients,
    write_ensemble_gradients,
};
use super::state::{BINARY_TARGET_ENTROPY, Sac, SacError, SacLosses};

/// PyTorch's log_sigmoid: min(x, 0) - log1p(exp(-|x|)).
fn log_sigmoid(x: f32) -> f32 {
    x.min(0.0) - (-x.abs()).exp().ln_1p()
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Rows of `obs` (width `width`) with one action column of `action`.
fn with_action(obs: &[f32], width: usize, action: f32, rows: usize) -> Vec<f32> {
    side_by_side(obs, width, &vec![action; rows], 1, rows)
}

impl Sac {
    pub(super) fn binary_fused_step(&mut self) -> Result<SacLosses, SacError> {
        let batch = self.replay.sample_rows(self.config.batch_size, &mut self.rng)?;
        let (rows, critics) = (batch.rows, self.config.critics);
        let (stored_dim, obs_dim) = (self.config.obs_dim + self.config.privileged_dim, self.config.obs_dim);
        let counts = self.config.bootstrap_critics.then(|| bootstrap::counts(&batch, critics, self.config.seed));
        let target_entropy = self.config.target_entropy.unwrap_or(BINARY_TARGET_ENTROPY);

        tch::no_grad(|| {
            // Both passes of the actor before its update, as one: the observations, then the
            // next observations.
            let actor = read_actor(&self.actor, &[&self.actor.mean]);
            let mut actor_input = leading_columns(&batch.obs, stored_dim, obs_dim);
            actor_input.extend(leading_columns(&batch.next_obs, stored_dim, obs_dim));
            let actor_tape = actor.forward(&actor_input, 2 * rows);
            let logit = actor_tape.last();
            let log_probs: Vec<(f32, f32)> = logit.iter().map(|&l| (log_sigmoid(l), log_sigmoid(-l))).collect();

            let mean_entropy_term = log_probs[..rows]
                .iter()
                .map(|&(plus, minus)| f64::from(-(plus.exp() * plus + minus.exp() * minus)) - target_entropy)
                .sum::<f64>()
                / rows as f64;
            let (alpha, alpha_loss) =
                tch::with_grad(|| self.temperature_step(|log_alpha| log_alpha * mean_entropy_term));
            let alpha_value = alpha.double_value(&[]) as f32;

            let subset = self.target_subset_indices().unwrap_or_else(|| (0..critics).collect());
            let targets = read_members(&self.target, &subset);
            let [next_plus, next_minus] = [1.0, -1.0].map(|a| {
                let input = with_action(&batch.next_obs, stored_dim, a, rows);
                let q: Vec<Vec<f32>> = targets.iter().map(|target| target.forward(&input, rows).into_last()).collect();
                (0..rows).map(|r| q.iter().map(|q| q[r]).fold(f32::INFINITY, f32::min)).collect::<Vec<f32>>()
            });
            let gamma = self.config.gamma as f32;
            let target: Vec<f32> = (0..rows)
                .map(|r| {
                    let (plus, minus) = log_probs[rows + r];
                    let value = |logp: f32, q: f32| logp.exp() * (q - alpha_value * logp);
                    let next_v = value(plus, next_plus[r]) + value(minus, next_minus[r]);
                    batch.rewards[r] + (1.0 - batch.terminated[r]) * gamma * next_v
                })
                .collect();

            let nets = read_ensemble(&self.critics);
            let input = side_by_side(&batch.obs, stored_dim, &batch.actions, 1, rows);
            let mut critic_loss = 0.0_f64;
            let gradients: Vec<Vec<LayerGradient>> = nets
                .iter()
                .enumerate()
                .map(|(k, net)| {
                    let tape = net.forward(&input, rows);
                    let (mut loss, mut d_q) = (0.0_f64, Vec::with_capacity(rows));
                    for (r, (&q, &t)) in tape.last().iter().zip(&target).enumerate() {
                        let weight = counts.as_ref().map_or(1.0, |c| c[k * rows + r]);
                        let error = q - t;
                        loss += f64::from(error * error * weight);
                        d_q.push(weight * error / rows as f32);
                    }
                    critic_loss += loss / rows as f64;
                    net.backward(&input, &tape, d_q, rows)
                })
                .collect();
            write_ensemble_gradients(&self.critics, &gradients);
            self.critic_opt.step();

            let nets = read_ensemble(&self.critics);
            let [all_plus, all_minus] = [1.0, -1.0].map(|a| {
                let input = with_action(&batch.obs, stored_dim, a, rows);
                nets.iter().map(|net| net.forward(&input, rows).into_last()).collect::<Vec<Vec<f32>>>()
            });
            let (q_plus, q_minus) = self.binary_actor_values(&all_plus, &all_minus, rows);

            let mut actor_loss = 0.0_f64;
            let d_logit: Vec<f32> = (0..rows)
                .map(|r| {
                    let (lp_plus, lp_minus) = log_probs[r];
                    let (p_plus, p_minus) = (lp_plus.exp(), lp_minus.exp());
                    let (v_plus, v_minus) = (alpha_value * lp_plus - q_plus[r], alpha_value * lp_minus - q_minus[r]);
                    actor_loss += f64::from(p_plus * v_plus + p_minus * v_minus);
                    // Through p = exp(logp) and logp = log_sigmoid(+-logit), as autograd goes.
                    let scale = 1.0 / rows as f32;
                    let d_lp_plus = p_plus * alpha_value * scale + v_plus * scale * p_plus;
                    let d_lp_minus = p_minus * alpha_value * scale + v_minus * scale * p_minus;
                    let l = logit[r];
                    d_lp_plus * sigmoid(-l) - d_lp_minus * sigmoid(l)
                })
                .collect();
            let actor_gradients = actor.backward(&actor_input, &actor_tape, d_logit, rows);
            self.write_binary_actor_gradients(&actor_gradients);
            self.actor_opt.step();
            self.polyak();
            self.gradient_steps += 1;
            Ok(SacLosses {
                critic: critic_loss * 0.5,
                actor: actor_loss / rows as f64,
                alpha: alpha_loss.double_value(&[]),
                alpha_value: f64::from(alpha_value),
            })
        })
    }

    /// The values the binary actor weighs its two actions by, per row, from every critic's
    /// `[N][B]` values: `binary_gradient_step`'s rule.
    fn binary_actor_values(&self, plus: &[Vec<f32>], minus: &[Vec<f32>], rows: usize) -> (Vec<f32>, Vec<f32>) {
        let n = plus.len() as f32;
        let mean = |q: &[Vec<f32>], r: usize| q.iter().map(|q| q[r]).sum::<f32>() / n;
        let low = |q: &[Vec<f32>], r: usize| q.iter().map(|q| q[r]).fold(f32::INFINITY, f32::min);
        let kappa = self.config.deviation_pessimism as f32;
        (0..rows)
            .map(|r| {
                if kappa > 0.0 {
                    // The first action's value at its lower confidence bound against the
                    // second's: the spread over critics of its advantage (the sample deviation,
                    // as `std_dim(0, true, ..)`).
                    let advantages: Vec<f32> = plus.iter().zip(minus).map(|(p, m)| p[r] - m[r]).collect();
                    let centre = advantages.iter().sum::<f32>() / n;
                    let spread =
                        (advantages.iter().map(|a| (a - centre) * (a - centre)).sum::<f32>() / (n - 1.0)).sqrt();
                    (mean(plus, r) - spread * kappa, mean(minus, r))
                } else if plus.len() == 2 {
                    (low(plus, r), low(minus, r))
                } else {
                    (mean(plus, r), mean(minus, r))
                }
            })
            .unzip()
    }

    /// The body's and the mean head's gradients into the actor's buffers; the log-std head,
    /// which a binary policy never reads, gets zero.
    fn write_binary_actor_gradients(&self, gradients: &[LayerGradient]) {
        write_actor_gradients(&self.actor, &[&self.actor.mean], gradients);
        let _ = self.actor.log_std.ws.grad().zero_();
        if let Some(b) = &self.actor.log_std.bs {
            let _ = b.grad().zero_();
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::sac::fused::tests::{filled, matches_autograd};
    use crate::sac::{ActionSpace, SacConfig};

    #[test]
    fn the_binary_step_matches_autograd() {
        let base = SacConfig { action_space: ActionSpace::Binary, batch_size: 64, ..Default::default() };
        // The study's recommended learner, the paper's (twin critics), an ensemble's mean, a
        // privileged critic, a fixed temperature.
        let configs = [
            SacConfig {
                critics: 10,
                target_critics: 2,
                bootstrap_critics: true,
                deviation_pessimism: 0.5,
                hidden: vec![64, 64],
                batch_size: 128,
                gamma: 0.5,
                initial_alpha: 0.1,
                ..base.clone()
            },
            base.clone(),
            SacConfig { critics: 5, target_critics: 5, hidden: vec![32], ..base.clone() },
            SacConfig {
                obs_dim: 4,
                privileged_dim: 3,
                critics: 5,
                target_critics: 2,
                hidden: vec![48, 40],
                ..base.clone()
            },
            SacConfig { fixed_alpha: Some(0.2), gamma: 0.9, ..base.clone() },
        ];
        // The log-std head: a binary policy never reads it.
        matches_autograd(&configs, |name| name.contains("log_std"));
    }

    #[test]
    fn the_binary_step_is_the_same_from_the_same_seed() {
        let config = SacConfig {
            action_space: ActionSpace::Binary,
            critics: 10,
            bootstrap_critics: true,
            deviation_pessimism: 0.5,
            hidden: vec![64, 64],
            batch_size: 128,
            ..Default::default()
        };
        let run = || {
            let mut agent = filled(&config);
            let losses = agent.update(20).expect("steps");
            let probe = agent.q_values(&[0.3; 7], &[1.0]).expect("probe");
            (losses.iter().map(|l| (l.critic.to_bits(), l.actor.to_bits())).collect::<Vec<_>>(), probe)
        };
        assert_eq!(run(), run());
    }
}
