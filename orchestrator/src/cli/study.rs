//! `blendlab study run FILE` and `blendlab demo`: a whole study in this process.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Args, Subcommand};

use blendlab_core::results::StudyResults;
use blendlab_core::study::Study;
use blendlab_orchestrator::jobs::run::{InProcessOptions, run_in_process, write_results};

use super::progress_bar;

#[derive(Debug, Subcommand)]
pub enum StudyCommand {
    /// Run a whole study in this process: every station and the learner over in-process Zenoh.
    Run(StudyRunArgs),
    /// Check a study file and print it resolved (every default filled in), without running it.
    Check(StudyCheckArgs),
    /// Latencies of the study loop over a Zenoh router on 127.0.0.1 (p50, p99 against targets).
    Bench(StudyBenchArgs),
    /// Progress of an orchestrated study: which subject, stage and station; what is left.
    Status(super::orchestrate::StatusArgs),
    /// Withdraw a subject: delete their recordings here, their replay entries at the learner
    /// and their waiting transitions at every station worker; mark the agents that learnt
    /// from them.
    Forget(super::orchestrate::ForgetArgs),
}

#[derive(Debug, Args)]
pub struct StudyBenchArgs {
    /// Emotion samples sent through the router.
    #[arg(long, default_value_t = 2000)]
    samples: usize,
    /// Decisions per station in the lockstep run (two stations).
    #[arg(long, default_value_t = 300)]
    decisions: u32,
    /// Hidden layers of the SAC networks (the policy frame's size follows): [256, 256] is SB3's.
    #[arg(long, value_delimiter = ',', default_values_t = [256, 256])]
    hidden: Vec<i64>,
    /// Keep the stations' outbox in memory (default: on disk, written ahead and fsynced, as a
    /// deployed station keeps it), to see what writing ahead costs.
    #[arg(long)]
    memory_outbox: bool,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct StudyRunArgs {
    /// The study file (TOML; `studies/paper.toml` is the paper's protocol).
    file: PathBuf,
    #[command(flatten)]
    output: OutputArgs,
}

#[derive(Debug, Args)]
pub struct StudyCheckArgs {
    file: PathBuf,
}

#[derive(Debug, Args)]
pub struct OutputArgs {
    /// Where results.json, the resolved study.toml and the agents' checkpoints go
    /// (default: runs/<study id>).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// One JSON object on stdout, nothing else.
    #[arg(long)]
    json: bool,
    /// Serve Prometheus metrics of the learner and every station on this address while it runs.
    #[arg(long, value_name = "ADDR")]
    metrics: Option<std::net::SocketAddr>,
    /// Record every signal in Rerun: `<out>/<study id>.rrd`, with a blueprint by subject.
    #[arg(long)]
    viz: bool,
    /// With --viz, stream to this live viewer too (e.g. rerun+http://127.0.0.1:9876/proxy).
    #[arg(long, value_name = "URL", requires = "viz")]
    viz_viewer: Option<String>,
    /// Learner seeds run at once (default: the machine's cores); the numbers do not depend on it.
    #[arg(long, value_name = "N")]
    threads: Option<usize>,
}

#[derive(Debug, Args)]
pub struct DemoArgs {
    #[command(flatten)]
    output: OutputArgs,
}

pub fn run(command: StudyCommand) -> anyhow::Result<ExitCode> {
    match command {
        StudyCommand::Run(args) => {
            let study = Study::load(&args.file)?;
            run_study(&study, &args.output)
        }
        StudyCommand::Bench(args) => {
            let spinner = super::spinner(!args.json, "measuring the study loop over 127.0.0.1");
            let bench = blendlab_orchestrator::jobs::bench::run(
                args.samples,
                args.decisions,
                &args.hidden,
                !args.memory_outbox,
            )?;
            spinner.finish_and_clear();
            if args.json {
                println!("{}", serde_json::to_string(&bench)?);
            } else {
                println!(
                    "study loop over a Zenoh router at {} (policy frames of {} bytes)",
                    bench.endpoint, bench.policy_frame_bytes
                );
                for l in &bench.latencies {
                    println!(
                        "{:<42} n {:>5}  p50 {:>8.3} ms  p99 {:>8.3} ms  max {:>8.3} ms  target p99 < {:>4} ms  {}",
                        l.stage,
                        l.stats.n,
                        l.stats.p50_ms,
                        l.stats.p99_ms,
                        l.stats.max_ms,
                        l.target_p99_ms,
                        if l.meets_target { "ok" } else { "MISSED" }
                    );
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        StudyCommand::Status(args) => super::orchestrate::status(args),
        StudyCommand::Forget(args) => super::orchestrate::forget(args),
        StudyCommand::Check(args) => {
            let study = Study::load(&args.file)?;
            print!("{}", study.resolved_toml());
            Ok(ExitCode::SUCCESS)
        }
    }
}

pub fn demo(args: DemoArgs) -> anyhow::Result<ExitCode> {
    let study = Study::paper()?;
    run_study(&study, &args.output)
}

fn run_study(study: &Study, output: &OutputArgs) -> anyhow::Result<ExitCode> {
    let out = output.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(study.id()));
    if !output.json {
        let p = &study.file.protocol;
        let l = &study.file.learner;
        eprintln!(
            "study {} from {}: {} subjects, {:?} timing; {} training trials x {} decisions of {} steps at {} steps/s, \
             {} offline gradient steps after each, evaluation {} x {} steps; SAC {:?}, {} gradient steps per transition, \
             batch {}, gamma {}, reward scale {}, learning starts after {}, lr {}, {} torch thread(s) on {}",
            study.id(),
            study.source,
            study.subjects.len(),
            study.file.study.timing,
            p.training_trials,
            p.decisions_per_trial,
            p.decision_period_steps,
            p.steps_per_s,
            p.offline_gradient_steps,
            p.evaluation_trials,
            p.evaluation_trial_steps,
            l.hidden,
            l.gradient_steps_per_transition,
            l.batch_size,
            l.gamma,
            l.reward_scale,
            l.learning_starts_transitions,
            l.learning_rate,
            l.torch_threads,
            l.device,
        );
    }
    // A study run in one process starts from nothing: checkpoints of an earlier run in the same
    // directory would be resumed by the learner while the stations start again from decision 0.
    let checkpoints = out.join("checkpoints");
    if checkpoints.exists() {
        std::fs::remove_dir_all(&checkpoints)
            .with_context(|| format!("clearing the checkpoints of an earlier run in {}", checkpoints.display()))?;
    }
    let bar = progress_bar(!output.json, (study.subjects.len() * study.learner_seeds().len()) as u64, "sessions");
    let (metrics, _server) = super::serve_metrics(output.metrics, output.json)?;
    let viz_rrd = output.viz.then(|| out.join(format!("{}.rrd", study.id())));
    if let Some(rrd) = &viz_rrd {
        std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
        if !output.json {
            eprintln!("recording every signal into {}", rrd.display());
        }
    }
    let threads = output.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from));
    let options = InProcessOptions {
        checkpoint_dir: Some(checkpoints),
        metrics,
        viz_rrd,
        viz_viewer: output.viz_viewer.clone(),
        threads,
    };
    let (mut results, _learner) = run_in_process(study, &options, &|session| {
        bar.inc(1);
        bar.set_message(format!("{} done", session.subject));
    })?;
    bar.finish_and_clear();
    results.out_dir = Some(out.display().to_string());
    write_results(&out, study, &results).with_context(|| format!("writing results into {}", out.display()))?;
    print_results(&results, output.json)?;
    Ok(ExitCode::SUCCESS)
}

pub fn print_results(results: &StudyResults, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string(results)?);
    } else {
        print!("{}", results.table());
        println!(
            "mean reward per 1000-step evaluation trial; normalised: 0 = the better of always-human and \
             always-autopilot, 1 = the oracle. {:.0} s. Results in {}",
            results.wall_s,
            results.out_dir.as_deref().unwrap_or("-")
        );
    }
    Ok(())
}
