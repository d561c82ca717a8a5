//! Running a study: every station and the learner on one Zenoh session in this process
//! (`blendlab study run`, `blendlab demo`), or the stations of some subjects against a learner
//! elsewhere (`blendlab station`). The same session code runs in both, so the same study gives
//! the same numbers either way (lockstep timing).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use blendlab_agents::autopilot::builtin_policy;

use crate::learner::service::{LearnerOptions, LearnerReport, run_learner};
use crate::net;
use crate::station::link::{ZenohStationLink, open_outbox};
use crate::telemetry::Metrics;
use crate::telemetry::viz::VizBridge;
use blendlab_core::run::results::StudyResults;
use blendlab_core::run::session::run_session;
use blendlab_core::run::{SeedRun, StudyRunError, run_study, session_id};
use blendlab_core::study::{Pace, ResolvedSubject, Study};
use blendlab_core::wire::record::SessionResult;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{0}")]
    Net(#[from] net::NetError),
    #[error("{0}")]
    Station(#[from] blendlab_core::run::session::StationError),
    #[error("{0}")]
    Learner(#[from] crate::learner::service::LearnerError),
    #[error("{0}")]
    Study(#[from] StudyRunError),
    #[error("{path}: {message}")]
    Output { path: String, message: String },
    #[error("{0}")]
    Thread(String),
}

/// Runs the sessions of `subjects` on `session`, one thread per station, and returns their
/// results in the order given. `progress` hears of each finished session.
pub fn run_stations(
    session: &zenoh::Session,
    study: &Study,
    subjects: &[ResolvedSubject],
    progress: &(dyn Fn(&SessionResult) + Sync),
) -> Result<Vec<SessionResult>, RunError> {
    run_stations_with_metrics(session, study, subjects, None, progress)
}

/// [`run_stations`], counting into `metrics`.
pub fn run_stations_with_metrics(
    session: &zenoh::Session,
    study: &Study,
    subjects: &[ResolvedSubject],
    metrics: Option<Arc<Metrics>>,
    progress: &(dyn Fn(&SessionResult) + Sync),
) -> Result<Vec<SessionResult>, RunError> {
    run_stations_durable(session, study, subjects, metrics, None, progress)
}

/// [`run_stations_with_metrics`], each station's outbox on disk in `outbox_root/<station>`
/// (in memory without a root); real-time stations start at phases of their own
/// (`blendlab_core::run::start_offsets`).
pub fn run_stations_durable(
    session: &zenoh::Session,
    study: &Study,
    subjects: &[ResolvedSubject],
    metrics: Option<Arc<Metrics>>,
    outbox_root: Option<&std::path::Path>,
    progress: &(dyn Fn(&SessionResult) + Sync),
) -> Result<Vec<SessionResult>, RunError> {
    // Real-time stations of one process start at phases of their own, as independent ones do;
    // simulated ones fly as fast as they can, and their numbers never depend on when.
    let offsets = match study.file.station.pace {
        Pace::RealTime => blendlab_core::run::start_offsets(study, false),
        Pace::Simulated => Default::default(),
    };
    let offset = |s: &ResolvedSubject| offsets.get(&s.station).copied().unwrap_or(Duration::ZERO);
    run_stations_staggered(session, study, subjects, metrics, outbox_root, &offset, progress)
}

/// [`run_stations_durable`], each station starting its session `start_offset(subject)` after
/// its link is open. Stations started by one call otherwise fly in phase: every one decides in
/// the same millisecond each decision period, which stations on machines of their own, started
/// by their operators, never do.
pub fn run_stations_staggered(
    session: &zenoh::Session,
    study: &Study,
    subjects: &[ResolvedSubject],
    metrics: Option<Arc<Metrics>>,
    outbox_root: Option<&std::path::Path>,
    start_offset: &(dyn Fn(&ResolvedSubject) -> Duration + Sync),
    progress: &(dyn Fn(&SessionResult) + Sync),
) -> Result<Vec<SessionResult>, RunError> {
    std::thread::scope(|scope| {
        let handles: Vec<_> = subjects
            .iter()
            .map(|subject| {
                let metrics = metrics.clone();
                scope.spawn(move || -> Result<SessionResult, RunError> {
                    tch::set_num_threads(study.file.learner.torch_threads);
                    let autopilot = builtin_policy(tch::Device::Cpu)
                        .map_err(|e| RunError::Thread(format!("loading the autopilot: {e}")))?;
                    let dir = outbox_root.map(|root| root.join(&subject.station));
                    let outbox = open_outbox(session, study, &subject.station, dir)?;
                    for r in outbox.recovered() {
                        tracing::info!(
                            "station {}: resending {} unacknowledged transitions of session {} from its outbox",
                            subject.station,
                            r.transitions,
                            r.session
                        );
                    }
                    let mut link = ZenohStationLink::open_with_outbox(
                        session,
                        study,
                        subject,
                        &session_id(subject),
                        metrics,
                        outbox,
                    )?;
                    std::thread::sleep(start_offset(subject));
                    let result = run_session(study, subject, &autopilot, &mut link);
                    if let Err(e) = &result {
                        blendlab_core::run::session::end_failed_session(&mut link, study, subject, e);
                    }
                    let result = result?;
                    progress(&result);
                    Ok(result)
                })
            })
            .collect();
        // Each station's end was acknowledged by the learner (`StationLink::end_session`):
        // the caller may close the session at once.
        handles
            .into_iter()
            .map(|h| h.join().map_err(|_| RunError::Thread("a station thread panicked".into()))?)
            .collect()
    })
}

/// What an in-process run writes and serves besides its results.
#[derive(Clone, Default)]
pub struct InProcessOptions {
    pub checkpoint_dir: Option<PathBuf>,
    pub metrics: Option<Arc<Metrics>>,
    /// Record every signal into this `.rrd` (the Rerun bridge).
    pub viz_rrd: Option<PathBuf>,
    /// ... and stream it to this viewer too (`rerun+http://127.0.0.1:9876/proxy`).
    pub viz_viewer: Option<String>,
    /// Jobs run at once: learner seeds (each a whole study run) and each subject's baselines
    /// (0 or 1: one after another).
    pub threads: usize,
}

impl std::fmt::Debug for InProcessOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InProcessOptions")
            .field("checkpoint_dir", &self.checkpoint_dir)
            .field("viz_rrd", &self.viz_rrd)
            .field("viz_viewer", &self.viz_viewer)
            .finish_non_exhaustive()
    }
}

/// The whole study in this process, once per learner seed (`Study::learner_seeds`), up to
/// `options.threads` jobs (seeds, each subject's baselines) at a time. Each seed is a
/// lockstep run of its own (its own in-process Zenoh session, learner and stations), so the
/// numbers depend on the seeds alone, whatever the thread count. The recording, the metrics and
/// the learner report are the first seed's; checkpoints go to `seed-<seed>/` under the
/// checkpoint directory when there are several seeds.
pub fn run_in_process(
    study: &Study,
    options: &InProcessOptions,
    progress: &(dyn Fn(&SessionResult) + Sync),
) -> Result<(StudyResults, LearnerReport), RunError> {
    // Before any job: the first seed's bridge would refuse only after the other seeds had run.
    if let Some(rrd) = options.viz_rrd.as_ref().filter(|_| cfg!(not(feature = "viz"))) {
        return Err(RunError::Output { path: rrd.display().to_string(), message: crate::telemetry::NOT_BUILT.into() });
    }
    let started = Instant::now();
    let meter = blendlab_core::cpu_split::Meter::start();
    tch::set_num_threads(study.file.learner.torch_threads);
    let several = study.learner_seeds().len() > 1;
    let seed_options = |run: SeedRun<'_>, seed: u64| {
        let first = run.is_first();
        InProcessOptions {
            checkpoint_dir: options.checkpoint_dir.as_ref().map(|d| {
                let d = run.learner.map_or_else(|| d.clone(), |name| d.join(name));
                if several { d.join(format!("seed-{seed}")) } else { d }
            }),
            metrics: if first { options.metrics.clone() } else { None },
            viz_rrd: if first { options.viz_rrd.clone() } else { None },
            viz_viewer: if first { options.viz_viewer.clone() } else { None },
            threads: 1,
        }
    };
    let run_seed =
        |run: SeedRun<'_>, seeded: &Study| run_one_seed(seeded, &seed_options(run, seeded.file.learner.seed), progress);
    let (mut results, mut learners) = run_study(study, options.threads, &run_seed)?;
    results.wall_s = started.elapsed().as_secs_f64();
    results.cpu_split = Some(meter.split());
    results.provenance = Some(blendlab_core::run::results::RunProvenance::of(study));
    let learner = learners.swap_remove(0);
    results.learner = serde_json::to_value(&learner.counts).unwrap_or_default();
    Ok((results, learner))
}

/// One learner seed's run: the learner and every station on one in-process Zenoh session.
fn run_one_seed(
    study: &Study,
    options: &InProcessOptions,
    progress: &(dyn Fn(&SessionResult) + Sync),
) -> Result<(Vec<SessionResult>, LearnerReport), RunError> {
    let session = zenoh::Wait::wait(zenoh::open(net::local_config()?))
        .map_err(net::zenoh_err("opening the study's in-process Zenoh session"))?;
    let viz = match &options.viz_rrd {
        Some(rrd) => Some(
            VizBridge::start(&session, study, rrd, options.viz_viewer.as_deref())
                .map_err(|e| RunError::Output { path: rrd.display().to_string(), message: e.to_string() })?,
        ),
        None => None,
    };
    let (checkpoint_dir, metrics) = (options.checkpoint_dir.clone(), options.metrics.clone());
    let stop = Arc::new(AtomicBool::new(false));
    let learner_options = LearnerOptions { checkpoint_dir, until_done: true, metrics: metrics.clone() };
    let (sessions, learner) = std::thread::scope(|scope| {
        let learner = scope.spawn(|| run_learner(&session, study, &learner_options, stop.clone()));
        let sessions = run_stations_with_metrics(&session, study, &study.subjects, metrics, progress);
        if sessions.is_err() {
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
        }
        let learner = learner.join().map_err(|_| RunError::Thread("the learner thread panicked".into()));
        (sessions, learner)
    });
    if let Some(viz) = viz {
        viz.finish();
    }
    let sessions = sessions?;
    let learner = learner??;
    let _ = zenoh::Wait::wait(session.close());
    Ok((sessions, learner))
}
