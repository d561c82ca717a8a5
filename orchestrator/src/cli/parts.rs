//! The parts of a study as separate processes: `blendlab router`, `blendlab learner` and
//! `blendlab station`, which find each other through a Zenoh router endpoint.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context as _, bail};
use clap::Args;

use blendlab_core::study::Study;
use blendlab_core::study::access::station_scopes;
use blendlab_orchestrator::jobs::run::run_stations_durable;
use blendlab_orchestrator::learner::service::{LearnerOptions, run_learner};
use blendlab_orchestrator::net;
use blendlab_orchestrator::net_security::{Credentials, secure_client, secure_router};

#[derive(Debug, Args)]
pub struct RouterArgs {
    /// Endpoints to listen on; bind to 127.0.0.1 unless the study spans machines.
    #[arg(long, value_name = "ENDPOINT", default_value = blendlab_orchestrator::defaults::ROUTER_ENDPOINT)]
    listen: Vec<String>,
    /// Secure the router with this study's [deployment] settings (TLS, users, access control).
    #[arg(long, value_name = "FILE")]
    study: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct LearnerArgs {
    #[arg(long, value_name = "FILE")]
    study: PathBuf,
    /// The router to join.
    #[arg(long, value_name = "ENDPOINT", default_value = blendlab_orchestrator::defaults::ROUTER_ENDPOINT)]
    connect: Vec<String>,
    /// Checkpoints of every agent (restored from here at start).
    #[arg(long, value_name = "DIR")]
    checkpoint_dir: Option<PathBuf>,
    /// Exit once training is over and every station of the study has finished.
    #[arg(long)]
    until_done: bool,
    /// `user:password` for a study whose [deployment] requires authentication.
    #[arg(long, value_name = "FILE")]
    credentials: Option<PathBuf>,
    /// Overrides the study's `learner.device` (`cpu`, `cuda`, `cuda:N`).
    #[arg(long)]
    device: Option<String>,
    /// Serve Prometheus metrics on this address (e.g. 127.0.0.1:9464; port 0 picks one).
    #[arg(long, value_name = "ADDR")]
    metrics: Option<std::net::SocketAddr>,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct StationArgs {
    #[arg(long, value_name = "FILE")]
    study: PathBuf,
    #[arg(long, value_name = "ENDPOINT", default_value = blendlab_orchestrator::defaults::ROUTER_ENDPOINT)]
    connect: Vec<String>,
    /// Subject ids of the study to run here, comma-separated (default: all), each at its own
    /// station id.
    #[arg(long, value_delimiter = ',', conflicts_with = "worker")]
    subjects: Vec<String>,
    /// Be a station worker with this id: run whatever sessions the orchestrator assigns, one
    /// at a time, until stopped.
    #[arg(long, value_name = "ID")]
    worker: Option<String>,
    /// `user:password` for a study whose [deployment] requires authentication.
    #[arg(long, value_name = "FILE")]
    credentials: Option<PathBuf>,
    /// Where unacknowledged transitions wait on disk, one directory per station id (default:
    /// `$XDG_STATE_HOME/blendlab/<study>/outbox`, or `~/.local/state/...`). A station restarted
    /// on the same directory sends again what its predecessor still held.
    #[arg(long, value_name = "DIR")]
    outbox_dir: Option<PathBuf>,
    /// Serve Prometheus metrics on this address (e.g. 127.0.0.1:9465; port 0 picks one).
    #[arg(long, value_name = "ADDR")]
    metrics: Option<std::net::SocketAddr>,
    /// A person flies (the game window, the keyboard, `--source` as the camera): the one
    /// subject named by `--subjects`, or, with `--worker`, whoever the orchestrator assigns.
    #[arg(long, requires = "source")]
    human: bool,
    #[command(flatten)]
    person: super::human::HumanArgs,
    /// With --human: `{"sessions": [...], "human": {...}}` (frame times, keys, camera).
    #[arg(long)]
    json: bool,
}

/// Sets `stop` on SIGINT or SIGTERM.
pub fn stop_on_signal(stop: Arc<AtomicBool>) {
    tokio::spawn(async move {
        let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(s) => s,
            Err(_) => return,
        };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
        stop.store(true, Ordering::Relaxed);
    });
}

/// A client of the study's router, secured as the study's [deployment] says.
pub fn client(
    connect: &[String],
    study: &Study,
    credentials: Option<&std::path::Path>,
) -> anyhow::Result<zenoh::Session> {
    let mut config = net::client_config(connect, Duration::from_secs(10))?;
    let credentials = credentials.map(Credentials::from_file).transpose()?;
    secure_client(&study.file.deployment, &mut config, credentials.as_ref())?;
    zenoh::Wait::wait(zenoh::open(config))
        .map_err(|e| anyhow::anyhow!("no router answered at {}: {e}", connect.join(", ")))
}

pub async fn router(args: RouterArgs) -> anyhow::Result<ExitCode> {
    let mut config = net::router_config(&args.listen)?;
    if let Some(path) = &args.study {
        let study = Study::load(path)?;
        secure_router(&study.file.deployment, &mut config, study.id(), &station_scopes(&study))?;
    }
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("opening a router on {}: {e}", args.listen.join(", ")))?;
    if args.json {
        println!("{}", serde_json::json!({"zid": session.zid().to_string(), "listen": args.listen}));
    } else {
        eprintln!("router {} listening on {}; Ctrl-C or SIGTERM stops it", session.zid(), args.listen.join(", "));
    }
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
    session.close().await.map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
    Ok(ExitCode::SUCCESS)
}

pub async fn learner(args: LearnerArgs) -> anyhow::Result<ExitCode> {
    let mut study = Study::load(&args.study)?;
    if let Some(device) = &args.device {
        study.file.learner.device = device.clone();
    }
    let stop = Arc::new(AtomicBool::new(false));
    stop_on_signal(stop.clone());
    let (metrics, _server) = super::serve_metrics(args.metrics, args.json)?;
    let options = LearnerOptions { checkpoint_dir: args.checkpoint_dir.clone(), until_done: args.until_done, metrics };
    let json = args.json;
    let report = tokio::task::spawn_blocking(move || -> anyhow::Result<_> {
        tch::set_num_threads(study.file.learner.torch_threads);
        let session = client(&args.connect, &study, args.credentials.as_deref())?;
        if !json {
            eprintln!(
                "learner for study {}: {} agents, on {}",
                study.id(),
                study.agents().len(),
                study.file.learner.device
            );
        }
        let report = run_learner(&session, &study, &options, stop)?;
        let _ = zenoh::Wait::wait(session.close());
        Ok(report)
    })
    .await
    .context("the learner's thread")??;
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        eprintln!(
            "learner: {} transitions received, {} accepted, {} duplicates, rejected {:?}",
            report.counts.received, report.counts.accepted, report.counts.duplicates, report.counts.rejected
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn station(args: StationArgs) -> anyhow::Result<ExitCode> {
    let study = Study::load(&args.study)?;
    let outbox_root = match &args.outbox_dir {
        Some(dir) => dir.clone(),
        None => blendlab_orchestrator::defaults::outbox_root(study.id())
            .context("neither XDG_STATE_HOME nor HOME is set: say where the outbox goes with --outbox-dir")?,
    };
    if let Some(worker) = args.worker.clone() {
        let stop = Arc::new(AtomicBool::new(false));
        stop_on_signal(stop.clone());
        let (metrics, _server) = super::serve_metrics(args.metrics, args.json)?;
        let json = args.json;
        tokio::task::spawn_blocking(move || -> anyhow::Result<()> {
            tch::set_num_threads(study.file.learner.torch_threads);
            let session = client(&args.connect, &study, args.credentials.as_deref())?;
            let outbox = Some(outbox_root.join(&worker));
            let human = args.human.then(|| {
                let person = args.person.clone();
                blendlab_orchestrator::station::human::HumanWorker {
                    options: person.options(),
                    perceiver: Box::new(move || person.perceiver()),
                }
            });
            blendlab_orchestrator::station::worker::run_worker(
                &session,
                &study,
                &worker,
                blendlab_orchestrator::station::worker::WorkerOptions { metrics, outbox_dir: outbox, human },
                stop,
                &|line| {
                    if !json {
                        eprintln!("{line}");
                    }
                },
            )?;
            let _ = zenoh::Wait::wait(session.close());
            Ok(())
        })
        .await
        .context("the worker's thread")??;
        return Ok(ExitCode::SUCCESS);
    }
    let subjects = if args.subjects.is_empty() {
        study.subjects.clone()
    } else {
        let mut chosen = Vec::new();
        for id in &args.subjects {
            match study.subject(id) {
                Some(s) => chosen.push(s.clone()),
                None => bail!("--subjects: `{id}` is not a subject of {}", study.source),
            }
        }
        chosen
    };
    let json = args.json;
    let (metrics, _server) = super::serve_metrics(args.metrics, args.json)?;
    if args.human {
        let [subject] = subjects.as_slice() else {
            bail!("--human flies one subject: name it with --subjects (the study has {})", subjects.len());
        };
        let subject = subject.clone();
        let (report, result) = tokio::task::spawn_blocking(move || -> anyhow::Result<_> {
            let session = client(&args.connect, &study, args.credentials.as_deref())?;
            let session_id = blendlab_core::run::session_id(&subject);
            let outcome = blendlab_orchestrator::station::human::run_human_session(
                &session,
                &study,
                &subject,
                &session_id,
                args.person.options(),
                args.person.perceiver(),
                Some(outbox_root.join(&subject.station)),
                metrics,
            );
            let _ = zenoh::Wait::wait(session.close());
            let (result, report) = outcome?;
            Ok((report, result))
        })
        .await
        .context("the station's thread")??;
        if json {
            println!("{}", serde_json::json!({"sessions": [result], "human": report}));
        } else {
            eprintln!(
                "station {}: session of {} done, stage means {:?}",
                result.station, result.subject, result.stage_means
            );
            super::human::print_report(&report);
        }
        return Ok(ExitCode::SUCCESS);
    }
    let results = tokio::task::spawn_blocking(move || -> anyhow::Result<_> {
        let session = client(&args.connect, &study, args.credentials.as_deref())?;
        let results = run_stations_durable(&session, &study, &subjects, metrics, Some(&outbox_root), &|r| {
            if !json {
                eprintln!("station {}: session of {} done, stage means {:?}", r.station, r.subject, r.stage_means);
            }
        })?;
        let _ = zenoh::Wait::wait(session.close());
        Ok(results)
    })
    .await
    .context("the stations' thread")??;
    if json {
        println!("{}", serde_json::to_string(&results)?);
    }
    Ok(ExitCode::SUCCESS)
}
