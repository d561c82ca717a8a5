//! Learner throughput: SAC gradient steps per second and A2C env steps per second while
//! training, with the floating-point work behind a SAC step counted from the layer shapes.

use std::time::{Duration, Instant};

use blendlab_env::LanderConfig;
use blendlab_env::rng::Rng;
use serde::{Deserialize, Serialize};
use tch::Device;

use crate::a2c::{A2c, A2cConfig, A2cError};
use crate::autopilot::train_env::{HoverTrainEnv, StartMix};
use crate::replay::Transition;
use crate::sac::{ActionSpace, Sac, SacConfig, SacError};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SacRate {
    pub hidden: Vec<i64>,
    pub batch_size: usize,
    pub threads: usize,
    pub gradient_steps: u64,
    pub gradient_steps_per_s: f64,
    /// Multiply-adds x 2 of the matrix products this implementation runs per step.
    pub gflop_per_step: f64,
    pub achieved_gflop_per_s: f64,
    /// The work of SB3's step for the same shape (it also back-propagates the actor's loss into
    /// the critics' weights), for comparing like with like; `None` for the binary action space,
    /// which SB3's SAC does not have.
    pub sb3_gflop_per_step: Option<f64>,
    /// What plain matrix products of the step's layer shapes reach on this machine, measured in
    /// the same run on the same threads, through the products the step itself runs on: the
    /// ceiling for this step's arithmetic.
    pub matmul_gflop_per_s: f64,
    /// Whose products the ceiling timed: `dense` (either fused step, on CPU, `crate::dense`) or
    /// `libtorch` (the autograd step).
    #[serde(default)]
    pub ceiling_products: String,
    /// `achieved_gflop_per_s / matmul_gflop_per_s`: how much of the step is arithmetic.
    pub fraction_of_matmul_peak: f64,
    /// libtorch's products (MKL on CPU) at the same shapes, the critics stacked into one product
    /// per layer as the autograd step stacks them, in the same run: the other implementation
    /// this machine offers, so that a ceiling timed through our own kernel cannot flatter the
    /// step by being slow itself. Equal to `matmul_gflop_per_s` where the step runs on libtorch.
    #[serde(default)]
    pub libtorch_matmul_gflop_per_s: f64,
    /// `achieved_gflop_per_s` over the faster of the two ceilings: the step against the best
    /// matrix products this machine has at its shapes (issue 40's figure).
    #[serde(default)]
    pub fraction_of_best_matmul_peak: f64,
}

/// GFLOP/s of the forward products `[batch, in] x [in, out]` of every layer of the actor and
/// the critics, one after another, for about `duration`, through the products the step runs on
/// (`products`, `Sac::step_products`): libtorch's with the critics stacked as the autograd step
/// stacks them, or `dense`'s one critic at a time as the fused steps run them.
pub fn matmul_gflop_per_s(config: &SacConfig, products: &str, duration: Duration) -> f64 {
    if products == "dense" {
        return dense_gflop_per_s(config, duration);
    }
    let batch = config.batch_size as i64;
    let (obs, act) = (config.obs_dim as i64, config.act_dim as i64);
    let widths = |first: i64, last: i64| {
        let mut w = vec![first];
        w.extend_from_slice(&config.hidden);
        w.push(last);
        w
    };
    let critics = config.critics as i64;
    let shapes: Vec<(i64, i64, i64)> = widths(obs, 2 * act)
        .windows(2)
        .map(|w| (batch, w[0], w[1]))
        .chain(widths(obs + act, 1).windows(2).map(|w| (batch * critics, w[0], w[1])))
        .collect();
    let _guard = tch::no_grad_guard();
    let operands: Vec<(tch::Tensor, tch::Tensor)> = shapes
        .iter()
        .map(|&(m, k, n)| {
            let opts = (tch::Kind::Float, Device::Cpu);
            (tch::Tensor::ones([m, k], opts), tch::Tensor::ones([k, n], opts))
        })
        .collect();
    let flops: f64 = shapes.iter().map(|&(m, k, n)| 2.0 * (m * k * n) as f64).sum();
    let round = || {
        for (a, b) in &operands {
            let _ = a.mm(b);
        }
    };
    best_rate(flops, duration, round)
}

fn dense_gflop_per_s(config: &SacConfig, duration: Duration) -> f64 {
    let batch = config.batch_size;
    let (obs, act) = (config.obs_dim, config.act_dim);
    let widths = |first: usize, last: usize| {
        let mut w = vec![first];
        w.extend(config.hidden.iter().map(|&h| h as usize));
        w.push(last);
        w
    };
    let actor = widths(obs, 2 * act).windows(2).map(|w| (w[0], w[1])).collect::<Vec<_>>();
    let critic = widths(obs + act, 1).windows(2).map(|w| (w[0], w[1])).collect::<Vec<_>>();
    let shapes: Vec<(usize, usize)> =
        actor.into_iter().chain(std::iter::repeat_n(critic, config.critics).flatten()).collect();
    let mut operands: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> =
        shapes.iter().map(|&(k, n)| (vec![1.0; batch * k], vec![1.0; k * n], vec![0.0; batch * n])).collect();
    let flops: f64 = shapes.iter().map(|&(k, n)| 2.0 * (batch * k * n) as f64).sum();
    let round = || {
        for ((a, b, c), &(k, n)) in operands.iter_mut().zip(&shapes) {
            crate::dense::product(crate::dense::Strided::rows(a, k), b, k, batch, n, c);
        }
    };
    best_rate(flops, duration, round)
}

/// GFLOP/s of `round` (`flops` per call) in the best of five windows of `duration / 5`: a
/// ceiling, so the window a shared machine's neighbours took least from (one window over the
/// whole of a 0.2 s measurement read 49.5 and 87.3 GFLOP/s in two runs a minute apart).
fn best_rate(flops: f64, duration: Duration, mut round: impl FnMut()) -> f64 {
    round();
    (0..5)
        .map(|_| {
            let (started, mut rounds) = (Instant::now(), 0_u64);
            while started.elapsed() < duration / 5 || rounds == 0 {
                round();
                rounds += 1;
            }
            rounds as f64 * flops / started.elapsed().as_secs_f64() / 1e9
        })
        .fold(0.0, f64::max)
}

/// Forward FLOPs of one MLP over `batch` rows.
fn mlp_flops(sizes: &[i64], batch: f64) -> f64 {
    sizes.windows(2).map(|w| 2.0 * batch * (w[0] * w[1]) as f64).sum()
}

/// (ours, SB3's) FLOPs of one SAC gradient step. A backward pass through a layer costs its
/// forward twice (input and weight gradients) or once (input gradients only). The target's
/// critics are REDQ's subset when it draws one (`target_critics` of `critics`).
///
/// The binary step (`ActionSpace::Binary`) sums each expectation over both actions instead of
/// sampling one: the target critics run on both next actions and the critics, without
/// gradients, on both current ones, and the actor's loss does not reach the critics. SB3's SAC
/// has no binary action space, hence `None`.
pub fn sac_step_flops(config: &SacConfig) -> (f64, Option<f64>) {
    let batch = config.batch_size as f64;
    let (obs, act) = (config.obs_dim as i64, config.act_dim as i64);
    let mut actor_sizes = vec![obs];
    actor_sizes.extend_from_slice(&config.hidden);
    let last = *actor_sizes.last().unwrap_or(&obs);
    let actor = mlp_flops(&actor_sizes, batch) + 2.0 * 2.0 * batch * (last * act) as f64;
    let mut critic_sizes = vec![obs + act];
    critic_sizes.extend_from_slice(&config.hidden);
    critic_sizes.push(1);
    let one_critic = mlp_flops(&critic_sizes, batch);
    let critics = config.critics as f64 * one_critic;
    let target = config.target_critics.min(config.critics) as f64 * one_critic;
    if config.action_space == ActionSpace::Binary {
        // actor(s) with grad + actor(s') + actor bwd; target on both next actions + critics
        // fwd/bwd + critics on both actions.
        return (4.0 * actor + 2.0 * target + 3.0 * critics + 2.0 * critics, None);
    }
    // actor(s) with grad + actor(s') + target critics + critics fwd/bwd + critics on a_pi + actor bwd.
    let common = actor + actor + target + 3.0 * critics + critics + 2.0 * actor;
    (common + critics, Some(common + 2.0 * critics))
}

/// Gradient steps per second over `gradient_steps` steps (rounded up to tens, after 20 untimed
/// ones) on a buffer of 1000 random transitions.
///
/// A count, not a time window: a step's cost is not stationary. On this buffer some ReLUs die
/// early, their weights' Adam first moments decay through the subnormal range from about 750
/// steps on, and floating-point operations on subnormals take microcode assists (measured,
/// [256, 256]: this learner 190-200 steps/s before, about 140 after; SB3's 80-90 before, 70-80
/// after). A fixed window would time a faster learner over more of the costly steps.
pub fn sac_rate(config: SacConfig, threads: usize, gradient_steps: u64) -> Result<SacRate, SacError> {
    tch::set_num_threads(threads as i32);
    let (obs_dim, act_dim) = (config.obs_dim, config.act_dim);
    let mut agent = Sac::new(config.clone(), Device::Cpu)?;
    let mut rng = Rng::new(0);
    for _ in 0..1000 {
        let obs: Vec<f32> = (0..obs_dim).map(|_| rng.uniform(0.0, 1.0) as f32).collect();
        let next_obs: Vec<f32> = (0..obs_dim).map(|_| rng.uniform(0.0, 1.0) as f32).collect();
        let action: Vec<f32> = (0..act_dim).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
        let t = Transition {
            obs: &obs,
            action: &action,
            reward: 1.0,
            next_obs: &next_obs,
            terminated: false,
            truncated: false,
        };
        agent.replay_push(t)?;
    }
    agent.update(20)?;
    let started = Instant::now();
    let mut steps = 0_u64;
    while steps < gradient_steps.max(1) {
        agent.update(10)?;
        steps += 10;
    }
    let elapsed = started.elapsed();
    let rate = steps as f64 / elapsed.as_secs_f64();
    let (ours, sb3) = sac_step_flops(&config);
    let ceiling_products = agent.step_products().to_string();
    let matmul = matmul_gflop_per_s(&config, &ceiling_products, elapsed / 5);
    let libtorch_matmul =
        if ceiling_products == "libtorch" { matmul } else { matmul_gflop_per_s(&config, "libtorch", elapsed / 5) };
    let best = matmul.max(libtorch_matmul);
    let achieved = rate * ours / 1e9;
    Ok(SacRate {
        hidden: config.hidden,
        batch_size: config.batch_size,
        threads,
        gradient_steps: steps,
        gradient_steps_per_s: rate,
        gflop_per_step: ours / 1e9,
        achieved_gflop_per_s: achieved,
        sb3_gflop_per_step: sb3.map(|f| f / 1e9),
        matmul_gflop_per_s: matmul,
        ceiling_products,
        fraction_of_matmul_peak: if matmul > 0.0 { achieved / matmul } else { 0.0 },
        libtorch_matmul_gflop_per_s: libtorch_matmul,
        fraction_of_best_matmul_peak: if best > 0.0 { achieved / best } else { 0.0 },
    })
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct A2cRate {
    pub num_envs: usize,
    pub threads: usize,
    pub env_steps: u64,
    pub env_steps_per_s: f64,
}

/// Env steps per second of A2C (SB3's defaults) training on the hover task with `num_envs`
/// landers: rollouts, env stepping and updates all counted.
pub fn a2c_rate(num_envs: usize, threads: usize, duration: Duration) -> Result<A2cRate, A2cError> {
    tch::set_num_threads(crate::a2c::TORCH_THREADS);
    let lander = LanderConfig::default();
    let mut env = HoverTrainEnv::new(&lander, StartMix::default(), num_envs, 0, threads)
        .map_err(|e| A2cError::Env(Box::new(e)))?;
    let mut agent = A2c::new(A2cConfig::default(), Device::Cpu)?;
    let mut starts = Vec::new();
    for _ in 0..20 {
        agent.update(&mut env, 1.0, &mut starts)?;
    }
    let (first, started) = (agent.env_steps(), Instant::now());
    while started.elapsed() < duration {
        agent.update(&mut env, 1.0, &mut starts)?;
    }
    let steps = agent.env_steps() - first;
    Ok(A2cRate { num_envs, threads, env_steps: steps, env_steps_per_s: steps as f64 / started.elapsed().as_secs_f64() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sac_step_of_the_blending_shape_is_about_0_6_gflop_as_sb3_runs_it() {
        let (ours, sb3) = sac_step_flops(&SacConfig::default());
        let sb3 = sb3.expect("SB3 has the continuous step");
        assert!((sb3 / 1e9 - 0.626).abs() < 0.01, "{sb3}");
        assert!(ours < sb3);
    }

    /// The study's binary learner, [7 -> 64 -> 64] with ten critics at batch 128 and a target of
    /// two: counted by hand, 4 actor passes of 1.196 MFLOP and 5.4 ensemble passes of 11.96.
    #[test]
    fn the_binary_step_counts_both_actions_and_the_target_subset() {
        let config = SacConfig {
            obs_dim: 7,
            act_dim: 1,
            hidden: vec![64, 64],
            batch_size: 128,
            critics: 10,
            target_critics: 2,
            action_space: ActionSpace::Binary,
            ..SacConfig::default()
        };
        let (ours, sb3) = sac_step_flops(&config);
        assert_eq!(sb3, None);
        let actor = 128.0 * 2.0 * (7.0 * 64.0 + 64.0 * 64.0 + 2.0 * 64.0);
        let ensemble = 10.0 * 128.0 * 2.0 * (8.0 * 64.0 + 64.0 * 64.0 + 64.0);
        assert!((ours - (4.0 * actor + 5.4 * ensemble)).abs() < 1.0, "{ours}");
        assert!((ours / 1e6 - 69.4).abs() < 0.1, "{ours}");
    }

    #[test]
    fn rates_are_measured_on_real_updates() {
        let sac = sac_rate(SacConfig { hidden: vec![16], batch_size: 8, ..Default::default() }, 1, 25).expect("sac");
        assert!(sac.gradient_steps == 30 && sac.gradient_steps_per_s > 0.0, "{sac:?}");
        let a2c = a2c_rate(2, 1, Duration::from_millis(50)).expect("a2c");
        assert!(a2c.env_steps >= 10 && a2c.env_steps_per_s > 0.0, "{a2c:?}");
    }
}
