//! `blendlab orchestrator`, `blendlab study status`, `blendlab eval cross-subject` and
//! `blendlab replay counterfactual`: running a study across machines and reading its directory.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::{Context as _, bail};
use clap::{Args, Subcommand};

use blendlab_core::findings::cross_subject::run_job;
use blendlab_core::study::{CrossSubjectJob, CrossSubjectKind, Study};
use blendlab_core::study_dir::StudyDir;
use blendlab_core::study_dir::state::{SessionStatus, StudyState};
use blendlab_orchestrator::net;
use blendlab_orchestrator::scheduler::{Progress, run_orchestrator};

#[derive(Debug, Args)]
pub struct OrchestratorArgs {
    #[arg(long, value_name = "FILE")]
    study: PathBuf,
    /// The study directory: state, recordings, results and report (default: runs/<study id>).
    /// Start again on the same directory to resume.
    #[arg(long, value_name = "DIR")]
    dir: Option<PathBuf>,
    /// The study's router to join ...
    #[arg(long, value_name = "ENDPOINT", conflicts_with = "listen")]
    connect: Vec<String>,
    /// ... or be the router, listening here (127.0.0.1 unless the study spans machines).
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// `user:password` for a study whose [deployment] requires authentication.
    #[arg(long, value_name = "FILE")]
    credentials: Option<PathBuf>,
    /// One JSON object (the final state) on stdout, nothing on a terminal.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct StatusArgs {
    /// The study directory.
    #[arg(long, value_name = "DIR")]
    study: PathBuf,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct ForgetArgs {
    /// The study directory.
    #[arg(long, value_name = "DIR")]
    study: PathBuf,
    /// The subject's pseudonymous id.
    subject: String,
    /// The study's router, to reach the learner and the station workers.
    #[arg(long, value_name = "ENDPOINT", default_value = blendlab_orchestrator::defaults::ROUTER_ENDPOINT)]
    connect: Vec<String>,
    /// `user:password` for a study whose [deployment] requires authentication.
    #[arg(long, value_name = "FILE")]
    credentials: Option<PathBuf>,
    /// How long to wait for the machines' answers.
    #[arg(long, default_value_t = blendlab_orchestrator::defaults::FORGET_WAIT_S)]
    wait_s: f64,
    /// Only the study directory: no machine is asked (run again with the network later).
    #[arg(long)]
    offline: bool,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Pooled agents trained offline on some subjects' recorded transitions, tested live on others.
    CrossSubject(CrossSubjectArgs),
}

#[derive(Debug, Args)]
pub struct CrossSubjectArgs {
    #[arg(long, value_name = "FILE")]
    study: PathBuf,
    /// The study directory whose recordings train the agents (default: runs/<study id>).
    #[arg(long, value_name = "DIR")]
    dir: Option<PathBuf>,
    /// Run this kind instead of the study file's [[cross_subject]] jobs.
    #[arg(long, value_enum)]
    kind: Option<KindArg>,
    /// Folds of `--kind k-fold`.
    #[arg(long)]
    k: Option<u32>,
    #[arg(long)]
    gradient_steps: Option<u32>,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Subcommand)]
pub enum ReplayCommand {
    /// A new policy on a recorded session: where it disagrees, and (synthetic subjects) the
    /// session's trials re-flown under it with the same seeds.
    Counterfactual(CounterfactualArgs),
}

#[derive(Debug, Args)]
pub struct CounterfactualArgs {
    /// The study directory.
    #[arg(long, value_name = "DIR")]
    study: PathBuf,
    /// The recorded session (`s01-a1`: see `blendlab study status`).
    #[arg(long)]
    session: String,
    /// A learner checkpoint directory of an agent, or a policy snapshot file.
    #[arg(long, value_name = "PATH")]
    policy: PathBuf,
    /// Also re-fly the session's trials under the new policy (synthetic subjects).
    #[arg(long)]
    rerun: bool,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum KindArg {
    LeaveOneOut,
    KFold,
    Matrix,
}

fn connect(args: &OrchestratorArgs, study: &Study) -> anyhow::Result<zenoh::Session> {
    if args.listen.is_empty() {
        let connect = if args.connect.is_empty() {
            vec![blendlab_orchestrator::defaults::ROUTER_ENDPOINT.to_string()]
        } else {
            args.connect.clone()
        };
        return super::parts::client(&connect, study, args.credentials.as_deref());
    }
    let mut config = net::router_config(&args.listen)?;
    blendlab_orchestrator::net_security::secure_router(
        &study.file.deployment,
        &mut config,
        study.id(),
        &blendlab_core::study::access::station_scopes(study),
    )?;
    zenoh::Wait::wait(zenoh::open(config))
        .map_err(|e| anyhow::anyhow!("opening a router on {}: {e}", args.listen.join(", ")))
}

pub async fn orchestrator(args: OrchestratorArgs) -> anyhow::Result<ExitCode> {
    let study = Study::load(&args.study)?;
    let dir = args.dir.clone().unwrap_or_else(|| PathBuf::from("runs").join(study.id()));
    let stop = Arc::new(AtomicBool::new(false));
    super::parts::stop_on_signal(stop.clone());
    let json = args.json;
    let state = tokio::task::spawn_blocking(move || -> anyhow::Result<StudyState> {
        let session = connect(&args, &study)?;
        let bar = super::progress_bar(!json, study.subjects.len() as u64, "sessions");
        let say = |line: String| {
            if !json {
                bar.println(line);
            }
        };
        let state = run_orchestrator(&session, &study, &dir, stop, &|p| match p {
            Progress::Assigned { subject, session, station, first_stage } => {
                say(format!("{subject}: session {session} on {station} from stage {}", first_stage + 1));
            }
            Progress::Stage { subject, stage } => say(format!("{subject}: stage {} recorded", stage + 1)),
            Progress::Ended { subject, session, outcome, reason } => {
                if matches!(outcome, blendlab_core::study_dir::state::AttemptOutcome::Done) {
                    bar.inc(1);
                }
                say(format!(
                    "{subject}: session {session} {outcome:?}{}",
                    reason.as_ref().map_or(String::new(), |r| format!(": {r}"))
                ));
            }
            Progress::Finished => say(format!("study complete: {}", dir.join("report.md").display())),
        })?;
        bar.finish_and_clear();
        let _ = zenoh::Wait::wait(session.close());
        Ok(state)
    })
    .await
    .context("the orchestrator's thread")??;
    if json {
        println!("{}", serde_json::to_string(&state)?);
    }
    Ok(if state.complete { ExitCode::SUCCESS } else { ExitCode::from(3) })
}

pub fn status(args: StatusArgs) -> anyhow::Result<ExitCode> {
    let dir = StudyDir::new(&args.study);
    let Some(state) = StudyState::load(&dir.state())? else {
        bail!(
            "{}: no state.json (not a study directory, or the orchestrator never started there)",
            args.study.display()
        )
    };
    if args.json {
        println!("{}", serde_json::to_string(&state)?);
        return Ok(ExitCode::SUCCESS);
    }
    let study = Study::load(&dir.study_file()).ok();
    let stages = study.as_ref().map_or(0, |s| s.file.protocol.training_trials);
    println!(
        "study {}: {} of {} sessions ended{}; {} orchestrator start(s)",
        state.study,
        state.sessions.len() - state.remaining(),
        state.sessions.len(),
        if state.complete { ", complete" } else { "" },
        state.orchestrator_starts
    );
    println!("{:<12} {:<8} {:>8} {:>9}  {:<14} now", "subject", "status", "stages", "attempts", "station");
    for s in &state.sessions {
        let withdrawn = state.forgotten.iter().find(|f| f.subject == s.subject);
        let now = match (s.status, s.attempts.last()) {
            _ if withdrawn.is_some() => {
                let marked = withdrawn.map(|f| f.agents_marked.join(", ")).unwrap_or_default();
                format!(
                    "withdrawn (study forget); agents that learnt from them: {}",
                    if marked.is_empty() { "-" } else { &marked }
                )
            }
            (SessionStatus::Running, Some(a)) => format!("session {} from stage {}", a.session, a.first_stage + 1),
            (SessionStatus::Pending, Some(a)) => {
                format!("waiting for a station ({})", a.reason.as_deref().unwrap_or("-"))
            }
            (SessionStatus::Pending, None) => {
                match study.as_ref().and_then(|st| st.subject(&s.subject)).and_then(|r| r.worker.clone()) {
                    Some(pinned) => format!("waiting for its station worker {pinned}"),
                    None => "waiting for a station".into(),
                }
            }
            (SessionStatus::Failed, Some(a)) => a.reason.clone().unwrap_or_default(),
            _ => String::new(),
        };
        println!(
            "{:<12} {:<8} {:>8} {:>9}  {:<14} {}",
            s.learner_seed.map_or_else(|| s.subject.clone(), |seed| format!("{} seed {seed}", s.subject)),
            format!("{:?}", s.status).to_lowercase(),
            format!("{}/{stages}", s.stages.len()),
            s.attempts.len(),
            s.attempts.last().map_or("-", |a| a.station.as_str()),
            now
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub fn eval(command: EvalCommand) -> anyhow::Result<ExitCode> {
    let EvalCommand::CrossSubject(args) = command;
    let study = Study::load(&args.study)?;
    let dir = StudyDir::new(&args.dir.clone().unwrap_or_else(|| PathBuf::from("runs").join(study.id())));
    let jobs = match args.kind {
        Some(kind) => vec![CrossSubjectJob {
            kind: match kind {
                KindArg::LeaveOneOut => CrossSubjectKind::LeaveOneOut,
                KindArg::KFold => CrossSubjectKind::KFold,
                KindArg::Matrix => CrossSubjectKind::Matrix,
            },
            subjects: None,
            k: args.k,
            gradient_steps: args.gradient_steps,
            evaluation_trials: None,
        }],
        None if study.file.cross_subject.is_empty() => {
            bail!("{} declares no [[cross_subject]] jobs; give --kind leave-one-out, k-fold or matrix", study.source)
        }
        None => study.file.cross_subject.clone(),
    };
    if matches!(args.kind, Some(KindArg::KFold)) && args.k.is_none_or(|k| k < 2 || k as usize > study.subjects.len()) {
        bail!("--kind k-fold needs --k between 2 and the study's {} subjects", study.subjects.len());
    }
    let spinner = super::spinner(!args.json, "training and evaluating cross-subject agents");
    let baselines = blendlab_core::run::study_baselines(&study)?;
    let mut reports = Vec::new();
    for (i, job) in jobs.iter().enumerate() {
        reports.push(run_job(&study, job, i, &dir.recordings(), &baselines).map_err(anyhow::Error::msg)?);
    }
    spinner.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string(&reports)?);
    } else {
        for r in &reports {
            println!(
                "{:?}: {} gradient steps per agent, {} evaluation trials",
                r.kind, r.gradient_steps, r.evaluation_trials
            );
            for c in &r.cells {
                println!(
                    "  trained on {:<40} tested on {:<8} {:>8.1} ± {:>6.1}  normalised {}",
                    c.train.join(","),
                    c.test,
                    c.mean,
                    c.ci95,
                    c.normalised_score.map_or_else(|| "n/a".into(), |v| format!("{v:.2}"))
                );
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

pub fn replay(command: ReplayCommand) -> anyhow::Result<ExitCode> {
    let ReplayCommand::Counterfactual(args) = command;
    let dir = StudyDir::new(&args.study);
    let policy = blendlab_core::findings::counterfactual::load_policy(&args.policy).map_err(anyhow::Error::msg)?;
    let spinner = super::spinner(!args.json && args.rerun, "re-flying the session under the new policy");
    let report = blendlab_core::findings::counterfactual::replay(&dir, &args.session, &policy, args.rerun)
        .map_err(anyhow::Error::msg)?;
    spinner.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "session {} ({}): {} decisions, the new policy agrees on {} ({:.1}%); human flies {:.1}% recorded, {:.1}% new",
        report.session,
        report.subject,
        report.decisions,
        report.agreements,
        100.0 * report.agreement_rate,
        100.0 * report.recorded_human_fraction,
        100.0 * report.new_human_fraction
    );
    for d in report.disagreements.iter().take(20) {
        println!("  decision {:>5}: recorded {:+.2}, new {:+.2}", d.decision_index, d.recorded_action, d.new_action);
    }
    if let Some(r) = &report.rerun {
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        println!(
            "re-run: training trials {:?}; evaluation mean {:.1} (the session's last stage: {})",
            r.training_trial_rewards.iter().map(|v| format!("{v:.1}")).collect::<Vec<_>>(),
            mean(&r.evaluation_rewards),
            r.recorded_last_stage_rewards.as_ref().map_or_else(|| "n/a".into(), |v| format!("{:.1}", mean(v)))
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub fn forget(args: ForgetArgs) -> anyhow::Result<ExitCode> {
    use blendlab_orchestrator::scheduler::forget::forget_subject;
    let dir = StudyDir::new(&args.study);
    let study =
        Study::load(&dir.study_file()).with_context(|| format!("{}: not a study directory", args.study.display()))?;
    let session = if args.offline {
        None
    } else {
        Some(super::parts::client(&args.connect, &study, args.credentials.as_deref())?)
    };
    let wait = std::time::Duration::from_secs_f64(args.wait_s.max(0.1));
    let outcome = forget_subject(session.as_ref(), &dir, &args.subject, wait)?;
    if let Some(session) = session {
        let _ = zenoh::Wait::wait(session.close());
    }
    if args.json {
        println!("{}", serde_json::to_string(&outcome)?);
    } else {
        println!(
            "{}: {} recording files of sessions [{}] deleted from {}",
            outcome.subject,
            outcome.recording_files_removed,
            outcome.sessions.join(", "),
            args.study.display()
        );
        for m in &outcome.machines {
            println!(
                "  {}: {} replay entries, {} outbox transitions, {} files deleted{}",
                m.machine,
                m.replay_removed,
                m.outbox_removed,
                m.files_removed,
                if m.replay_unattributed > 0 {
                    format!("; {} replay entries of unknown source could not be checked", m.replay_unattributed)
                } else {
                    String::new()
                }
            );
        }
        if !outcome.agents_marked.is_empty() {
            println!(
                "  agents that learnt from them (marked; retrain without them): {}",
                outcome.agents_marked.join(", ")
            );
        }
        if outcome.report_rewritten {
            println!("  results.json, report.md and the plots were written again without them");
        }
        for e in &outcome.errors {
            eprintln!("  error: {e}");
        }
    }
    if !outcome.learner_answered || !outcome.errors.is_empty() {
        if !args.json {
            eprintln!(
                "not every machine confirmed (no learner answered, or errors above): run the same command again \
                 once they are up; what is done stays done"
            );
        }
        return Ok(ExitCode::from(3));
    }
    Ok(ExitCode::SUCCESS)
}
