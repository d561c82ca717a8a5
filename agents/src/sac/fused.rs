//! The continuous SAC gradient step on CPU with its gradients written out by hand instead of
//! recorded by autograd, on host memory: every product through `dense` (`host_net`), libtorch
//! left only the optimisers' and the Polyak step's updates of the flat buffers.
//!
//! Why: at the study's shapes (two critics of [64, 64], batch 128) a step is some 40 small
//! products and twice as many operations on `[batch, act_dim]` tensors that cost far more to
//! dispatch than to compute; and libtorch's products are MKL's, whose rounding differs between
//! its kernel branches, so the paper and calibrated learners' numbers depended on the CPU.
//! `dense`'s give one sequence of f32 operations per output on every CPU.
//!
//! The formulas are the ones autograd differentiates (`Actor::sample`, `critic_step`, the actor
//! loss), in f32 and in its order, so the two paths agree to rounding:
//! `the_fused_step_matches_autograd` checks gradients and losses. Every random draw is the
//! autograd step's, in its order. CUDA keeps autograd: host loops there would be device round
//! trips.

use tch::Device;

use super::host_net::{
    HostNet, Tape, leading_columns, read_actor, read_ensemble, read_members, side_by_side, write_actor_gradients,
    write_ensemble_gradients,
};
use super::state::{LOG_STD_MAX, LOG_STD_MIN, Sac, SacError, SacLosses};
use crate::nets::normal_values;

/// Whether this agent's step can take a fused path (this one for continuous actions,
/// `binary_fused`'s for binary): CPU, at least one hidden layer, biases everywhere (what
/// `Sac::new` builds).
pub(super) fn supports(sac: &Sac) -> bool {
    sac.device == Device::Cpu
        && !sac.config.hidden.is_empty()
        && sac.actor.body.layers().iter().chain([&sac.actor.mean, &sac.actor.log_std]).all(|l| l.bs.is_some())
}

/// PyTorch's softplus (beta 1, threshold 20) and the factor its backward multiplies by.
fn softplus(x: f32) -> f32 {
    if x > 20.0 { x } else { x.exp().ln_1p() }
}
fn softplus_slope(x: f32) -> f32 {
    if x > 20.0 {
        1.0
    } else {
        let z = x.exp();
        z / (z + 1.0)
    }
}

/// The actor's heads for every row of its tape: the mean, and `log_std` before its clamp.
struct Heads {
    mean: Vec<f32>,
    log_std_raw: Vec<f32>,
}

impl Heads {
    /// From the joined last layer of [`read_actor`]`(.., [mean, log_std])`.
    fn split(tape: &Tape, act_dim: usize) -> Self {
        let (mut mean, mut log_std_raw) = (Vec::new(), Vec::new());
        for row in tape.last().chunks_exact(2 * act_dim) {
            mean.extend_from_slice(&row[..act_dim]);
            log_std_raw.extend_from_slice(&row[act_dim..]);
        }
        Self { mean, log_std_raw }
    }
}

/// A reparameterised squashed-Gaussian sample, as `Actor::sample` computes it, and what its
/// backward pass needs.
struct Squashed {
    pre_tanh: Vec<f32>,
    action: Vec<f32>,
    /// One per row.
    logp: Vec<f32>,
    std: Vec<f32>,
    noise: Vec<f32>,
    /// Per value: whether `log_std` lay within its clamp (else its gradient is zero).
    in_range: Vec<bool>,
}

/// The sample for rows `first..first + noise.len() / act_dim` of the tape.
fn squash(tape: &Heads, first: usize, noise: Vec<f32>, act_dim: usize) -> Squashed {
    let half_log_two_pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let n = noise.len();
    let (mut pre_tanh, mut action) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let (mut std, mut in_range) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let mut logp = Vec::with_capacity(n / act_dim.max(1));
    for (r, row_noise) in noise.chunks_exact(act_dim).enumerate() {
        let (mut gaussian, mut correction) = (0.0_f32, 0.0_f32);
        for (j, &eps) in row_noise.iter().enumerate() {
            let i = (first + r) * act_dim + j;
            let raw = tape.log_std_raw[i];
            let log_std = raw.clamp(LOG_STD_MIN as f32, LOG_STD_MAX as f32);
            let s = log_std.exp();
            let u = tape.mean[i] + s * eps;
            gaussian += eps * eps * -0.5 - log_std - half_log_two_pi as f32;
            correction += softplus(-u * 2.0) + u - std::f32::consts::LN_2;
            pre_tanh.push(u);
            action.push(u.tanh());
            std.push(s);
            in_range.push((LOG_STD_MIN as f32..=LOG_STD_MAX as f32).contains(&raw));
        }
        logp.push(gaussian + correction * 2.0);
    }
    Squashed { pre_tanh, action, logp, std, noise, in_range }
}

/// Gradients of the mean and raw log-std heads from dL/d(action) and dL/d(logp) (one per row).
fn squash_backward(s: &Squashed, d_action: &[f32], d_logp: &[f32], act_dim: usize) -> (Vec<f32>, Vec<f32>) {
    let n = s.action.len();
    let (mut d_mean, mut d_log_std) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for i in 0..n {
        let (a, g_logp) = (s.action[i], d_logp[i / act_dim]);
        // tanh's backward reads its output and softplus's its input, -2u, as autograd's do.
        let slope = softplus_slope(-s.pre_tanh[i] * 2.0);
        let d_u = d_action[i] * (1.0 - a * a) + g_logp * 2.0 * (1.0 - 2.0 * slope);
        d_mean.push(d_u);
        d_log_std.push(if s.in_range[i] { d_u * s.noise[i] * s.std[i] - g_logp } else { 0.0 });
    }
    (d_mean, d_log_std)
}

/// dL/d(action) `[B, act_dim]`, summed over the critics in their order, for dL/dQ `d_q`
/// (`[N][B]`); the critics' weights get no gradient (the actor's loss needs dQ/da only).
fn action_gradient(critics: &[HostNet], tapes: &[Tape], d_q: &[f32], rows: usize, act_dim: usize) -> Vec<f32> {
    let mut d_action = vec![0.0_f32; rows * act_dim];
    for (k, (net, tape)) in critics.iter().zip(tapes).enumerate() {
        let d_input = net.input_gradient(tape, &d_q[k * rows..(k + 1) * rows], rows);
        let width = d_input.len() / rows;
        for (d, row) in d_action.chunks_exact_mut(act_dim).zip(d_input.chunks_exact(width)) {
            for (d, &g) in d.iter_mut().zip(&row[width - act_dim..]) {
                *d += g;
            }
        }
    }
    d_action
}

impl Sac {
    pub(super) fn fused_gradient_step(&mut self) -> Result<SacLosses, SacError> {
        let (rows, act_dim) = (self.config.batch_size, self.config.act_dim);
        let (stored_dim, obs_dim) = (self.config.obs_dim + self.config.privileged_dim, self.config.obs_dim);
        let batch = self.replay.sample_rows(rows, &mut self.rng)?;
        let noise = normal_values(&mut self.rng, rows * act_dim);
        let next_noise = normal_values(&mut self.rng, rows * act_dim);
        let target_entropy = self.config.target_entropy.unwrap_or(-(act_dim as f64));

        tch::no_grad(|| {
            // Both passes of the actor before its update, as one: the observations, then the
            // next observations.
            let actor = read_actor(&self.actor, &[&self.actor.mean, &self.actor.log_std]);
            let mut actor_obs = leading_columns(&batch.obs, stored_dim, obs_dim);
            actor_obs.extend(leading_columns(&batch.next_obs, stored_dim, obs_dim));
            let actor_tape = actor.forward(&actor_obs, 2 * rows);
            let heads = Heads::split(&actor_tape, act_dim);
            let pi = squash(&heads, 0, noise, act_dim);
            let mean_logp_term = pi.logp.iter().map(|&l| f64::from(l) + target_entropy).sum::<f64>() / rows as f64;
            let (alpha, alpha_loss) =
                tch::with_grad(|| self.temperature_step(|log_alpha| -(log_alpha * mean_logp_term)));
            let alpha_value = alpha.double_value(&[]) as f32;

            let subset = self.target_subset_indices().unwrap_or_else(|| (0..self.config.critics).collect());
            let next = squash(&heads, rows, next_noise, act_dim);
            let next_input = side_by_side(&batch.next_obs, stored_dim, &next.action, act_dim, rows);
            let next_q: Vec<Vec<f32>> = read_members(&self.target, &subset)
                .iter()
                .map(|target| target.forward(&next_input, rows).into_last())
                .collect();
            let gamma = self.config.gamma as f32;
            let target: Vec<f32> = (0..rows)
                .map(|r| {
                    let q = next_q.iter().map(|q| q[r]).fold(f32::INFINITY, f32::min);
                    batch.rewards[r] + (1.0 - batch.terminated[r]) * gamma * (q - alpha_value * next.logp[r])
                })
                .collect();

            let input = side_by_side(&batch.obs, stored_dim, &batch.actions, act_dim, rows);
            let mut critic_loss = 0.0_f64;
            let gradients: Vec<_> = read_ensemble(&self.critics)
                .iter()
                .map(|net| {
                    let tape = net.forward(&input, rows);
                    let d_q: Vec<f32> = tape
                        .last()
                        .iter()
                        .zip(&target)
                        .map(|(&q, &t)| {
                            let error = q - t;
                            critic_loss += f64::from(error * error) / rows as f64;
                            error / rows as f32
                        })
                        .collect();
                    net.backward(&input, &tape, d_q, rows)
                })
                .collect();
            write_ensemble_gradients(&self.critics, &gradients);
            self.critic_opt.step();

            let pi_input = side_by_side(&batch.obs, stored_dim, &pi.action, act_dim, rows);
            let critics = read_ensemble(&self.critics);
            let tapes: Vec<Tape> = critics.iter().map(|net| net.forward(&pi_input, rows)).collect();
            let q_pi: Vec<f32> = tapes.iter().flat_map(|t| t.last().iter().copied()).collect();
            let (q_pi, d_q_pi) = self.actor_value_and_weights(&q_pi, rows);
            let d_action = action_gradient(&critics, &tapes, &d_q_pi, rows, act_dim);
            let actor_loss =
                pi.logp.iter().zip(&q_pi).map(|(&l, &q)| f64::from(alpha_value * l - q)).sum::<f64>() / rows as f64;
            let d_logp = vec![alpha_value / rows as f32; rows];
            let (d_mean, d_log_std) = squash_backward(&pi, &d_action, &d_logp, act_dim);
            let d_heads: Vec<f32> = d_mean
                .chunks_exact(act_dim)
                .zip(d_log_std.chunks_exact(act_dim))
                .flat_map(|(m, s)| m.iter().chain(s).copied())
                .collect();
            let actor_gradients = actor.backward(&actor_obs, &actor_tape, d_heads, rows);
            write_actor_gradients(&self.actor, &[&self.actor.mean, &self.actor.log_std], &actor_gradients);
            self.actor_opt.step();
            self.polyak();
            self.gradient_steps += 1;
            Ok(SacLosses {
                critic: critic_loss * 0.5,
                actor: actor_loss,
                alpha: alpha_loss.double_value(&[]),
                alpha_value: f64::from(alpha_value),
            })
        })
    }

    /// The value the actor climbs per row (`actor_q`'s) and dL/dQ `[N, B]` for the loss
    /// `-mean(value)`: the twin minimum's gradient split evenly between ties, as `amin`'s
    /// backward does, or an ensemble mean's.
    fn actor_value_and_weights(&self, q: &[f32], rows: usize) -> (Vec<f32>, Vec<f32>) {
        let n = self.config.critics;
        let mut weights = vec![0.0_f32; n * rows];
        let scale = -1.0 / rows as f32;
        let values = (0..rows)
            .map(|r| {
                let column = || (0..n).map(|k| q[k * rows + r]);
                if n == 2 {
                    let low = column().fold(f32::INFINITY, f32::min);
                    let ties = column().filter(|&v| v == low).count() as f32;
                    for k in 0..n {
                        if q[k * rows + r] == low {
                            weights[k * rows + r] = scale / ties;
                        }
                    }
                    low
                } else {
                    for k in 0..n {
                        weights[k * rows + r] = scale / n as f32;
                    }
                    column().sum::<f32>() / n as f32
                }
            })
            .collect();
        (values, weights)
    }
}

#[cfg(test)]
pub(super) mod tests {
    use blendlab_env::rng::Rng;
    use tch::Device;

    use crate::replay::Transition;
    use crate::sac::{Sac, SacConfig};

    /// An agent with 600 transitions of random data whose rewards depend on the action, so that
    /// every gradient is non-trivial.
    pub(in crate::sac) fn filled(config: &SacConfig) -> Sac {
        let mut agent = Sac::new(config.clone(), Device::Cpu).expect("agent");
        let mut rng = Rng::new(11);
        let stored = config.obs_dim + config.privileged_dim;
        for i in 0..600 {
            let obs: Vec<f32> = (0..stored).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
            let next: Vec<f32> = (0..stored).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
            let action: Vec<f32> = (0..config.act_dim).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
            let reward = obs[0] * action[0] - 0.1 * action.iter().map(|a| a * a).sum::<f32>();
            let t = Transition {
                obs: &obs,
                action: &action,
                reward,
                next_obs: &next,
                terminated: i % 37 == 0,
                truncated: false,
            };
            agent.replay_push(t).expect("push");
        }
        agent
    }

    fn gradients(agent: &Sac) -> Vec<(String, Vec<f32>)> {
        let mut out = Vec::new();
        for (label, vs) in [("actor", &agent.actor_vs), ("critic", &agent.critic_vs)] {
            let mut named: Vec<_> = vs.variables().into_iter().collect();
            named.sort_by(|a, b| a.0.cmp(&b.0));
            for (name, p) in named {
                out.push((format!("{label}.{name}"), crate::sac::host_net::host(&p.grad())));
            }
        }
        out
    }

    fn close(a: f64, b: f64, relative: f64) -> bool {
        (a - b).abs() <= relative * a.abs().max(b.abs()) + 1e-6
    }

    /// Six steps of each config, fused against autograd: losses (and the temperature) to
    /// rounding, and every gradient of the first step; a parameter `unread` names must have none
    /// on either side.
    pub(in crate::sac) fn matches_autograd(configs: &[SacConfig], unread: impl Fn(&str) -> bool) {
        for (c, config) in configs.iter().enumerate() {
            let mut fused = filled(config);
            let mut reference = filled(config);
            assert!(fused.fused_step, "config {c}: the fused step applies on CPU");
            reference.use_autograd_step();
            for step in 0..6 {
                let (f, r) = (fused.update(1).expect("fused")[0], reference.update(1).expect("autograd")[0]);
                let tolerance = if step == 0 { 1e-5 } else { 1e-3 };
                for (what, a, b) in [
                    ("critic", f.critic, r.critic),
                    ("actor", f.actor, r.actor),
                    ("alpha", f.alpha, r.alpha),
                    ("temperature", f.alpha_value, r.alpha_value),
                ] {
                    assert!(close(a, b, tolerance), "config {c} step {step}: {what} loss {a} against autograd's {b}");
                }
                if step == 0 {
                    for ((name, a), (_, b)) in gradients(&fused).into_iter().zip(gradients(&reference)) {
                        let scale = b.iter().fold(0.0_f32, |m, v| m.max(v.abs()));
                        let worst = a.iter().zip(&b).fold(0.0_f32, |m, (x, y)| m.max((x - y).abs()));
                        if unread(&name) {
                            assert!(scale == 0.0 && worst == 0.0, "config {c}: {name}, never read, has a gradient");
                            continue;
                        }
                        assert!(scale > 0.0, "config {c}: {name} has no gradient");
                        assert!(worst <= 1e-4 * scale, "config {c}: {name} differs by {worst} (largest {scale})");
                    }
                }
            }
            assert_eq!(fused.gradient_steps(), reference.gradient_steps());
        }
    }

    #[test]
    fn the_fused_step_matches_autograd() {
        let base = SacConfig { batch_size: 64, ..Default::default() };
        let configs = [
            base.clone(),
            SacConfig { act_dim: 2, hidden: vec![32], ..base.clone() },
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
        matches_autograd(&configs, |_| false);
    }
}
