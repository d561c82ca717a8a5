//! The continuous SAC gradient step on CPU with its gradients written out by hand instead of
//! recorded by autograd.
//!
//! Why: at the study's shapes (batch 256, hidden [256, 256]) the matrix products took about 60%
//! of an autograd step. Most of the rest was per-operation cost: recording the graph, running
//! its engine, accumulating each gradient into the flat buffer, and some 40 operations on
//! `[batch, act_dim]` tensors (the squashed Gaussian, its log-probability, the losses) that
//! cost far more to dispatch than to compute. Here the products and the `[batch, hidden]` passes
//! stay libtorch operations, writing straight into the flat gradient buffers, and everything of
//! width `act_dim` or 1 is a loop over host memory.
//!
//! The formulas are the ones autograd differentiates (`Actor::sample`, `critic_step`, the actor
//! loss), in f32 and in its order, so the two paths agree to rounding:
//! `the_fused_step_matches_autograd` checks gradients and losses. Every random draw is the
//! autograd step's, in its order. CUDA keeps autograd: host loops there would be device round
//! trips.

use tch::{Device, Kind, Tensor};

use super::state::{Actor, CriticEnsemble, LOG_STD_MAX, LOG_STD_MIN, Sac, SacError, SacLosses};
use crate::nets::normal_values;

/// Whether this agent's step can take a fused path (this one for continuous actions,
/// `binary_fused`'s for binary): CPU, at least one hidden layer, biases everywhere (what
/// `Sac::new` builds).
pub(super) fn supports(sac: &Sac) -> bool {
    sac.device == Device::Cpu
        && !sac.config.hidden.is_empty()
        && sac.actor.body.layers().iter().chain([&sac.actor.mean, &sac.actor.log_std]).all(|l| l.bs.is_some())
}

fn tensor(values: &[f32], rows: usize, cols: usize) -> Tensor {
    Tensor::from_slice(values).view([rows as i64, cols as i64])
}

/// The values of a contiguous f32 CPU tensor.
pub(super) fn host(t: &Tensor) -> Vec<f32> {
    let n = t.numel();
    let mut out = vec![0.0_f32; n];
    t.contiguous().copy_data(&mut out, n);
    out
}

/// Rows of `a` (width `wa`) beside rows of `b` (width `wb`): a critic's input.
pub(super) fn side_by_side(a: &[f32], wa: usize, b: &[f32], wb: usize, rows: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * (wa + wb));
    for r in 0..rows {
        out.extend_from_slice(&a[r * wa..(r + 1) * wa]);
        out.extend_from_slice(&b[r * wb..(r + 1) * wb]);
    }
    out
}

/// The first `keep` of every `width` values per row.
pub(super) fn leading_columns(values: &[f32], width: usize, keep: usize) -> Vec<f32> {
    if keep == width {
        return values.to_vec();
    }
    values.chunks_exact(width).flat_map(|row| &row[..keep]).copied().collect()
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

/// The actor's forward pass: the input of every body layer, the ReLU output the heads read,
/// and the heads' raw values (`log_std` before its clamp).
struct ActorTape {
    layer_inputs: Vec<Tensor>,
    features: Tensor,
    mean: Vec<f32>,
    log_std_raw: Vec<f32>,
}

fn linear(layer: &tch::nn::Linear, x: &Tensor) -> Tensor {
    match &layer.bs {
        Some(b) => b.addmm(x, &layer.ws.tr()),
        None => x.mm(&layer.ws.tr()),
    }
}

/// A head's output; one with a single output as a matrix-vector product (see `is_column`).
fn head(layer: &tch::nn::Linear, x: &Tensor) -> Tensor {
    match &layer.bs {
        Some(b) if layer.ws.size()[0] == 1 => b.addmv(x, &layer.ws.view([-1])),
        _ => linear(layer, x),
    }
}

fn actor_forward(actor: &Actor, obs: Tensor) -> ActorTape {
    let mut layer_inputs = Vec::with_capacity(actor.body.layers().len());
    let mut h = obs;
    for layer in actor.body.layers() {
        let mut z = linear(layer, &h);
        let _ = z.relu_();
        layer_inputs.push(std::mem::replace(&mut h, z));
    }
    let (mean, log_std_raw) = (host(&head(&actor.mean, &h)), host(&head(&actor.log_std, &h)));
    ActorTape { layer_inputs, features: h, mean, log_std_raw }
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
fn squash(tape: &ActorTape, first: usize, noise: Vec<f32>, act_dim: usize) -> Squashed {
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

/// Back-propagates the heads' gradients for the tape's first `rows` rows through the actor
/// into its gradient buffer.
fn actor_backward(actor: &Actor, tape: &ActorTape, d_mean: &[f32], d_log_std: &[f32], rows: usize, act_dim: usize) {
    let (d_mean, d_log_std) = (tensor(d_mean, rows, act_dim), tensor(d_log_std, rows, act_dim));
    let features = tape.features.narrow(0, 0, rows as i64);
    for (head, d) in [(&actor.mean, &d_mean), (&actor.log_std, &d_log_std)] {
        let _ = d.tr().mm_out(&head.ws.grad(), &features);
        if let Some(b) = &head.bs {
            let _ = d.sum_intlist_out(&b.grad(), [0_i64].as_slice(), false, Kind::Float);
        }
    }
    let mut d_h = d_mean.mm(&actor.mean.ws);
    let _ = d_h.addmm_(&d_log_std, &actor.log_std.ws);
    let _ = features.threshold_backward_grad_input(&d_h, &d_h, 0.0);
    let layers = actor.body.layers();
    for (i, layer) in layers.iter().enumerate().rev() {
        let input = &tape.layer_inputs[i].narrow(0, 0, rows as i64);
        let _ = d_h.tr().mm_out(&layer.ws.grad(), input);
        if let Some(b) = &layer.bs {
            let _ = d_h.sum_intlist_out(&b.grad(), [0_i64].as_slice(), false, Kind::Float);
        }
        if i > 0 {
            d_h = d_h.mm(&layer.ws);
            let _ = input.threshold_backward_grad_input(&d_h, &d_h, 0.0);
        }
    }
}

/// The critics' forward pass on `[B, D]` inputs: Q `[N, B, 1]` and every layer's input.
fn critic_forward(critics: &CriticEnsemble, input: &Tensor) -> (Tensor, Vec<Tensor>) {
    let n = critics.weights[0].size()[0];
    let mut layer_inputs = Vec::with_capacity(critics.weights.len());
    let mut h = input.unsqueeze(0).expand([n, -1, -1], false);
    let last = critics.weights.len() - 1;
    for (i, (w, b)) in critics.weights.iter().zip(&critics.biases).enumerate() {
        let mut z = if is_column(w) {
            (&h * w.transpose(1, 2)).sum_dim_intlist([-1_i64].as_slice(), true, Kind::Float) + b
        } else {
            b.baddbmm(&h, w, 1.0, 1.0)
        };
        if i < last {
            let _ = z.relu_();
        }
        layer_inputs.push(std::mem::replace(&mut h, z));
    }
    (h, layer_inputs)
}

/// A critic layer with one output (the Q head). As a batched product its matrices are
/// `[B, H] x [H, 1]`, which MKL runs at a twentieth of its rate (42 us at H = 256, two critics,
/// against 23 us for a product and a sum); so are its gradients, `[H, B] x [B, 1]` (51 us, where
/// `[1, B] x [B, H]` into the same memory takes 11) and `[B, 1] x [1, H]` (18 us, 12 broadcast).
fn is_column(weight: &Tensor) -> bool {
    weight.size().last() == Some(&1)
}

/// dL/d(last layer's input) for every layer from the top, calling `at_layer(i, input, d_z)`
/// with each layer's pre-activation gradient; stops below layer `lowest`.
fn critic_backward(
    critics: &CriticEnsemble,
    layer_inputs: &[Tensor],
    d_q: Tensor,
    lowest: usize,
    mut at_layer: impl FnMut(usize, &Tensor, &Tensor),
) -> Tensor {
    let mut d_z = d_q;
    for i in (lowest..critics.weights.len()).rev() {
        at_layer(i, &layer_inputs[i], &d_z);
        if i > lowest {
            let w = &critics.weights[i];
            d_z = if is_column(w) { &d_z * w.transpose(1, 2) } else { d_z.bmm(&w.transpose(1, 2)) };
            let _ = layer_inputs[i].threshold_backward_grad_input(&d_z, &d_z, 0.0);
        }
    }
    d_z
}

/// Writes the critics' weight and bias gradients for dL/dQ = `d_q`.
fn critic_weight_gradients(critics: &CriticEnsemble, layer_inputs: &[Tensor], d_q: Tensor) {
    let _ = critic_backward(critics, layer_inputs, d_q, 0, |i, input, d_z| {
        let (w, grad) = (&critics.weights[i], critics.weights[i].grad());
        if is_column(w) {
            // `[N, H, 1]` and `[N, 1, H]` are the same memory.
            let size = w.size();
            let _ = d_z.transpose(1, 2).bmm_out(&grad.view([size[0], 1, size[1]]), input);
        } else {
            let _ = input.transpose(1, 2).bmm_out(&grad, d_z);
        }
        let _ = d_z.sum_intlist_out(&critics.biases[i].grad(), [1_i64].as_slice(), true, Kind::Float);
    });
}

/// dL/d(action) `[B, act_dim]`, summed over the critics, for dL/dQ = `d_q`; the critics'
/// weights get no gradient (the actor's loss needs dQ/da only).
fn critic_action_gradient(critics: &CriticEnsemble, layer_inputs: &[Tensor], d_q: Tensor, act_dim: usize) -> Vec<f32> {
    let d_z = critic_backward(critics, layer_inputs, d_q, 0, |_, _, _| {});
    let w = &critics.weights[0];
    let action_rows = w.narrow(1, w.size()[1] - act_dim as i64, act_dim as i64);
    let per_critic = if act_dim == 1 {
        // A `[B, H] x [H, 1]` product again (see `is_column`).
        (&d_z * action_rows).sum_dim_intlist([-1_i64].as_slice(), true, Kind::Float)
    } else {
        d_z.bmm(&action_rows.transpose(1, 2))
    };
    host(&per_critic.sum_dim_intlist([0_i64].as_slice(), false, Kind::Float))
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
            let mut actor_obs = leading_columns(&batch.obs, stored_dim, obs_dim);
            actor_obs.extend(leading_columns(&batch.next_obs, stored_dim, obs_dim));
            let tape = actor_forward(&self.actor, tensor(&actor_obs, 2 * rows, obs_dim));
            let pi = squash(&tape, 0, noise, act_dim);
            let mean_logp_term = pi.logp.iter().map(|&l| f64::from(l) + target_entropy).sum::<f64>() / rows as f64;
            let (alpha, alpha_loss) =
                tch::with_grad(|| self.temperature_step(|log_alpha| -(log_alpha * mean_logp_term)));
            let alpha_value = alpha.double_value(&[]) as f32;

            let subset = self.target_subset_indices();
            let next = squash(&tape, rows, next_noise, act_dim);
            let next_input = tensor(
                &side_by_side(&batch.next_obs, stored_dim, &next.action, act_dim, rows),
                rows,
                stored_dim + act_dim,
            );
            let next_q = host(&critic_forward(&self.target, &next_input).0);
            let gamma = self.config.gamma as f32;
            let target: Vec<f32> = (0..rows)
                .map(|r| {
                    let q = match &subset {
                        Some(indices) => indices.iter().map(|&n| next_q[n * rows + r]).fold(f32::INFINITY, f32::min),
                        None => next_q.iter().skip(r).step_by(rows).copied().fold(f32::INFINITY, f32::min),
                    };
                    batch.rewards[r] + (1.0 - batch.terminated[r]) * gamma * (q - alpha_value * next.logp[r])
                })
                .collect();

            let critics = self.config.critics;
            let input = tensor(
                &side_by_side(&batch.obs, stored_dim, &batch.actions, act_dim, rows),
                rows,
                stored_dim + act_dim,
            );
            let (q, layer_inputs) = critic_forward(&self.critics, &input);
            let q = host(&q);
            let mut critic_loss = 0.0_f64;
            let d_q: Vec<f32> = q
                .iter()
                .enumerate()
                .map(|(i, &q)| {
                    let error = q - target[i % rows];
                    critic_loss += f64::from(error * error) / rows as f64;
                    error / rows as f32
                })
                .collect();
            critic_weight_gradients(
                &self.critics,
                &layer_inputs,
                Tensor::from_slice(&d_q).view([critics as i64, rows as i64, 1]),
            );
            self.critic_opt.step();

            let pi_input =
                tensor(&side_by_side(&batch.obs, stored_dim, &pi.action, act_dim, rows), rows, stored_dim + act_dim);
            let (q_pi, layer_inputs) = critic_forward(&self.critics, &pi_input);
            let (q_pi, d_q_pi) = self.actor_value_and_weights(&host(&q_pi), rows);
            let d_action = critic_action_gradient(
                &self.critics,
                &layer_inputs,
                Tensor::from_slice(&d_q_pi).view([critics as i64, rows as i64, 1]),
                act_dim,
            );
            let actor_loss =
                pi.logp.iter().zip(&q_pi).map(|(&l, &q)| f64::from(alpha_value * l - q)).sum::<f64>() / rows as f64;
            let d_logp = vec![alpha_value / rows as f32; rows];
            let (d_mean, d_log_std) = squash_backward(&pi, &d_action, &d_logp, act_dim);
            actor_backward(&self.actor, &tape, &d_mean, &d_log_std, rows, act_dim);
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
                out.push((format!("{label}.{name}"), super::host(&p.grad())));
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
