//! SAC gradient steps per second for the blending agent's shape (7 -> 1, [256, 256], batch 256):
//! `cargo run --release -p blendlab-agents --example sac_speed -- THREADS SECONDS [autograd]`
//! (`autograd`: the reference step instead of the fused one).

use std::time::{Duration, Instant};

use blendlab_agents::replay::Transition;
use blendlab_agents::sac::{Sac, SacConfig};
use blendlab_env::rng::Rng;
use tch::Device;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let threads: i32 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1);
    let seconds: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5.0);
    tch::set_num_threads(threads);
    blendlab_agents::torch_runtime::keep_tensor_memory_mapped();
    let mut agent = Sac::new(SacConfig::default(), Device::Cpu).expect("agent");
    let autograd = args.get(3).is_some_and(|a| a == "autograd");
    if autograd {
        agent.use_autograd_step();
    }
    let mut rng = Rng::new(0);
    for _ in 0..1000 {
        let obs: Vec<f32> = (0..7).map(|_| rng.uniform(0.0, 1.0) as f32).collect();
        let next: Vec<f32> = (0..7).map(|_| rng.uniform(0.0, 1.0) as f32).collect();
        let action = [rng.uniform(-1.0, 1.0) as f32];
        let t = Transition {
            obs: &obs,
            action: &action,
            reward: 1.0,
            next_obs: &next,
            terminated: false,
            truncated: false,
        };
        agent.replay_push(t).expect("push");
    }
    agent.update(20).expect("warm-up");
    let started = Instant::now();
    let mut steps = 0;
    while started.elapsed() < Duration::from_secs_f64(seconds) {
        agent.update(10).expect("update");
        steps += 10;
    }
    let rate = steps as f64 / started.elapsed().as_secs_f64();
    let step = if autograd { "autograd" } else { "fused" };
    println!("{threads} thread(s), {step} step: {rate:.1} gradient steps/s ({steps} steps)");
}
