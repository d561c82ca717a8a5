//! A study without a network: every station and the learner's agents in one process, joined
//! by memory instead of Zenoh. The stations run the same session code ([`crate::run::session`]) and
//! the agents the same [`AgentLearner`] as over the network; what the network adds (envelopes,
//! the outbox, acknowledgements, resends, liveliness, clocks) is left out, so a lockstep study
//! gives the numbers it gives over Zenoh, bit for bit. For tests of the session logic, and for a
//! researcher's quick look at a study file without a router.

use std::collections::BTreeMap;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use blendlab_agents::autopilot::builtin_policy;
use blendlab_faces::synthetic_face::FaceSample;

use crate::run::agent::{AgentLearner, AgentSettings};
use crate::run::results::StudyResults;
use crate::run::session::{StationError, StationLink, run_session};
use crate::run::{StudyRunError, run_study, session_id};
use crate::study::{ResolvedSubject, Study};
use crate::wire::protocol::{
    self, DecisionBody, GameStateBody, LearnerStatusBody, PolicyHeader, StationStatusBody, TransitionBody,
};
use crate::wire::record::SessionResult;

/// One agent as the stations see it: the learner and the frame it published last.
#[derive(Debug)]
struct Served {
    agent: AgentLearner,
    frame: Vec<u8>,
    header: PolicyHeader,
}

#[derive(Debug)]
struct AgentEnd {
    served: Mutex<Served>,
    published: Condvar,
}

/// The learner end: every agent of a study, each behind its own lock.
#[derive(Debug)]
pub struct MemoryLearner {
    study_id: String,
    agents: BTreeMap<String, AgentEnd>,
}

/// The agent's current policy as the frame a network learner would publish, and its header.
fn frame_of(study_id: &str, agent: &AgentLearner) -> Result<(Vec<u8>, PolicyHeader), String> {
    let frame = agent.policy_frame(study_id);
    let header = protocol::decode_policy(study_id, &frame).map_err(|e| e.to_string())?.0;
    Ok((frame, header))
}

fn publish(study_id: &str, served: &mut Served) -> Result<(), String> {
    (served.frame, served.header) = frame_of(study_id, &served.agent)?;
    Ok(())
}

impl MemoryLearner {
    /// A fresh agent for each of the study's agents, on the CPU.
    pub fn new(study: &Study) -> Result<Arc<Self>, StudyRunError> {
        let mut agents = BTreeMap::new();
        for name in study.agents() {
            let fail = |e: String| StudyRunError::Thread(format!("agent `{name}`: {e}"));
            let agent = AgentLearner::new(&name, AgentSettings::from_study(study, &name), tch::Device::Cpu)
                .map_err(|e| fail(e.to_string()))?;
            let (frame, header) = frame_of(study.id(), &agent).map_err(fail)?;
            let served = Served { agent, frame, header };
            agents.insert(name, AgentEnd { served: Mutex::new(served), published: Condvar::new() });
        }
        Ok(Arc::new(Self { study_id: study.id().into(), agents }))
    }

    /// A station's link for `subject`'s session `session`, registered with its agent as a
    /// network station registers (from training trial 0).
    pub fn connect(
        self: &Arc<Self>,
        subject: &ResolvedSubject,
        session: &str,
    ) -> Result<MemoryStationLink, StationError> {
        let fail = |message: String| StationError::Link { station: subject.station.clone(), message };
        let end = self.agents.get(&subject.agent).ok_or_else(|| fail(format!("no agent `{}`", subject.agent)))?;
        let mut served = end.served.lock().map_err(|_| fail("agent lock poisoned".into()))?;
        let refused = match served.agent.resume(&subject.station, &subject.id, session, 0) {
            Ok(true) => {
                publish(&self.study_id, &mut served).map_err(fail)?;
                end.published.notify_all();
                None
            }
            Ok(false) => None,
            Err(e) => Some(e.to_string()),
        };
        Ok(MemoryStationLink {
            learner: Arc::clone(self),
            agent: subject.agent.clone(),
            station: subject.station.clone(),
            subject: subject.id.clone(),
            session: session.into(),
            next_seq: 0,
            refused,
        })
    }

    /// Every agent's status, in name order (what a network learner reports at its end).
    pub fn statuses(&self) -> Vec<LearnerStatusBody> {
        self.agents.values().filter_map(|end| end.served.lock().ok().map(|s| s.agent.status(BTreeMap::new()))).collect()
    }
}

/// A station's side of the memory transport.
#[derive(Debug)]
pub struct MemoryStationLink {
    learner: Arc<MemoryLearner>,
    agent: String,
    station: String,
    subject: String,
    session: String,
    next_seq: u64,
    refused: Option<String>,
}

impl MemoryStationLink {
    fn fail(&self, message: impl std::fmt::Display) -> StationError {
        StationError::Link { station: self.station.clone(), message: message.to_string() }
    }

    fn end(&self) -> Result<&AgentEnd, StationError> {
        self.learner.agents.get(&self.agent).ok_or_else(|| self.fail(format!("no agent `{}`", self.agent)))
    }
}

impl StationLink for MemoryStationLink {
    fn publish_emotion(&mut self, _samples: &[FaceSample]) -> Result<(), StationError> {
        Ok(())
    }

    fn publish_decision(&mut self, _body: DecisionBody) -> Result<(), StationError> {
        Ok(())
    }

    /// Taken by the agent at once, in the station's thread, as the network learner takes it.
    fn publish_transition(&mut self, body: TransitionBody) -> Result<(), StationError> {
        let seq = self.next_seq;
        self.next_seq += 1;
        let end = self.end()?;
        let mut served = end.served.lock().map_err(|_| self.fail("agent lock poisoned"))?;
        served.agent.check(&self.station, &self.subject, &self.session, &body).map_err(|r| self.fail(r))?;
        let changed =
            served.agent.offer(&self.station, &self.subject, &self.session, seq, body).map_err(|e| self.fail(e))?;
        // Nothing else wants this thread: an async agent's learning is done before it goes on.
        let owed = served.agent.owed_gradient_steps();
        served.agent.pay_gradient_steps(owed).map_err(|e| self.fail(e))?;
        if changed {
            publish(&self.learner.study_id, &mut served).map_err(|e| self.fail(e))?;
            end.published.notify_all();
        }
        Ok(())
    }

    fn publish_state(&mut self, _body: GameStateBody) -> Result<(), StationError> {
        Ok(())
    }

    fn publish_status(&mut self, _body: StationStatusBody) -> Result<(), StationError> {
        Ok(())
    }

    fn rejected(&self) -> u64 {
        0
    }

    fn registration_refused(&self) -> Option<String> {
        self.refused.clone()
    }

    fn external_emotion(&self) -> Option<([f32; 7], f64)> {
        None
    }

    fn stepped(&mut self, _disturbed: bool, _emotion_age_s: f64, _stale: bool) {}

    fn unacknowledged(&self) -> u64 {
        0
    }

    fn resent(&self) -> u64 {
        0
    }

    fn settle(&mut self, _timeout: Duration) -> Result<u64, StationError> {
        Ok(0)
    }

    fn await_policy(
        &mut self,
        want: &dyn Fn(&PolicyHeader) -> bool,
        timeout: Duration,
    ) -> Result<Option<(PolicyHeader, Vec<u8>)>, StationError> {
        if self.refused.is_some() {
            return Ok(None);
        }
        let deadline = Instant::now() + timeout;
        let end = self.end()?;
        let mut served = end.served.lock().map_err(|_| self.fail("agent lock poisoned"))?;
        loop {
            if want(&served.header) {
                return Ok(Some((served.header.clone(), served.frame.clone())));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            served =
                end.published.wait_timeout(served, deadline - now).map_err(|_| self.fail("agent lock poisoned"))?.0;
        }
    }
}

/// One learner seed's study over memory: a thread per station, the agents shared.
pub fn run_seed(study: &Study) -> Result<(Vec<SessionResult>, Vec<LearnerStatusBody>), StudyRunError> {
    let learner = MemoryLearner::new(study)?;
    let sessions = std::thread::scope(|scope| {
        let handles: Vec<_> = study
            .subjects
            .iter()
            .map(|subject| {
                let learner = &learner;
                scope.spawn(move || -> Result<SessionResult, StudyRunError> {
                    tch::set_num_threads(study.file.learner.torch_threads);
                    let autopilot =
                        builtin_policy(tch::Device::Cpu).map_err(|e| StudyRunError::Autopilot(e.to_string()))?;
                    let station_error = |e: StationError| StudyRunError::Thread(e.to_string());
                    let mut link = learner.connect(subject, &session_id(subject)).map_err(station_error)?;
                    run_session(study, subject, &autopilot, &mut link).map_err(station_error)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().map_err(|_| StudyRunError::Thread("a station thread panicked".into()))?)
            .collect::<Result<Vec<_>, _>>()
    })?;
    Ok((sessions, learner.statuses()))
}

/// The whole study over memory, once per learner seed, `threads` seeds at a time; results as
/// `blendlab study run` gives them (its wall time, learner counts and latencies aside).
pub fn run_study_in_memory(study: &Study, threads: usize) -> Result<StudyResults, StudyRunError> {
    // Before the thread count: MKL fixes its code branch at its first call.
    blendlab_agents::numerics::ensure()?;
    tch::set_num_threads(study.file.learner.torch_threads);
    let started = Instant::now();
    let meter = crate::cpu_split::Meter::start();
    let (mut results, _) = run_study(study, threads, &|_, seeded: &Study| run_seed(seeded))?;
    results.wall_s = started.elapsed().as_secs_f64();
    results.cpu_split = Some(meter.split());
    results.provenance = Some(crate::run::results::RunProvenance::of(study));
    Ok(results)
}

impl crate::wire::protocol::SeedJob {
    /// Runs the job over memory: the sessions `run_study`'s seed gives, bit for bit (lockstep).
    pub fn run(&self, study: &Study) -> Result<Vec<SessionResult>, StudyRunError> {
        let learner_study = match &self.learner {
            Some(name) => study
                .with_learner(name)
                .ok_or_else(|| StudyRunError::Thread(format!("no learner `{name}` in study `{}`", study.id())))?,
            None => study.clone(),
        };
        tch::set_num_threads(study.file.learner.torch_threads);
        run_seed(&learner_study.with_learner_seed(self.seed)).map(|(sessions, _)| sessions)
    }
}
