//! The orchestrator (`blendlab orchestrator --study FILE --dir DIR`): schedules a study's
//! sessions on the station workers it discovers by liveliness, watches them, reschedules a
//! session whose station disappears (from its interrupted trial, per the study's policy), and
//! persists everything in the study directory so that a restarted orchestrator resumes the
//! study without losing or repeating a session. `state.rs` is what it persists, `recorder.rs`
//! records every stream; at the end it writes the results and the report (`blendlab_core::findings::report`).

pub mod forget;
pub mod pool;
pub mod recorder;

use std::collections::{BTreeSet, HashMap};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use blendlab_env::rng::Rng;
use zenoh::Wait as _;

use blendlab_core::study::{SessionOrder, StationLossPolicy, Study};
use blendlab_core::study_dir::state::{
    Attempt, AttemptOutcome, SessionState, SessionStatus, StudyState, write_atomically,
};
use blendlab_core::wire::protocol::{ControlBody, StudyKeys, WorkerCommand, WorkerState, limits};
use blendlab_core::wire::time::unix_now_s;

use blendlab_core::study_dir::{StudyDir, StudyDirError};

/// Seeds the counterbalanced session order.
const ORDER_STREAM: u64 = 0x0DE5;

#[derive(Debug, thiserror::Error)]
pub enum OrchestratorError {
    #[error("{0}")]
    Study(String),
    #[error(transparent)]
    State(#[from] blendlab_core::study_dir::state::StateError),
    #[error("orchestrator: {0}")]
    Zenoh(String),
    #[error("{0}")]
    Finish(String),
    #[error(transparent)]
    Dir(#[from] StudyDirError),
}

/// The order sessions are scheduled in: the file's, or a seeded shuffle.
pub fn session_order(study: &Study) -> Vec<String> {
    let mut order: Vec<String> = study.subjects.iter().map(|s| s.id.clone()).collect();
    if study.file.orchestrator.session_order == SessionOrder::Counterbalanced {
        Rng::derived(study.file.study.seed, ORDER_STREAM).shuffle(&mut order);
    }
    order
}

/// Opens (or creates) the study directory for `study`: a directory holding another study, or
/// this study with a different resolved file, is refused.
pub fn open_state(study: &Study, dir: &StudyDir) -> Result<StudyState, OrchestratorError> {
    std::fs::create_dir_all(&dir.root).map_err(|e| OrchestratorError::Study(format!("{}: {e}", dir.root.display())))?;
    let resolved = study.resolved_toml();
    if let Some(mut state) = StudyState::load(&dir.state())? {
        let saved = std::fs::read_to_string(dir.study_file()).unwrap_or_default();
        if state.study != study.id() || saved != resolved {
            return Err(OrchestratorError::Study(format!(
                "{} holds study `{}` with another study file; give this study its own --dir",
                dir.root.display(),
                state.study
            )));
        }
        state.orchestrator_starts += 1;
        state.save(&dir.state())?;
        return Ok(state);
    }
    if let Some(agent) = study.agents().into_iter().find(|a| study.contributors(a).len() > 1) {
        return Err(OrchestratorError::Study(format!(
            "{}: agent `{agent}` is pooled over several subjects; the orchestrator schedules sessions one by one and \
             trains personal agents live (pool subjects offline with [[cross_subject]] jobs, or run pooled agents \
             together with `blendlab study run`)",
            study.source
        )));
    }
    write_atomically(&dir.study_file(), resolved.as_bytes())?;
    let order = session_order(study);
    let assignment = serde_json::json!({
        "method": study.file.orchestrator.session_order,
        "seed": study.file.study.seed,
        "order": order,
    });
    write_atomically(&dir.assignment(), &serde_json::to_vec_pretty(&assignment).unwrap_or_default())?;
    let sessions =
        order.iter().filter_map(|id| study.subject(id)).flat_map(|s| SessionState::planned(study, s)).collect();
    let state = StudyState {
        format_version: blendlab_core::study_dir::state::STATE_FORMAT_VERSION,
        study: study.id().into(),
        started_unix_s: unix_now_s(),
        orchestrator_starts: 1,
        sessions,
        complete: false,
        forgotten: Vec::new(),
    };
    state.save(&dir.state())?;
    Ok(state)
}

/// What the orchestrator reports as it goes (for a terminal's progress display).
#[derive(Debug, Clone)]
pub enum Progress {
    Assigned { subject: String, session: String, station: String, first_stage: u32 },
    Stage { subject: String, stage: u32 },
    Ended { subject: String, session: String, outcome: AttemptOutcome, reason: Option<String> },
    Finished,
}

struct Orchestrator<'a> {
    session: &'a zenoh::Session,
    study: &'a Study,
    keys: StudyKeys,
    dir: StudyDir,
    state: StudyState,
    /// When each worker was last seen alive.
    last_seen: HashMap<String, Instant>,
    progress: &'a (dyn Fn(&Progress) + Sync),
    /// Until the study's end, when it is finished (written out).
    recorder: Option<recorder::Recorder>,
}

impl Orchestrator<'_> {
    fn alive_workers(&self) -> Result<BTreeSet<String>, OrchestratorError> {
        alive_workers(self.session, &self.keys)
    }

    /// Sends `command` to `worker`; its state, or why not.
    fn command(&self, worker: &str, command: &WorkerCommand) -> Result<WorkerState, String> {
        ask(self.session, &self.keys, worker, command)
    }

    /// Records what of `session`'s transitions the recorder did not hear live, from the worker
    /// that holds them until released.
    fn fill_in_recording(&self, worker: &str, session: &str) -> Result<(), String> {
        let key = self.keys.transition(worker).map_err(|e| e.to_string())?;
        let mut from = 0_u64;
        loop {
            let answer = self.command(worker, &WorkerCommand::Transitions { session: session.into(), from })?;
            let total = answer.transitions_total.unwrap_or(0);
            let got = answer.transitions.len() as u64;
            if got == 0 && from < total {
                return Err(format!("worker `{worker}` sent none of {session}'s transitions from {from} of {total}"));
            }
            self.recorder.as_ref().ok_or("the recorder has finished")?.fill_in(&key, answer.transitions)?;
            from += got;
            if from >= total {
                return Ok(());
            }
        }
    }

    fn save(&self) -> Result<(), OrchestratorError> {
        Ok(self.state.save(&self.dir.state())?)
    }

    /// Ends session `index`'s running attempt with `outcome` and decides what becomes of it.
    fn end_attempt(&mut self, index: usize, outcome: AttemptOutcome, reason: Option<String>) {
        let o = &self.study.file.orchestrator;
        let (policy, max_attempts) = (o.on_station_loss, o.max_attempts as usize);
        let Some(session) = self.state.sessions.get_mut(index) else { return };
        let subject = session.subject.clone();
        let Some(attempt) = session.attempts.last_mut() else { return };
        attempt.outcome = outcome;
        attempt.ended_unix_s = Some(unix_now_s());
        attempt.reason = reason.clone();
        let session_id = attempt.session.clone();
        session.status = match outcome {
            AttemptOutcome::Done => SessionStatus::Done,
            AttemptOutcome::Running => SessionStatus::Running,
            AttemptOutcome::Interrupted if policy == StationLossPolicy::MarkInterrupted => SessionStatus::Failed,
            _ if session.attempts.len() >= max_attempts => SessionStatus::Failed,
            _ => SessionStatus::Pending,
        };
        (self.progress)(&Progress::Ended { subject, session: session_id, outcome, reason });
    }

    /// One look at the stations: running attempts checked, finished ones recorded, free
    /// stations given pending sessions. Returns whether the state changed.
    fn tick(&mut self) -> Result<bool, OrchestratorError> {
        let now = Instant::now();
        let alive = self.alive_workers()?;
        for w in &alive {
            self.last_seen.insert(w.clone(), now);
        }
        let lost_after = Duration::from_secs_f64(self.study.file.orchestrator.station_lost_after_s);
        let mut changed = false;
        let mut busy: BTreeSet<String> = BTreeSet::new();
        let running: Vec<(usize, Attempt)> =
            self.state.sessions.iter().enumerate().filter_map(|(i, s)| s.running().map(|a| (i, a.clone()))).collect();
        for (index, attempt) in running {
            busy.insert(attempt.station.clone());
            if !alive.contains(&attempt.station) {
                let seen = self.last_seen.entry(attempt.station.clone()).or_insert(now);
                if now.duration_since(*seen) >= lost_after {
                    let reason = format!("station `{}` disappeared", attempt.station);
                    self.end_attempt(index, AttemptOutcome::Interrupted, Some(reason));
                    changed = true;
                }
                continue;
            }
            let worker = match self.command(&attempt.station, &WorkerCommand::State) {
                Ok(w) => w,
                Err(_) => continue, // alive but slow to answer: look again next time
            };
            if worker.session.as_deref() != Some(attempt.session.as_str()) {
                let reason = format!(
                    "station `{}` is not running {} (restarted, or never got it)",
                    attempt.station, attempt.session
                );
                self.end_attempt(index, AttemptOutcome::Interrupted, Some(reason));
                changed = true;
                continue;
            }
            if let Some(session) = self.state.sessions.get_mut(index) {
                for record in &worker.stages {
                    if let std::collections::btree_map::Entry::Vacant(slot) = session.stages.entry(record.stage) {
                        slot.insert(record.clone());
                        (self.progress)(&Progress::Stage { subject: session.subject.clone(), stage: record.stage });
                        changed = true;
                    }
                }
            }
            match worker.state.as_str() {
                "done" => {
                    if let Err(e) = self.fill_in_recording(&attempt.station, &attempt.session) {
                        // The worker keeps the session until released: again on the next tick.
                        tracing::warn!("recording {}'s transitions: {e}", attempt.session);
                        continue;
                    }
                    if let Some(session) = self.state.sessions.get_mut(index) {
                        session.result = worker.result.map(|r| *r);
                    }
                    self.end_attempt(index, AttemptOutcome::Done, None);
                    changed = true;
                }
                "failed" => {
                    self.end_attempt(index, AttemptOutcome::Failed, worker.error.clone());
                    changed = true;
                }
                _ => {}
            }
        }
        if changed {
            // Recorded before the stations may forget: a kill between the two repeats nothing.
            self.save()?;
        }
        for worker in alive.iter().filter(|w| !busy.contains(*w)) {
            let Ok(mut state) = self.command(worker, &WorkerCommand::State) else { continue };
            if state.state == "done" || state.state == "failed" {
                // Ended sessions stay with a worker until released, and we have recorded them
                // (or they belong to an attempt already ended as interrupted).
                let session = state.session.clone().unwrap_or_default();
                match self.command(worker, &WorkerCommand::Release { session }) {
                    Ok(s) => state = s,
                    Err(_) => continue,
                }
            }
            if state.state != "idle" {
                continue;
            }
            let Some(index) = next_pending(&self.state, self.study, worker) else {
                continue;
            };
            let first_stage = self.state.sessions[index].contiguous_stages();
            let session = &mut self.state.sessions[index];
            let attempt = Attempt {
                session: session.next_attempt_id(),
                station: worker.clone(),
                first_stage,
                started_unix_s: unix_now_s(),
                ended_unix_s: None,
                outcome: AttemptOutcome::Running,
                reason: None,
            };
            session.attempts.push(attempt.clone());
            session.status = SessionStatus::Running;
            let (subject, learner_seed) = (session.subject.clone(), session.learner_seed);
            // Persisted before it is sent: a kill in between only costs an attempt number.
            self.save()?;
            let command = WorkerCommand::Assign {
                session: attempt.session.clone(),
                subject: subject.clone(),
                first_stage,
                learner_seed,
            };
            match self.command(worker, &command) {
                Ok(_) => (self.progress)(&Progress::Assigned {
                    subject,
                    session: attempt.session,
                    station: worker.clone(),
                    first_stage,
                }),
                Err(reason) => {
                    self.end_attempt(index, AttemptOutcome::Interrupted, Some(format!("assignment refused: {reason}")));
                    self.save()?;
                }
            }
            changed = true;
        }
        Ok(changed)
    }
}

/// The station workers alive on the study's key space now.
pub(crate) fn alive_workers(session: &zenoh::Session, keys: &StudyKeys) -> Result<BTreeSet<String>, OrchestratorError> {
    let replies = session
        .liveliness()
        .get(keys.all_workers_alive())
        .timeout(Duration::from_secs(1))
        .wait()
        .map_err(|e| OrchestratorError::Zenoh(format!("asking for the stations' liveliness: {e}")))?;
    let mut alive = BTreeSet::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result()
            && let Some(key) = keys.parse(sample.key_expr().as_str())
            && key.stream == blendlab_core::wire::keyspace::Stream::WorkerAlive
            && let Some(id) = key.id
        {
            alive.insert(id.to_string());
        }
    }
    Ok(alive)
}

/// Sends `command` to `worker`; its state (checked to be that worker's, of this study), or why not.
pub(crate) fn ask(
    session: &zenoh::Session,
    keys: &StudyKeys,
    worker: &str,
    command: &WorkerCommand,
) -> Result<WorkerState, String> {
    let key = keys.worker_command(worker).map_err(|e| e.to_string())?;
    let payload = serde_json::to_vec(command).unwrap_or_default();
    let replies =
        session.get(&key).payload(payload).timeout(Duration::from_secs(3)).wait().map_err(|e| e.to_string())?;
    match replies.recv() {
        Ok(reply) => match reply.result() {
            Ok(sample) => {
                let bytes = sample.payload().to_bytes();
                if bytes.len() > limits::WORKER_STATE {
                    return Err(format!("a worker state of {} bytes", bytes.len()));
                }
                let state: WorkerState = serde_json::from_slice(&bytes).map_err(|e| format!("worker state: {e}"))?;
                if state.study != keys.study() || state.worker != worker {
                    return Err(format!("answer from worker `{}` of study `{}`", state.worker, state.study));
                }
                Ok(state)
            }
            Err(e) => Err(e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_default()),
        },
        Err(_) => Err(format!("worker `{worker}` did not answer")),
    }
}

/// The first pending session `worker` may run: one not pinned, or pinned to it.
pub fn next_pending(state: &StudyState, study: &Study, worker: &str) -> Option<usize> {
    state.sessions.iter().position(|s| {
        s.status == SessionStatus::Pending
            && study.subject(&s.subject).and_then(|r| r.worker.as_deref()).is_none_or(|pinned| pinned == worker)
    })
}

/// Runs `study` to its end (or until `stop`), in `dir`, on `session` (a client of, or itself,
/// the study's router). Returns the final state; the results and report are in `dir`.
pub fn run_orchestrator(
    session: &zenoh::Session,
    study: &Study,
    dir: &Path,
    stop: Arc<AtomicBool>,
    progress: &(dyn Fn(&Progress) + Sync),
) -> Result<StudyState, OrchestratorError> {
    let dir = StudyDir::new(dir);
    let _lock = dir.lock()?;
    let state = open_state(study, &dir)?;
    let keys = StudyKeys::new(study.id()).map_err(|e| OrchestratorError::Study(e.to_string()))?;
    let recorder =
        recorder::Recorder::start(session, study.id(), &dir.recordings()).map_err(OrchestratorError::Zenoh)?;
    let now = Instant::now();
    let last_seen = state.sessions.iter().filter_map(|s| s.running()).map(|a| (a.station.clone(), now)).collect();
    let mut o = Orchestrator { session, study, keys, dir, state, last_seen, progress, recorder: Some(recorder) };
    let period = Duration::from_secs_f64(study.file.orchestrator.poll_period_s);
    while o.state.remaining() > 0 && !stop.load(Ordering::Relaxed) {
        o.tick()?;
        std::thread::sleep(period);
    }
    if let Some(recorder) = o.recorder.take() {
        recorder.finish();
    }
    if o.state.remaining() == 0 {
        blendlab_core::findings::report::finish_study(study, &o.dir, &o.state).map_err(OrchestratorError::Finish)?;
        o.state.complete = true;
        o.save()?;
        if study.file.orchestrator.shutdown_learner_at_end
            && let Ok(key) = o.keys.control("learner")
        {
            let _ = session.put(&key, serde_json::to_vec(&ControlBody::Shutdown).unwrap_or_default()).wait();
        }
        (o.progress)(&Progress::Finished);
    }
    Ok(o.state)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn pending(subject: &str) -> SessionState {
        SessionState {
            subject: subject.into(),
            agent: subject.into(),
            learner_seed: None,
            status: SessionStatus::Pending,
            attempts: Vec::new(),
            stages: BTreeMap::new(),
            result: None,
        }
    }

    #[test]
    fn a_pinned_session_waits_for_its_worker_and_the_others_go_anywhere() {
        let text = "[study]\nid = \"pins\"\n[[subjects]]\nid = \"a\"\nprofile = \"stoic\"\nworker = \"lab-a\"\n\
                    [[subjects]]\nid = \"b\"\nprofile = \"stoic\"\n";
        let study = Study::parse(text, "pins.toml", None).expect("study");
        let mut state = StudyState {
            format_version: blendlab_core::study_dir::state::STATE_FORMAT_VERSION,
            study: "pins".into(),
            started_unix_s: 0.0,
            orchestrator_starts: 1,
            sessions: vec![pending("a"), pending("b")],
            complete: false,
            forgotten: Vec::new(),
        };
        assert_eq!(next_pending(&state, &study, "w1"), Some(1), "w1 skips the session pinned to lab-a");
        assert_eq!(next_pending(&state, &study, "lab-a"), Some(0));
        state.sessions[1].status = SessionStatus::Running;
        assert_eq!(next_pending(&state, &study, "w1"), None, "nothing w1 may run");
        let bad = "[study]\nid = \"pins\"\n[[subjects]]\nid = \"a\"\nprofile = \"stoic\"\nworker = \"lab a\"\n";
        let err = Study::parse(bad, "pins.toml", None).expect_err("a bad worker id");
        assert!(err.to_string().contains("pins.toml:3") && err.to_string().contains("worker `lab a`"), "{err}");
    }
}
