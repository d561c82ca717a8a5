//! `blendlab agents bench`: learner throughput, with Stable-Baselines3 side by side.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context as _;
use clap::{Args, Subcommand};
use serde::Serialize;

use blendlab_agents::bench::{A2cRate, SacRate, a2c_rate, sac_rate};
use blendlab_agents::sac::SacConfig;

use super::spinner;

#[derive(Debug, Subcommand)]
pub enum AgentsCommand {
    /// SAC gradient steps/s (batch 256, 7 -> 1) and A2C env steps/s while training, on one core
    /// and on all; `--sb3` runs Stable-Baselines3 on the same shapes in the same run.
    Bench(BenchArgs),
}

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Seconds per A2C measurement.
    #[arg(long, default_value_t = 5.0)]
    duration_s: f64,
    /// SAC gradient steps timed on each side, after 20 untimed ones: both sides do the same
    /// steps, because a step's cost grows after about 750 of them (see `sac_rate`).
    #[arg(long, default_value_t = 1000)]
    sac_steps: u64,
    /// SAC hidden layers measured, e.g. `256,256` (the SB3 comparison) and `64,64`.
    #[arg(long = "sac-hidden", value_delimiter = ';', default_values_t = ["256,256".to_string(), "64,64".to_string()])]
    sac_hidden: Vec<String>,
    /// Parallel landers in the A2C measurement.
    #[arg(long, default_value_t = 16)]
    a2c_envs: usize,
    /// Also measure Stable-Baselines3 2.9.2 on torch 2.13.0 (installed from PyPI into
    /// `--sb3-venv` on first use, about 3 GB).
    #[arg(long)]
    sb3: bool,
    #[arg(long, value_name = "DIR", default_value = ".venv-sb3")]
    sb3_venv: PathBuf,
    #[arg(long)]
    json: bool,
}

pub fn run(command: AgentsCommand) -> anyhow::Result<ExitCode> {
    match command {
        AgentsCommand::Bench(args) => bench(args),
    }
}

const SB3_REQUIREMENTS: [&str; 3] = ["torch==2.13.0", "stable-baselines3==2.9.2", "gymnasium[box2d]==1.4.0"];

/// SB3's side: SAC `train()` on a filled buffer (no env steps) for the steps ours took, and
/// A2C `learn()` on Gymnasium's LunarLander-v3 with the same number of envs.
const SB3_BENCH: &str = r#"
import json, sys, time
# sys.argv[3]: gradient steps timed (SAC), seconds (A2C).
what, threads, amount = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
import torch
torch.set_num_threads(threads)
import numpy as np
import gymnasium as gym
from gymnasium import spaces
if what == "sac":
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import configure
    hidden = [int(h) for h in sys.argv[4].split(",")]
    class Blend(gym.Env):
        observation_space = spaces.Box(-1, 1, (7,), np.float32)
        action_space = spaces.Box(-1, 1, (1,), np.float32)
        def reset(self, seed=None, options=None):
            return np.zeros(7, np.float32), {}
        def step(self, a):
            return np.zeros(7, np.float32), 0.0, False, False, {}
    model = SAC("MlpPolicy", Blend(), batch_size=256, policy_kwargs=dict(net_arch=hidden), device="cpu", seed=0)
    model.set_logger(configure(None, []))
    rng = np.random.default_rng(0)
    for _ in range(1000):
        model.replay_buffer.add(rng.uniform(0, 1, (1, 7)).astype(np.float32), rng.uniform(0, 1, (1, 7)).astype(np.float32),
                                rng.uniform(-1, 1, (1, 1)).astype(np.float32), np.array([1.0]), np.array([False]), [{}])
    model.train(gradient_steps=20, batch_size=256)
    steps, start = 0, time.perf_counter()
    while steps < amount:
        model.train(gradient_steps=10, batch_size=256)
        steps += 10
    print(json.dumps({"rate": steps / (time.perf_counter() - start), "steps": steps}))
else:
    from stable_baselines3 import A2C
    from stable_baselines3.common.env_util import make_vec_env
    n_envs = int(sys.argv[4])
    model = A2C("MlpPolicy", make_vec_env("LunarLander-v3", n_envs=n_envs, seed=0), device="cpu", seed=0)
    model.learn(20 * 5 * n_envs)
    chunk = 100 * 5 * n_envs
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < amount:
        model.learn(chunk, reset_num_timesteps=False)
        steps += chunk
    print(json.dumps({"rate": steps / (time.perf_counter() - start), "steps": steps}))
"#;

#[derive(Debug, Serialize)]
struct Row<T> {
    blendlab: T,
    sb3: Option<f64>,
    ratio_vs_sb3: Option<f64>,
}

fn sb3_rate(python: Option<&PathBuf>, args: &[String]) -> anyhow::Result<Option<f64>> {
    let Some(python) = python else { return Ok(None) };
    let report = super::pyvenv::run_json(python, SB3_BENCH, args, "the Stable-Baselines3 benchmark")?;
    Ok(Some(report["rate"].as_f64().context("the Stable-Baselines3 benchmark printed no rate")?))
}

fn bench(args: BenchArgs) -> anyhow::Result<ExitCode> {
    let duration = Duration::from_secs_f64(args.duration_s);
    let all = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
    let thread_counts: Vec<usize> = if all > 1 { vec![1, all] } else { vec![1] };
    let python =
        if args.sb3 { Some(super::pyvenv::ensure(&args.sb3_venv, &SB3_REQUIREMENTS, !args.json)?) } else { None };
    let spin = spinner(!args.json, "measuring");
    let mut sac_rows: Vec<Row<SacRate>> = Vec::new();
    for hidden in &args.sac_hidden {
        let layers: Vec<i64> = hidden
            .split(',')
            .map(|h| {
                h.trim().parse::<i64>().with_context(|| format!("--sac-hidden `{hidden}`: `{h}` is not a layer width"))
            })
            .collect::<anyhow::Result<_>>()?;
        for &threads in &thread_counts {
            spin.set_message(format!("SAC [{hidden}] on {threads} thread(s)"));
            let config = SacConfig { hidden: layers.clone(), ..Default::default() };
            let ours = sac_rate(config, threads, args.sac_steps)?;
            spin.set_message(format!("SB3 SAC [{hidden}] on {threads} thread(s)"));
            let sb3 = sb3_rate(
                python.as_ref(),
                &["sac".into(), threads.to_string(), ours.gradient_steps.to_string(), hidden.clone()],
            )?;
            let ratio = sb3.map(|s| ours.gradient_steps_per_s / s);
            sac_rows.push(Row { blendlab: ours, sb3, ratio_vs_sb3: ratio });
        }
    }
    let mut a2c_rows: Vec<Row<A2cRate>> = Vec::new();
    for &threads in &thread_counts {
        spin.set_message(format!("A2C on {threads} thread(s)"));
        let ours = a2c_rate(args.a2c_envs, threads, duration)?;
        spin.set_message(format!("SB3 A2C on {threads} thread(s)"));
        let sb3 = sb3_rate(
            python.as_ref(),
            &["a2c".into(), threads.to_string(), args.duration_s.to_string(), args.a2c_envs.to_string()],
        )?;
        let ratio = sb3.map(|s| ours.env_steps_per_s / s);
        a2c_rows.push(Row { blendlab: ours, sb3, ratio_vs_sb3: ratio });
    }
    spin.finish_and_clear();
    let profile = if cfg!(debug_assertions) { "dev" } else { "release" };
    if args.json {
        let report = serde_json::json!({ "build_profile": profile, "sac": sac_rows, "a2c": a2c_rows });
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    let vs = |sb3: Option<f64>, ratio: Option<f64>| match (sb3, ratio) {
        (Some(s), Some(r)) => format!("  SB3 {s:>8.1}  ratio {r:.2}x"),
        _ => String::new(),
    };
    println!("blendlab agents bench ({profile} build)");
    for row in &sac_rows {
        let r = &row.blendlab;
        println!(
            "  SAC {:?} batch {} on {} thread(s): {:>8.1} gradient steps/s, {:.3} GFLOP/step, {:>5.1} GFLOP/s \
             ({:.0}% of plain matmuls' {:.1}){}",
            r.hidden,
            r.batch_size,
            r.threads,
            r.gradient_steps_per_s,
            r.gflop_per_step,
            r.achieved_gflop_per_s,
            100.0 * r.fraction_of_matmul_peak,
            r.matmul_gflop_per_s,
            vs(row.sb3, row.ratio_vs_sb3)
        );
    }
    for row in &a2c_rows {
        let r = &row.blendlab;
        println!(
            "  A2C {} landers on {} thread(s): {:>8.0} env steps/s while training (SB3: Gymnasium's LunarLander-v3){}",
            r.num_envs,
            r.threads,
            r.env_steps_per_s,
            vs(row.sb3, row.ratio_vs_sb3)
        );
    }
    Ok(ExitCode::SUCCESS)
}
