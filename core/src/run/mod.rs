//! A whole study's flow, whatever carries its messages: the baselines once on the study's own
//! evaluation trials, one run per learner seed (seeds and each subject's baselines `threads`
//! jobs at a time; each seed's numbers depend on the seeds alone), and the results merged over
//! the seeds. The transport is the caller's:
//! `blendlab study run` runs each seed over an in-process Zenoh session, [`crate::run::memory`] over
//! memory, and the two give the same numbers.
//!
//! Its parts: a station's session behind its link and front-end traits (`session`), a learner's
//! agent (`agent`) and the directory its checkpoint is swapped into whole (`durable`), the study
//! without a network (`memory`), the results it merges over seeds and scores against the
//! baselines (`results`), the per-subject gate on an agent's evaluation policy (`gate`), a station worker's command rules (`worker`), a sweep's jobs on the
//! workers (`job_pool`) and what a learner has heard of each session's end (`end_watch`).

pub mod agent;
pub mod durable;
pub mod end_watch;
pub mod gate;
pub mod job_pool;
pub mod memory;
pub mod results;
pub mod session;
pub mod worker;

use std::sync::atomic::{AtomicUsize, Ordering};

use blendlab_agents::autopilot::builtin_policy;
use blendlab_faces::separability::face_separability;

use crate::run::results::{StudyResults, merge_seeds};
use crate::study::{ResolvedSubject, Study};
use crate::subjects::baselines::{ProfileBaselines, TrialSettings, profile_baselines};
use crate::wire::protocol::SeedJob;
use crate::wire::record::SessionResult;

#[derive(Debug, thiserror::Error)]
pub enum StudyRunError {
    #[error("baselines of `{subject}`: {message}")]
    Baselines { subject: String, message: String },
    #[error("loading the autopilot: {0}")]
    Autopilot(String),
    #[error("{0}")]
    Thread(String),
    #[error(transparent)]
    Numerics(#[from] blendlab_agents::numerics::NumericsError),
}

/// When each station starts flying after its link is open: all at once when `aligned`, else
/// uniform over one decision period, drawn from the study's seed, as stations on machines of
/// their own, started by their operators, fly (never all deciding in the same millisecond).
pub fn start_offsets(study: &Study, aligned: bool) -> std::collections::HashMap<String, std::time::Duration> {
    let protocol = &study.file.protocol;
    let period_s = f64::from(protocol.decision_period_steps) / protocol.steps_per_s;
    let mut rng = blendlab_env::rng::Rng::derived(study.file.study.seed, START_OFFSET_STREAM);
    let spread_s = if aligned { 0.0 } else { period_s };
    study
        .subjects
        .iter()
        .map(|s| (s.station.clone(), std::time::Duration::from_secs_f64(rng.uniform(0.0, 1.0) * spread_s)))
        .collect()
}

/// The seed stream of the stations' start offsets (distinct from every simulation's).
const START_OFFSET_STREAM: u64 = 0x5CA1_E0FF;

/// The session id of a subject's (only) session in a study run; the orchestrator numbers re-runs.
pub fn session_id(subject: &ResolvedSubject) -> String {
    format!("{}-1", subject.id)
}

/// The study's evaluation trials: what its stations' evaluation blocks fly.
pub fn evaluation_settings(study: &Study) -> TrialSettings {
    let p = &study.file.protocol;
    TrialSettings {
        trial_steps: p.evaluation_trial_steps,
        decision_period_steps: p.decision_period_steps,
        steps_per_s: p.steps_per_s,
        trials: p.evaluation_trials,
        seed: study.evaluation_seed(),
        tuning_trials: TrialSettings::default().tuning_trials,
        tuning_seed: study.tuning_seed(),
        face_rate_hz: study.file.station.face_rate_hz,
        disturbance: p.evaluation_disturbance().kind(),
    }
}

/// Every subject's baselines on the study's evaluation trials (the ones its stations fly).
/// Every subject's baselines, one subject per core at a time (each a job of its own).
pub fn study_baselines(study: &Study) -> Result<Vec<ProfileBaselines>, StudyRunError> {
    map_in_threads(study, cores(), study.subjects.len(), |k| subject_baselines(study, k))?.into_iter().collect()
}

/// This machine's cores, as the standard library counts them (1 when it cannot tell).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
}

/// `job(0), .., job(count - 1)` on up to `threads` threads, each taking the next job left, the
/// results in job order: a job's numbers depend on its index and seeds alone, never on the thread
/// that ran it. Each thread runs libtorch with the study's `torch_threads`: OpenMP's team size is
/// a thread's own, and on a thread that never set it (a tokio worker, the orchestrator's) libtorch
/// takes one thread per core whose idle members spin between its small parallel regions, a core's
/// worth of CPU spent on nothing (measured in the orchestrator's cross-subject jobs).
pub fn map_in_threads<T: Send>(
    study: &Study,
    threads: usize,
    count: usize,
    job: impl Fn(usize) -> T + Sync,
) -> Result<Vec<T>, StudyRunError> {
    let next = AtomicUsize::new(0);
    let torch_threads = study.file.learner.torch_threads;
    let mut done: Vec<(usize, T)> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads.clamp(1, count.max(1)))
            .map(|_| {
                scope.spawn(|| {
                    tch::set_num_threads(torch_threads);
                    let mut done = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        if i >= count {
                            break done;
                        }
                        done.push((i, job(i)));
                    }
                })
            })
            .collect();
        workers
            .into_iter()
            .map(|w| w.join().map_err(|_| StudyRunError::Thread("a study job's thread panicked".into())))
            .collect::<Result<Vec<_>, _>>()
    })?
    .into_iter()
    .flatten()
    .collect();
    done.sort_by_key(|(i, _)| *i);
    Ok(done.into_iter().map(|(_, t)| t).collect())
}

/// Subject `k`'s baselines: independent of every other subject's, so they are a job of their own.
fn subject_baselines(study: &Study, k: usize) -> Result<ProfileBaselines, StudyRunError> {
    let s = &study.subjects[k];
    let settings = evaluation_settings(study);
    let autopilot = builtin_policy(tch::Device::Cpu).map_err(|e| StudyRunError::Autopilot(e.to_string()))?;
    let fail = |message: String| StudyRunError::Baselines { subject: s.id.clone(), message };
    let auc = face_separability(&s.profile.face, study.file.station.face_rate_hz, 0.0, 20.0, 0)
        .map_err(|e| fail(e.to_string()))?
        .auc;
    profile_baselines(&s.profile, &autopilot, &settings, auc).map_err(|e| fail(e.to_string()))
}

/// Which whole run of a study a job is: one learner's (`None`: the primary `[learner]`, else a
/// `[learners.NAME]`) run with one of the learner seeds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SeedRun<'a> {
    pub learner: Option<&'a str>,
    pub seed_index: usize,
}

impl SeedRun<'_> {
    /// The primary learner's first seed: the run whose recording, metrics and learner counts a
    /// study run reports.
    pub fn is_first(&self) -> bool {
        self.learner.is_none() && self.seed_index == 0
    }
}

/// One learner seed's run: which run it is, and the study with that learner and seed as its
/// only ones.
pub type SeedRunner<'a, T, E> = dyn Fn(SeedRun<'_>, &Study) -> Result<(Vec<SessionResult>, T), E> + Sync + 'a;

/// The independent parts of a study run, in the order the workers take them: the seeds first
/// (the longest; the primary learner's, then each compared learner's), then each subject's
/// baselines.
enum Job {
    /// A learner (its index in `learner_studies`) with one seed.
    Seed(usize, usize),
    Baselines(usize),
}

enum Done<T, E> {
    /// A learner's (its index in `learner_studies`) seed run.
    Seed(usize, Result<(Vec<SessionResult>, T), E>),
    Baselines(Box<Result<ProfileBaselines, StudyRunError>>),
}

/// The study once for each of its learners: the primary first, then `[learners.*]` by name.
pub fn learner_studies(study: &Study) -> Vec<(Option<String>, Study)> {
    std::iter::once((None, study.clone()))
        .chain(study.compared.iter().filter_map(|(name, _)| study.with_learner(name).map(|s| (Some(name.clone()), s))))
        .collect()
}

/// Runs the study once per learner and learner seed through `run_seed`, and every subject's
/// baselines, `threads` jobs at a time (one thread: one after another); returns the merged
/// results (the compared learners' under `learners`) and each run's extra output `T`, the
/// primary learner's seeds first in seed order, then each compared learner's. The numbers do
/// not depend on `threads`. The results' wall time is the caller's to fill in.
pub fn run_study<T: Send, E: Send + From<StudyRunError>>(
    study: &Study,
    threads: usize,
    run_seed: &SeedRunner<'_, T, E>,
) -> Result<(StudyResults, Vec<T>), E> {
    let learners = learner_studies(study);
    let seeds: Vec<Vec<u64>> = learners.iter().map(|(_, s)| s.learner_seeds()).collect();
    let jobs: Vec<Job> = (0..learners.len())
        .flat_map(|l| (0..seeds[l].len()).map(move |i| Job::Seed(l, i)))
        .chain((0..study.subjects.len()).map(Job::Baselines))
        .collect();
    let done = map_in_threads(study, threads, jobs.len(), |j| match jobs[j] {
        Job::Seed(l, i) => {
            let (name, learner_study) = &learners[l];
            let run = SeedRun { learner: name.as_deref(), seed_index: i };
            Done::Seed(l, run_seed(run, &learner_study.with_learner_seed(seeds[l][i])))
        }
        Job::Baselines(k) => {
            Done::Baselines(Box::new(crate::cpu_split::charged(crate::cpu_split::Part::Baselines, || {
                subject_baselines(study, k)
            })))
        }
    })?;
    // In job order: every learner's seeds in order, then every subject's baselines.
    let (mut runs, mut baselines) = (Vec::new(), Vec::new());
    for job in done {
        match job {
            Done::Seed(l, run) => runs.push(run.map(|r| (l, r))),
            Done::Baselines(b) => baselines.push(*b),
        }
    }
    let runs = runs.into_iter().collect::<Result<Vec<_>, E>>()?;
    let baselines = baselines.into_iter().collect::<Result<Vec<_>, _>>()?;
    let mut extras = Vec::new();
    let mut by_learner: Vec<Vec<Vec<SessionResult>>> = (0..learners.len()).map(|_| Vec::new()).collect();
    for (l, (sessions, extra)) in runs {
        by_learner[l].push(sessions);
        extras.push(extra);
    }
    Ok((merged_results(study, &by_learner, &baselines), extras))
}

/// Every learner's seeds' sessions (`by_learner[learner][seed][subject]`, learners in
/// [`learner_studies`]' order, seeds in each one's order) merged and scored: the primary's
/// results, the compared learners' under `learners`. Wherever the runs ran, the same numbers.
pub fn merged_results(
    study: &Study,
    by_learner: &[Vec<Vec<SessionResult>>],
    baselines: &[ProfileBaselines],
) -> StudyResults {
    let learners = learner_studies(study);
    let seeds: Vec<Vec<u64>> = learners.iter().map(|(_, s)| s.learner_seeds()).collect();
    let mut results = study_results(study, &seeds[0], &by_learner[0], baselines);
    for (((name, learner_study), sessions), seeds) in learners.iter().zip(by_learner).zip(&seeds).skip(1) {
        if let Some(name) = name {
            results.learners.insert(name.clone(), study_results(learner_study, seeds, sessions, baselines));
        }
    }
    results
}

impl SeedJob {
    /// Every seed job of `study`, in [`merged_results`]' order.
    pub fn all(study: &Study) -> Vec<Self> {
        learner_studies(study)
            .into_iter()
            .flat_map(|(learner, s)| {
                s.learner_seeds().into_iter().map(move |seed| Self { learner: learner.clone(), seed })
            })
            .collect()
    }
}

/// Each subject's sessions merged over the seeds (`sessions[seed][subject]`, subjects in the
/// study's order), scored against its baselines.
pub fn study_results(
    study: &Study,
    seeds: &[u64],
    sessions: &[Vec<SessionResult>],
    baselines: &[ProfileBaselines],
) -> StudyResults {
    let subjects = study
        .subjects
        .iter()
        .enumerate()
        .map(|(k, subject)| {
            let by_seed: Vec<(u64, &SessionResult)> =
                seeds.iter().copied().zip(sessions.iter().map(|s| &s[k])).collect();
            merge_seeds(&by_seed, &baselines[k], subject.profile.separable)
        })
        .collect();
    let timing = format!("{:?}", study.file.study.timing).to_lowercase();
    let mut results = StudyResults::new(study.id(), &timing, subjects);
    results.learning_signal = Some(crate::run::results::LearningSignalProvenance::of(study));
    results
}
