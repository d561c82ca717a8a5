//! `blendlab autopilot train` and `blendlab autopilot eval`: the hover autopilot.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context as _, bail};
use clap::{Args, Subcommand};
use tch::Device;

use blendlab_agents::a2c::A2cPolicy;
use blendlab_agents::autopilot::eval::{AutopilotEval, EvalSettings, evaluate};
use blendlab_agents::autopilot::{AutopilotTrainConfig, Provenance, discrete_actions, load_policy, train};

use blendlab_env::heuristic::{heuristic, hover_heuristic};

use super::progress_bar;

#[derive(Debug, Subcommand)]
pub enum AutopilotCommand {
    /// Train the hover autopilot (A2C on the hover reward, from reset and in-flight states) and
    /// write its policy and provenance; the committed one came from the defaults.
    Train(TrainArgs),
    /// Fly the autopilot for long flights (no time limit) from the reset state and from the
    /// fixed hand-over set.
    Eval(EvalArgs),
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Env steps of training (default: the committed policy's).
    #[arg(long)]
    steps: Option<u64>,
    /// Parallel landers (default: the committed policy's).
    #[arg(long)]
    envs: Option<usize>,
    /// Threads stepping the landers and running libtorch (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Where `hover-a2c.blps` and `hover-a2c.json` go.
    #[arg(long, value_name = "DIR", default_value = "agents/autopilot")]
    out: PathBuf,
    /// Flights per origin in the evaluation that follows training (0: none).
    #[arg(long, default_value_t = 200)]
    eval_episodes: usize,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Flights from the reset state, and as many sampled from the hand-over set.
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// A policy written by `autopilot train` (default: the committed one).
    #[arg(long, value_name = "FILE", conflicts_with = "baseline")]
    policy: Option<PathBuf>,
    /// Fly a hand-written baseline instead: `hover-heuristic` (Gymnasium's heuristic held at the
    /// hover point), `heuristic` (it lands) or `noop`.
    #[arg(long)]
    baseline: Option<Baseline>,
    /// Steps per flight.
    #[arg(long, default_value_t = 10_000)]
    steps_per_run: u32,
    /// Fly every case of the hand-over set, not a sample of `--episodes`.
    #[arg(long)]
    all_handover: bool,
    /// List every flight's outcome in the JSON (`cases`).
    #[arg(long)]
    cases: bool,
    #[arg(long)]
    threads: Option<usize>,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Baseline {
    HoverHeuristic,
    Heuristic,
    Noop,
}

impl Baseline {
    fn actions(self, obs: &[f32]) -> Vec<i64> {
        let hover = blendlab_env::lander::HoverConfig::default();
        obs.chunks_exact(8)
            .map(|row| {
                let s: [f32; 8] = row.try_into().unwrap_or([0.0; 8]);
                let action = match self {
                    Self::HoverHeuristic => hover_heuristic(&s, hover.target_x_obs, hover.target_y_obs),
                    Self::Heuristic => heuristic(&s, false),
                    Self::Noop => blendlab_env::Action::NOOP_DISCRETE,
                };
                match action {
                    blendlab_env::Action::Discrete(a) => a,
                    blendlab_env::Action::Continuous(_) => 0,
                }
            })
            .collect()
    }
}

pub fn run(command: AutopilotCommand) -> anyhow::Result<ExitCode> {
    match command {
        AutopilotCommand::Train(args) => run_train(args),
        AutopilotCommand::Eval(args) => run_eval(args),
    }
}

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
}

fn run_train(args: TrainArgs) -> anyhow::Result<ExitCode> {
    let defaults = AutopilotTrainConfig::default();
    let config = AutopilotTrainConfig {
        seed: args.seed,
        total_env_steps: args.steps.unwrap_or(defaults.total_env_steps),
        num_envs: args.envs.unwrap_or(defaults.num_envs),
        ..defaults
    };
    if config.total_env_steps == 0 || config.num_envs == 0 {
        bail!("--steps and --envs must be at least 1");
    }
    let threads = args.threads.unwrap_or_else(cores).max(1);
    tch::set_num_threads(threads as i32);
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let bar = progress_bar(!args.json, config.total_env_steps, "training");
    let started = Instant::now();
    let mut recent: std::collections::VecDeque<f64> = std::collections::VecDeque::new();
    let agent = train(&config, threads, Device::Cpu, |report| {
        for r in &report.finished_episode_returns {
            recent.push_back(*r);
            if recent.len() > 200 {
                recent.pop_front();
            }
        }
        bar.set_position(report.env_steps);
        if report.updates % 200 == 0 && !recent.is_empty() {
            let mean = recent.iter().sum::<f64>() / recent.len() as f64;
            bar.set_message(format!("training (hover return {mean:.0})"));
        }
    })
    .context("training the autopilot")?;
    let training_wall_s = started.elapsed().as_secs_f64();
    bar.finish_and_clear();

    let snapshot = agent.policy_snapshot();
    let policy_path = args.out.join("hover-a2c.blps");
    std::fs::write(&policy_path, &snapshot).with_context(|| format!("writing {}", policy_path.display()))?;
    let evaluation = if args.eval_episodes > 0 {
        let policy = load_policy(&snapshot, Device::Cpu)?;
        let settings = EvalSettings { episodes: args.eval_episodes, threads, ..Default::default() };
        serde_json::to_value(run_evaluation(&policy, &settings, !args.json)?)?
    } else {
        serde_json::Value::Null
    };
    let provenance = Provenance {
        command: std::env::args().collect::<Vec<_>>().join(" "),
        config,
        training_wall_s,
        training_threads: threads,
        env_steps: agent.env_steps(),
        updates: agent.updates(),
        evaluation,
    };
    let sidecar = args.out.join("hover-a2c.json");
    std::fs::write(&sidecar, serde_json::to_string_pretty(&provenance)? + "\n")
        .with_context(|| format!("writing {}", sidecar.display()))?;
    if args.json {
        println!("{}", serde_json::to_string(&provenance)?);
    } else {
        println!(
            "trained {} env steps in {training_wall_s:.0} s on {threads} thread(s); wrote {} and {}",
            provenance.env_steps,
            policy_path.display(),
            sidecar.display()
        );
        if !provenance.evaluation.is_null() {
            println!("{}", serde_json::to_string_pretty(&provenance.evaluation)?);
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn run_evaluation(policy: &A2cPolicy, settings: &EvalSettings, show: bool) -> anyhow::Result<AutopilotEval> {
    let bar = progress_bar(show, u64::from(settings.steps_per_run), "flying");
    let eval = evaluate(settings, |obs| discrete_actions(policy, obs), |t| bar.set_position(u64::from(t) + 1))
        .context("evaluating the autopilot")?;
    bar.finish_and_clear();
    Ok(eval)
}

fn run_eval(args: EvalArgs) -> anyhow::Result<ExitCode> {
    let threads = args.threads.unwrap_or_else(cores).max(1);
    tch::set_num_threads(threads as i32);
    let settings = EvalSettings {
        episodes: args.episodes,
        seed: args.seed,
        steps_per_run: args.steps_per_run,
        all_handover_cases: args.all_handover,
        threads,
        report_cases: args.cases,
    };
    if let Some(baseline) = args.baseline {
        let bar = progress_bar(!args.json, u64::from(settings.steps_per_run), "flying");
        let eval = evaluate(
            &settings,
            |obs| Ok::<_, std::convert::Infallible>(baseline.actions(obs)),
            |t| bar.set_position(u64::from(t) + 1),
        )?;
        bar.finish_and_clear();
        return report(&eval, &format!("baseline {baseline:?}"), args.json);
    }
    let bytes = match &args.policy {
        Some(path) => std::fs::read(path).with_context(|| format!("reading {}", path.display()))?,
        None => blendlab_agents::autopilot::BUILTIN_POLICY.to_vec(),
    };
    let what = args.policy.as_ref().map_or_else(|| "the committed autopilot".to_string(), |p| p.display().to_string());
    let policy = load_policy(&bytes, Device::Cpu).with_context(|| format!("loading {what}"))?;
    let eval = run_evaluation(&policy, &settings, !args.json)?;
    report(&eval, &what, args.json)
}

fn report(eval: &AutopilotEval, what: &str, json: bool) -> anyhow::Result<ExitCode> {
    if json {
        println!("{}", serde_json::to_string(eval)?);
    } else {
        print!("{}", eval.table(what));
    }
    Ok(ExitCode::SUCCESS)
}
