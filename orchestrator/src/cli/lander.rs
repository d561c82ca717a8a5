//! `blendlab lander eval` and `blendlab lander bench`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context as _, bail};
use clap::{Args, Subcommand};

use blendlab_env::LanderConfig;
use blendlab_env::bench::{render_cost, step_throughput};
use blendlab_env::eval::{Policy, evaluate};

use super::{progress_bar, spinner};

#[derive(Debug, Subcommand)]
pub enum LanderCommand {
    /// Evaluate a fixed policy over seeded episodes, in the columns of the Gymnasium reference.
    Eval(EvalArgs),
    /// Env steps per second on one core and the cost of a rendered frame; `--gymnasium` runs
    /// Gymnasium's LunarLander side by side and reports the ratio.
    Bench(BenchArgs),
    /// Fly a seeded episode with the heuristic and write the frame after `--steps` as a PNG.
    Render(RenderArgs),
}

#[derive(Debug, Args)]
pub struct RenderArgs {
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Heuristic steps before the frame is taken (the episode's end stops earlier).
    #[arg(long, default_value_t = 60)]
    steps: u32,
    /// Disturb the whole flight: none, fog, blur or wind.
    #[arg(long, default_value = "none")]
    disturbance: String,
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// heuristic, random or noop.
    #[arg(long, default_value = "heuristic")]
    policy: Policy,
    /// The continuous action space (LunarLanderContinuous).
    #[arg(long)]
    continuous: bool,
    /// Gymnasium's `enable_wind` (wind power 15, turbulence 1.5).
    #[arg(long)]
    wind: bool,
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    /// Episode i uses seed `seed + i`.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print the summary as JSON on stdout, nothing else.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Seconds of stepping per measurement.
    #[arg(long, default_value_t = 5.0)]
    duration_s: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    continuous: bool,
    /// Frames rendered per rendering measurement.
    #[arg(long, default_value_t = 300)]
    render_frames: u32,
    /// Also measure Gymnasium 1.4.0 (installed from PyPI into `--gymnasium-venv` on first use).
    #[arg(long)]
    gymnasium: bool,
    #[arg(long, value_name = "DIR", default_value = ".venv-bench")]
    gymnasium_venv: PathBuf,
    #[arg(long)]
    json: bool,
}

pub fn run(command: LanderCommand) -> anyhow::Result<ExitCode> {
    match command {
        LanderCommand::Eval(args) => eval(args),
        LanderCommand::Bench(args) => bench(args),
        LanderCommand::Render(args) => render_png(args),
    }
}

fn render_png(args: RenderArgs) -> anyhow::Result<ExitCode> {
    use blendlab_env::{DisturbanceConfig, DisturbanceKind, DisturbanceSchedule, LunarLander, ScheduleConfig};
    let kind = match args.disturbance.as_str() {
        "none" => None,
        "fog" => Some(DisturbanceKind::Fog),
        "blur" => Some(DisturbanceKind::Blur),
        "wind" => Some(DisturbanceKind::Wind),
        other => bail!("unknown disturbance `{other}` (none, fog, blur or wind)"),
    };
    let config = LanderConfig::default();
    let mut env = match kind {
        None => LunarLander::new(config)?,
        Some(kind) => {
            let schedule = DisturbanceSchedule::new(DisturbanceConfig {
                kind,
                schedule: ScheduleConfig::Intervals { intervals_steps: vec![[0, u64::MAX]] },
                seed: args.seed,
                ..Default::default()
            })?;
            LunarLander::with_disturbances(config, schedule)?
        }
    };
    let (mut obs, _) = env.reset(Some(args.seed));
    for _ in 0..args.steps {
        let step = env.step(blendlab_env::heuristic::heuristic(&obs, false))?;
        obs = step.obs;
        if step.terminated || step.truncated {
            break;
        }
    }
    let frame = blendlab_env::render::render(&env);
    let file = std::fs::File::create(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), frame.width as u32, frame.height as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().with_context(|| format!("writing {}", args.out.display()))?;
    writer.write_image_data(&frame.rgb).with_context(|| format!("writing {}", args.out.display()))?;
    writer.finish().with_context(|| format!("writing {}", args.out.display()))?;
    println!("{}: frame after step {} of seed {}", args.out.display(), args.steps, args.seed);
    Ok(ExitCode::SUCCESS)
}

fn eval(args: EvalArgs) -> anyhow::Result<ExitCode> {
    let config = LanderConfig { continuous: args.continuous, enable_wind: args.wind, ..Default::default() };
    let bar = progress_bar(!args.json, args.episodes as u64, "episodes");
    let (summary, _) = evaluate(args.policy, &config, args.episodes, args.seed, |_| bar.inc(1))?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(ExitCode::SUCCESS);
    }
    let o = |k: &str| summary.outcomes.get(k).copied().unwrap_or(0.0);
    println!(
        "{:?} policy, {}{}, {} episodes from seed {}",
        summary.policy,
        if summary.continuous { "continuous" } else { "discrete" },
        if summary.wind { ", wind" } else { "" },
        summary.episodes,
        summary.first_seed
    );
    println!(
        "  return mean {:.1}  std {:.1}  median {:.1}  min {:.1}  max {:.1}",
        summary.return_mean, summary.return_std, summary.return_median, summary.return_min, summary.return_max
    );
    println!("  fraction > 200: {:.3}   mean length: {:.1}", summary.frac_return_gt_200, summary.length_mean);
    println!(
        "  landed {:.3} / crash {:.3} / out of bounds {:.3} / time limit {:.3}",
        o("landed"),
        o("crash"),
        o("out_of_bounds"),
        o("time_limit")
    );
    Ok(ExitCode::SUCCESS)
}

fn bench(args: BenchArgs) -> anyhow::Result<ExitCode> {
    let duration = Duration::from_secs_f64(args.duration_s);
    let config = LanderConfig { continuous: args.continuous, ..Default::default() };
    let spin = spinner(!args.json, "stepping blendlab's lander");
    let ours = step_throughput(&config, args.seed, duration)?;
    spin.set_message("rendering");
    let render = render_cost(args.seed, args.render_frames)?;
    spin.finish_and_clear();
    let gymnasium = if args.gymnasium {
        Some(gymnasium_steps_per_s(&args.gymnasium_venv, args.duration_s, args.continuous, !args.json)?)
    } else {
        None
    };
    let ratio = gymnasium.map(|g| ours.steps_per_s / g);
    let profile = if cfg!(debug_assertions) {
        "dev (env and physics at opt-level 3, physics without debug assertions)"
    } else {
        "release"
    };
    if args.json {
        let report = serde_json::json!({
            "build_profile": profile,
            "blendlab": ours,
            "gymnasium_steps_per_s": gymnasium,
            "ratio_vs_gymnasium": ratio,
            "render": render,
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("blendlab lander bench ({profile} build, one core, random actions, resets included)");
    println!("  blendlab:  {:>9.0} steps/s  ({} steps, {} episodes)", ours.steps_per_s, ours.steps, ours.episodes);
    if let (Some(g), Some(r)) = (gymnasium, ratio) {
        println!("  gymnasium: {g:>9.0} steps/s  (1.4.0, unwrapped, same run)");
        println!("  ratio:     {r:>9.2}x");
    }
    println!(
        "  render: {:.2} ms/frame clear, {:.2} fog, {:.2} blur (600x400 RGB)",
        render.clear_ms_per_frame, render.fog_ms_per_frame, render.blur_ms_per_frame
    );
    Ok(ExitCode::SUCCESS)
}

/// The Python side of the comparison, measured as the reference figure was: unwrapped env,
/// 1000 pre-drawn random actions cycled, resets inside the loop.
const GYMNASIUM_BENCH: &str = r#"
import json, sys, time
import numpy as np
from gymnasium.envs.box2d.lunar_lander import LunarLander
duration, continuous = float(sys.argv[1]), sys.argv[2] == "1"
env = LunarLander(continuous=continuous)
rng = np.random.default_rng(0)
actions = [rng.uniform(-1, 1, size=2).astype(np.float32) for _ in range(1000)] if continuous else [int(a) for a in rng.integers(0, 4, size=1000)]
env.reset(seed=0)
steps, start = 0, time.perf_counter()
while time.perf_counter() - start < duration:
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        steps += 1
        if terminated or truncated:
            env.reset()
elapsed = time.perf_counter() - start
print(json.dumps({"steps": steps, "elapsed_s": elapsed, "steps_per_s": steps / elapsed}))
"#;

fn gymnasium_steps_per_s(venv: &Path, duration_s: f64, continuous: bool, show: bool) -> anyhow::Result<f64> {
    let python = super::pyvenv::ensure(venv, &["gymnasium[box2d]==1.4.0"], show)?;
    let spin = spinner(show, "stepping Gymnasium's lander");
    let args = [duration_s.to_string(), if continuous { "1" } else { "0" }.to_string()];
    let report = super::pyvenv::run_json(&python, GYMNASIUM_BENCH, &args, "the Gymnasium benchmark");
    spin.finish_and_clear();
    report?["steps_per_s"].as_f64().context("the Gymnasium benchmark printed no steps_per_s")
}
