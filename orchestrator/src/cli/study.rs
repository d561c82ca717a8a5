//! `blendlab study run FILE` and `blendlab demo`: a whole study in this process.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context as _;
use clap::{Args, Subcommand};

use blendlab_core::run::results::StudyResults;
use blendlab_core::study::Study;
use blendlab_orchestrator::jobs::run::{InProcessOptions, run_in_process};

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
    /// How many subjects the study needs: the probability that it finds its learner above the
    /// better fixed policy with N subjects, from resampled simulated runs; power.json, .md, .html.
    Power(StudyPowerArgs),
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
pub struct StudyPowerArgs {
    /// The study file: its protocol and primary learner fly the pool.
    file: PathBuf,
    /// Study sizes, subjects (each at least 2).
    #[arg(long, value_delimiter = ',', default_value = "4,8,16,32")]
    subjects: Vec<usize>,
    /// Training minutes per subject (sets the decisions per training trial; default: the file's).
    #[arg(long)]
    minutes: Option<f64>,
    /// The paired test's level.
    #[arg(long, default_value_t = 0.05)]
    alpha: f64,
    /// Draw subjects from this profiles file's profiles (default: the shipped ones).
    #[arg(long, value_name = "FILE")]
    profiles: Option<PathBuf>,
    /// Simulated studies per size.
    #[arg(long, default_value_t = 2000)]
    studies: usize,
    /// Reuse a run already flown as the pool instead of flying one: DIR holds its results.json
    /// and resolved study.toml (`study run --out DIR`, `demo --out DIR`, or an earlier power's
    /// `pool/`). Refused unless its protocol, stations and primary learner are the file's and
    /// its subjects are the pool's profiles, one each.
    #[arg(long, value_name = "DIR")]
    pool: Option<PathBuf>,
    #[command(flatten)]
    output: DesignOutputArgs,
}

/// Where `study sweep` and `study power` write, and how.
#[derive(Debug, Args)]
pub struct DesignOutputArgs {
    /// Where the page (`sweep` or `power`: .json, .md, .html, plots/) and the runs behind it
    /// (`variant-NN/`, `pool/`) go (default: runs/<study id>-sweep or runs/<study id>-power).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// One JSON object on stdout (the page's JSON), nothing else.
    #[arg(long)]
    json: bool,
    /// Jobs of a run at once (default: the machine's cores); the numbers do not depend on it.
    #[arg(long, value_name = "N")]
    threads: Option<usize>,
}

#[derive(Debug, Args)]
pub struct StudySweepArgs {
    /// The study file the variants override.
    file: PathBuf,
    /// A dotted key of the study file and the values it takes (`learner.gamma=0.5,0.9`,
    /// `protocol.decisions_per_trial=60,120`, `subjects.0.profile=smiler,stoic`); several give
    /// the grid of every combination, the first varying slowest.
    #[arg(long = "set", value_name = "KEY=V1,V2,...", required = true)]
    set: Vec<blendlab_core::design::sweep::Axis>,
    /// Run the variants' seed jobs on the station workers of this router (`station --worker ID
    /// --study FILE`), as many at once as there are workers; the numbers are the same as here.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// User and password for the router (a study with `[deployment]` credentials).
    #[arg(long, value_name = "FILE", requires = "connect")]
    credentials: Option<PathBuf>,
    #[command(flatten)]
    output: DesignOutputArgs,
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
        StudyCommand::Power(args) => power(&args),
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

/// A run with its checkpoints in `checkpoints`, no metrics and no recording.
fn quiet_options(checkpoints: PathBuf, threads: Option<usize>) -> InProcessOptions {
    InProcessOptions {
        checkpoint_dir: Some(checkpoints),
        metrics: None,
        viz_rrd: None,
        viz_viewer: None,
        threads: threads.unwrap_or_else(default_threads),
    }
}

/// A page's JSON on stdout with `--json`, else its markdown and where it is.
fn print_page(
    json: bool,
    value: &impl serde::Serialize,
    markdown: &str,
    path: &std::path::Path,
    name: &str,
) -> anyhow::Result<ExitCode> {
    if json {
        println!("{}", serde_json::to_string(value)?);
    } else {
        print!("{markdown}");
        println!("{name}: {} (and {name}.html, {name}.json, plots/ beside it)", path.display());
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
    let report = write_run(study, out, &results)?;
    Ok((results, report))
}

/// results.json, the resolved study.toml and the report of a run into `out`; the report's path.
fn write_run(study: &Study, out: &std::path::Path, results: &StudyResults) -> anyhow::Result<PathBuf> {
    blendlab_core::findings::report::write_run(out, study, results)
        .map_err(|e| anyhow::anyhow!("writing into {}: {e}", out.display()))
}

/// `study sweep`: every variant checked before any runs, then each run as `study run` runs it.
fn sweep(args: &StudySweepArgs) -> anyhow::Result<ExitCode> {
    use blendlab_core::design::sweep::{SweepReport, grid, summarise, variant_study, write_sweep};
    let text = std::fs::read_to_string(&args.file).with_context(|| format!("reading {}", args.file.display()))?;
    let source = args.file.display().to_string();
    let variants = grid(&args.set);
    let studies: Vec<Study> =
        variants.iter().map(|v| variant_study(&text, &source, args.file.parent(), v)).collect::<Result<_, _>>()?;
    let id = studies.first().map_or_else(String::new, |s| s.id().to_string());
    let out = args.output.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(format!("{id}-sweep")));
    let sessions: usize = studies.iter().map(|s| s.subjects.len() * s.learner_runs()).sum();
    let bar = progress_bar(!args.output.json, sessions as u64, "sessions");
    let started = std::time::Instant::now();
    let (mut rows, mut jobs) = (Vec::new(), Vec::new());
    if args.connect.is_empty() {
        for (variant, study) in variants.iter().zip(&studies) {
            let dir = out.join(variant.dir_name());
            let options = quiet_options(dir.join("checkpoints"), args.output.threads);
            let t = std::time::Instant::now();
            let (results, _) = run_into(study, &dir, &options, &bar, &format!("variant {}: ", variant.index))?;
            rows.push(summarise(variant, study, &results, Some(t.elapsed().as_secs_f64()), &dir));
        }
    } else {
        use blendlab_core::run::job_pool::JobPool;
        let planned = blendlab_core::design::sweep::pool_jobs(&variants, &studies)?;
        let session = super::parts::client(&args.connect, &studies[0], args.credentials.as_deref())?;
        let keys = blendlab_core::wire::protocol::StudyKeys::new(&id)?;
        let mut pool = JobPool::new(planned.clone());
        bar.set_length(planned.len() as u64);
        let o = &studies[0].file.orchestrator;
        let timing = (Duration::from_secs_f64(o.poll_period_s), Duration::from_secs_f64(o.station_lost_after_s));
        blendlab_orchestrator::scheduler::pool::run_pool(&session, &keys, &mut pool, timing, &|event| {
            if event.contains(" done on ") {
                bar.inc(1);
            }
            bar.set_message(event.to_string());
        })?;
        let _ = zenoh::Wait::wait(session.close());
        let (sessions, records) = pool.finish().context("the pool ended with jobs missing")?;
        for (variant, study) in variants.iter().zip(&studies) {
            let mut results = blendlab_core::design::sweep::variant_results(study, variant, &planned, &sessions)
                .map_err(anyhow::Error::msg)?;
            let dir = out.join(variant.dir_name());
            results.out_dir = Some(dir.display().to_string());
            write_run(study, &dir, &results)?;
            rows.push(summarise(variant, study, &results, None, &dir));
        }
        jobs = records;
    }
    bar.finish_and_clear();
    let report = SweepReport {
        file: source,
        study: id,
        axes: args.set.clone(),
        variants: rows,
        wall_s: started.elapsed().as_secs_f64(),
        jobs,
    };
    let path =
        write_sweep(&out, &report).map_err(|e| anyhow::anyhow!("writing the sweep into {}: {e}", out.display()))?;
    print_page(args.output.json, &report, &blendlab_core::design::sweep::sweep_markdown(&report), &path, "sweep")
}

/// `study power`: the pool flown once as `study run` flies it, then resampled.
fn power(args: &StudyPowerArgs) -> anyhow::Result<ExitCode> {
    use blendlab_core::design::power::{
        PowerReport, PowerSettings, TEST, analyse, pool_study, smallest_for_80_percent,
        smallest_for_80_percent_pool_low, write_power,
    };
    let settings = PowerSettings { subjects: args.subjects.clone(), alpha: args.alpha, studies: args.studies };
    settings.check()?;
    let text = std::fs::read_to_string(&args.file).with_context(|| format!("reading {}", args.file.display()))?;
    let source = args.file.display().to_string();
    let pool = pool_study(&text, &source, args.file.parent(), args.profiles.as_deref(), args.minutes)?;
    let out = args.output.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(format!("{}-power", pool.id())));
    let started = std::time::Instant::now();
    let results = match &args.pool {
        Some(dir) => reused_pool(&pool, dir)?,
        None => {
            let sessions = (pool.subjects.len() * pool.learner_runs()) as u64;
            let bar = progress_bar(!args.output.json, sessions, "pool sessions");
            let options = quiet_options(out.join("pool/checkpoints"), args.output.threads);
            let (results, _) = run_into(&pool, &out.join("pool"), &options, &bar, "pool: ")?;
            bar.finish_and_clear();
            results
        }
    };
    let (profiles, curve) = analyse(&results, &settings, pool.file.study.seed)?;
    let p = &pool.file.protocol;
    let report = PowerReport {
        file: source,
        study: pool.id().to_string(),
        training_minutes_per_subject: f64::from(p.training_trials * p.decisions_per_trial * p.decision_period_steps)
            / p.steps_per_s
            / 60.0,
        test: TEST.into(),
        pool: profiles,
        smallest_subjects_for_80_percent: smallest_for_80_percent(&curve),
        smallest_subjects_for_80_percent_pool_low: smallest_for_80_percent_pool_low(&curve),
        pool_from: args.pool.as_ref().map(|dir| dir.display().to_string()),
        curve,
        settings,
        wall_s: started.elapsed().as_secs_f64(),
    };
    let path =
        write_power(&out, &report).map_err(|e| anyhow::anyhow!("writing the analysis into {}: {e}", out.display()))?;
    print_page(args.output.json, &report, &blendlab_core::design::power::power_markdown(&report), &path, "power")
}

/// `study power --pool DIR`: the run in `dir`, checked to be a draw of `pool`'s design.
fn reused_pool(pool: &Study, dir: &std::path::Path) -> anyhow::Result<StudyResults> {
    let read = |name: &str| {
        let path = dir.join(name);
        std::fs::read_to_string(&path).with_context(|| format!("--pool: reading {}", path.display()))
    };
    let study_path = dir.join("study.toml");
    let run = Study::parse(&read("study.toml")?, &study_path.display().to_string(), Some(dir))?;
    let results: StudyResults = serde_json::from_str(&read("results.json")?)
        .with_context(|| format!("--pool: {} is not a run's results", dir.join("results.json").display()))?;
    blendlab_core::design::power::check_reused_pool(pool, &run, &results)?;
    Ok(results)
}

pub fn print_results(results: &StudyResults, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string(results)?);
    } else {
        print!("{}", results.tables());
        if let Some(split) = &results.cpu_split {
            println!("{}", split.describe());
        }
    }
    Ok(())
}
