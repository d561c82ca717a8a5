//! Prints one episode step by step: `cargo run -p blendlab-env --example trace -- SEED POLICY [continuous]`.

use blendlab_env::heuristic::heuristic;
use blendlab_env::rng::Rng;
use blendlab_env::{Action, LanderConfig, LunarLander};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    let policy = args.get(2).map(String::as_str).unwrap_or("heuristic");
    let continuous = args.get(3).is_some_and(|s| s == "continuous");
    let gravity_m_s2: f64 = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(-10.0);
    let mut env = LunarLander::new(LanderConfig { continuous, gravity_m_s2, ..Default::default() }).expect("config");
    let (mut obs, _) = env.reset(Some(seed));
    println!("reset {obs:?} joints {:?}", env.joint_angles());
    let mut total = 0.0;
    // The same stream as `blendlab lander eval --policy random`.
    let mut rng = Rng::derived(seed, 0xAC7);
    loop {
        let action = match policy {
            "noop" => env.noop(),
            "random" => Action::Discrete(rng.integers(0, 4)),
            "gentle" => Action::Discrete(if obs[3] < -0.04 { 2 } else { 0 }),
            _ => heuristic(&obs, continuous),
        };
        let step = env.step(action).expect("step");
        total += step.reward;
        obs = step.obs;
        let j = env.joint_angles().unwrap_or_default();
        let e = env.joint_anchor_errors_m().unwrap_or_default();
        println!(
            "{:4} a={:?} x={:+.3} y={:+.3} vx={:+.3} vy={:+.3} ang={:+.3} w={:+.3} legs={}{} joints={:+.3},{:+.3} anchor_err={:.4},{:.4} r={:+.2} {:?}",
            step.info.episode_step,
            action,
            obs[0],
            obs[1],
            obs[2],
            obs[3],
            obs[4],
            obs[5],
            obs[6],
            obs[7],
            j[0],
            j[1],
            e[0],
            e[1],
            step.reward,
            step.info.outcome
        );
        if step.terminated || step.truncated {
            println!("return {total:.1}");
            break;
        }
    }
}
