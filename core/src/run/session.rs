//! A station's session for one subject, without the network: the paper's Algorithm 1 from the
//! station's side. Training trials of continuous play, a blending decision every
//! `decision_period_steps` from the newest emotion sample, a transition per window, the stale
//! check every step; after each training trial the post-offline policy and an evaluation block
//! with the deterministic policy. What it sends and receives goes through a [`StationLink`].

use std::time::{Duration, Instant};

use blendlab_agents::a2c::A2cPolicy;
use blendlab_agents::snapshot::Policy;
use blendlab_env::Outcome;
use blendlab_env::rng::Rng;
use blendlab_faces::synthetic_face::FaceSample;

use crate::study::{EmotionSource, Pace, ResolvedSubject, Study, Timing, TrainingSessions};
use crate::subjects::baselines::trial_seed;
use crate::subjects::trial::BlendingTrial;
use crate::wire::latency::{LatencyStats, summarise};
use crate::wire::protocol::{
    ACT_DIM, AutopilotWindow, DecisionBody, GameStateBody, GateChoice, LanderStates, OBS_DIM, PolicyHeader,
    StationStatusBody, TransitionBody, TrialCheck,
};
use crate::wire::record::{SessionResult, StageRecord, push_stage};
use crate::wire::time::unix_now_s;

/// Random streams of a session, apart from the trials' own.
const ACTION_STREAM: u64 = 0xAC7;
const TRAINING_STREAM: u64 = 0x7AA1;
/// Latency samples kept per session (a whole paper session has 360 decisions).
const MAX_LATENCY_SAMPLES: usize = 100_000;

#[derive(Debug, thiserror::Error)]
pub enum StationError {
    #[error("station `{station}`: {message}")]
    Link { station: String, message: String },
    #[error("station `{station}`: no policy from agent `{agent}` within {waited:?} ({reason})")]
    NoPolicy { station: String, agent: String, waited: Duration, reason: String },
    #[error("station `{station}`: policy from agent `{agent}` unusable: {message}")]
    BadPolicy { station: String, agent: String, message: String },
    #[error("station `{station}`: {message}")]
    Game { station: String, message: String },
    #[error("station `{station}`: session aborted by the experimenter ({reason})")]
    Aborted { station: String, reason: String },
}

/// What the step a front end is shown: the heads-up display of a human station.
#[derive(Debug, Clone, PartialEq)]
pub struct StepView {
    pub phase: &'static str,
    /// Training trial, or the stage an evaluation block follows.
    pub stage: u32,
    pub autopilot_flies: bool,
    pub stale_emotion: bool,
    pub disturbed: bool,
    pub game_step: u64,
    pub trial_steps: u64,
    pub steps_per_s: f64,
    pub outcome: Option<Outcome>,
}

/// A station's person-facing side (the window, the keys and the camera of a human station);
/// a synthetic station has none ([`Headless`]). Every method is called on the session's thread.
pub trait FrontEnd {
    /// Who flies a new trial: `None` is the subject's synthetic pilot.
    fn operator(&mut self) -> Option<crate::subjects::trial::Operator> {
        None
    }
    /// Before a trial: the start screen, a countdown. An error aborts the session.
    fn before_trial(&mut self, _phase: &'static str, _stage: u32, _trial: u32) -> Result<(), StationError> {
        Ok(())
    }
    /// After every game step, with the trial as it is now. Where an experimenter's pause holds
    /// the game and an abort ends the session.
    fn after_step(&mut self, _trial: &BlendingTrial, _view: &StepView) -> Result<(), StationError> {
        Ok(())
    }
    /// A training decision was taken (a face record's moment).
    fn decided(&mut self, _decision: &DecisionBody, _disturbed: bool) {}
    /// The session's state changed (`registering`, `training`, `offline_wait`, ...).
    fn state(&mut self, _state: &str) {}
}

/// No window, no keys, no camera: the synthetic station.
#[derive(Debug, Default)]
pub struct Headless;

impl FrontEnd for Headless {}

/// The station's side of the network.
pub trait StationLink {
    fn publish_emotion(&mut self, samples: &[FaceSample]) -> Result<(), StationError>;
    fn publish_decision(&mut self, body: DecisionBody) -> Result<(), StationError>;
    fn publish_transition(&mut self, body: TransitionBody) -> Result<(), StationError>;
    fn publish_state(&mut self, body: GameStateBody) -> Result<(), StationError>;
    fn publish_status(&mut self, body: StationStatusBody) -> Result<(), StationError>;
    /// The session's final status (`done` or `failed`), which the learner must acknowledge:
    /// asked again until it is, up to `timeout`. Whether it was.
    fn end_session(&mut self, body: StationStatusBody, timeout: Duration) -> Result<bool, StationError> {
        let _ = timeout;
        self.publish_status(body).map(|()| true)
    }
    /// Messages the link refused so far (broken or foreign policy frames), each logged.
    fn rejected(&self) -> u64;
    /// Why the learner refused this session's registration, if it did.
    fn registration_refused(&self) -> Option<String> {
        None
    }
    /// The newest sample from the station's emotion key and its age in seconds; `None` until
    /// one arrived (or where the study's faces are synthetic).
    fn external_emotion(&self) -> Option<([f32; 7], f64)>;
    /// Called after every game step (the station's metrics, resending what is overdue).
    fn stepped(&mut self, disturbed: bool, emotion_age_s: f64, stale: bool);
    /// Transitions published and not yet acknowledged by the learner.
    fn unacknowledged(&self) -> u64;
    /// Transitions sent again for want of an acknowledgement, so far.
    fn resent(&self) -> u64;
    /// Each policy's delivery so far: from its publication to its arrival here, in ms.
    fn policy_delivery_ms(&self) -> Vec<f64> {
        Vec::new()
    }
    /// Waits up to `timeout` for the learner to acknowledge everything, resending what is
    /// overdue; returns what is still unacknowledged.
    fn settle(&mut self, timeout: Duration) -> Result<u64, StationError>;
    /// The newest policy frame received whose header satisfies `want`, waiting up to `timeout`;
    /// `None` when none did in time.
    fn await_policy(
        &mut self,
        want: &dyn Fn(&PolicyHeader) -> bool,
        timeout: Duration,
    ) -> Result<Option<(PolicyHeader, Vec<u8>)>, StationError>;
}

struct Held {
    header: PolicyHeader,
    policy: Policy,
}

struct Session<'a, L: StationLink> {
    study: &'a Study,
    subject: &'a ResolvedSubject,
    autopilot: &'a A2cPolicy,
    link: &'a mut L,
    front: &'a mut dyn FrontEnd,
    held: Held,
    status: StationStatusBody,
    external: bool,
    decision_ms: Vec<f64>,
    adoption_ms: Vec<f64>,
    /// Set when a decision is taken; cleared by the first step flown under it.
    decided_at: Option<Instant>,
    /// Published once the decision is applied, so that the message never delays the game.
    unpublished_decision: Option<DecisionBody>,
    /// The lander of this trial the last published scene showed: a new one gets its terrain.
    scene_episode: Option<u64>,
}

impl<L: StationLink> Session<'_, L> {
    fn err(&self, message: impl std::fmt::Display) -> StationError {
        StationError::Game { station: self.subject.station.clone(), message: message.to_string() }
    }

    fn adopt(&mut self, header: PolicyHeader, bytes: &[u8]) -> Result<(), StationError> {
        let policy = policy_from_frame(self.subject, &header, bytes)?;
        self.status.policy_version = header.policy_version;
        if header.published_unix_s > 0.0 && self.adoption_ms.len() < MAX_LATENCY_SAMPLES {
            self.adoption_ms.push((unix_now_s() - header.published_unix_s) * 1e3);
        }
        self.held = Held { header, policy };
        Ok(())
    }

    /// The agent's state and its age: the synthetic face's newest sample in game time, or the
    /// newest on the emotion key in wall-clock time (none yet: stale).
    fn emotion(&self, trial: &BlendingTrial) -> ([f32; 7], f64) {
        if self.external {
            self.link.external_emotion().unwrap_or(([1.0 / 7.0; 7], f64::INFINITY))
        } else {
            (trial.newest_probs(), trial.emotion_age_s())
        }
    }

    /// Waits for a policy satisfying `want`; past the timeout, goes on with the one it has.
    fn wait_for(&mut self, want: &dyn Fn(&PolicyHeader) -> bool) -> Result<(), StationError> {
        if want(&self.held.header) {
            return Ok(());
        }
        let timeout = Duration::from_secs_f64(self.study.file.station.lockstep_timeout_s);
        match self.link.await_policy(want, timeout)? {
            Some((header, bytes)) => self.adopt(header, &bytes),
            None => {
                self.status.lockstep_timeouts += 1;
                tracing::warn!(
                    "station {}: no policy of agent {} arrived within {timeout:?}; going on with version {}",
                    self.subject.station,
                    self.subject.agent,
                    self.held.header.policy_version
                );
                Ok(())
            }
        }
    }

    /// Adopts any newer policy that has arrived, without waiting (async timing).
    fn poll_newer(&mut self) -> Result<(), StationError> {
        let have = self.held.header.policy_version;
        if let Some((header, bytes)) = self.link.await_policy(&|h| h.policy_version > have, Duration::ZERO)? {
            self.adopt(header, &bytes)?;
        }
        Ok(())
    }

    fn set_state(&mut self, state: &str) -> Result<(), StationError> {
        self.front.state(state);
        self.status.state = state.into();
        self.link.publish_status(self.status.clone())
    }

    /// One window of `steps` steps; the autopilot flies when `autopilot_flies` or the emotion
    /// sample is stale. Returns the window's summed standard reward and the steps the autopilot
    /// flew.
    #[allow(clippy::too_many_arguments)]
    fn window(
        &mut self,
        trial: &mut BlendingTrial,
        steps: u32,
        autopilot_flies: bool,
        phase: &'static str,
        trial_index: u32,
        trial_reward: &mut f64,
        pacer: &mut Pacer,
    ) -> Result<(f64, u32), StationError> {
        let stale_limit = self.study.file.station.stale_emotion_s;
        let state_period = u64::from(self.study.file.station.game_state_period_steps);
        let mut total = 0.0;
        let mut autopilot_steps = 0;
        for _ in 0..steps {
            let stale = self.emotion(trial).1 > stale_limit;
            if stale != self.status.stale_emotion {
                self.status.stale_emotion = stale;
                self.link.publish_status(self.status.clone())?;
            }
            if stale {
                self.status.stale_steps_total += 1;
            }
            let autopilot = autopilot_flies || stale;
            autopilot_steps += u32::from(autopilot);
            if let Some(at) = self.decided_at.take()
                && self.decision_ms.len() < MAX_LATENCY_SAMPLES
            {
                self.decision_ms.push(at.elapsed().as_secs_f64() * 1e3);
            }
            let step = trial.step(autopilot, self.autopilot).map_err(|e| self.err(e))?;
            self.link.stepped(trial.disturbed(), self.emotion(trial).1, stale);
            if let Some(decision) = self.unpublished_decision.take() {
                self.link.publish_decision(decision)?;
            }
            total += step.reward;
            *trial_reward += step.reward;
            let view = StepView {
                phase,
                stage: trial_index,
                autopilot_flies: autopilot,
                stale_emotion: stale,
                disturbed: trial.disturbed(),
                game_step: trial.game_step(),
                trial_steps: self.trial_steps(phase),
                steps_per_s: self.study.file.protocol.steps_per_s,
                outcome: step.outcome,
            };
            self.front.after_step(trial, &view)?;
            self.link.publish_emotion(&trial.take_face_samples())?;
            if trial.game_step().is_multiple_of(state_period) || step.outcome.is_some() {
                let new_lander = self.scene_episode != Some(trial.episode());
                self.scene_episode = Some(trial.episode());
                self.link.publish_state(GameStateBody {
                    phase: phase.into(),
                    trial: trial_index,
                    game_step: trial.game_step(),
                    lander: trial.lander_obs().to_vec(),
                    disturbed: trial.disturbed(),
                    controller: if autopilot { "autopilot" } else { "human" }.into(),
                    trial_reward: *trial_reward,
                    outcome: step.outcome.map(outcome_name),
                    scene: trial.scene(new_lander),
                })?;
            }
            pacer.tick();
        }
        Ok((total, autopilot_steps))
    }

    /// The lander potential of the game now (0 when the study has none).
    fn potential(&self, trial: &BlendingTrial) -> f64 {
        self.study.potential.as_ref().map_or(0.0, |p| p.value(&trial.lander_obs()))
    }

    fn trial_steps(&self, phase: &str) -> u64 {
        let p = &self.study.file.protocol;
        if phase == "evaluation" {
            u64::from(p.evaluation_trial_steps)
        } else {
            u64::from(p.decisions_per_trial) * u64::from(p.decision_period_steps)
        }
    }

    fn new_trial(&mut self, seed: u64, evaluation: bool) -> Result<BlendingTrial, StationError> {
        self.scene_episode = None;
        let p = &self.study.file.protocol;
        let disturbance = if evaluation { p.evaluation_disturbance() } else { p.disturbance };
        let rate = self.study.file.station.face_rate_hz;
        let trial = match self.front.operator() {
            None => {
                BlendingTrial::with_disturbance(&self.subject.profile, disturbance.kind(), p.steps_per_s, rate, seed)
            }
            Some(operator) => BlendingTrial::with_operator(
                &self.subject.profile,
                crate::subjects::trial::default_disturbance(disturbance.kind(), p.steps_per_s, seed),
                operator,
                p.steps_per_s,
                rate,
                seed,
            ),
        };
        trial.map_err(|e| self.err(e))
    }
}

fn outcome_name(outcome: Outcome) -> String {
    match outcome {
        Outcome::Landed => "landed",
        Outcome::Crash => "crash",
        Outcome::OutOfBounds => "out_of_bounds",
        Outcome::TimeLimit => "time_limit",
    }
    .into()
}

/// Real-time pacing: one step per `1 / steps_per_s` of wall-clock time; nothing when simulated.
#[derive(Debug)]
pub struct Pacer {
    period: Option<Duration>,
    next: Instant,
}

impl Pacer {
    fn new(pace: Pace, steps_per_s: f64) -> Self {
        let period = (pace == Pace::RealTime).then(|| Duration::from_secs_f64(1.0 / steps_per_s));
        Self { period, next: Instant::now() }
    }

    pub fn real_time(steps_per_s: f64) -> Self {
        Self::new(Pace::RealTime, steps_per_s)
    }

    pub fn tick(&mut self) {
        if let Some(period) = self.period {
            self.next += period;
            let now = Instant::now();
            if self.next > now {
                std::thread::sleep(self.next - now);
            } else if now - self.next > period * 10 {
                // Far behind (the machine stalled): do not sprint to catch up.
                self.next = now;
            }
        }
    }
}

/// The seed block of a subject's training trials (trial `t` is `trial_seed(block, t)`), for
/// re-running a session's trials elsewhere (counterfactual replay): the subject's alone, or
/// with `[protocol] training_sessions = "per_learner_seed"` the subject's and the learner seed's.
pub fn training_seed_block(study: &Study, subject: &ResolvedSubject) -> u64 {
    session_stream(study, subject, TRAINING_STREAM).next_u64()
}

/// A session's random stream `stream` (its training trials' seeds, the exploration coin): the
/// subject's, or under `per_learner_seed` drawn again with the learner seed.
fn session_stream(study: &Study, subject: &ResolvedSubject, stream: u64) -> Rng {
    let shared = Rng::derived(subject.seed, stream);
    match study.file.protocol.training_sessions {
        TrainingSessions::Shared => shared,
        TrainingSessions::PerLearnerSeed => Rng::derived(shared.clone().next_u64(), study.file.learner.seed),
    }
}

/// Runs `subject`'s whole session: registration, the training trials with their decisions and
/// transitions, and an evaluation block after each.
pub fn run_session<L: StationLink>(
    study: &Study,
    subject: &ResolvedSubject,
    autopilot: &A2cPolicy,
    link: &mut L,
) -> Result<SessionResult, StationError> {
    run_session_from(study, subject, autopilot, link, 0, &mut |_| {})
}

/// [`run_session`] from training stage `first_stage` on (the re-run of an interrupted session):
/// stages whose training the learner already has (its policy says so) are only evaluated.
/// `on_stage` hears of each stage as it finishes.
pub fn run_session_from<L: StationLink>(
    study: &Study,
    subject: &ResolvedSubject,
    autopilot: &A2cPolicy,
    link: &mut L,
    first_stage: u32,
    on_stage: &mut dyn FnMut(&StageRecord),
) -> Result<SessionResult, StationError> {
    run_session_with(study, subject, autopilot, link, first_stage, on_stage, &mut Headless)
}

/// Ends a session that failed with `error`: its `failed` status, acknowledged by the learner
/// as `done` is (so that a learner waiting for the study's end hears of it).
pub fn end_failed_session<L: StationLink>(
    link: &mut L,
    study: &Study,
    subject: &ResolvedSubject,
    error: &StationError,
) {
    let mut status = StationStatusBody::new("failed", &subject.agent);
    status.error = Some(error.to_string());
    let timeout = Duration::from_secs_f64(study.file.station.final_ack_timeout_s);
    if let Err(e) = link.end_session(status, timeout) {
        tracing::warn!("station {}: could not say that its session failed: {e}", subject.station);
    }
}

/// [`run_session_from`] with a person-facing `front` end (a human station's window, keys and
/// camera). An abort from it still waits for the learner to acknowledge what was sent, so that
/// nothing already recorded is lost.
pub fn run_session_with<L: StationLink>(
    study: &Study,
    subject: &ResolvedSubject,
    autopilot: &A2cPolicy,
    link: &mut L,
    first_stage: u32,
    on_stage: &mut dyn FnMut(&StageRecord),
    front: &mut dyn FrontEnd,
) -> Result<SessionResult, StationError> {
    let outcome = crate::cpu_split::charged(crate::cpu_split::Part::Stations, || {
        session_body(study, subject, autopilot, link, first_stage, on_stage, front)
    });
    if let Err(StationError::Aborted { .. }) = &outcome {
        let left = link.settle(Duration::from_secs_f64(study.file.station.final_ack_timeout_s))?;
        if left > 0 {
            tracing::warn!(
                "station {}: aborted with {left} transitions unacknowledged (kept in the outbox)",
                subject.station
            );
        }
    }
    outcome
}

fn session_body<L: StationLink>(
    study: &Study,
    subject: &ResolvedSubject,
    autopilot: &A2cPolicy,
    link: &mut L,
    first_stage: u32,
    on_stage: &mut dyn FnMut(&StageRecord),
    front: &mut dyn FrontEnd,
) -> Result<SessionResult, StationError> {
    let mut s = register(study, subject, autopilot, link, front)?;
    let mut actions = match first_stage {
        0 => session_stream(study, subject, ACTION_STREAM),
        n => Rng::derived(session_stream(study, subject, ACTION_STREAM).next_u64(), u64::from(n)),
    };
    let mut pacer = Pacer::new(study.file.station.pace, study.file.protocol.steps_per_s);
    let mut result = empty_result(subject, first_stage);
    for t in first_stage..study.file.protocol.training_trials {
        s.status.trial = t;
        let record = if s.held.header.offline_done_trials > t {
            // The interrupted session finished this trial's training: evaluate only.
            s.set_state("evaluating")?;
            let rewards = evaluate(&mut s, &mut pacer, t)?;
            StageRecord {
                stage: t,
                training_reward: None,
                evaluation_rewards: rewards,
                policy_version: s.held.header.policy_version,
                gate: s.held.header.gate.clone(),
            }
        } else {
            s.train_stage(t, &mut actions, &mut pacer, &mut result)?
        };
        push_stage(&mut result, &record);
        on_stage(&record);
    }
    s.finish(result)
}

/// The snapshot at the end of a policy frame as a policy this station can fly.
fn policy_from_frame(subject: &ResolvedSubject, header: &PolicyHeader, bytes: &[u8]) -> Result<Policy, StationError> {
    let snapshot = &bytes[bytes.len() - header.snapshot_bytes as usize..];
    Policy::from_snapshot(snapshot, OBS_DIM, ACT_DIM, tch::Device::Cpu).map_err(|e| StationError::BadPolicy {
        station: subject.station.clone(),
        agent: subject.agent.clone(),
        message: e.to_string(),
    })
}

/// Registers the session with its agent and holds the policy the learner answers with.
fn register<'a, L: StationLink>(
    study: &'a Study,
    subject: &'a ResolvedSubject,
    autopilot: &'a A2cPolicy,
    link: &'a mut L,
    front: &'a mut dyn FrontEnd,
) -> Result<Session<'a, L>, StationError> {
    let register_timeout = Duration::from_secs_f64(study.file.station.register_timeout_s);
    let mut status = StationStatusBody::new("registering", &subject.agent);
    front.state("registering");
    link.publish_status(status.clone())?;
    let registered = link.await_policy(&|_| true, register_timeout)?;
    let (header, bytes) = registered.ok_or_else(|| StationError::NoPolicy {
        station: subject.station.clone(),
        agent: subject.agent.clone(),
        waited: register_timeout,
        reason: link.registration_refused().unwrap_or_else(|| "is the learner running?".into()),
    })?;
    let policy = policy_from_frame(subject, &header, &bytes)?;
    status.policy_version = header.policy_version;
    Ok(Session {
        study,
        subject,
        autopilot,
        link,
        front,
        held: Held { header, policy },
        status,
        external: study.file.station.emotion_source == EmotionSource::External,
        decision_ms: Vec::new(),
        adoption_ms: Vec::new(),
        decided_at: None,
        unpublished_decision: None,
        scene_episode: None,
    })
}

fn empty_result(subject: &ResolvedSubject, first_stage: u32) -> SessionResult {
    SessionResult {
        subject: subject.id.clone(),
        profile: subject.profile.name.clone(),
        agent: subject.agent.clone(),
        station: subject.station.clone(),
        stage_means: Vec::new(),
        stage_trial_rewards: Vec::new(),
        first_stage,
        training_rewards: Vec::new(),
        human_decisions: 0,
        decisions: 0,
        stale_steps: 0,
        lockstep_timeouts: 0,
        evaluation_policy_versions: Vec::new(),
        rejected_messages: 0,
        unacknowledged_transitions: 0,
        resent_transitions: 0,
        decision_to_applied_ms: LatencyStats::default(),
        policy_adoption_ms: LatencyStats::default(),
        policy_delivery_ms: LatencyStats::default(),
        evaluation_gates: Vec::new(),
    }
}

impl<L: StationLink> Session<'_, L> {
    /// Training trial `t` (a decision and a transition per window), its offline phase, and the
    /// evaluation block after it.
    fn train_stage(
        &mut self,
        t: u32,
        actions: &mut Rng,
        pacer: &mut Pacer,
        result: &mut SessionResult,
    ) -> Result<StageRecord, StationError> {
        let p = self.study.file.protocol.clone();
        self.set_state("training")?;
        self.front.before_trial("training", t, t)?;
        let mut trial = self.new_trial(trial_seed(training_seed_block(self.study, self.subject), t), false)?;
        let steps = u64::from(p.decisions_per_trial) * u64::from(p.decision_period_steps);
        // The autopilot's flight of the whole trial, flown before the person touches it: the
        // game's draws follow the step count, so the copy meets the trial's own noise.
        let autopilot_trial = if self.study.file.learner.gate.checks_trials() {
            let (reward, _, _) = trial.autopilot_flight(steps as u32, 0, self.autopilot).map_err(|e| self.err(e))?;
            Some(reward * 1000.0 / steps as f64)
        } else {
            None
        };
        let mut trial_reward = 0.0;
        for d in 0..p.decisions_per_trial {
            self.training_window(&mut trial, t, d, actions, pacer, result, &mut trial_reward, autopilot_trial)?;
        }
        let training_reward = trial_reward * 1000.0 / steps as f64;

        self.set_state("offline_wait")?;
        let done = t + 1;
        self.wait_for(&|h: &PolicyHeader| h.offline_done_trials >= done)?;
        self.set_state("evaluating")?;
        let rewards = evaluate(self, pacer, t)?;
        Ok(StageRecord {
            stage: t,
            training_reward: Some(training_reward),
            evaluation_rewards: rewards,
            policy_version: self.held.header.policy_version,
            gate: self.held.header.gate.clone(),
        })
    }

    /// Decision `d` of training trial `t`: the policy (the one lockstep says, or the newest)
    /// decides from the emotion sample, the window is flown, its transition sent.
    #[allow(clippy::too_many_arguments)]
    fn training_window(
        &mut self,
        trial: &mut BlendingTrial,
        t: u32,
        d: u32,
        actions: &mut Rng,
        pacer: &mut Pacer,
        result: &mut SessionResult,
        trial_reward: &mut f64,
        autopilot_trial_per_1000_steps: Option<f64>,
    ) -> Result<(), StationError> {
        let p = &self.study.file.protocol;
        let (dpt, period) = (u64::from(p.decisions_per_trial), p.decision_period_steps);
        let index = u64::from(t) * dpt + u64::from(d);
        if self.study.file.study.timing == Timing::Lockstep {
            if index > 0 {
                self.wait_for(&|h: &PolicyHeader| h.ingested_through.is_some_and(|i| i + 1 >= index))?;
            }
        } else {
            self.poll_newer()?;
        }
        let (probs, age_s) = self.emotion(trial);
        let obs = probs.to_vec();
        let action = if self.held.header.warmup {
            vec![actions.uniform(-1.0, 1.0) as f32]
        } else {
            self.held.policy.sample(&obs, actions).map_err(|e| self.err(e))?
        };
        self.decided_at = Some(Instant::now());
        let human = action.first().copied().unwrap_or(0.0) > 0.0;
        let stale_now = age_s > self.study.file.station.stale_emotion_s;
        self.status.decision_index = index;
        let decision = DecisionBody {
            decision_index: index,
            game_step: trial.game_step(),
            action: action.first().copied().unwrap_or(0.0),
            controller: if human && !stale_now { "human" } else { "autopilot" }.into(),
            policy_version: self.held.header.policy_version,
            stale_emotion: stale_now,
        };
        self.front.decided(&decision, trial.disturbed());
        self.unpublished_decision = Some(decision);
        result.decisions += 1;
        result.human_decisions += u64::from(human);
        let potential_start = self.potential(trial);
        let lander_start = self.study.file.learner.critics_read_lander_state.then(|| trial.lander_obs().to_vec());
        let disturbed = trial.disturbed();
        let signal = self.study.file.learner.learning_signal;
        // A rollout goes no further than the trial itself would.
        let rollout_steps = signal.needs_rollouts().then(|| {
            let left = (dpt - u64::from(d) - 1) * u64::from(period);
            u64::from(self.study.file.learner.autopilot_rollout_steps).min(left) as u32
        });
        // A window the autopilot flies is its own counterfactual, bit for bit: the rollout signal
        // flies nothing more for it.
        let own_counterfactual = rollout_steps.is_some() && !human;
        let autopilot_window = if signal.needs_autopilot_window() && !own_counterfactual {
            let (reward, end, continuation) =
                trial.autopilot_flight(period, rollout_steps.unwrap_or(0), self.autopilot).map_err(|e| self.err(e))?;
            let potential_end = self.study.potential.as_ref().map_or(0.0, |p| p.value(&end));
            Some(AutopilotWindow { reward, potential_end, continuation_reward: rollout_steps.map(|_| continuation) })
        } else {
            None
        };
        let (reward, autopilot_steps) = self.window(trial, period, !human, "training", t, trial_reward, pacer)?;
        let (autopilot_window, continuation_reward) = match rollout_steps {
            None => (autopilot_window, None),
            Some(_) if own_counterfactual => {
                // The transition's reward travels as f32: the same bits here make the payment 0.
                let window = AutopilotWindow {
                    reward: f64::from(reward as f32),
                    potential_end: self.potential(trial),
                    continuation_reward: Some(0.0),
                };
                (Some(window), Some(0.0))
            }
            Some(steps) => {
                let (_, _, own) = trial.autopilot_flight(0, steps, self.autopilot).map_err(|e| self.err(e))?;
                (autopilot_window, Some(own))
            }
        };
        let last_of_trial = u64::from(d) + 1 == dpt;
        self.link.publish_transition(TransitionBody {
            agent: self.subject.agent.clone(),
            decision_index: index,
            obs,
            action,
            reward: reward as f32,
            next_obs: self.emotion(trial).0.to_vec(),
            // The blending task never terminates: landers restart inside the trial.
            terminated: false,
            truncated: last_of_trial,
            partial_trial: false,
            autopilot_steps,
            potential_start,
            potential_end: self.potential(trial),
            disturbed,
            autopilot_window,
            continuation_reward,
            trial_check: autopilot_trial_per_1000_steps.filter(|_| last_of_trial).map(|autopilot| TrialCheck {
                reward_per_1000_steps: *trial_reward * 1000.0 / (dpt * u64::from(period)) as f64,
                autopilot_reward_per_1000_steps: autopilot,
            }),
            lander_state: lander_start.map(|start| LanderStates { start, end: trial.lander_obs().to_vec() }),
        })
    }

    /// The end of the session: what the learner has not acknowledged, the counts, `done`.
    fn finish(mut self, mut result: SessionResult) -> Result<SessionResult, StationError> {
        let final_wait = Duration::from_secs_f64(self.study.file.station.final_ack_timeout_s);
        result.unacknowledged_transitions = self.link.settle(final_wait)?;
        if result.unacknowledged_transitions > 0 {
            tracing::warn!(
                "station {}: {} transitions still unacknowledged after {final_wait:?}",
                self.subject.station,
                result.unacknowledged_transitions
            );
        }
        result.resent_transitions = self.link.resent();
        result.stale_steps = self.status.stale_steps_total;
        result.lockstep_timeouts = self.status.lockstep_timeouts;
        result.rejected_messages = self.link.rejected();
        result.decision_to_applied_ms = summarise(&self.decision_ms);
        result.policy_adoption_ms = summarise(&self.adoption_ms);
        result.policy_delivery_ms = summarise(&self.link.policy_delivery_ms());
        self.status.stage_means = Some(result.stage_means.clone());
        self.front.state("done");
        self.status.state = "done".into();
        if !self.link.end_session(self.status.clone(), final_wait)? {
            tracing::warn!(
                "station {}: the learner did not acknowledge the end of the session within {final_wait:?}",
                self.subject.station
            );
        }
        Ok(result)
    }
}

/// The evaluation block after training stage `stage`: the deterministic policy on the study's
/// evaluation trials (the baselines fly the same ones), or the autopilot where the agent's gate
/// is shut. Reward per trial, scaled to 1000 steps.
fn evaluate<L: StationLink>(s: &mut Session<'_, L>, pacer: &mut Pacer, stage: u32) -> Result<Vec<f64>, StationError> {
    let p = s.study.file.protocol.clone();
    let eval_seed = s.study.evaluation_seed();
    let fixed = match s.held.header.gate.as_ref().map(|g| g.flies) {
        None | Some(GateChoice::Learner) => None,
        Some(GateChoice::Autopilot) => Some(vec![-1.0_f32]),
    };
    let mut rewards = Vec::new();
    for i in 0..p.evaluation_trials {
        s.front.before_trial("evaluation", stage, i)?;
        let mut trial = s.new_trial(trial_seed(eval_seed, i), true)?;
        let mut total = 0.0;
        let mut done = 0;
        while done < p.evaluation_trial_steps {
            let steps = p.decision_period_steps.min(p.evaluation_trial_steps - done);
            let action = match &fixed {
                Some(action) => action.clone(),
                None => s.held.policy.act(&s.emotion(&trial).0).map_err(|e| s.err(e))?,
            };
            s.decided_at = Some(Instant::now());
            let human = action.first().copied().unwrap_or(0.0) > 0.0;
            let mut running = total;
            total += s.window(&mut trial, steps, !human, "evaluation", stage, &mut running, pacer)?.0;
            done += steps;
        }
        rewards.push(total * 1000.0 / f64::from(p.evaluation_trial_steps));
    }
    Ok(rewards)
}
