//! The learner process's Zenoh side: one dispatcher that decodes and checks every message, the
//! agents (each its own SAC, replay and policy key) served by one thread per core, the register
//! queryable, and the counters a researcher reads in the learner's status.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TryRecvError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::Serialize;
use zenoh::Wait as _;
use zenoh::qos::CongestionControl;

use crate::telemetry::Metrics;
use blendlab_core::run::agent::{AgentError, AgentForgot, AgentLearner, AgentSettings};
use blendlab_core::run::end_watch::EndWatch;
use blendlab_core::wire::latency::{LatencyStats, summarise};
use blendlab_core::wire::time::unix_now_s;

const MAX_LATENCY_SAMPLES: usize = 1_000_000;
use blendlab_core::study::{Study, Timing};
use blendlab_core::wire::protocol::{
    self, AckBody, ControlBody, Envelope, LearnerStatusBody, RegisterBody, StationStatusBody, StudyKeys,
    TransitionBody, WireError, limits,
};

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error("learner: {0}")]
    Zenoh(String),
    #[error(transparent)]
    Agent(#[from] AgentError),
    #[error("learner: device `{0}` is not `cpu`, `cuda` or `cuda:N`")]
    Device(String),
    /// `--until-done` gave up on sessions whose station left without ending them.
    #[error("learner: {0}")]
    Unended(String),
}

#[derive(Clone, Default)]
pub struct LearnerOptions {
    /// Agents are checkpointed here after every offline phase and at the end, and restored
    /// from here at start.
    pub checkpoint_dir: Option<PathBuf>,
    /// Return once every agent has finished and every contributing station reported its end.
    pub until_done: bool,
    pub metrics: Option<Arc<Metrics>>,
}

/// Counts of everything the learner was offered.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LearnerCounts {
    pub received: u64,
    /// Passed the checks and offered to its agent (duplicates not included).
    pub accepted: u64,
    pub duplicates: u64,
    /// By reason: the wire's (`not_json`, `oversized`, ...) and the learner's own.
    pub rejected: BTreeMap<String, u64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct LearnerReport {
    pub counts: LearnerCounts,
    /// From a station's publication (its envelope's clock) to the agent taking the transition.
    pub transition_to_ingest_ms: LatencyStats,
    /// The network's part of it: from the publication to the learner's dispatcher.
    pub transition_to_dispatch_ms: LatencyStats,
    pub agents: Vec<LearnerStatusBody>,
}

pub fn parse_device(name: &str) -> Result<tch::Device, LearnerError> {
    match name {
        "cpu" => Ok(tch::Device::Cpu),
        "cuda" => Ok(tch::Device::Cuda(0)),
        other => other
            .strip_prefix("cuda:")
            .and_then(|n| n.parse().ok())
            .map(tch::Device::Cuda)
            .ok_or_else(|| LearnerError::Device(other.into())),
    }
}

impl std::fmt::Debug for LearnerOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LearnerOptions")
            .field("checkpoint_dir", &self.checkpoint_dir)
            .field("until_done", &self.until_done)
            .field("metrics", &self.metrics.is_some())
            .finish()
    }
}

/// Shared between the dispatcher and the workers.
#[derive(Debug, Default)]
struct Shared {
    metrics: Option<Arc<Metrics>>,
    counts: Mutex<LearnerCounts>,
    frames: Mutex<HashMap<String, Vec<u8>>>,
    finished: Mutex<BTreeSet<String>>,
    ingest_ms: Mutex<Vec<f64>>,
    dispatch_ms: Mutex<Vec<f64>>,
}

/// Keeps how long ago `t_unix_s` was, in ms, while `samples` has room.
fn note_latency(samples: &Mutex<Vec<f64>>, t_unix_s: f64) {
    if let Ok(mut samples) = samples.lock()
        && samples.len() < MAX_LATENCY_SAMPLES
    {
        samples.push((unix_now_s() - t_unix_s) * 1e3);
    }
}

impl Shared {
    fn reject(&self, reason: &str, key: &str, detail: &str) {
        if let Some(m) = &self.metrics {
            m.learner.messages_rejected.with_label_values(&[reason]).inc();
        }
        let Ok(mut counts) = self.counts.lock() else { return };
        let n = counts.rejected.entry(reason.into()).or_default();
        *n += 1;
        if *n <= 10 || n.is_multiple_of(1000) {
            tracing::warn!("learner: rejected a message on {key} ({reason}: {detail}); {n} so far");
        }
    }

    fn rejected(&self) -> BTreeMap<String, u64> {
        self.counts.lock().map(|c| c.rejected.clone()).unwrap_or_default()
    }
}

enum Inbound {
    Transition(String, Vec<u8>),
    Control(String, Vec<u8>),
    Status(String, Vec<u8>),
    /// A station's final status, asked as a query and already answered.
    EndAcknowledged(String, Vec<u8>),
    /// A registration the register queryable passed on: (subject, agent, station, session).
    Registered([String; 4]),
    /// A station's liveliness token appeared (`true`) or went.
    StationAlive(String, bool),
}

enum Work {
    Transition(Box<Envelope<TransitionBody>>),
    /// A station's registration with a session and starting trial; replied from the worker.
    Resume(Box<(RegisterBody, zenoh::query::Query)>),
    Extra(u32),
    Checkpoint,
    /// Withdraw a subject (`study forget`); the agent answers with what it removed.
    Forget(String, std::sync::mpsc::Sender<(String, Option<AgentForgot>)>),
}

struct Worker {
    agent: AgentLearner,
    session: zenoh::Session,
    keys: StudyKeys,
    shared: Arc<Shared>,
    checkpoint_dir: Option<PathBuf>,
    checkpoint_period: Duration,
    /// Changed since the last checkpoint.
    dirty: bool,
    last_checkpoint: std::time::Instant,
    /// What each (station, session) stream was last acknowledged through.
    acked: HashMap<(String, String), u64>,
    /// Offline phases the metrics have counted.
    offline_done: u32,
    /// Owed gradient steps taken since the policy was last published.
    paid_since_publish: u64,
}

impl Worker {
    fn publish(&self) -> Result<(), LearnerError> {
        let frame = self.agent.policy_frame(self.keys.study());
        let name = self.agent.name().to_string();
        let key = self.keys.policy(&name).map_err(|e| LearnerError::Zenoh(e.to_string()))?;
        self.session
            .put(&key, frame.clone())
            .congestion_control(CongestionControl::Block)
            .priority(crate::net::priority(blendlab_core::wire::keyspace::Stream::Policy))
            .wait()
            .map_err(|e| LearnerError::Zenoh(format!("put on {key}: {e}")))?;
        if let Ok(mut frames) = self.shared.frames.lock() {
            frames.insert(name.clone(), frame);
        }
        let status = self.agent.status(self.shared.rejected());
        if let Some(m) = &self.shared.metrics {
            m.learner.policy_version.with_label_values(&[name.as_str()]).set(status.policy_version as i64);
            m.learner.replay_transitions.with_label_values(&[name.as_str()]).set(status.replay_size as i64);
        }
        let key = self.keys.learner_status(&name).map_err(|e| LearnerError::Zenoh(e.to_string()))?;
        let _ = self
            .session
            .put(&key, serde_json::to_vec(&status).unwrap_or_default())
            .priority(crate::net::priority(blendlab_core::wire::keyspace::Stream::LearnerStatus))
            .wait();
        if self.agent.finished()
            && let Ok(mut finished) = self.shared.finished.lock()
        {
            finished.insert(name);
        }
        Ok(())
    }

    /// Gradient steps taken since `before`, and their mean duration, into the metrics.
    fn count_updates(&self, before: u64, started: std::time::Instant) {
        let Some(m) = &self.shared.metrics else { return };
        let steps = self.agent.gradient_steps().saturating_sub(before);
        if steps == 0 {
            return;
        }
        let name = [self.agent.name()];
        m.learner.updates.with_label_values(&name).inc_by(steps);
        let per_step = started.elapsed().as_secs_f64() / steps as f64;
        let histogram = m.learner.update_duration_seconds.with_label_values(&name);
        for _ in 0..steps {
            histogram.observe(per_step);
        }
    }

    /// Saves the agent (with a checkpoint directory) and acknowledges what the save holds.
    fn checkpoint(&mut self) -> Result<(), LearnerError> {
        if let Some(dir) = &self.checkpoint_dir {
            self.agent.save(&dir.join(self.agent.name()))?;
        }
        self.dirty = false;
        self.last_checkpoint = std::time::Instant::now();
        self.acknowledge();
        Ok(())
    }

    /// Tells every station how far its transitions are taken; only what changed.
    fn acknowledge(&mut self) {
        for (station, session, through) in self.agent.acknowledgeable() {
            let stream = (station.clone(), session.clone());
            if self.acked.get(&stream) == Some(&through) {
                continue;
            }
            let Ok(key) = self.keys.ack(&station) else { continue };
            let ack = AckBody {
                protocol_version: protocol::PROTOCOL_VERSION,
                study: self.keys.study().into(),
                station,
                session,
                acked_through: through,
            };
            let put = self
                .session
                .put(&key, serde_json::to_vec(&ack).unwrap_or_default())
                .priority(crate::net::priority(blendlab_core::wire::keyspace::Stream::Ack));
            if put.wait().is_ok() {
                self.acked.insert(stream, through);
            }
        }
    }

    /// Without a checkpoint directory a transition is as durable as it will get once taken;
    /// with one, only once checkpointed, at most `checkpoint_period` later.
    fn settle(&mut self) -> Result<(), LearnerError> {
        if !self.dirty {
            return Ok(());
        }
        if self.checkpoint_dir.is_none() {
            self.dirty = false;
            self.acknowledge();
        } else if self.last_checkpoint.elapsed() >= self.checkpoint_period {
            self.checkpoint()?;
        }
        Ok(())
    }

    /// One owed gradient step (async), publishing the policy once it has learnt what one
    /// transition calls for, or all it owed, or finished an offline phase.
    fn train_a_little(&mut self) -> Result<(), LearnerError> {
        if self.agent.owed_gradient_steps() == 0 {
            return Ok(());
        }
        let (steps_before, started) = (self.agent.gradient_steps(), std::time::Instant::now());
        self.paid_since_publish += self.agent.pay_gradient_steps(1)?;
        self.count_updates(steps_before, started);
        self.dirty = true;
        let offline_done = self.note_offline_phases()?;
        let per_transition = u64::from(self.agent.gradient_steps_per_transition().max(1));
        if offline_done || self.agent.owed_gradient_steps() == 0 || self.paid_since_publish >= per_transition {
            self.paid_since_publish = 0;
            self.publish()?;
        }
        Ok(())
    }

    /// Counts the offline phases finished since last asked, checkpointing after them; whether
    /// any finished.
    fn note_offline_phases(&mut self) -> Result<bool, LearnerError> {
        let now_done = self.agent.offline_done_trials();
        if now_done <= self.offline_done {
            return Ok(false);
        }
        if let Some(m) = &self.shared.metrics {
            m.learner
                .offline_phases
                .with_label_values(&[self.agent.name()])
                .inc_by(u64::from(now_done - self.offline_done));
        }
        self.offline_done = now_done;
        self.checkpoint()?;
        Ok(true)
    }

    fn finish(mut self) -> Result<LearnerStatusBody, LearnerError> {
        self.checkpoint()?;
        Ok(self.agent.status(self.shared.rejected()))
    }

    fn handle(&mut self, work: Work) -> Result<(), LearnerError> {
        match work {
            Work::Transition(envelope) => {
                let envelope = *envelope;
                note_latency(&self.shared.ingest_ms, envelope.t_unix_s);
                let (station, subject) = (envelope.station.clone(), envelope.subject.clone());
                if let Err(refusal) = self.agent.check(&station, &subject, &envelope.session, &envelope.body) {
                    self.shared.reject(refusal.reason(), &station, &refusal.to_string());
                    return Ok(());
                }
                let duplicates = self.agent.duplicates;
                let steps_before = self.agent.gradient_steps();
                let started = std::time::Instant::now();
                let changed = self.agent.offer(&station, &subject, &envelope.session, envelope.seq, envelope.body)?;
                self.count_updates(steps_before, started);
                let duplicate = self.agent.duplicates > duplicates;
                self.dirty = true;
                if duplicate {
                    // A repeat means the station has not heard our acknowledgement.
                    self.acked.remove(&(station.clone(), envelope.session.clone()));
                }
                if let Ok(mut counts) = self.shared.counts.lock() {
                    if duplicate {
                        counts.duplicates += 1;
                    } else {
                        counts.accepted += 1;
                    }
                }
                if let Some(m) = &self.shared.metrics {
                    let family =
                        if duplicate { &m.learner.transitions_duplicated } else { &m.learner.transitions_accepted };
                    family.with_label_values(&[self.agent.name()]).inc();
                }
                if changed {
                    self.note_offline_phases()?;
                    // What it owes is published as it is learnt (`train_a_little`).
                    if self.agent.owed_gradient_steps() == 0 {
                        self.publish()?;
                    }
                }
            }
            Work::Extra(steps) => {
                let (steps_before, started) = (self.agent.gradient_steps(), std::time::Instant::now());
                self.agent.extra_updates(steps)?;
                self.count_updates(steps_before, started);
                self.agent.bump_version();
                self.publish()?;
            }
            Work::Checkpoint => self.checkpoint()?,
            Work::Forget(subject, reply) => {
                let forgot = self.agent.forget(&subject);
                if forgot.is_some() {
                    // On disk at once: a restart must not bring the entries back.
                    self.checkpoint()?;
                    self.publish()?;
                }
                let _ = reply.send((self.agent.name().to_string(), forgot));
            }
            Work::Resume(resume) => {
                let (register, query) = *resume;
                match self.agent.resume(&register.station, &register.subject, &register.session, register.first_trial) {
                    Ok(changed) => {
                        if changed {
                            self.dirty = true;
                            self.publish()?;
                        }
                        let frame = self.agent.policy_frame(self.keys.study());
                        let _ = query.reply(query.key_expr().clone(), frame).wait();
                    }
                    Err(e) => {
                        self.shared.reject("resume", &register.session, &e.to_string());
                        let _ = query.reply_err(e.to_string()).wait();
                    }
                }
            }
        }
        Ok(())
    }
}

/// Serves `workers` (several agents) on one thread: whatever waits in the inbox first, so
/// that taking data in never waits behind more than one gradient step, then one owed gradient
/// step of the next agent that owes any, round robin. One such thread per core serves every
/// agent: the training of many async agents shares the cores instead of crowding them with a
/// runnable thread each, and a transition is taken within one step whatever the backlog.
fn serve(mut workers: Vec<(usize, Worker)>, inbox: Receiver<(usize, Work)>) -> AgentStatuses {
    for (_, worker) in &mut workers {
        worker.publish()?;
    }
    let mut next = 0;
    'serve: loop {
        for (_, worker) in &mut workers {
            worker.settle()?;
        }
        loop {
            match inbox.try_recv() {
                Ok((i, work)) => workers[i].1.handle(work)?,
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => break 'serve,
            }
        }
        let n = workers.len();
        let owing = (0..n).map(|k| (next + k) % n).find(|&i| workers[i].1.agent.owed_gradient_steps() > 0);
        if let Some(i) = owing {
            workers[i].1.train_a_little()?;
            next = i + 1;
            continue;
        }
        match inbox.recv_timeout(Duration::from_millis(100)) {
            Ok((i, work)) => workers[i].1.handle(work)?,
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
    }
    workers.into_iter().map(|(place, worker)| Ok((place, worker.finish()?))).collect()
}

/// Where an agent's work goes: the thread that serves it, and the agent's place there.
#[derive(Clone)]
struct Inbox {
    thread: SyncSender<(usize, Work)>,
    place: usize,
}

impl Inbox {
    fn send(&self, work: Work) -> Result<(), ()> {
        self.thread.send((self.place, work)).map_err(|_| ())
    }
}

type Inboxes = HashMap<String, Inbox>;
/// Each agent's final status, with its place among the study's agents.
type AgentStatuses = Result<Vec<(usize, LearnerStatusBody)>, LearnerError>;
/// A thread serving agents; it ends with their final statuses.
type AgentThread = std::thread::JoinHandle<AgentStatuses>;

/// Serves `study`'s agents on `session` until `stop` is set (or, with `until_done`, until the
/// study's training is over and its stations have said so).
pub fn run_learner(
    session: &zenoh::Session,
    study: &Study,
    options: &LearnerOptions,
    stop: Arc<AtomicBool>,
) -> Result<LearnerReport, LearnerError> {
    let keys = StudyKeys::new(study.id()).map_err(|e| LearnerError::Zenoh(e.to_string()))?;
    let device = parse_device(&study.file.learner.device)?;
    let shared = Arc::new(Shared { metrics: options.metrics.clone(), ..Shared::default() });
    let (inbound_tx, inbound) = sync_channel::<Inbound>(1 << 16);
    let subscribe = |key: String, wrap: fn(String, Vec<u8>) -> Inbound| {
        let tx = inbound_tx.clone();
        session
            .declare_subscriber(&key)
            .callback(move |sample| {
                let _ = tx.send(wrap(sample.key_expr().to_string(), sample.payload().to_bytes().into_owned()));
            })
            .wait()
            .map_err(zerr("subscribing"))
    };
    let _transitions = subscribe(keys.all_transitions(), Inbound::Transition)?;
    let _control =
        subscribe(keys.control("learner").map_err(|e| LearnerError::Zenoh(e.to_string()))?, Inbound::Control)?;
    let _statuses = subscribe(keys.all_station_status(), Inbound::Status)?;
    let _ends = declare_end_heard(session, &keys, study, inbound_tx.clone())?;
    let _stations_alive = watch_stations_alive(session, &keys, inbound_tx.clone())?;
    let _alive = session
        .liveliness()
        .declare_token(keys.alive("learner", "learner").map_err(|e| LearnerError::Zenoh(e.to_string()))?)
        .wait()
        .map_err(zerr("liveliness"))?;
    // The study's reference clock, until an orchestrator process serves it.
    let _clock = crate::clock::serve(session, study.id()).map_err(zerr("declaring the clock queryable"))?;

    let (inboxes, handles) = start_agents(session, study, options, &keys, &shared, device)?;
    let queryable = declare_register(session, &keys, study, &shared, &inboxes, inbound_tx.clone())?;
    drop(inbound_tx);
    let forget_queryable = declare_forget(session, &keys, study, &inboxes)?;
    // A subject's session may be re-run on another station: the study ends by subject and
    // agent (each learner seed's copy of it).
    let expected_subjects: BTreeSet<(String, String)> = study
        .orchestrated_agents()
        .iter()
        .flat_map(|a| study.contributors(&a.agent).into_iter().map(|s| (s.id.clone(), a.name.clone())))
        .collect();
    let grace = Duration::from_secs_f64(study.file.station.final_ack_timeout_s);
    let mut dispatcher = Dispatcher {
        shared: shared.clone(),
        keys: keys.clone(),
        study: study.clone(),
        inboxes,
        ends: EndWatch::new(expected_subjects, grace),
    };
    let mut unended = None;
    while !stop.load(Ordering::Relaxed) {
        if options.until_done {
            let finished = shared.finished.lock().map(|f| f.len()).unwrap_or(0);
            let now = std::time::Instant::now();
            if finished == dispatcher.inboxes.len() && dispatcher.ends.all_ended(now) {
                break;
            }
            unended = dispatcher.ends.overdue(now);
            if unended.is_some() {
                break;
            }
        }
        let message = match inbound.recv_timeout(Duration::from_millis(50)) {
            Ok(m) => m,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        if dispatcher.dispatch(message) == Flow::Shutdown {
            break;
        }
    }
    // The queryables hold senders to the workers: they go first, so that they see the end.
    let _ = queryable.undeclare().wait();
    let _ = forget_queryable.undeclare().wait();
    drop(dispatcher);
    let mut agents = Vec::new();
    for handle in handles {
        match handle.join() {
            Ok(result) => agents.extend(result?),
            Err(_) => return Err(LearnerError::Zenoh("an agent's thread panicked".into())),
        }
    }
    if let Some(message) = unended {
        return Err(LearnerError::Unended(message));
    }
    agents.sort_by_key(|(place, _)| *place);
    let agents = agents.into_iter().map(|(_, status)| status).collect();
    let counts = shared.counts.lock().map(|c| c.clone()).unwrap_or_default();
    let summary = |samples: &Mutex<Vec<f64>>| summarise(&samples.lock().map(|s| s.clone()).unwrap_or_default());
    let (transition_to_ingest_ms, transition_to_dispatch_ms) =
        (summary(&shared.ingest_ms), summary(&shared.dispatch_ms));
    Ok(LearnerReport { counts, transition_to_ingest_ms, transition_to_dispatch_ms, agents })
}

fn zerr(what: &str) -> impl Fn(zenoh::Error) -> LearnerError {
    let what = what.to_string();
    move |e: zenoh::Error| LearnerError::Zenoh(format!("{what}: {e}"))
}

/// Every agent, restored from the checkpoint directory when it has one, served by one thread
/// per core (async) or per agent (lockstep), never more threads than agents.
fn start_agents(
    session: &zenoh::Session,
    study: &Study,
    options: &LearnerOptions,
    keys: &StudyKeys,
    shared: &Arc<Shared>,
    device: tch::Device,
) -> Result<(Inboxes, Vec<AgentThread>), LearnerError> {
    let agents = study.orchestrated_agents();
    // Async agents train apart from taking data in and share the cores; lockstep agents train
    // as they ingest, each on a thread of its own, so that one agent's offline phase never
    // holds another's acknowledgements (which would have its stations resend).
    let threads = match study.file.study.timing {
        Timing::Async => std::thread::available_parallelism().map_or(1, std::num::NonZero::get),
        Timing::Lockstep => agents.len(),
    }
    .min(agents.len())
    .max(1);
    let mut groups: Vec<Vec<(usize, Worker)>> = (0..threads).map(|_| Vec::new()).collect();
    let channels: Vec<_> = (0..threads).map(|_| sync_channel::<(usize, Work)>(1 << 14)).collect();
    let mut inboxes: Inboxes = HashMap::new();
    for (place, seeded) in agents.iter().enumerate() {
        let name = &seeded.name;
        let agent = open_agent(&study.with_learner_seed(seeded.seed), options, (&seeded.agent, name), device)?;
        let worker = Worker {
            offline_done: agent.offline_done_trials(),
            agent,
            session: session.clone(),
            keys: keys.clone(),
            shared: shared.clone(),
            checkpoint_dir: options.checkpoint_dir.clone(),
            checkpoint_period: Duration::from_secs_f64(study.file.learner.checkpoint_period_s),
            dirty: false,
            last_checkpoint: std::time::Instant::now(),
            acked: HashMap::new(),
            paid_since_publish: 0,
        };
        let thread = place % threads;
        let inbox = Inbox { thread: channels[thread].0.clone(), place: groups[thread].len() };
        inboxes.insert(name.clone(), inbox);
        groups[thread].push((place, worker));
    }
    let mut handles = Vec::new();
    let torch_threads = study.file.learner.torch_threads;
    let background = study.file.study.timing == Timing::Async;
    for (k, (group, (_, rx))) in groups.into_iter().zip(channels).enumerate() {
        handles.push(
            std::thread::Builder::new()
                .name(format!("learner-{k}"))
                .spawn(move || {
                    // libtorch's thread count is per thread, and a new thread's MKL takes one
                    // per core until an operation large enough to go parallel initialises it:
                    // the small networks' GEMMs never are, so each ran on every core, spinning
                    // (a fifth of the demo's CPU was the kernel switching between them).
                    tch::set_num_threads(torch_threads);
                    if background {
                        lower_priority();
                    }
                    blendlab_core::cpu_split::charged(blendlab_core::cpu_split::Part::LearnerThreads, || {
                        serve(group, rx)
                    })
                })
                .map_err(|e| LearnerError::Zenoh(e.to_string()))?,
        );
    }
    Ok((inboxes, handles))
}

/// Async agents' training is throughput work beside the latency work of the learner's process
/// (Zenoh's threads delivering policies and taking transitions in, and stations sharing the
/// machine): its threads run at nice 9, so that a wake-up of those never waits behind a gradient
/// step, and training still has every core nobody else wants. Measured at 64 stations: policy
/// delivery p99 5-7 ms against 7-10 at nice 0 (README, Performance).
fn lower_priority() {
    // The crate's portable scale (0-99) maps 25 to nice 9 on Linux.
    let value = thread_priority::ThreadPriorityValue::try_from(25u8).unwrap_or_default();
    if let Err(e) = thread_priority::set_current_thread_priority(thread_priority::ThreadPriority::Crossplatform(value))
    {
        tracing::warn!("learner: could not lower a training thread's priority: {e:?}");
    }
}

fn open_agent(
    study: &Study,
    options: &LearnerOptions,
    (agent, name): (&str, &str),
    device: tch::Device,
) -> Result<AgentLearner, LearnerError> {
    let settings = AgentSettings::from_study(study, agent);
    let restored = match &options.checkpoint_dir {
        Some(dir) => AgentLearner::restore(name, settings.clone(), &dir.join(name), device)?,
        None => None,
    };
    Ok(match restored {
        Some(agent) => {
            tracing::info!(
                "learner: agent {name} resumed from {}",
                options.checkpoint_dir.as_ref().map_or(String::new(), |d| d.display().to_string())
            );
            agent
        }
        None => AgentLearner::new(name, settings, device)?,
    })
}

/// The register queryable: a registration goes to its agent's worker (which answers with the
/// policy); a plain get is answered with the agent's newest frame.
fn declare_register(
    session: &zenoh::Session,
    keys: &StudyKeys,
    study: &Study,
    shared: &Arc<Shared>,
    inboxes: &Inboxes,
    heard: SyncSender<Inbound>,
) -> Result<zenoh::query::Queryable<()>, LearnerError> {
    let register_key = keys.all_registers();
    let (frames, routes, study_id, register_keys) =
        (shared.clone(), inboxes.clone(), study.id().to_string(), keys.clone());
    let study = study.clone();
    session
        .declare_queryable(&register_key)
        .callback(move |query| {
            let agent =
                register_keys.parse(query.key_expr().as_str()).and_then(|k| k.id).unwrap_or_default().to_string();
            let register = query.payload().map(|p| p.to_bytes()).filter(|b| !b.is_empty()).map(|bytes| {
                if bytes.len() > limits::COMMAND {
                    return Err("oversized registration".to_string());
                }
                serde_json::from_slice::<RegisterBody>(&bytes).map_err(|e| format!("registration: {e}")).and_then(|r| {
                    if r.study != study_id || r.protocol_version != protocol::PROTOCOL_VERSION {
                        Err(format!("registration for study `{}` v{}", r.study, r.protocol_version))
                    } else if study.foreign_station(&r.station, &r.subject) {
                        Err(format!("station `{}` may not fly subject `{}`", r.station, r.subject))
                    } else {
                        Ok(r)
                    }
                })
            });
            match (register, routes.get(&agent)) {
                (Some(Ok(register)), Some(inbox)) => {
                    let r = &register;
                    let _ = heard.send(Inbound::Registered([
                        r.subject.clone(),
                        agent.clone(),
                        r.station.clone(),
                        r.session.clone(),
                    ]));
                    let _ = inbox.send(Work::Resume(Box::new((register, query))));
                }
                (Some(Err(reason)), _) => {
                    let why = if reason.contains("may not fly") { "foreign_station" } else { "schema" };
                    frames.reject(why, query.key_expr().as_str(), &reason);
                    let _ = query.reply_err(reason).wait();
                }
                _ => match frames.frames.lock().ok().and_then(|f| f.get(&agent).cloned()) {
                    Some(frame) => {
                        let _ = query.reply(query.key_expr().clone(), frame).wait();
                    }
                    None => {
                        let _ = query.reply_err(format!("no agent `{agent}` here")).wait();
                    }
                },
            }
        })
        .wait()
        .map_err(zerr("declaring the register queryable"))
}

/// The end of a session, acknowledged: a station's final status comes as a query on its
/// status key, is handed to the dispatcher as a status, and is answered at once.
fn declare_end_heard(
    session: &zenoh::Session,
    keys: &StudyKeys,
    study: &Study,
    heard: SyncSender<Inbound>,
) -> Result<zenoh::query::Queryable<()>, LearnerError> {
    let (study_id, status_keys) = (study.id().to_string(), keys.clone());
    session
        .declare_queryable(keys.all_station_status())
        .callback(move |query| {
            let key = query.key_expr().as_str();
            let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let envelope = protocol::decode::<StationStatusBody>(&study_id, &bytes, limits::STATUS);
            let from_key = status_keys.parse(key).and_then(|k| k.id).map(str::to_string);
            let answer = match envelope {
                Ok(e) if from_key.as_deref() == Some(e.station.as_str()) && e.body.is_final() => {
                    Ok(protocol::EndAckBody {
                        protocol_version: protocol::PROTOCOL_VERSION,
                        study: study_id.clone(),
                        station: e.station,
                        session: e.session,
                    })
                }
                Ok(_) => Err("an end of session is a `done` or `failed` status on its own station's key".to_string()),
                Err(e) => Err(e.to_string()),
            };
            // Answered before the dispatcher hears of it: once every end is acknowledged the
            // learner may stop, and its queryable with it.
            match answer {
                Ok(ack) => {
                    let _ = query.reply(query.key_expr().clone(), serde_json::to_vec(&ack).unwrap_or_default()).wait();
                    let _ = heard.send(Inbound::EndAcknowledged(key.to_string(), bytes));
                }
                Err(reason) => {
                    let _ = query.reply_err(reason).wait();
                }
            }
        })
        .wait()
        .map_err(zerr("declaring the end-of-session queryable"))
}

/// Stations coming and going (their liveliness tokens, those already there included).
fn watch_stations_alive(
    session: &zenoh::Session,
    keys: &StudyKeys,
    heard: SyncSender<Inbound>,
) -> Result<zenoh::pubsub::Subscriber<()>, LearnerError> {
    let alive_keys = keys.clone();
    session
        .liveliness()
        .declare_subscriber(keys.all(blendlab_core::wire::keyspace::Stream::StationAlive))
        .history(true)
        .callback(move |sample| {
            let Some(station) = alive_keys.parse(sample.key_expr().as_str()).and_then(|k| k.id) else { return };
            let alive = sample.kind() == zenoh::sample::SampleKind::Put;
            let _ = heard.send(Inbound::StationAlive(station.to_string(), alive));
        })
        .wait()
        .map_err(zerr("watching the stations' liveliness"))
}

/// The forget queryable: every agent removes the subject's entries and the answers are summed.
fn declare_forget(
    session: &zenoh::Session,
    keys: &StudyKeys,
    study: &Study,
    inboxes: &Inboxes,
) -> Result<zenoh::query::Queryable<()>, LearnerError> {
    let (routes, study_id) = (inboxes.clone(), study.id().to_string());
    session
        .declare_queryable(keys.forget())
        .callback(move |query| {
            let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let request = protocol::ForgetRequest::decode(&study_id, &bytes);
            let routes = routes.clone();
            // The agents answer from their own threads; this one must not wait for them.
            std::thread::spawn(move || {
                let answer = request.map(|r| forget_everywhere(&routes, &r));
                let _ = match answer {
                    Ok(reply) => {
                        query.reply(query.key_expr().clone(), serde_json::to_vec(&reply).unwrap_or_default()).wait()
                    }
                    Err(reason) => query.reply_err(reason).wait(),
                };
            });
        })
        .wait()
        .map_err(zerr("declaring the forget queryable"))
}

#[derive(Debug, PartialEq, Eq)]
enum Flow {
    Continue,
    Shutdown,
}

/// Decodes and checks what arrives on the subscribers and routes it to the agents.
struct Dispatcher {
    shared: Arc<Shared>,
    keys: StudyKeys,
    study: Study,
    inboxes: Inboxes,
    /// What was heard of each session's end.
    ends: EndWatch,
}

impl Dispatcher {
    fn dispatch(&mut self, message: Inbound) -> Flow {
        match message {
            Inbound::Transition(key, bytes) => self.transition(&key, &bytes),
            Inbound::Control(key, bytes) => return self.control(&key, &bytes),
            Inbound::Status(key, bytes) => self.status(&key, &bytes, false),
            Inbound::EndAcknowledged(key, bytes) => self.status(&key, &bytes, true),
            Inbound::Registered([subject, agent, station, session]) => {
                self.ends.registered(&subject, &agent, &station, &session);
            }
            Inbound::StationAlive(station, alive) => {
                self.ends.station_alive(&station, alive, std::time::Instant::now());
            }
        }
        Flow::Continue
    }

    fn transition(&mut self, key: &str, bytes: &[u8]) {
        let shared = &self.shared;
        if let Ok(mut counts) = shared.counts.lock() {
            counts.received += 1;
        }
        if let Some(m) = &shared.metrics {
            m.learner.transitions_received.inc();
        }
        match protocol::decode::<TransitionBody>(self.study.id(), bytes, limits::TRANSITION) {
            Err(e) => shared.reject(e.reason(), key, &e.to_string()),
            Ok(envelope) if self.keys.parse(key).and_then(|k| k.id) != Some(envelope.station.as_str()) => {
                let e = WireError::Schema(format!("station `{}` on another station's key", envelope.station));
                shared.reject("key_mismatch", key, &e.to_string());
            }
            Ok(envelope) if self.study.foreign_station(&envelope.station, &envelope.subject) => {
                let detail = format!("station `{}` may not fly subject `{}`", envelope.station, envelope.subject);
                shared.reject("foreign_station", key, &detail);
            }
            Ok(envelope) => match self.inboxes.get(&envelope.body.agent) {
                Some(inbox) => {
                    note_latency(&shared.dispatch_ms, envelope.t_unix_s);
                    self.ends.transition(&envelope.subject, &envelope.body.agent);
                    let _ = inbox.send(Work::Transition(Box::new(envelope)));
                }
                None => shared.reject("unknown_agent", key, &format!("no agent `{}`", envelope.body.agent)),
            },
        }
    }

    fn control(&mut self, key: &str, bytes: &[u8]) -> Flow {
        let shared = &self.shared;
        if bytes.len() > limits::COMMAND {
            shared.reject("oversized", key, "command");
            return Flow::Continue;
        }
        match serde_json::from_slice::<ControlBody>(bytes) {
            Ok(ControlBody::OfflineUpdate { agent, gradient_steps }) => match self.inboxes.get(&agent) {
                Some(inbox) => {
                    let _ = inbox.send(Work::Extra(gradient_steps));
                }
                None => shared.reject("unknown_agent", key, &agent),
            },
            Ok(ControlBody::Checkpoint) => {
                for inbox in self.inboxes.values() {
                    let _ = inbox.send(Work::Checkpoint);
                }
            }
            Ok(ControlBody::Shutdown) => return Flow::Shutdown,
            Err(e) => shared.reject("schema", key, &e.to_string()),
        }
        Flow::Continue
    }

    fn status(&mut self, key: &str, bytes: &[u8], acknowledged: bool) {
        let now = std::time::Instant::now();
        match protocol::decode::<StationStatusBody>(self.study.id(), bytes, limits::STATUS) {
            Ok(e) if acknowledged => self.ends.end_acknowledged(&e.subject, &e.body.agent, &e.body.state, now),
            Ok(e) => self.ends.status(&e.subject, &e.body.agent, &e.body.state, now),
            Err(e) => self.shared.reject(e.reason(), key, &e.to_string()),
        }
    }
}

/// Asks every agent to forget the subject and adds up their answers.
fn forget_everywhere(routes: &Inboxes, request: &protocol::ForgetRequest) -> protocol::ForgetReply {
    let (tx, rx) = std::sync::mpsc::channel();
    let asked =
        routes.values().filter(|inbox| inbox.send(Work::Forget(request.subject.clone(), tx.clone())).is_ok()).count();
    drop(tx);
    let mut reply = protocol::ForgetReply {
        protocol_version: protocol::PROTOCOL_VERSION,
        study: request.study.clone(),
        machine: "learner".into(),
        subject: request.subject.clone(),
        ..protocol::ForgetReply::default()
    };
    let mut answered = 0;
    while answered < asked {
        match rx.recv_timeout(Duration::from_secs(60)) {
            Ok((agent, forgot)) => {
                answered += 1;
                if let Some(f) = forgot {
                    reply.replay_removed += f.replay_removed;
                    reply.replay_unattributed += f.replay_unattributed;
                    reply.agents_marked.push(agent);
                }
            }
            Err(_) => {
                reply.error = Some(format!("{} of {asked} agents did not answer", asked - answered));
                break;
            }
        }
    }
    reply.agents_marked.sort();
    reply
}
