//! Tuning aid for the hover autopilot: trains with the defaults overridden by a JSON object
//! (`AutopilotTrainConfig` fields) and prints the learning curve.
//! `cargo run -p blendlab-agents --example hover_tune -- '{"total_env_steps": 1000000}' OUT.blps`

use blendlab_agents::autopilot::{AutopilotTrainConfig, train};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let mut config = serde_json::to_value(AutopilotTrainConfig::default())?;
    if let Some(overrides) = args.get(1) {
        let overrides: serde_json::Value = serde_json::from_str(overrides)?;
        merge(&mut config, overrides);
    }
    let config: AutopilotTrainConfig = serde_json::from_value(config)?;
    let threads: usize = std::env::var("THREADS").ok().and_then(|t| t.parse().ok()).unwrap_or(2);
    tch::set_num_threads(threads as i32);
    let started = std::time::Instant::now();
    let (mut returns, mut lengths, mut next_print) = (Vec::new(), Vec::new(), 0);
    let agent = train(&config, threads, tch::Device::Cpu, |r| {
        returns.extend_from_slice(&r.finished_episode_returns);
        lengths.extend_from_slice(&r.finished_episode_lengths);
        if r.env_steps >= next_print && !returns.is_empty() {
            next_print += 100_000;
            let n = returns.len() as f64;
            println!(
                "{:>8} steps {:>5.0} s  return {:>7.1}  length {:>6.1}  entropy {:.3}  value loss {:.2}  episodes {}",
                r.env_steps,
                started.elapsed().as_secs_f64(),
                returns.iter().sum::<f64>() / n,
                lengths.iter().sum::<u64>() as f64 / n,
                r.entropy,
                r.value_loss,
                returns.len()
            );
            returns.clear();
            lengths.clear();
        }
    })?;
    if let Some(out) = args.get(2) {
        std::fs::write(out, agent.policy_snapshot())?;
    }
    Ok(())
}

fn merge(base: &mut serde_json::Value, overrides: serde_json::Value) {
    match (base, overrides) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                merge(b.entry(k).or_insert(serde_json::Value::Null), v);
            }
        }
        (b, o) => *b = o,
    }
}
