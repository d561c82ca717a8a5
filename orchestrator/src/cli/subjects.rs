//! `blendlab subjects`: the synthetic subjects, their separability and their baselines.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Args, Subcommand};
use tch::Device;

use blendlab_agents::autopilot::builtin_policy;
use blendlab_core::subjects::baselines::{ProfileBaselines, TrialSettings, profile_baselines, rescue_rate};
use blendlab_core::subjects::{SubjectProfile, builtin_profiles, load_profiles};
use blendlab_env::DisturbanceKind;
use blendlab_perception::separability::face_separability;

use super::progress_bar;

#[derive(Debug, Subcommand)]
pub enum SubjectsCommand {
    /// The profiles and the separability of each face (held-out AUC, fog on vs off).
    List(CommonArgs),
    /// Reward per 1000-step trial of the oracle, always-human, always-autopilot and random
    /// blending for every profile, with 95% intervals.
    Baselines(BaselineArgs),
    /// Fits the lander potential of the `potential_shaped` learning signal in simulation: the
    /// value of a lander's state to a seeing pilot (of the tuning profiles by default), from
    /// states as a study reaches them (`core/src/learning_signal/fit.rs`).
    FitPotential(FitPotentialArgs),
}

#[derive(Debug, Args)]
pub struct FitPotentialArgs {
    /// The pilots to fit on: the tuning set, never a reported subject.
    #[arg(long, value_name = "FILE", default_value = "core/profiles/tuning.json")]
    profiles: PathBuf,
    /// The study's rate (the pilots' delays are seconds at this rate).
    #[arg(long, default_value_t = 10.0)]
    steps_per_s: f64,
    /// Behaviour trials per profile (the last tenth held out for scoring).
    #[arg(long, default_value_t = 120)]
    trials: u32,
    #[arg(long, default_value_t = 6000)]
    gradient_steps: usize,
    /// Who flies on from a state to value it: `oracle` (the same game, the oracle deciding) or
    /// `seeing-pilot` (a fresh pilot who can see, in clear weather).
    #[arg(long, default_value = "oracle")]
    continuation: String,
    #[arg(long, default_value_t = blendlab_core::learning_signal::fit::FitSettings::default().seed)]
    seed: u64,
    /// Where to write it (a study names it with `[learner] potential_file`).
    #[arg(long, value_name = "FILE", default_value = "lander-potential.json")]
    out: PathBuf,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct CommonArgs {
    /// A profile file (default: the six built in; format in `orchestrator/src/subjects/mod.rs`).
    #[arg(long, value_name = "FILE")]
    profiles: Option<PathBuf>,
    /// 0: the profiles as written; 1: their shifts shrunk to nothing, noise tripled.
    #[arg(long, default_value_t = 0.0)]
    difficulty: f64,
    /// Face samples per second.
    #[arg(long, default_value_t = 3.0)]
    face_rate_hz: f64,
    /// Length of the session the separability is measured on.
    #[arg(long, default_value_t = 20.0)]
    separability_minutes: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct BaselineArgs {
    #[command(flatten)]
    common: CommonArgs,
    #[arg(long, default_value_t = 10)]
    trials: u32,
    /// The study's real-time rate (the pilot's delays are seconds at this rate).
    #[arg(long, default_value_t = 50.0)]
    steps_per_s: f64,
    /// Trials `face_ceiling`'s reader is fitted on (seeded apart from the evaluation's).
    #[arg(long, default_value_t = 20)]
    tuning_trials: u32,
    /// Flies the blur disturbance instead of fog: the pilot sees everything (its clear-weather rate).
    #[arg(long)]
    blur: bool,
}

fn profiles(args: &CommonArgs) -> anyhow::Result<Vec<SubjectProfile>> {
    Ok(match &args.profiles {
        Some(path) => load_profiles(path)?,
        None => builtin_profiles()?,
    })
}

fn separability(profile: &SubjectProfile, args: &CommonArgs) -> anyhow::Result<f64> {
    let s = face_separability(&profile.face, args.face_rate_hz, args.difficulty, args.separability_minutes, args.seed)
        .with_context(|| format!("separability of `{}`", profile.name))?;
    Ok(s.auc)
}

pub fn run(command: SubjectsCommand) -> anyhow::Result<ExitCode> {
    match command {
        SubjectsCommand::List(args) => list(&args),
        SubjectsCommand::Baselines(args) => baselines(&args),
        SubjectsCommand::FitPotential(args) => fit_potential(&args),
    }
}

fn list(args: &CommonArgs) -> anyhow::Result<ExitCode> {
    let profiles = profiles(args)?;
    let mut rows = Vec::new();
    for p in &profiles {
        rows.push(serde_json::json!({ "name": p.name, "description": p.description, "separability_auc": separability(p, args)? }));
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "profiles": rows }))?);
    } else {
        for r in &rows {
            println!(
                "{:<18} AUC {:.3}  {}",
                r["name"].as_str().unwrap_or(""),
                r["separability_auc"].as_f64().unwrap_or(0.0),
                r["description"].as_str().unwrap_or("")
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn baselines(args: &BaselineArgs) -> anyhow::Result<ExitCode> {
    let profiles = profiles(&args.common)?;
    let autopilot = builtin_policy(Device::Cpu).context("loading the committed autopilot")?;
    let settings = TrialSettings {
        trials: args.trials,
        seed: args.common.seed,
        steps_per_s: args.steps_per_s,
        tuning_trials: args.tuning_trials,
        disturbance: if args.blur { DisturbanceKind::Blur } else { DisturbanceKind::Fog },
        ..Default::default()
    };
    if settings.trials < 2 {
        anyhow::bail!("--trials must be at least 2 for a confidence interval");
    }
    let bar = progress_bar(!args.common.json, profiles.len() as u64, "profiles");
    let mut out: Vec<ProfileBaselines> = Vec::new();
    let mut rescues = Vec::new();
    for p in &profiles {
        let auc = separability(p, &args.common)?;
        out.push(
            profile_baselines(p, &autopilot, &settings, auc).with_context(|| format!("baselines of `{}`", p.name))?,
        );
        rescues.push(rescue_rate(p, &autopilot, &settings).with_context(|| format!("rescues of `{}`", p.name))?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    if args.common.json {
        let profiles: Vec<serde_json::Value> = out
            .iter()
            .zip(&rescues)
            .map(|(b, r)| {
                let mut v = serde_json::to_value(b).unwrap_or_default();
                v["autopilot_rescue"] = serde_json::to_value(r).unwrap_or_default();
                v
            })
            .collect();
        let report =
            serde_json::json!({ "settings": settings, "difficulty": args.common.difficulty, "profiles": profiles });
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "reward per {}-step trial, {} trials, blending every {} steps, default fog, seed {}",
        settings.trial_steps, settings.trials, settings.decision_period_steps, settings.seed
    );
    println!(
        "{:<18} {:>6} {:>6} {:>18} {:>18} {:>18} {:>18} {:>18} {:>18} {:>8}",
        "profile",
        "AUC",
        "play",
        "oracle",
        "always human",
        "always autopilot",
        "random",
        "hindsight",
        "face ceiling",
        "rescue"
    );
    let cell = |e: &blendlab_core::subjects::baselines::Estimate| format!("{:>8.1} ± {:<7.1}", e.mean, e.ci95);
    for (b, r) in out.iter().zip(&rescues) {
        println!(
            "{:<18} {:>6.3} {:>6.3} {:>18} {:>18} {:>18} {:>18} {:>18} {:>18} {:>8.3}",
            b.name,
            b.separability_auc,
            b.in_play_auc,
            cell(&b.oracle),
            cell(&b.always_human),
            cell(&b.always_autopilot),
            cell(&b.random),
            cell(&b.hindsight),
            cell(&b.face_ceiling),
            r.rescue_rate
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn fit_potential(args: &FitPotentialArgs) -> anyhow::Result<ExitCode> {
    use blendlab_core::learning_signal::fit::{FitSettings, fit_potential};
    let profiles = load_profiles(&args.profiles)?;
    let autopilot = builtin_policy(Device::Cpu).context("loading the committed autopilot")?;
    tch::set_num_threads(1);
    let settings =
        FitSettings::for_command(&args.continuation, args.steps_per_s, args.trials, args.gradient_steps, args.seed)?;
    let profiles_file = args.profiles.display().to_string();
    let command = settings.command(&profiles_file);
    if !args.json {
        eprintln!("fitting on {} profiles, {} trials each ({command})", profiles.len(), args.trials);
    }
    let start = std::time::Instant::now();
    let potential = fit_potential(&profiles, &autopilot, &settings, &profiles_file, &command)
        .context("fitting the lander potential")?;
    let text = serde_json::to_string_pretty(&potential)?;
    std::fs::write(&args.out, format!("{text}\n")).with_context(|| format!("writing {}", args.out.display()))?;
    let mut summary = serde_json::to_value(&potential.provenance)?;
    summary["out"] = args.out.display().to_string().into();
    summary["fingerprint"] = potential.fingerprint().into();
    summary["wall_s"] = start.elapsed().as_secs_f64().into();
    if args.json {
        println!("{summary}");
    } else {
        let p = &potential.provenance;
        println!(
            "{}: rho {:.3} per step, {} states (held out {}), held-out R^2 {:.3} ({:.3} at decision instants), {:.0} s",
            args.out.display(),
            p.reward_rate_per_step,
            p.samples,
            p.held_out_samples,
            p.held_out_r2,
            p.held_out_r2_decision_states,
            start.elapsed().as_secs_f64()
        );
    }
    Ok(ExitCode::SUCCESS)
}
