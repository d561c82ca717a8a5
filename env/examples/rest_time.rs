//! Steps from the first leg contact to the end of each heuristic episode (the rest test's
//! latency; Box2D's: median 62, min 44, n = 49 in the reference), and what the heuristic fired
//! after touchdown: `cargo run -p blendlab-env --example rest_time -- EPISODES [FIRST_SEED]`.

use blendlab_env::heuristic::heuristic;
use blendlab_env::{Action, LanderConfig, LunarLander, Outcome};

fn main() {
    let episodes: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(200);
    let first_seed: u64 = std::env::args().nth(2).and_then(|s| s.parse().ok()).unwrap_or(0);
    let mut env = LunarLander::new(LanderConfig::default()).expect("config");
    let (mut to_rest, mut fired_after, mut lengths) = (Vec::new(), Vec::new(), Vec::new());
    let mut limits = 0;
    let mut limit_seeds = Vec::new();
    for seed in first_seed..first_seed + episodes {
        let (mut obs, _) = env.reset(Some(seed));
        let (mut first_contact, mut fired) = (None, 0);
        loop {
            let action = heuristic(&obs, false);
            let step = env.step(action).expect("step");
            let t = step.info.episode_step;
            if first_contact.is_none() && (step.obs[6] != 0.0 || step.obs[7] != 0.0) {
                first_contact = Some(t);
            }
            if first_contact.is_some() && action != Action::Discrete(0) {
                fired += 1;
            }
            obs = step.obs;
            if step.terminated || step.truncated {
                lengths.push(t);
                match step.info.outcome {
                    Some(Outcome::Landed) => {
                        to_rest.push(t - first_contact.unwrap_or(t));
                        fired_after.push(fired);
                    }
                    Some(Outcome::TimeLimit) => {
                        limits += 1;
                        limit_seeds.push(seed);
                    }
                    _ => {}
                }
                break;
            }
        }
    }
    let stats = |v: &mut Vec<u32>| {
        if v.is_empty() {
            return "none".to_string();
        }
        v.sort_unstable();
        let mean = v.iter().map(|x| f64::from(*x)).sum::<f64>() / v.len().max(1) as f64;
        format!("median {} mean {mean:.1} min {} max {} (n {})", v[v.len() / 2], v[0], v[v.len() - 1], v.len())
    };
    println!("first contact to rest: {}", stats(&mut to_rest));
    println!("engine steps after first contact (landed): {}", stats(&mut fired_after));
    println!("episode length: {}; time limits {limits} (seeds {limit_seeds:?})", stats(&mut lengths));
}
