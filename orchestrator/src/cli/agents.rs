//! `blendlab agents bench`: learner throughput, with Stable-Baselines3 side by side, or the
//! learners of a study file at the study's own shapes (`--study`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context as _;
use clap::{Args, Subcommand};
use serde::{Deserialize, Serialize};

use blendlab_agents::bench::{A2cRate, SacRate, a2c_rate, sac_rate};
use blendlab_agents::numerics::{NumericPath, NumericsMode};
use blendlab_agents::sac::{ActionSpace, SacConfig};
use blendlab_core::run::agent::AgentSettings;
use blendlab_core::study::Study;

use super::spinner;

#[derive(Debug, Subcommand)]
pub enum AgentsCommand {
    /// SAC gradient steps/s (batch 256, 7 -> 1) and A2C env steps/s while training, on one core
    /// and on all; `--sb3` runs Stable-Baselines3 on the same shapes in the same run; `--study
    /// FILE` measures that study's learners instead, at its shapes.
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
    /// Also time the SAC rows under the other numeric path (`--numerics portable` and `fast`),
    /// in a child process started right after this one's rows: what portability costs.
    #[arg(long)]
    numerics_side_by_side: bool,
    /// Only the SAC rows (the child of `--numerics-side-by-side`).
    #[arg(long, hide = true)]
    sac_only: bool,
    /// Measure this study file's learners instead (its `[learner]` and every `[learners.NAME]`):
    /// each at its own layers, critics, target subset, batch and action space, on its
    /// `torch_threads`, with the plain matrix products of its shapes timed in the same run as its
    /// ceiling, and the gradient steps the study's protocol asks of it.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["sb3", "numerics_side_by_side", "sac_only"])]
    study: Option<PathBuf>,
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

#[derive(Debug, Serialize, Deserialize)]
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

/// What `--sac-only` prints: the SAC rows and the numeric path they ran on.
#[derive(Debug, Serialize, Deserialize)]
struct SacRows {
    numerics: NumericPath,
    sac: Vec<Row<SacRate>>,
}

/// The SAC rows of this bench under the other numeric path: a child process, since a process
/// fixes its path once, before libtorch computes.
fn other_numerics_rows(args: &BenchArgs, mode: NumericsMode) -> anyhow::Result<SacRows> {
    let other = if mode == NumericsMode::Portable { NumericsMode::Fast } else { NumericsMode::Portable };
    let exe = std::env::current_exe().context("finding this binary to run the other numeric path")?;
    let mut child = std::process::Command::new(&exe);
    if other == NumericsMode::Fast {
        blendlab_agents::numerics::restore_given_kernel_env(&mut child);
    }
    let out = child
        .args(["--numerics", other.name(), "agents", "bench", "--sac-only", "--json"])
        .args(["--sac-steps", &args.sac_steps.to_string(), "--sac-hidden", &args.sac_hidden.join(";")])
        .stderr(std::process::Stdio::inherit())
        .output()
        .with_context(|| format!("running {} --numerics {other} agents bench", exe.display()))?;
    anyhow::ensure!(out.status.success(), "the {other} numerics bench failed ({})", out.status);
    serde_json::from_slice(&out.stdout).context("the other numerics bench printed no SAC rows")
}

/// A row's SB3 figure and ratio for people; empty without `--sb3`.
fn vs(sb3: Option<f64>, ratio: Option<f64>) -> String {
    match (sb3, ratio) {
        (Some(s), Some(r)) => format!("  SB3 {s:>8.1}  ratio {r:.2}x"),
        _ => String::new(),
    }
}

/// One SAC row for people.
fn print_sac_row(row: &Row<SacRate>) {
    let r = &row.blendlab;
    let vs = vs(row.sb3, row.ratio_vs_sb3);
    println!(
        "  SAC {:?} batch {} on {} thread(s): {:>8.1} gradient steps/s, {:.3} GFLOP/step, {:>5.1} GFLOP/s \
         ({:.0}% of plain matmuls' {:.1}){vs}",
        r.hidden,
        r.batch_size,
        r.threads,
        r.gradient_steps_per_s,
        r.gflop_per_step,
        r.achieved_gflop_per_s,
        100.0 * r.fraction_of_matmul_peak,
        r.matmul_gflop_per_s,
    );
}

fn bench(args: BenchArgs) -> anyhow::Result<ExitCode> {
    if let Some(file) = &args.study {
        return study_bench(file, args.sac_steps, args.json);
    }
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
    let numerics = blendlab_agents::numerics::ensure()?;
    if args.sac_only {
        spin.finish_and_clear();
        println!("{}", serde_json::to_string(&SacRows { numerics, sac: sac_rows })?);
        return Ok(ExitCode::SUCCESS);
    }
    let other = if args.numerics_side_by_side {
        spin.set_message("SAC under the other numeric path");
        Some(other_numerics_rows(&args, numerics.mode)?)
    } else {
        None
    };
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
    let profile = build_profile();
    if args.json {
        let mut report = serde_json::json!({
            "build_profile": profile, "numerics": numerics, "sac": sac_rows, "a2c": a2c_rows
        });
        if let Some(other) = &other {
            report["sac_other_numerics"] = serde_json::to_value(other)?;
        }
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("blendlab agents bench ({profile} build; numerics {})", numerics.describe());
    sac_rows.iter().for_each(print_sac_row);
    if let Some(other) = &other {
        println!("  under numerics {}:", other.numerics.mode);
        other.sac.iter().for_each(print_sac_row);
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

/// What `--json` reports as `build_profile`: a dev build's rates are not a release build's.
fn build_profile() -> &'static str {
    if cfg!(debug_assertions) { "dev" } else { "release" }
}

/// One learner of a study, measured at the study's settings.
#[derive(Debug, Serialize)]
struct StudyLearnerRate {
    /// `learner` for the study's `[learner]`, else NAME of `[learners.NAME]` (the keys of
    /// results.json).
    learner: String,
    action_space: ActionSpace,
    critics: usize,
    target_critics: usize,
    bootstrap_critics: bool,
    gradient_steps_per_transition: usize,
    rate: SacRate,
    /// Gradient steps the study's protocol asks of this learner in one run: every agent, every
    /// learner seed, online (one batch of `gradient_steps_per_transition` per transition from the
    /// `learning_starts_transitions`-th on) and offline (`offline_gradient_steps` per trial).
    gradient_steps_in_study: u64,
    /// `gradient_steps_in_study` at the measured rate: the learner's part of a run, in seconds of
    /// one process on `rate.threads` threads.
    learner_s_in_study: f64,
}

fn study_bench(file: &Path, gradient_steps: u64, json: bool) -> anyhow::Result<ExitCode> {
    let study = Study::load(file)?;
    let numerics = blendlab_agents::numerics::ensure()?;
    let mut learners: Vec<(String, Study)> = vec![("learner".to_string(), study.clone())];
    for (name, _) in &study.compared {
        let only = study.with_learner(name).with_context(|| format!("{}: no learner `{name}`", file.display()))?;
        learners.push((name.clone(), only));
    }
    let agent =
        study.agents().into_iter().next().with_context(|| format!("{}: the study has no subjects", file.display()))?;
    let spin = spinner(!json, "measuring");
    let mut rows = Vec::new();
    for (name, learner_study) in &learners {
        let config = AgentSettings::from_study(learner_study, &agent).sac;
        let threads = usize::try_from(learner_study.file.learner.torch_threads.max(1)).unwrap_or(1);
        spin.set_message(format!(
            "{name}: SAC {:?} x{} critics, batch {}",
            config.hidden, config.critics, config.batch_size
        ));
        let rate = sac_rate(config.clone(), threads, gradient_steps)?;
        let steps = learner_study
            .agents()
            .iter()
            .map(|a| AgentSettings::from_study(learner_study, a).gradient_steps_per_run())
            .sum::<u64>()
            * learner_study.learner_seeds().len() as u64;
        rows.push(StudyLearnerRate {
            learner: name.clone(),
            action_space: config.action_space,
            critics: config.critics,
            target_critics: config.target_critics.min(config.critics),
            bootstrap_critics: config.bootstrap_critics,
            gradient_steps_per_transition: config.gradient_steps_per_env_step,
            learner_s_in_study: steps as f64 / rate.gradient_steps_per_s,
            gradient_steps_in_study: steps,
            rate,
        });
    }
    spin.finish_and_clear();
    let profile = build_profile();
    if json {
        let report = serde_json::json!({
            "build_profile": profile,
            "numerics": numerics,
            "study": { "id": study.id(), "file": file.display().to_string() },
            "learners": rows,
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("blendlab agents bench --study {} ({profile} build; numerics {})", file.display(), numerics.describe());
    for r in &rows {
        let rate = &r.rate;
        println!(
            "  {}: {:?} SAC {:?} x{} critics (target {}), batch {}, {} thread(s): {:>7.1} gradient steps/s, \
             {:.4} GFLOP/step, {:>5.2} GFLOP/s ({:.0}% of plain {} matmuls' {:.1} at these shapes, \
             {:.0}% of the better of them and libtorch's {:.1}); {} gradient steps in the study: {:.0} s",
            r.learner,
            r.action_space,
            rate.hidden,
            r.critics,
            r.target_critics,
            rate.batch_size,
            rate.threads,
            rate.gradient_steps_per_s,
            rate.gflop_per_step,
            rate.achieved_gflop_per_s,
            100.0 * rate.fraction_of_matmul_peak,
            rate.ceiling_products,
            rate.matmul_gflop_per_s,
            100.0 * rate.fraction_of_best_matmul_peak,
            rate.libtorch_matmul_gflop_per_s,
            r.gradient_steps_in_study,
            r.learner_s_in_study,
        );
    }
    Ok(ExitCode::SUCCESS)
}
