use super::*;
use crate::probes::IdentityVecEnv;

/// Mean deterministic reward per 100-step episode on fresh identity envs.
fn evaluate(agent: &A2c, mut env: IdentityVecEnv, episodes: u32) -> f64 {
    let mut total = 0.0;
    for _ in 0..episodes * env.episode_steps {
        let actions = agent.act_deterministic(&env.observations()).expect("act");
        let steps = match env.space {
            ActionSpace::Discrete { .. } => {
                let a: Vec<i64> = actions.iter().map(|&a| a as i64).collect();
                env.step(Actions::Discrete(&a))
            }
            ActionSpace::Continuous { .. } => env.step(Actions::Continuous(&actions)),
        }
        .expect("step");
        total += steps.iter().map(|s| f64::from(s.reward)).sum::<f64>();
    }
    total / f64::from(episodes) / env.num_envs() as f64
}

/// A2C's one libtorch thread (`TORCH_THREADS`, what `agents bench` trains on). Left to libtorch's
/// default (one per core), the idle thread spins in OpenMP's wait: with two other tests on the
/// two cores, `truncation_bootstraps_and_termination_does_not` took 40 s and 39 CPU s instead
/// of 8 s and 5.
fn one_torch_thread() {
    tch::set_num_threads(TORCH_THREADS);
}

fn identity_agent(space: ActionSpace, seed: u64) -> A2c {
    one_torch_thread();
    // SB3's identity tests: gamma 0.4, otherwise A2C's defaults.
    let obs_dim = if let ActionSpace::Discrete { n } = space { n } else { 1 };
    A2c::new(A2cConfig { obs_dim, action_space: space, gamma: 0.4, seed, ..Default::default() }, Device::Cpu)
        .expect("agent")
}

#[test]
fn learns_the_discrete_identity_task() {
    let mut agent = identity_agent(ActionSpace::Discrete { n: 4 }, 1);
    let mut env = IdentityVecEnv::discrete(4, 4, 1);
    let before = evaluate(&agent, IdentityVecEnv::discrete(4, 2, 99), 2);
    agent.learn(&mut env, 6000, |_| {}).expect("learn");
    let after = evaluate(&agent, IdentityVecEnv::discrete(4, 2, 99), 5);
    assert!(after > 90.0, "mean episode reward {after} (before training {before})");
}

#[test]
fn learns_the_continuous_identity_task() {
    let mut agent = identity_agent(ActionSpace::Continuous { dim: 1 }, 2);
    let mut env = IdentityVecEnv::continuous(4, 2);
    agent.learn(&mut env, 40_000, |_| {}).expect("learn");
    let after = evaluate(&agent, IdentityVecEnv::continuous(2, 98), 5);
    assert!(after > 90.0, "mean episode reward {after}");
}

fn reports(seed: u64) -> Vec<(u64, u64, u64, u64)> {
    let mut agent = identity_agent(ActionSpace::Discrete { n: 3 }, seed);
    let mut env = IdentityVecEnv::discrete(3, 2, seed);
    let mut out = Vec::new();
    agent
        .learn(&mut env, 400, |r| {
            out.push((r.policy_loss.to_bits(), r.value_loss.to_bits(), r.entropy.to_bits(), r.grad_norm.to_bits()))
        })
        .expect("learn");
    out
}

#[test]
fn same_seed_same_updates() {
    let a = reports(3);
    assert_eq!(a.len(), 40, "400 steps / (5 steps x 2 envs)");
    assert_eq!(a, reports(3));
    assert_ne!(a, reports(4));
}

/// Reward 1 every step of 8-step episodes cut by a time limit; the observation never changes, so
/// V is 1/(1-gamma) when truncation bootstraps and much less when it is taken for termination.
struct ConstantTask {
    steps: Vec<u32>,
    terminate_at_limit: bool,
}

impl VecEnv for ConstantTask {
    type Error = std::convert::Infallible;
    fn num_envs(&self) -> usize {
        self.steps.len()
    }
    fn obs_dim(&self) -> usize {
        1
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: 2 }
    }
    fn observations(&self) -> Vec<f32> {
        vec![0.0; self.steps.len()]
    }
    fn step(&mut self, _: Actions<'_>) -> Result<Vec<EnvStep>, Self::Error> {
        let terminate = self.terminate_at_limit;
        Ok(self
            .steps
            .iter_mut()
            .map(|s| {
                *s += 1;
                let limit = *s % 8 == 0;
                EnvStep { reward: 1.0, terminated: limit && terminate, truncated: limit, final_obs: Some(vec![0.0]) }
            })
            .collect())
    }
}

fn constant_task_value(terminate_at_limit: bool) -> f32 {
    let config = A2cConfig {
        obs_dim: 1,
        action_space: ActionSpace::Discrete { n: 2 },
        gamma: 0.9,
        learning_rate: 3e-3,
        seed: 5,
        ..Default::default()
    };
    one_torch_thread();
    let mut agent = A2c::new(config, Device::Cpu).expect("agent");
    let mut env = ConstantTask { steps: vec![0, 3, 5, 6], terminate_at_limit };
    agent.learn(&mut env, 40_000, |_| {}).expect("learn");
    agent.values(&[0.0]).expect("value")[0]
}

#[test]
fn truncation_bootstraps_and_termination_does_not() {
    let right = constant_task_value(false);
    let wrong = constant_task_value(true);
    assert!((right - 10.0).abs() < 1.0, "value {right}, expected 1/(1-0.9) = 10");
    assert!(wrong < 7.0, "termination at the limit must cut the value: {wrong}");
}

#[test]
fn a_snapshot_acts_as_the_agent_and_refuses_other_shapes() {
    let agent = identity_agent(ActionSpace::Discrete { n: 4 }, 7);
    let bytes = agent.policy_snapshot();
    let policy = A2cPolicy::from_snapshot(&bytes, 4, ActionSpace::Discrete { n: 4 }, Device::Cpu).expect("load");
    let obs: Vec<f32> = (0..40).map(|i| ((i * 13) as f32 * 0.31).sin()).collect();
    assert_eq!(policy.act(&obs).expect("act"), agent.act_deterministic(&obs).expect("act"));
    let err = A2cPolicy::from_snapshot(&bytes, 4, ActionSpace::Continuous { dim: 4 }, Device::Cpu).expect_err("kind");
    assert!(err.to_string().contains("continuous"), "{err}");
    let err = A2cPolicy::from_snapshot(&bytes, 5, ActionSpace::Discrete { n: 4 }, Device::Cpu).expect_err("dims");
    assert!(err.to_string().contains("4->4 network, a 5->4"), "{err}");
    let err = policy.act(&[0.0; 3]).expect_err("ragged batch");
    assert!(err.to_string().contains("multiple of 4"), "{err}");
}

#[test]
fn an_env_of_other_shape_is_refused() {
    let mut agent = identity_agent(ActionSpace::Discrete { n: 4 }, 0);
    let mut env = IdentityVecEnv::discrete(3, 1, 0);
    let err = agent.learn(&mut env, 10, |_| {}).expect_err("3 vs 4");
    assert!(matches!(err, A2cError::EnvMismatch { .. }), "{err}");
}

/// The host forward against libtorch's on the committed autopilot: the same action for every
/// observation (none of these ties within rounding), logits equal to rounding. Observations
/// over the lander's whole range, and many near the hover the autopilot holds, where its
/// choices are closest.
#[test]
fn the_host_forward_chooses_what_libtorch_chooses() {
    let policy = crate::autopilot::builtin_policy(Device::Cpu).expect("the committed autopilot");
    assert!(policy.host.is_some(), "a discrete policy on CPU flies through its host forward");
    let mut rng = Rng::new(40);
    let obs: Vec<f32> = (0..20_000)
        .flat_map(|row| {
            let spread = if row % 2 == 0 { 1.5 } else { 0.05 };
            let mut o: Vec<f32> = (0..6).map(|_| rng.uniform(-spread, spread) as f32).collect();
            o.extend((0..2).map(|_| f32::from(rng.unit() < 0.2)));
            o
        })
        .collect();
    assert_eq!(policy.act(&obs).expect("host"), policy.act_libtorch(&obs).expect("libtorch"));

    let host = policy.host.as_ref().expect("host");
    let log_probs = match tch::no_grad(|| policy.net.dist(&obs_batch(&obs, 8, Device::Cpu).expect("batch"))) {
        policy::Dist::Categorical { log_probs } => to_vec(&log_probs),
        other => panic!("the autopilot is discrete: {other:?}"),
    };
    let mut scratch = [Vec::new(), Vec::new()];
    let mut worst = 0.0_f64;
    for (row, want) in obs.chunks_exact(8).zip(log_probs.chunks_exact(4)) {
        let logits: Vec<f64> = host.logits(row, &mut scratch).into_iter().map(f64::from).collect();
        let max = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let lse = max + logits.iter().map(|l| (l - max).exp()).sum::<f64>().ln();
        for (l, w) in logits.iter().zip(want) {
            worst = worst.max((l - lse - f64::from(*w)).abs());
        }
    }
    assert!(worst < 1e-4, "host log-probabilities differ from libtorch's by up to {worst}");
}
