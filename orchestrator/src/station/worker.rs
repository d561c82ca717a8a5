//! A station worker (`blendlab station --worker ID`): a station with no subject of its own,
//! which the orchestrator finds by its liveliness token and gives sessions to, one at a time,
//! through its command queryable. The session runs exactly as a fixed station's does, under
//! the worker's id; its stages and its end wait in the worker's state until the orchestrator
//! has recorded them and says so (`release`), so that a restarted orchestrator loses nothing.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use zenoh::Wait as _;

use super::link::{ZenohStationLink, open_outbox};
use crate::telemetry::Metrics;
use blendlab_core::run::session::{FrontEnd, Headless, StationError, run_session_with};
use blendlab_core::run::worker::{Assignment, answer_command, idle};
use blendlab_core::study::Study;
use blendlab_core::wire::protocol::{self, StudyKeys, WorkerCommand, WorkerState, limits, valid_id};

#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("worker `{worker}`: {message}")]
    Setup { worker: String, message: String },
}

struct Shared {
    state: Mutex<WorkerState>,
    /// The session's transitions as published, kept until it is released: the orchestrator
    /// fills in from them what it did not record (`WorkerCommand::Transitions`).
    transitions: Arc<Mutex<Vec<String>>>,
}

/// What one answer to `transitions` carries at most, under the worker state's limit.
const TRANSITIONS_PER_ANSWER_BYTES: usize = protocol::limits::WORKER_STATE / 2;

/// What a worker runs with besides its study.
#[derive(Debug, Default)]
pub struct WorkerOptions {
    pub metrics: Option<Arc<Metrics>>,
    /// Its durable outbox (`None`: in memory).
    pub outbox_dir: Option<std::path::PathBuf>,
    /// A person flies its sessions (`station --human --worker`).
    pub human: Option<super::human::HumanWorker>,
}

/// Serves as worker `worker` of `study` until `stop` is set (between sessions: a running one
/// is finished first unless the process is killed).
pub fn run_worker(
    session: &zenoh::Session,
    study: &Study,
    worker: &str,
    options: WorkerOptions,
    stop: Arc<AtomicBool>,
    on_event: &(dyn Fn(&str) + Sync),
) -> Result<(), WorkerError> {
    let fail = |message: String| WorkerError::Setup { worker: worker.into(), message };
    if !valid_id(worker) {
        return Err(fail(format!("`{worker}` is not 1-64 of A-Z a-z 0-9 _ -")));
    }
    let WorkerOptions { metrics, outbox_dir, human } = options;
    let keys = StudyKeys::new(study.id()).map_err(|e| fail(e.to_string()))?;
    // Before anything is announced: what a killed predecessor held goes out again first.
    let outbox = open_outbox(session, study, worker, outbox_dir).map_err(|e| fail(e.to_string()))?;
    for r in outbox.recovered() {
        on_event(&format!(
            "worker {worker}: resending {} unacknowledged transitions of session {} from the outbox{}",
            r.transitions,
            r.session,
            if r.torn_lines > 0 { format!(" ({} torn line cut off)", r.torn_lines) } else { String::new() }
        ));
    }
    let shared = Arc::new(Shared { state: Mutex::new(idle(study.id(), worker)), transitions: Arc::default() });
    let (assign_tx, assignments) = std::sync::mpsc::channel::<Assignment>();
    let queryable = declare_commands(session, &keys, study, worker, shared.clone(), assign_tx).map_err(fail)?;
    let face_root = human.as_ref().and_then(|h| h.options.face_record_dir.clone());
    let _forget = declare_forget(session, &keys, worker, outbox.clone(), face_root).map_err(fail)?;
    let _alive = session
        .liveliness()
        .declare_token(keys.alive("worker", worker).map_err(|e| fail(e.to_string()))?)
        .wait()
        .map_err(|e| fail(format!("liveliness: {e}")))?;
    let autopilot = blendlab_agents::autopilot::builtin_policy(tch::Device::Cpu)
        .map_err(|e| fail(format!("loading the autopilot: {e}")))?;
    on_event(&format!("worker {worker} of study {} ready", study.id()));
    let flight = Flight { session, worker, metrics, outbox, human, autopilot, shared: shared.clone(), on_event };
    while !stop.load(Ordering::Relaxed) {
        let assignment = match assignments.recv_timeout(Duration::from_millis(200)) {
            Ok(a) => a,
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => continue,
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        };
        let (id, outcome) = match assignment {
            Assignment::Session { session, subject, first_stage, learner_seed } => {
                let Some(mut resolved) = study.subject(&subject).cloned() else { continue };
                // The session flies under this worker's station id; the learner keys by subject.
                resolved.station = worker.to_string();
                // A seed's session trains that seed's copy of the agent, on that seed's streams.
                let flown = match learner_seed {
                    Some(seed) => {
                        resolved.agent = study.seeded_agent(&resolved.agent, seed);
                        study.with_learner_seed(seed)
                    }
                    None => study.clone(),
                };
                on_event(&format!("worker {worker}: session {session} of {subject} from stage {first_stage}"));
                let outcome = flight.fly(&flown, &resolved, &session, first_stage).map(|r| (Some(r), None));
                (session, outcome.map_err(|e| e.to_string()))
            }
            Assignment::Job { job, study, run } => {
                on_event(&format!("worker {worker}: job {job} ({:?} seed {})", run.learner, run.seed));
                (job, run.run(&study).map(|sessions| (None, Some(sessions))).map_err(|e| e.to_string()))
            }
        };
        if let Ok(mut state) = shared.state.lock() {
            match outcome {
                Ok((result, job_results)) => {
                    state.state = "done".into();
                    state.result = result.map(Box::new);
                    state.job_results = job_results;
                }
                Err(e) => {
                    state.state = "failed".into();
                    state.error = Some(e);
                }
            }
            on_event(&format!("worker {worker}: {id} {}", state.state));
        }
    }
    let _ = queryable.undeclare().wait();
    Ok(())
}

/// The worker's command queryable: each command answered with the worker's state.
fn declare_commands(
    session: &zenoh::Session,
    keys: &StudyKeys,
    study: &Study,
    worker: &str,
    shared: Arc<Shared>,
    assign: std::sync::mpsc::Sender<Assignment>,
) -> Result<zenoh::query::Queryable<()>, String> {
    let (study_id, worker) = (study.id().to_string(), worker.to_string());
    let subjects: Vec<String> = study.subjects.iter().map(|s| s.id.clone()).collect();
    let seeds = study.learner_seeds();
    let base_dir = std::path::Path::new(&study.source).parent().map(std::path::Path::to_path_buf);
    session
        .declare_queryable(keys.worker_command(worker.as_str()).map_err(|e| e.to_string())?)
        .callback(move |query| {
            let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let command = if bytes.len() > limits::COMMAND {
                Err("oversized command".to_string())
            } else {
                serde_json::from_slice::<WorkerCommand>(&bytes).map_err(|e| format!("command: {e}"))
            };
            let Ok(mut state) = shared.state.lock() else { return };
            let asked_from = match &command {
                Ok(WorkerCommand::Transitions { from, .. }) => Some(*from),
                _ => None,
            };
            let answer = command.and_then(|c| {
                answer_command(&mut state, c, &study_id, &worker, (&subjects, &seeds), base_dir.as_deref())
            });
            let _ = match answer {
                Ok(assigned) => {
                    if let Some(assignment) = assigned {
                        let _ = assign.send(assignment);
                    }
                    if state.session.is_none()
                        && let Ok(mut kept) = shared.transitions.lock()
                    {
                        kept.clear(); // released
                    }
                    let reply = match asked_from {
                        Some(from) => serde_json::to_vec(&with_transitions(&state, &shared.transitions, from)),
                        None => serde_json::to_vec(&*state),
                    };
                    query.reply(query.key_expr().clone(), reply.unwrap_or_default()).wait()
                }
                Err(e) => query.reply_err(e).wait(),
            };
        })
        .wait()
        .map_err(|e| format!("declaring the command queryable: {e}"))
}

/// The worker's state with the session's transitions from index `from`, as many as fit one answer.
fn with_transitions(state: &WorkerState, kept: &Mutex<Vec<String>>, from: u64) -> WorkerState {
    let mut answer = state.clone();
    let Ok(kept) = kept.lock() else { return answer };
    let mut bytes = 0;
    answer.transitions = kept
        .iter()
        .skip(usize::try_from(from).unwrap_or(usize::MAX))
        .take_while(|line| {
            bytes += line.len() + 8;
            bytes <= TRANSITIONS_PER_ANSWER_BYTES
        })
        .cloned()
        .collect();
    answer.transitions_total = Some(kept.len() as u64);
    answer
}

/// The worker's part of `study forget`: its outbox's and face records' entries of the subject.
fn declare_forget(
    session: &zenoh::Session,
    keys: &StudyKeys,
    worker: &str,
    outbox: Arc<super::outbox::Outbox>,
    face_root: Option<std::path::PathBuf>,
) -> Result<zenoh::query::Queryable<()>, String> {
    let (study_id, machine) = (keys.study().to_string(), format!("worker/{worker}"));
    session
        .declare_queryable(keys.forget())
        .callback(move |query| {
            let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let answer = protocol::ForgetRequest::decode(&study_id, &bytes).and_then(|request| {
                let gone = outbox.forget_subject(&request.subject).map_err(|e| e.to_string())?;
                let faces = match &face_root {
                    Some(root) => {
                        super::human::face_record::forget(root, &request.subject).map_err(|e| e.to_string())?
                    }
                    None => 0,
                };
                Ok(protocol::ForgetReply {
                    protocol_version: protocol::PROTOCOL_VERSION,
                    study: study_id.clone(),
                    machine: machine.clone(),
                    subject: request.subject,
                    outbox_removed: gone.transitions,
                    files_removed: gone.files + faces,
                    ..protocol::ForgetReply::default()
                })
            });
            let _ = match answer {
                Ok(reply) => {
                    query.reply(query.key_expr().clone(), serde_json::to_vec(&reply).unwrap_or_default()).wait()
                }
                Err(reason) => query.reply_err(reason).wait(),
            };
        })
        .wait()
        .map_err(|e| format!("declaring the forget queryable: {e}"))
}

/// What flying an assigned session needs, set up once per worker.
struct Flight<'a> {
    session: &'a zenoh::Session,
    worker: &'a str,
    metrics: Option<Arc<Metrics>>,
    outbox: Arc<super::outbox::Outbox>,
    human: Option<super::human::HumanWorker>,
    autopilot: blendlab_agents::a2c::A2cPolicy,
    shared: Arc<Shared>,
    on_event: &'a (dyn Fn(&str) + Sync),
}

impl Flight<'_> {
    /// One assigned session, its stages recorded in the worker's state as they finish.
    fn fly(
        &self,
        study: &Study,
        subject: &blendlab_core::study::ResolvedSubject,
        session_id: &str,
        first_stage: u32,
    ) -> Result<blendlab_core::wire::record::SessionResult, StationError> {
        let flown = match &self.human {
            Some(_) => super::human::HumanWorker::study(study),
            None => study.clone(),
        };
        if let Ok(mut kept) = self.shared.transitions.lock() {
            kept.clear();
        }
        let mut link = ZenohStationLink::open_with_outbox(
            self.session,
            &flown,
            subject,
            session_id,
            self.metrics.clone(),
            self.outbox.clone(),
        )?
        .starting_at_trial(first_stage)
        .keeping_transitions_in(self.shared.transitions.clone());
        let mut person =
            self.human.as_ref().map(|h| h.front_end(self.session, &flown, subject, session_id)).transpose()?;
        let mut headless = Headless;
        let front: &mut dyn FrontEnd = match person.as_mut() {
            Some(p) => p,
            None => &mut headless,
        };
        let mut record_stage = |stage: &blendlab_core::wire::record::StageRecord| {
            if let Ok(mut state) = self.shared.state.lock() {
                state.stages.push(stage.clone());
            }
        };
        let result =
            run_session_with(&flown, subject, &self.autopilot, &mut link, first_stage, &mut record_stage, front);
        if let Some(person) = person {
            let r = person.finish();
            (self.on_event)(&format!(
                "worker {}: {} frames shown ({} in fog), frame time p99 {:.1} ms, {} face records",
                self.worker,
                r.window.frames_presented,
                r.window.fog_frames_presented,
                r.frame_times.p99_ms,
                r.face_records
            ));
        }
        if let Err(e) = &result {
            blendlab_core::run::session::end_failed_session(&mut link, &flown, subject, e);
        }
        result
    }
}
