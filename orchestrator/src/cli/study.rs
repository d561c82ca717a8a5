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
    /// Run a grid of overrides of a study file (`--set learner.gamma=0.5,0.9`), each variant a
    /// whole `study run`; writes sweep.json, sweep.md and sweep.html with every variant's scores.
    Sweep(StudySweepArgs),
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
    /// Decisions per station (default: 300 in the two-station lockstep run; with --stations,
    /// 20, one a second).
    #[arg(long)]
    decisions: Option<u32>,
    /// Hidden layers of the SAC networks (the policy frame's size follows); default [256, 256]
    /// (SB3's) in the lockstep run, the paper study's [64, 64] with --stations.
    #[arg(long, value_delimiter = ',')]
    hidden: Option<Vec<i64>>,
    /// Keep the stations' outbox in memory (default: on disk, each transition written as it is
    /// sent and fsynced within 50 ms, as a deployed station keeps it), to see what the disk costs.
    #[arg(long)]
    memory_outbox: bool,
    /// How the loop scales instead: this many asynchronous real-time stations (50 Hz game
    /// state each) against one learner; several counts (`8,16,32`) run one after another.
    #[arg(long, value_delimiter = ',', value_name = "N")]
    stations: Vec<usize>,
    /// With --stations: stations per Zenoh client session (one station machine).
    #[arg(long, value_name = "N")]
    stations_per_session: Option<usize>,
    /// With --stations: the learner's update ratio (default: the paper study's 20).
    #[arg(long)]
    gradient_steps_per_transition: Option<u32>,
    /// With --stations: the learner's batch (default: the paper study's 128).
    #[arg(long)]
    batch_size: Option<u32>,
    /// With --stations: every station starts at the same instant, so that all decide in the
    /// same millisecond every second (the worst case); by default each starts at a phase of its
    /// own within one decision period, as independent stations fly.
    #[arg(long)]
    aligned_starts: bool,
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
pub struct StudySweepArgs {
    /// The study file the variants override.
    file: PathBuf,
    /// A dotted key of the study file and the values it takes (`learner.gamma=0.5,0.9`,
    /// `protocol.decisions_per_trial=60,120`, `subjects.0.profile=smiler,stoic`); several give
    /// the grid of every combination, the first varying slowest.
    #[arg(long = "set", value_name = "KEY=V1,V2,...", required = true)]
    set: Vec<blendlab_core::sweep::Axis>,
    /// Where sweep.json, sweep.md, sweep.html and each variant's run (`variant-NN/`) go
    /// (default: runs/<study id>-sweep).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// One JSON object on stdout (the sweep), nothing else.
    #[arg(long)]
    json: bool,
    /// Jobs of a variant run at once (default: the machine's cores); the numbers do not depend on it.
    #[arg(long, value_name = "N")]
    threads: Option<usize>,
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
    /// The study's independent jobs run at once: learner seeds and each subject's baselines
    /// (default: the machine's cores; 1 runs them one after another); the numbers do not
    /// depend on it.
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
        StudyCommand::Bench(args) if !args.stations.is_empty() => scale_bench(&args),
        StudyCommand::Bench(args) => {
            let spinner = super::spinner(!args.json, "measuring the study loop over 127.0.0.1");
            let bench = blendlab_orchestrator::jobs::bench::run(
                args.samples,
                args.decisions.unwrap_or(300),
                args.hidden.as_deref().unwrap_or(&[256, 256]),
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
        StudyCommand::Sweep(args) => sweep(&args),
        StudyCommand::Check(args) => {
            let study = Study::load(&args.file)?;
            print!("{}", study.resolved_toml());
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// Where ingest p99 counts as past the knee.
const KNEE_MS: f64 = 50.0;

fn scale_bench(args: &StudyBenchArgs) -> anyhow::Result<ExitCode> {
    use blendlab_orchestrator::jobs::scale::{self, ScaleSettings};
    let defaults = ScaleSettings::default();
    let settings = ScaleSettings {
        decisions: args.decisions.unwrap_or(defaults.decisions),
        stations_per_session: args.stations_per_session.unwrap_or(defaults.stations_per_session),
        hidden: args.hidden.clone().unwrap_or(defaults.hidden),
        gradient_steps_per_transition: args
            .gradient_steps_per_transition
            .unwrap_or(defaults.gradient_steps_per_transition),
        batch_size: args.batch_size.unwrap_or(defaults.batch_size),
        durable_outbox: !args.memory_outbox,
        aligned_starts: args.aligned_starts,
    };
    if let Some(bad) = args.stations.iter().find(|&&n| n == 0) {
        anyhow::bail!("--stations: {bad} stations cannot run a study; give counts of at least 1");
    }
    let bar = progress_bar(!args.json, args.stations.len() as u64, "station counts");
    let mut rows = Vec::new();
    for &n in &args.stations {
        bar.set_message(format!("{n} stations, {} s of flight each", settings.decisions));
        rows.push(scale::run(n, &settings)?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    if args.json {
        let json = if rows.len() == 1 { serde_json::to_string(&rows[0])? } else { serde_json::to_string(&rows)? };
        println!("{json}");
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{:>8} {:>6} {:>8} {:>5} {:>11} {:>11} {:>14} {:>11} {:>11}",
        "stations",
        "sent",
        "ingested",
        "lost",
        "ingest p50",
        "ingest p99",
        "delivery p99",
        "learner cpu",
        "process cpu"
    );
    for r in &rows {
        println!(
            "{:>8} {:>6} {:>8} {:>5} {:>8.2} ms {:>8.2} ms {:>11.2} ms {:>11.2} {:>11.2}",
            r.stations,
            r.sent,
            r.ingested,
            r.lost,
            r.ingest_p50_ms,
            r.ingest_p99_ms,
            r.adoption_p99_ms,
            r.learner_cpu_cores,
            r.process_cpu_cores
        );
    }
    match scale::knee(&rows, KNEE_MS) {
        Some(n) => println!("knee: ingest p99 passes {KNEE_MS} ms at {n} stations"),
        None => println!("knee: ingest p99 stayed under {KNEE_MS} ms at every count measured"),
    }
    Ok(ExitCode::SUCCESS)
}

pub fn demo(args: DemoArgs) -> anyhow::Result<ExitCode> {
    let study = Study::paper()?;
    run_study(&study, &args.output)
}

fn run_study(study: &Study, output: &OutputArgs) -> anyhow::Result<ExitCode> {
    let out = output.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(study.id()));
    if !output.json {
        eprintln!("{}", study.describe());
    }
    let bar = progress_bar(!output.json, (study.subjects.len() * study.learner_runs()) as u64, "sessions");
    let (metrics, _server) = super::serve_metrics(output.metrics, output.json)?;
    let viz_rrd = output.viz.then(|| out.join(format!("{}.rrd", study.id())));
    if let Some(rrd) = &viz_rrd {
        std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
        if !output.json {
            eprintln!("recording every signal into {}", rrd.display());
        }
    }
    let options = InProcessOptions {
        checkpoint_dir: Some(out.join("checkpoints")),
        metrics,
        viz_rrd,
        viz_viewer: output.viz_viewer.clone(),
        threads: output.threads.unwrap_or_else(default_threads),
    };
    let (results, report) = run_into(study, &out, &options, &bar, "")?;
    bar.finish_and_clear();
    print_results(&results, output.json)?;
    if !output.json {
        println!("report: {} (and report.html, plots/ beside it)", report.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

/// Runs `study` in this process into `out` (its checkpoints from nothing): results.json, the
/// resolved study.toml and the report; returns the results and the report's path.
fn run_into(
    study: &Study,
    out: &std::path::Path,
    options: &InProcessOptions,
    bar: &indicatif::ProgressBar,
    label: &str,
) -> anyhow::Result<(StudyResults, PathBuf)> {
    // A study run in one process starts from nothing: checkpoints of an earlier run in the same
    // directory would be resumed by the learner while the stations start again from decision 0.
    if let Some(checkpoints) = options.checkpoint_dir.as_ref().filter(|c| c.exists()) {
        std::fs::remove_dir_all(checkpoints)
            .with_context(|| format!("clearing the checkpoints of an earlier run in {}", checkpoints.display()))?;
    }
    let (mut results, _learner) = run_in_process(study, options, &|session| {
        bar.inc(1);
        bar.set_message(format!("{label}{} done", session.subject));
    })?;
    results.out_dir = Some(out.display().to_string());
    write_results(out, study, &results).with_context(|| format!("writing results into {}", out.display()))?;
    let report = blendlab_core::report::Report {
        study,
        results: &results,
        sessions: &[],
        cross_subject: &[],
        orchestrator_starts: None,
    };
    let report = blendlab_core::report::write_report(out, &report)
        .map_err(|e| anyhow::anyhow!("writing the report into {}: {e}", out.display()))?;
    Ok((results, report))
}

/// `study sweep`: every variant checked before any runs, then each run as `study run` runs it.
fn sweep(args: &StudySweepArgs) -> anyhow::Result<ExitCode> {
    use blendlab_core::sweep::{SweepReport, grid, summarise, variant_study, write_sweep};
    let text = std::fs::read_to_string(&args.file).with_context(|| format!("reading {}", args.file.display()))?;
    let source = args.file.display().to_string();
    let variants = grid(&args.set);
    let studies: Vec<Study> =
        variants.iter().map(|v| variant_study(&text, &source, args.file.parent(), v)).collect::<Result<_, _>>()?;
    let id = studies.first().map_or_else(String::new, |s| s.id().to_string());
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(format!("{id}-sweep")));
    let sessions: usize = studies.iter().map(|s| s.subjects.len() * s.learner_runs()).sum();
    let bar = progress_bar(!args.json, sessions as u64, "sessions");
    let started = std::time::Instant::now();
    let mut rows = Vec::new();
    for (variant, study) in variants.iter().zip(&studies) {
        let dir = out.join(variant.dir_name());
        let options = InProcessOptions {
            checkpoint_dir: Some(dir.join("checkpoints")),
            metrics: None,
            viz_rrd: None,
            viz_viewer: None,
            threads: args.threads.unwrap_or_else(default_threads),
        };
        let t = std::time::Instant::now();
        let (results, _) = run_into(study, &dir, &options, &bar, &format!("variant {}: ", variant.index))?;
        rows.push(summarise(variant, study, &results, t.elapsed().as_secs_f64(), &dir));
    }
    bar.finish_and_clear();
    let report = SweepReport {
        file: source,
        study: id,
        axes: args.set.clone(),
        variants: rows,
        wall_s: started.elapsed().as_secs_f64(),
    };
    let path =
        write_sweep(&out, &report).map_err(|e| anyhow::anyhow!("writing the sweep into {}: {e}", out.display()))?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", blendlab_core::sweep::sweep_markdown(&report));
        println!("sweep: {} (and sweep.html, sweep.json, plots/ beside it)", path.display());
    }
    Ok(ExitCode::SUCCESS)
}

pub fn print_results(results: &StudyResults, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string(results)?);
    } else {
        print!("{}", results.tables());
    }
    Ok(())
}
