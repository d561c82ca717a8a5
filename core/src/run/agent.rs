//! One learner agent, without the network: a SAC blending agent fed by the transitions of its
//! contributing subjects, in lockstep order or as they come, with the study's offline phases.
//!
//! Lockstep: decision `d` of every contributor is held back until all contributors have sent
//! theirs, then ingested sorted by (station, subject); a training trial's last round is followed
//! by its offline phase before the policy is published. So the agent's numbers depend on the
//! seeds alone, whatever the timing of the stations.

use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use blendlab_agents::replay::Transition;
use blendlab_agents::sac::{Sac, SacConfig, SacError, SacLosses};
use serde::{Deserialize, Serialize};
use tch::Device;

use crate::cpu_split::{Part, charged};
use crate::learning_signal::potential::LANDER_OBS_DIM;
use crate::learning_signal::{LearningSignal, SignalSettings, learning_reward};
use crate::run::gate::{Evidence, verdict, with_trial_check};
use crate::study::{Gate, Study, Timing};
pub use crate::wire::protocol::PartialTrial;
use crate::wire::protocol::{
    self, ACT_DIM, GateVerdict, LearnerStatusBody, OBS_DIM, PolicyHeader, TransitionBody, TrialCheck,
};

/// Why writing a checkpoint failed, whatever the step.
#[derive(Debug)]
struct SaveError(String);

impl From<std::io::Error> for SaveError {
    fn from(e: std::io::Error) -> Self {
        Self(e.to_string())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error("agent `{agent}`: {source}")]
    Sac { agent: String, source: SacError },
    #[error("agent `{agent}` checkpoint {path}: {reason}")]
    Checkpoint { agent: String, path: String, reason: String },
}

/// Why a well-formed message was still refused (the counted reasons beside `WireError`'s).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    #[error("no agent `{0}` in this study")]
    UnknownAgent(String),
    #[error("subject `{subject}` at station `{station}` does not feed agent `{agent}`")]
    NotAContributor { agent: String, subject: String, station: String },
    #[error("transition: {0}")]
    BadTransition(String),
    #[error("session `{session}` of subject `{subject}` at station `{station}` never registered with agent `{agent}`")]
    UnregisteredSession { agent: String, subject: String, station: String, session: String },
    #[error("subject `{subject}` was withdrawn from the study (`study forget`)")]
    Forgotten { subject: String },
}

impl Refusal {
    pub fn reason(&self) -> &'static str {
        match self {
            Self::UnknownAgent(_) => "unknown_agent",
            Self::NotAContributor { .. } => "not_a_contributor",
            Self::BadTransition(_) => "bad_transition",
            Self::UnregisteredSession { .. } => "unregistered_session",
            Self::Forgotten { .. } => "forgotten_subject",
        }
    }
}

#[derive(Debug, Clone)]
pub struct AgentSettings {
    pub sac: SacConfig,
    pub timing: Timing,
    pub reward_scale: f64,
    /// What a transition is paid (`learning_signal`), and the numbers it pays by.
    pub learning_signal: LearningSignal,
    pub signal_settings: SignalSettings,
    pub decisions_per_trial: u64,
    pub training_trials: u32,
    pub offline_gradient_steps: u32,
    /// Subject ids of every contributor (any station may fly a subject's session).
    pub contributors: BTreeSet<String>,
    /// The per-subject gate on the evaluation policy (`core::run::gate`) and its level.
    pub gate: Gate,
    pub gate_alpha: f64,
}

impl AgentSettings {
    pub fn from_study(study: &Study, agent: &str) -> Self {
        let l = &study.file.learner;
        let p = &study.file.protocol;
        let index = study.agents().iter().position(|a| a == agent).unwrap_or(0) as u64;
        Self {
            sac: SacConfig {
                obs_dim: OBS_DIM,
                act_dim: ACT_DIM,
                hidden: l.hidden.clone(),
                learning_rate: l.learning_rate,
                batch_size: l.batch_size as usize,
                gamma: l.gamma,
                learning_starts_steps: u64::from(l.learning_starts_transitions),
                gradient_steps_per_env_step: l.gradient_steps_per_transition as usize,
                seed: blendlab_env::rng::Rng::derived(l.seed, index).next_u64(),
                action_space: l.action_space,
                initial_alpha: l.initial_temperature,
                critics: l.critics as usize,
                target_critics: 2,
                bootstrap_critics: l.bootstrap_critics,
                deviation_pessimism: l.deviation_pessimism,
                privileged_dim: if l.critics_read_lander_state { LANDER_OBS_DIM } else { 0 },
                ..SacConfig::default()
            },
            timing: study.file.study.timing,
            reward_scale: l.reward_scale,
            learning_signal: l.learning_signal,
            signal_settings: l.signal_settings(),
            decisions_per_trial: u64::from(p.decisions_per_trial),
            training_trials: p.training_trials,
            offline_gradient_steps: p.offline_gradient_steps,
            contributors: study.contributors(agent).iter().map(|s| s.id.clone()).collect(),
            gate: l.gate,
            gate_alpha: l.gate_alpha,
        }
    }

    /// Gradient steps a whole run asks of this agent: one batch of `gradient_steps_per_env_step`
    /// per transition from the `learning_starts_steps`-th on, and `offline_gradient_steps` after
    /// each training trial. What a learner bench multiplies its rate by.
    pub fn gradient_steps_per_run(&self) -> u64 {
        let transitions = self.contributors.len() as u64 * u64::from(self.training_trials) * self.decisions_per_trial;
        let trained = (transitions + 1).saturating_sub(self.sac.learning_starts_steps.max(1));
        trained * self.sac.gradient_steps_per_env_step as u64
            + u64::from(self.training_trials) * u64::from(self.offline_gradient_steps)
    }
}

/// What survives a restart besides the SAC checkpoint (`learner.json`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Progress {
    version: u64,
    next_round: u64,
    ingested_through: Option<u64>,
    offline_done: u32,
    ingested: u64,
    /// Async: contributors whose trial `t` ended.
    trial_ends: BTreeMap<u32, BTreeSet<String>>,
    /// Lockstep: transitions waiting for their round, keyed (decision, subject, station).
    pending: Vec<((u64, String, String), TransitionBody)>,
    /// Exactly-once: every (station, session) stream's accepted sequence numbers.
    seen: Vec<(String, String, Vec<u64>)>,
    /// The session each contributor is flying now; a re-run supersedes the interrupted one.
    #[serde(default)]
    current_session: BTreeMap<String, String>,
    /// Every session that registered: (subject, station). Only they may send transitions.
    #[serde(default)]
    sessions: BTreeMap<String, (String, String)>,
    /// Transitions ingested per (subject, session, trial), to tag an interrupted trial's.
    #[serde(default)]
    trial_counts: Vec<((String, String, u32), u64)>,
    /// Interrupted trials: their transitions stay in the replay, tagged here.
    #[serde(default)]
    partial: Vec<PartialTrial>,
    /// Subjects withdrawn after the agent learnt from them; refused from then on.
    #[serde(default)]
    forgotten: BTreeSet<String>,
    /// Async: gradient steps the ingested transitions call for and not yet taken (the agent
    /// takes data in at once and trains when its worker has the time, `pay_gradient_steps`).
    #[serde(default)]
    owed_gradient_steps: u64,
    /// The gate's verdict as of the last offline phase (`None` without a gate): what evaluation
    /// blocks fly by. Kept, not recomputed, so that a restored agent publishes the same one.
    #[serde(default)]
    gate: Option<GateVerdict>,
    /// Async: for each offline phase queued behind the owed steps, how many of them are still
    /// to be taken before it is complete (its steps included).
    #[serde(default)]
    offline_due: Vec<u64>,
    /// `face_and_trial`: each contributor's latest training trial against the autopilot's
    /// flight of it.
    #[serde(default)]
    trial_checks: BTreeMap<String, TrialCheck>,
}

/// What forgetting a subject did to an agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AgentForgot {
    pub replay_removed: u64,
    pub replay_unattributed: u64,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ResumeError {
    #[error("agent `{agent}` has the offline phases of {done} training trials; cannot resume at trial {asked}")]
    Ahead { agent: String, done: u32, asked: u32 },
    #[error("subject `{subject}` does not feed agent `{agent}`")]
    NotAContributor { agent: String, subject: String },
    #[error("session `{session}` is registered by another subject or station")]
    SessionTaken { session: String },
    #[error("{0}")]
    Agent(String),
}

impl From<AgentError> for ResumeError {
    fn from(e: AgentError) -> Self {
        Self::Agent(e.to_string())
    }
}

#[derive(Debug)]
pub struct AgentLearner {
    name: String,
    settings: AgentSettings,
    sac: Sac,
    progress: Progress,
    pending: BTreeMap<(u64, String, String), TransitionBody>,
    seen: protocol::SeqTracker,
    trial_counts: BTreeMap<(String, String, u32), u64>,
    last_losses: Option<SacLosses>,
    pub duplicates: u64,
    started_unix_ms: u64,
}

fn now_unix_ms() -> u64 {
    (crate::wire::time::unix_now_s() * 1e3) as u64
}

impl AgentLearner {
    pub fn new(name: &str, settings: AgentSettings, device: Device) -> Result<Self, AgentError> {
        let sac =
            Sac::new(settings.sac.clone(), device).map_err(|source| AgentError::Sac { agent: name.into(), source })?;
        Ok(Self {
            name: name.into(),
            settings,
            sac,
            progress: Progress::default(),
            pending: BTreeMap::new(),
            seen: protocol::SeqTracker::default(),
            trial_counts: BTreeMap::new(),
            last_losses: None,
            duplicates: 0,
            started_unix_ms: now_unix_ms(),
        })
    }

    /// Every stream's contiguously accepted sequence numbers: what may be acknowledged.
    pub fn acknowledgeable(&self) -> Vec<(String, String, u64)> {
        self.seen
            .streams()
            .into_iter()
            .filter_map(|(station, session)| {
                let through = self.seen.contiguous_through(&station, &session)?;
                Some((station, session, through))
            })
            .collect()
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn offline_done_trials(&self) -> u32 {
        self.progress.offline_done
    }

    pub fn gradient_steps(&self) -> u64 {
        self.sac.gradient_steps()
    }

    /// Every training trial's offline phase is done: the agent has learnt all it will.
    pub fn finished(&self) -> bool {
        self.progress.offline_done >= self.settings.training_trials
    }

    /// Checks a transition against the agent, and the message against what was taken before:
    /// `Ok(false)` for a duplicate, `Ok(true)` when the policy changed and is to be published.
    pub fn offer(
        &mut self,
        station: &str,
        subject: &str,
        session: &str,
        seq: u64,
        body: TransitionBody,
    ) -> Result<bool, AgentError> {
        if !self.seen.accept(station, session, seq) {
            self.duplicates += 1;
            return Ok(false);
        }
        let trial = (body.decision_index / self.settings.decisions_per_trial) as u32;
        if self.progress.current_session.get(subject).is_some_and(|current| current != session) {
            // Still in flight from a session that was superseded by its re-run: real
            // experience, so it is learnt from, but tagged, and it moves no round.
            self.ingest(&body, subject, session)?;
            self.tag_partial(subject, session, trial, 1);
            self.progress.version += 1;
            return Ok(true);
        }
        match self.settings.timing {
            Timing::Lockstep => {
                if body.decision_index >= self.progress.next_round {
                    self.pending.insert((body.decision_index, subject.into(), station.into()), body);
                }
                self.drain_rounds()
            }
            Timing::Async => {
                let ended = body.truncated;
                self.store(&body, subject, session)?;
                if ended {
                    let ends = self.progress.trial_ends.entry(trial).or_default();
                    ends.insert(subject.into());
                    if ends.len() == self.settings.contributors.len() {
                        self.queue_offline_phase();
                    }
                }
                self.progress.version += 1;
                Ok(true)
            }
        }
    }

    /// What is refused before the agent takes a transition: a subject that does not feed it, a
    /// session that never registered (from this station, for this subject), bad values.
    pub fn check(&self, station: &str, subject: &str, session: &str, body: &TransitionBody) -> Result<(), Refusal> {
        if self.progress.forgotten.contains(subject) {
            return Err(Refusal::Forgotten { subject: subject.into() });
        }
        if !self.settings.contributors.contains(subject) {
            return Err(Refusal::NotAContributor {
                agent: self.name.clone(),
                subject: subject.into(),
                station: station.into(),
            });
        }
        let bad = |m: String| Err(Refusal::BadTransition(m));
        if body.obs.len() != OBS_DIM || body.next_obs.len() != OBS_DIM {
            return bad(format!(
                "observations of {} and {} values, {OBS_DIM} expected",
                body.obs.len(),
                body.next_obs.len()
            ));
        }
        if body.action.len() != ACT_DIM {
            return bad(format!("action of {} values, {ACT_DIM} expected", body.action.len()));
        }
        let values = body.obs.iter().chain(&body.next_obs).chain(&body.action).chain(std::iter::once(&body.reward));
        if values.clone().any(|v| !v.is_finite()) {
            return bad("a value is not finite".into());
        }
        if body.action.iter().any(|a| a.abs() > 1.0) {
            return bad("action outside [-1, 1]".into());
        }
        if self.settings.learning_signal.needs_autopilot_window() {
            match &body.autopilot_window {
                None => {
                    return bad(format!(
                        "no autopilot_window: agent `{}` is paid by autopilot_relative, which needs the station to fly \
                         the autopilot's window on a copy of its game (a station of this study file sends it)",
                        self.name
                    ));
                }
                Some(w) if !(w.reward.is_finite() && w.potential_end.is_finite()) => {
                    return bad("autopilot_window: a value is not finite".into());
                }
                Some(_) => {}
            }
        }
        if self.settings.learning_signal.needs_rollouts() {
            let counterfactual = body.autopilot_window.and_then(|w| w.continuation_reward);
            match (body.continuation_reward, counterfactual) {
                (Some(own), Some(other)) if own.is_finite() && other.is_finite() => {}
                (Some(_), Some(_)) => return bad("continuation_reward: a value is not finite".into()),
                _ => {
                    return bad(format!(
                        "no continuation_reward with the transition and its autopilot_window: agent `{}` is paid by \
                         autopilot_rollout, which needs the station to fly the autopilot on after both windows",
                        self.name
                    ));
                }
            }
        }
        if self.settings.sac.privileged_dim > 0 {
            match &body.lander_state {
                None => {
                    return bad(format!(
                        "no lander_state: agent `{}`'s critics read the lander's state \
                         (critics_read_lander_state), which a station of this study file sends",
                        self.name
                    ));
                }
                Some(s) if s.start.len() != LANDER_OBS_DIM || s.end.len() != LANDER_OBS_DIM => {
                    return bad(format!(
                        "lander_state of {} and {} values, {LANDER_OBS_DIM} expected",
                        s.start.len(),
                        s.end.len()
                    ));
                }
                Some(s) if s.start.iter().chain(&s.end).any(|v| !v.is_finite()) => {
                    return bad("lander_state: a value is not finite".into());
                }
                Some(_) => {}
            }
        }
        if self.settings.gate.checks_trials() && body.truncated {
            match &body.trial_check {
                None => {
                    return bad(format!(
                        "no trial_check with the trial's last transition: agent `{}` is gated by face_and_trial, \
                         which needs the station to fly the autopilot's trial on a copy of its game",
                        self.name
                    ));
                }
                Some(c) if !(c.reward_per_1000_steps.is_finite() && c.autopilot_reward_per_1000_steps.is_finite()) => {
                    return bad("trial_check: a value is not finite".into());
                }
                Some(_) => {}
            }
        }
        let total = self.settings.decisions_per_trial * u64::from(self.settings.training_trials);
        if body.decision_index >= total {
            return bad(format!("decision index {} beyond the study's {total}", body.decision_index));
        }
        if self.progress.sessions.get(session) != Some(&(subject.to_string(), station.to_string())) {
            return Err(Refusal::UnregisteredSession {
                agent: self.name.clone(),
                subject: subject.into(),
                station: station.into(),
                session: session.into(),
            });
        }
        Ok(())
    }

    fn drain_rounds(&mut self) -> Result<bool, AgentError> {
        let mut changed = false;
        loop {
            let round = self.progress.next_round;
            let ready: Vec<_> = self
                .pending
                .range((round, String::new(), String::new())..(round + 1, String::new(), String::new()))
                .map(|(k, _)| k.clone())
                .collect();
            if ready.len() < self.settings.contributors.len() {
                return Ok(changed);
            }
            for key in ready {
                if let Some(body) = self.pending.remove(&key) {
                    let session = self.progress.current_session.get(&key.1).cloned().unwrap_or_default();
                    self.ingest(&body, &key.1, &session)?;
                }
            }
            if (round + 1).is_multiple_of(self.settings.decisions_per_trial) {
                self.offline_phase()?;
            }
            self.progress.ingested_through = Some(round);
            self.progress.next_round += 1;
            self.progress.version += 1;
            changed = true;
        }
    }

    /// Takes a transition and trains on it at once (lockstep: the round's policy includes it).
    fn ingest(&mut self, body: &TransitionBody, subject: &str, session: &str) -> Result<(), AgentError> {
        let owed = self.take(body, subject, session)?;
        self.train(owed as u64)
    }

    /// Takes a transition and owes its gradient steps (async).
    fn store(&mut self, body: &TransitionBody, subject: &str, session: &str) -> Result<(), AgentError> {
        let owed = self.take(body, subject, session)?;
        self.progress.owed_gradient_steps += owed as u64;
        Ok(())
    }

    /// Into the replay; returns the gradient steps the transition calls for.
    fn take(&mut self, body: &TransitionBody, subject: &str, session: &str) -> Result<usize, AgentError> {
        let trial = (body.decision_index / self.settings.decisions_per_trial) as u32;
        *self.trial_counts.entry((subject.into(), session.into(), trial)).or_default() += 1;
        // A superseded session's trial says nothing about the policy its re-run trains.
        let current = self.progress.current_session.get(subject).is_none_or(|c| c == session);
        if let (Some(check), true) = (body.trial_check, current) {
            self.progress.trial_checks.insert(subject.into(), check);
        }
        // The critics' extra inputs go after the face in each stored observation (the replay's
        // privileged part); the policy reads the first OBS_DIM values alone.
        let with = |face: &[f32], lander: &[f32]| -> Cow<'_, [f32]> { face.iter().chain(lander).copied().collect() };
        let (obs, next_obs) = match body.lander_state.as_ref().filter(|_| self.settings.sac.privileged_dim > 0) {
            Some(s) => (with(&body.obs, &s.start), with(&body.next_obs, &s.end)),
            None => (Cow::Borrowed(&body.obs[..]), Cow::Borrowed(&body.next_obs[..])),
        };
        let transition = Transition {
            obs: &obs,
            action: &body.action,
            reward: (self.learning_reward(body) * self.settings.reward_scale) as f32,
            next_obs: &next_obs,
            terminated: body.terminated,
            truncated: body.truncated,
        };
        let owed = self
            .sac
            .store_from(transition, self.source_of(subject))
            .map_err(|source| AgentError::Sac { agent: self.name.clone(), source })?;
        self.progress.ingested += 1;
        Ok(owed)
    }

    /// What the study's learning signal pays for `body`'s window, before the reward scale.
    pub fn learning_reward(&self, body: &TransitionBody) -> f64 {
        learning_reward(self.settings.learning_signal, self.settings.signal_settings, &body.into())
    }

    fn train(&mut self, steps: u64) -> Result<(), AgentError> {
        if steps == 0 {
            return Ok(());
        }
        let losses = charged(Part::GradientSteps, || self.sac.update(steps as usize))
            .map_err(|source| AgentError::Sac { agent: self.name.clone(), source })?;
        if let Some(last) = losses.last() {
            self.last_losses = Some(*last);
        }
        Ok(())
    }

    /// The update-to-data ratio: gradient steps per ingested transition.
    pub fn gradient_steps_per_transition(&self) -> u32 {
        self.settings.sac.gradient_steps_per_env_step as u32
    }

    /// Gradient steps the async agent owes for what it took in.
    pub fn owed_gradient_steps(&self) -> u64 {
        self.progress.owed_gradient_steps
    }

    /// Takes up to `max` of the owed gradient steps (a queued offline phase is complete once its
    /// own are taken); returns how many it took.
    pub fn pay_gradient_steps(&mut self, max: u64) -> Result<u64, AgentError> {
        let steps = max.min(self.progress.owed_gradient_steps);
        self.train(steps)?;
        self.progress.owed_gradient_steps -= steps;
        for due in &mut self.progress.offline_due {
            *due = due.saturating_sub(steps);
        }
        self.complete_offline_phases();
        if steps > 0 {
            self.progress.version += 1;
        }
        Ok(steps)
    }

    /// Async: the offline phase after a trial goes behind the owed online steps, so that the
    /// agent's worker keeps taking data in while it runs (the stations wait for it).
    fn queue_offline_phase(&mut self) {
        if self.sac.replay().is_empty() {
            // Nothing to learn from, as `extra_updates` finds: the phase is over at once.
            self.offline_phase_done();
            return;
        }
        self.progress.owed_gradient_steps += u64::from(self.settings.offline_gradient_steps);
        self.progress.offline_due.push(self.progress.owed_gradient_steps);
        self.complete_offline_phases();
    }

    fn complete_offline_phases(&mut self) {
        while self.progress.offline_due.first() == Some(&0) {
            self.progress.offline_due.remove(0);
            self.offline_phase_done();
        }
    }

    /// A training trial's offline phase is behind the policy: the next evaluation block is due,
    /// so the gate takes its verdict now (once per trial, not with every published policy).
    fn offline_phase_done(&mut self) {
        self.progress.offline_done += 1;
        self.progress.gate = self.gate_verdict();
    }

    /// The replay's source number of a contributor: its place among them, from 1 (0 is unknown).
    fn source_of(&self, subject: &str) -> u32 {
        self.settings.contributors.iter().position(|c| c == subject).map_or(0, |i| i as u32 + 1)
    }

    /// Withdraws `subject`: its replay entries and waiting transitions go, its transitions are
    /// refused from now on, and the agent is marked as having learnt from it. `None` when the
    /// subject never fed this agent.
    pub fn forget(&mut self, subject: &str) -> Option<AgentForgot> {
        if !self.settings.contributors.contains(subject) {
            return None;
        }
        let removed = self.sac.remove_replay_source(self.source_of(subject)) as u64;
        self.pending.retain(|key, _| key.1 != subject);
        self.progress.forgotten.insert(subject.into());
        self.progress.trial_checks.remove(subject);
        if self.progress.gate.is_some() {
            self.progress.gate = self.gate_verdict();
        }
        self.progress.version += 1;
        Some(AgentForgot { replay_removed: removed, replay_unattributed: self.sac.replay().count_from(0) as u64 })
    }

    fn offline_phase(&mut self) -> Result<(), AgentError> {
        self.extra_updates(self.settings.offline_gradient_steps)?;
        self.offline_phase_done();
        Ok(())
    }

    fn tag_partial(&mut self, subject: &str, session: &str, trial: u32, transitions: u64) {
        match self
            .progress
            .partial
            .iter_mut()
            .find(|p| p.subject == subject && p.session == session && p.trial == trial)
        {
            Some(p) => p.transitions += transitions,
            None => self.progress.partial.push(PartialTrial {
                subject: subject.into(),
                session: session.into(),
                trial,
                transitions,
            }),
        }
    }

    /// Interrupted trials whose transitions stay in the replay, tagged.
    pub fn partial_trials(&self) -> &[PartialTrial] {
        &self.progress.partial
    }

    /// Transitions ingested from `subject`'s session `session` in training trial `trial`.
    pub fn ingested_from(&self, subject: &str, session: &str, trial: u32) -> u64 {
        self.trial_counts.get(&(subject.to_string(), session.to_string(), trial)).copied().unwrap_or(0)
    }

    /// `subject` goes on in session `session` from training trial `first_trial` (a station
    /// registering). A new session supersedes the subject's previous one: what the agent took
    /// from the interrupted trial stays in the replay, tagged as partial, and the lockstep
    /// rounds rewind to the trial's start so that the re-run is learnt as a whole trial.
    /// Returns whether anything changed (a policy to publish). Repeating it is harmless.
    pub fn resume(
        &mut self,
        station: &str,
        subject: &str,
        session: &str,
        first_trial: u32,
    ) -> Result<bool, ResumeError> {
        if !self.settings.contributors.contains(subject) || self.progress.forgotten.contains(subject) {
            return Err(ResumeError::NotAContributor { agent: self.name.clone(), subject: subject.into() });
        }
        match self.progress.sessions.get(session) {
            Some(known) if known != &(subject.to_string(), station.to_string()) => {
                return Err(ResumeError::SessionTaken { session: session.into() });
            }
            Some(_) => {}
            None => {
                self.progress.sessions.insert(session.into(), (subject.into(), station.into()));
            }
        }
        let done = self.progress.offline_done;
        if first_trial > done {
            return Err(ResumeError::Ahead { agent: self.name.clone(), done, asked: first_trial });
        }
        let previous = self.progress.current_session.insert(subject.into(), session.into());
        let Some(previous) = previous.filter(|p| p != session) else { return Ok(false) };
        // Offline phases are done for trials before `done`; the interrupted one is `done`.
        let taken = self.ingested_from(subject, &previous, done);
        let waiting: Vec<_> = self.pending.keys().filter(|k| k.1 == subject).cloned().collect();
        for key in &waiting {
            if let Some(body) = self.pending.remove(key) {
                self.ingest(&body, subject, &previous)?;
            }
        }
        let tagged = taken + waiting.len() as u64;
        if tagged > 0 {
            self.tag_partial(subject, &previous, done, tagged);
        }
        if self.settings.timing == Timing::Lockstep && self.settings.contributors.len() == 1 {
            let start = u64::from(done) * self.settings.decisions_per_trial;
            if self.progress.next_round > start {
                self.progress.next_round = start;
                self.progress.ingested_through = start.checked_sub(1);
            }
        }
        self.progress.version += 1;
        Ok(true)
    }

    /// Gradient steps on the replay (an `offline_update` command); counts as a new version.
    pub fn extra_updates(&mut self, steps: u32) -> Result<(), AgentError> {
        if self.sac.replay().is_empty() {
            return Ok(());
        }
        self.train(u64::from(steps))
    }

    pub fn bump_version(&mut self) {
        self.progress.version += 1;
    }

    pub fn header(&self, study: &str, snapshot_bytes: usize) -> PolicyHeader {
        PolicyHeader {
            protocol_version: protocol::PROTOCOL_VERSION,
            study: study.into(),
            agent: self.name.clone(),
            policy_version: self.progress.version,
            snapshot_bytes: snapshot_bytes as u64,
            ingested_through: self.progress.ingested_through,
            offline_done_trials: self.progress.offline_done,
            warmup: self.sac.env_steps() < self.settings.sac.learning_starts_steps,
            transitions_ingested: self.progress.ingested,
            gradient_steps: self.sac.gradient_steps(),
            published_unix_s: crate::wire::time::unix_now_s(),
            learner_started_unix_ms: self.started_unix_ms,
            gate: self.progress.gate.clone(),
        }
    }

    /// The gate's verdict on the replay's windows the person flew (`None` without a gate, or
    /// before the agent's learning start: stations then act at random anyway).
    fn gate_verdict(&self) -> Option<GateVerdict> {
        if self.settings.gate == Gate::None || self.sac.env_steps() < self.settings.sac.learning_starts_steps {
            return None;
        }
        // The replay holds what the agent was paid, the person's advantage over the autopilot on a
        // window the agent gave them (the study insists on a signal that pays it), times the
        // reward scale.
        let evidence: Vec<Evidence> = self
            .sac
            .replay()
            .rows_oldest_first()
            .filter(|(_, action, _)| action.first().is_some_and(|a| *a > 0.0))
            .map(|(stored, _, reward)| Evidence {
                face: stored[..OBS_DIM].to_vec(),
                advantage: f64::from(reward) / self.settings.reward_scale,
            })
            .collect();
        let face = verdict(&evidence, self.settings.gate_alpha);
        Some(if self.settings.gate.checks_trials() { with_trial_check(face, self.latest_trial_gain()) } else { face })
    }

    /// The mean over contributors of their latest training trial's gain over the autopilot's
    /// flight of it, per 1000 steps; `None` before any trial was checked.
    fn latest_trial_gain(&self) -> Option<f64> {
        let checks = &self.progress.trial_checks;
        (!checks.is_empty())
            .then(|| checks.values().map(TrialCheck::gain_per_1000_steps).sum::<f64>() / checks.len() as f64)
    }

    /// The current policy as a wire frame (header + snapshot).
    pub fn policy_frame(&self, study: &str) -> Vec<u8> {
        let snapshot = self.sac.policy_snapshot();
        protocol::encode_policy(&self.header(study, snapshot.len()), &snapshot)
    }

    pub fn status(&self, rejected: BTreeMap<String, u64>) -> LearnerStatusBody {
        LearnerStatusBody {
            agent: self.name.clone(),
            policy_version: self.progress.version,
            transitions_ingested: self.progress.ingested,
            gradient_steps: self.sac.gradient_steps(),
            replay_size: self.sac.replay().len() as u64,
            offline_done_trials: self.progress.offline_done,
            alpha: self.sac.alpha(),
            critic_loss: self.last_losses.map(|l| l.critic),
            actor_loss: self.last_losses.map(|l| l.actor),
            entropy: None,
            duplicates_total: self.duplicates,
            rejected,
            partial_trials: self.progress.partial.clone(),
            trained_on_forgotten: self.progress.forgotten.iter().cloned().collect(),
        }
    }

    /// Writes the SAC checkpoint and the ingest progress into `dir` (atomically per file).
    pub fn save(&self, dir: &Path) -> Result<(), AgentError> {
        let fail = |reason: String| AgentError::Checkpoint {
            agent: self.name.clone(),
            path: dir.display().to_string(),
            reason,
        };
        // Weights, replay, sidecar and progress from the same moment, or the previous
        // checkpoint whole: a learner killed mid-save must restart from one of them.
        crate::run::durable::replace_dir(dir, |staging| -> Result<(), SaveError> {
            self.sac.save_checkpoint(staging).map_err(|e| SaveError(e.to_string()))?;
            let mut progress = self.progress.clone();
            progress.pending = self.pending.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
            progress.seen = self.seen.entries();
            progress.trial_counts = self.trial_counts.iter().map(|(k, v)| (k.clone(), *v)).collect();
            let text = serde_json::to_string(&progress).map_err(|e| SaveError(e.to_string()))?;
            std::fs::write(staging.join("learner.json"), text)?;
            Ok(())
        })
        .map_err(|e| fail(e.0))
    }

    /// Restores an agent saved by [`save`](Self::save); `None` when `dir` holds none.
    pub fn restore(
        name: &str,
        settings: AgentSettings,
        dir: &Path,
        device: Device,
    ) -> Result<Option<Self>, AgentError> {
        let fail =
            |reason: String| AgentError::Checkpoint { agent: name.into(), path: dir.display().to_string(), reason };
        crate::run::durable::recover(dir).map_err(|e| fail(format!("recovering an interrupted save: {e}")))?;
        let progress_path = dir.join("learner.json");
        if !progress_path.exists() {
            return Ok(None);
        }
        let sac = Sac::load_checkpoint(dir, OBS_DIM, ACT_DIM, device).map_err(|e| fail(e.to_string()))?;
        let text = std::fs::read_to_string(&progress_path).map_err(|e| fail(e.to_string()))?;
        let mut progress: Progress = serde_json::from_str(&text).map_err(|e| fail(e.to_string()))?;
        let pending = std::mem::take(&mut progress.pending).into_iter().collect();
        let seen = protocol::SeqTracker::from_entries(std::mem::take(&mut progress.seen));
        let trial_counts = std::mem::take(&mut progress.trial_counts).into_iter().collect();
        Ok(Some(Self {
            name: name.into(),
            settings,
            sac,
            progress,
            pending,
            seen,
            trial_counts,
            last_losses: None,
            duplicates: 0,
            started_unix_ms: now_unix_ms(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::protocol::GateChoice;

    fn study(timing: &str) -> Study {
        let text = format!(
            "[study]\nid = \"t\"\ntiming = \"{timing}\"\n[protocol]\ntraining_trials = 2\ndecisions_per_trial = 5\n\
             offline_gradient_steps = 7\n[learner]\nhidden = [8]\nbatch_size = 4\nlearning_starts_transitions = 3\n\
             gradient_steps_per_transition = 2\n[[subjects]]\nid = \"a\"\nprofile = \"stoic\"\nagent = \"pool\"\n\
             [[subjects]]\nid = \"b\"\nprofile = \"smiler\"\nagent = \"pool\"\n"
        );
        Study::parse(&text, "t.toml", None).expect("study")
    }

    fn body(decision: u64, subject: &str) -> TransitionBody {
        let x = decision as f32 * 0.1 + if subject == "a" { 0.0 } else { 0.05 };
        TransitionBody {
            agent: "pool".into(),
            decision_index: decision,
            obs: vec![x; 7],
            action: vec![(x * 3.0).sin()],
            reward: -10.0 * x,
            next_obs: vec![x + 0.1; 7],
            terminated: false,
            truncated: decision % 5 == 4,
            partial_trial: false,
            ..Default::default()
        }
    }

    fn agent(study: &Study) -> AgentLearner {
        AgentLearner::new("pool", AgentSettings::from_study(study, "pool"), Device::Cpu).expect("agent")
    }

    fn offer(agent: &mut AgentLearner, decision: u64, subject: &str) -> bool {
        let (station, session) = (format!("st-{subject}"), format!("{subject}-1"));
        agent.resume(&station, subject, &session, 0).expect("registered");
        agent.check(&station, subject, &session, &body(decision, subject)).expect("valid");
        agent.offer(&station, subject, &session, decision, body(decision, subject)).expect("offer")
    }

    #[test]
    fn lockstep_order_does_not_depend_on_arrival_order() {
        let study = study("lockstep");
        let (mut first, mut second) = (agent(&study), agent(&study));
        for d in 0..10 {
            offer(&mut first, d, "a");
            offer(&mut first, d, "b");
        }
        // All of b's first, then a's: nothing moves until a round is complete.
        for d in 0..10 {
            assert!(!offer(&mut second, d, "b"), "a round without a is not ingested");
        }
        for d in 0..10 {
            offer(&mut second, d, "a");
        }
        assert_eq!(first.sac.policy_snapshot(), second.sac.policy_snapshot());
        let owed = first.owed_gradient_steps();
        first.pay_gradient_steps(owed).expect("paid");
        // 2 subjects x 2 trials x 5 decisions, the 3rd on trained twice (18 x 2), 2 x 7 offline.
        assert_eq!(first.settings.gradient_steps_per_run(), 50);
        assert_eq!(first.gradient_steps(), first.settings.gradient_steps_per_run());
        let header = first.header("t", 0);
        assert_eq!((header.ingested_through, header.offline_done_trials), (Some(9), 2));
        assert!(first.finished());
        assert!(!offer(&mut first, 3, "a"), "a repeated sequence number is a duplicate");
        assert_eq!(first.duplicates, 1);
    }

    #[test]
    fn a_restored_agent_goes_on_exactly_as_the_one_that_never_stopped() {
        let study = study("lockstep");
        let dir = tempfile::tempdir().expect("dir");
        let mut running = agent(&study);
        for d in 0..6 {
            offer(&mut running, d, "a");
            offer(&mut running, d, "b");
        }
        // Half a round pending at the checkpoint.
        offer(&mut running, 6, "a");
        running.save(dir.path()).expect("save");
        let mut restored =
            AgentLearner::restore("pool", AgentSettings::from_study(&study, "pool"), dir.path(), Device::Cpu)
                .expect("restore")
                .expect("a checkpoint");
        assert!(!offer(&mut restored, 6, "a") && restored.duplicates == 1, "what was taken stays taken");
        for agent in [&mut running, &mut restored] {
            offer(agent, 6, "b");
            for d in 7..10 {
                offer(agent, d, "a");
                offer(agent, d, "b");
            }
        }
        assert_eq!(running.sac.policy_snapshot(), restored.sac.policy_snapshot());
        assert_eq!(running.header("t", 0).policy_version, restored.header("t", 0).policy_version);
        assert!(
            AgentLearner::restore(
                "pool",
                AgentSettings::from_study(&study, "pool"),
                &dir.path().join("none"),
                Device::Cpu
            )
            .expect("no checkpoint is not an error")
            .is_none()
        );
    }

    #[test]
    fn transitions_from_outside_the_agent_are_refused_with_a_reason() {
        let study = study("async");
        let agent = agent(&study);
        let mut agent = agent;
        agent.resume("st-a", "a", "a-1", 0).expect("register a");
        agent.resume("st-other", "b", "b-1", 0).expect("register b");
        assert!(agent.resume("st-x", "a", "b-1", 0).is_err(), "a session is bound to its subject and station");
        let reason = |station: &str, subject: &str, b: TransitionBody| {
            let session = format!("{subject}-1");
            agent.check(station, subject, &session, &b).expect_err("refused").reason()
        };
        assert_eq!(reason("st-a", "zz", body(0, "b")), "not_a_contributor");
        assert!(agent.check("st-other", "b", "b-1", &body(0, "b")).is_ok(), "any station may fly a contributor");
        assert_eq!(reason("st-a", "b", body(0, "b")), "unregistered_session", "b's session is st-other's");
        let mut long = body(0, "a");
        long.obs.push(0.0);
        assert_eq!(reason("st-a", "a", long), "bad_transition");
        let mut nan = body(0, "a");
        nan.reward = f32::NAN;
        assert_eq!(reason("st-a", "a", nan), "bad_transition");
        assert_eq!(reason("st-a", "a", body(10, "a")), "bad_transition");
    }

    /// Subject `a`'s own agent, paid by `signal`, with session `a-1` registered from station `st-x`.
    fn registered_agent_paid_by(signal: &str) -> AgentLearner {
        let text = format!(
            "[study]\nid = \"t\"\n[protocol]\ntraining_trials = 2\ndecisions_per_trial = 5\n\
             offline_gradient_steps = 3\n[learner]\nhidden = [8]\nbatch_size = 4\nlearning_signal = \"{signal}\"\n\
             [[subjects]]\nid = \"a\"\nprofile = \"stoic\"\n"
        );
        let study = Study::parse(&text, "t.toml", None).expect("study");
        let mut agent = AgentLearner::new("a", AgentSettings::from_study(&study, "a"), Device::Cpu).expect("agent");
        agent.resume("st-x", "a", "a-1", 0).expect("registered");
        agent
    }

    /// An agent paid against the autopilot's window refuses a transition that lacks it, by name,
    /// and is paid the difference when it comes.
    #[test]
    fn autopilot_relative_needs_the_stations_autopilot_window() {
        let agent = registered_agent_paid_by("autopilot_relative");
        let mut b = body(0, "a");
        b.agent = "a".into();
        let refused = agent.check("st-x", "a", "a-1", &b).expect_err("no autopilot window");
        assert_eq!(refused.reason(), "bad_transition");
        assert!(refused.to_string().contains("autopilot_window"), "{refused}");
        b.autopilot_window = Some(crate::wire::protocol::AutopilotWindow {
            reward: f64::NAN,
            potential_end: 0.0,
            continuation_reward: None,
        });
        assert!(agent.check("st-x", "a", "a-1", &b).is_err(), "a non-finite window is refused");
        b.autopilot_window =
            Some(crate::wire::protocol::AutopilotWindow { reward: 3.0, potential_end: 5.0, continuation_reward: None });
        (b.potential_start, b.potential_end) = (1.0, 7.0);
        agent.check("st-x", "a", "a-1", &b).expect("valid with its window");
        let own = f64::from(b.reward) + 7.0 - 1.0;
        assert_eq!(agent.learning_reward(&b), own - (3.0 + 5.0 - 1.0));
    }

    /// An agent paid by the rollout signal needs both continuations, and pays the person's
    /// window with the autopilot flying on after it against the autopilot's.
    #[test]
    fn autopilot_rollout_needs_both_continuations() {
        let agent = registered_agent_paid_by("autopilot_rollout");
        let mut b = body(0, "a");
        b.agent = "a".into();
        b.autopilot_window = Some(crate::wire::protocol::AutopilotWindow {
            reward: 3.0,
            potential_end: 0.0,
            continuation_reward: Some(-8.0),
        });
        let refused = agent.check("st-x", "a", "a-1", &b).expect_err("no continuation of its own");
        assert!(refused.to_string().contains("continuation_reward"), "{refused}");
        b.continuation_reward = Some(f64::INFINITY);
        assert!(agent.check("st-x", "a", "a-1", &b).is_err(), "a non-finite continuation is refused");
        b.continuation_reward = Some(-40.0);
        agent.check("st-x", "a", "a-1", &b).expect("valid with both");
        assert_eq!(agent.learning_reward(&b), (f64::from(b.reward) - 40.0) - (3.0 - 8.0));
    }

    /// One training trial of 80 windows paid `advantage` against the autopilot, under `gate`,
    /// the last window carrying `trial_check`: the verdict that travels with the policy.
    fn gate_after_one_trial(
        gate: &str,
        advantage: &dyn Fn(u64, f32) -> f64,
        trial_check: Option<TrialCheck>,
    ) -> GateVerdict {
        let text = format!(
            "[study]\nid = \"t\"\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = 80\n\
             offline_gradient_steps = 3\n[learner]\nhidden = [8]\nbatch_size = 4\n\
             learning_starts_transitions = 3\ngradient_steps_per_transition = 1\n\
             learning_signal = \"autopilot_relative\"\ngate = \"{gate}\"\n\
             [[subjects]]\nid = \"a\"\nprofile = \"stoic\"\n"
        );
        let study = Study::parse(&text, "t.toml", None).expect("study");
        let mut agent = AgentLearner::new("a", AgentSettings::from_study(&study, "a"), Device::Cpu).expect("agent");
        agent.resume("st-x", "a", "a-1", 0).expect("registered");
        assert!(agent.header("t", 0).gate.is_none(), "no verdict before the learning start");
        for d in 0..80 {
            let mut b = gate_window(d, advantage);
            b.trial_check = trial_check.filter(|_| b.truncated);
            agent.check("st-x", "a", "a-1", &b).expect("valid");
            agent.offer("st-x", "a", "a-1", d, b).expect("offer");
        }
        agent.header("t", 0).gate.expect("a verdict with the policy")
    }

    /// Window `d` of [`gate_after_one_trial`]'s trial: a face of fear `(37 d mod 11) / 10`, given
    /// to the person three windows in four, paid `advantage` against the autopilot when it was.
    fn gate_window(d: u64, advantage: &dyn Fn(u64, f32) -> f64) -> TransitionBody {
        let fear = ((d * 37) % 11) as f32 / 10.0;
        let mut b = body(d, "a");
        b.agent = "a".into();
        b.obs = vec![fear, 1.0 - fear, 0.0, 0.0, 0.0, 0.0, 0.0];
        b.action = vec![if d % 4 == 3 { -1.0 } else { 1.0 }];
        b.reward = 0.0;
        b.truncated = d == 79;
        let autopilot = if b.action[0] > 0.0 { -advantage(d, fear) } else { 0.0 };
        b.autopilot_window = Some(crate::wire::protocol::AutopilotWindow {
            reward: autopilot,
            potential_end: 0.0,
            continuation_reward: None,
        });
        b
    }

    fn face_noise(d: u64) -> f64 {
        ((d * 7919) % 13) as f64 - 6.0
    }

    /// The gate reads the windows the agent gave the person: a face that tracks the advantage
    /// the station measured against the autopilot opens it, one that does not keeps the
    /// autopilot, and the verdict of the offline phase travels with the policy.
    #[test]
    fn the_gate_opens_only_for_a_face_that_predicts_the_persons_advantage() {
        let reads = gate_after_one_trial(
            "face_predicts_advantage",
            &|d, fear| 40.0 - 80.0 * f64::from(fear) + face_noise(d),
            None,
        );
        assert!(!reads.gated && reads.flies == GateChoice::Learner, "{reads:?}");
        assert_eq!(reads.windows, 60, "the windows the person flew");
        assert_eq!(reads.trial_gain_per_1000_steps, None, "no trial check asked");
        let blank = gate_after_one_trial("face_predicts_advantage", &|d, _| -20.0 + 3.0 * face_noise(d), None);
        assert!(blank.gated && blank.flies == GateChoice::Autopilot, "{blank:?}");
        assert!(blank.mean_advantage.is_some_and(|m| (m + 20.0).abs() < 5.0), "{blank:?}");
    }

    /// `face_and_trial`: a face that reads still leaves the autopilot flying when the trial it
    /// trained on lost to the autopilot's flight of the same trial, and a trial's last window
    /// without that check is refused by name.
    #[test]
    fn face_and_trial_shuts_the_gate_on_a_trial_that_lost_to_the_autopilot() {
        let reads = |d: u64, fear: f32| 40.0 - 80.0 * f64::from(fear) + face_noise(d);
        let check = |reward: f64| TrialCheck { reward_per_1000_steps: reward, autopilot_reward_per_1000_steps: 100.0 };
        let gained = gate_after_one_trial("face_and_trial", &reads, Some(check(130.0)));
        assert!(!gained.gated && gained.flies == GateChoice::Learner, "{gained:?}");
        assert_eq!(gained.trial_gain_per_1000_steps, Some(30.0));
        let lost = gate_after_one_trial("face_and_trial", &reads, Some(check(60.0)));
        assert!(lost.gated && lost.flies == GateChoice::Autopilot, "{lost:?}");
        assert_eq!(lost.trial_gain_per_1000_steps, Some(-40.0));
        assert_eq!(lost.correlation, gained.correlation, "the face test is the same");

        let text = "[study]\nid = \"t\"\n[learner]\nlearning_signal = \"autopilot_relative\"\n\
                    gate = \"face_and_trial\"\n[[subjects]]\nid = \"a\"\nprofile = \"stoic\"\n";
        let study = Study::parse(text, "t.toml", None).expect("study");
        let mut agent = AgentLearner::new("a", AgentSettings::from_study(&study, "a"), Device::Cpu).expect("agent");
        agent.resume("st-x", "a", "a-1", 0).expect("registered");
        let mut b = body(4, "a");
        (b.agent, b.truncated) = ("a".into(), true);
        b.autopilot_window =
            Some(crate::wire::protocol::AutopilotWindow { reward: 1.0, potential_end: 0.0, continuation_reward: None });
        let refused = agent.check("st-x", "a", "a-1", &b).expect_err("no trial check");
        assert!(refused.to_string().contains("trial_check"), "{refused}");
        b.trial_check = Some(TrialCheck { reward_per_1000_steps: f64::NAN, autopilot_reward_per_1000_steps: 0.0 });
        assert!(agent.check("st-x", "a", "a-1", &b).is_err(), "a non-finite check is refused");
        b.trial_check = Some(check(90.0));
        agent.check("st-x", "a", "a-1", &b).expect("valid with its check");
        b.truncated = false;
        b.trial_check = None;
        agent.check("st-x", "a", "a-1", &b).expect("only a trial's last window carries one");
    }

    /// `critics_read_lander_state`: a transition without the lander's two states (or with the
    /// wrong number of values) is refused by name; with them the replay keeps them after the
    /// face, the policy the stations get still reads the face alone, and the gate still tests
    /// the face (a face that predicts the advantage opens it).
    #[test]
    fn critics_that_read_the_lander_need_its_state_and_leave_the_policy_and_the_gate_to_the_face() {
        use crate::wire::protocol::LanderStates;
        let text = "[study]\nid = \"t\"\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = 80\n\
                    offline_gradient_steps = 3\n[learner]\nhidden = [8]\nbatch_size = 4\n\
                    learning_starts_transitions = 3\ngradient_steps_per_transition = 1\n\
                    learning_signal = \"autopilot_relative\"\ngate = \"face_predicts_advantage\"\n\
                    critics_read_lander_state = true\n[[subjects]]\nid = \"a\"\nprofile = \"stoic\"\n";
        let study = Study::parse(text, "t.toml", None).expect("study");
        let mut agent = AgentLearner::new("a", AgentSettings::from_study(&study, "a"), Device::Cpu).expect("agent");
        agent.resume("st-x", "a", "a-1", 0).expect("registered");
        let state =
            |d: u64, at: f32| (0..LANDER_OBS_DIM).map(|i| (d as f32 + at) * 0.01 + i as f32).collect::<Vec<_>>();
        let reads = |d: u64, fear: f32| 40.0 - 80.0 * f64::from(fear) + face_noise(d);
        for d in 0..80 {
            let mut b = gate_window(d, &reads);
            if d == 0 {
                let refused = agent.check("st-x", "a", "a-1", &b).expect_err("no lander state");
                assert!(refused.to_string().contains("lander_state"), "{refused}");
                b.lander_state = Some(LanderStates { start: state(d, 0.0), end: vec![0.0; 3] });
                let refused = agent.check("st-x", "a", "a-1", &b).expect_err("a short end state");
                assert!(refused.to_string().contains("lander_state of 8 and 3 values"), "{refused}");
                b.lander_state = Some(LanderStates { start: vec![f32::NAN; LANDER_OBS_DIM], end: state(d, 1.0) });
                assert!(agent.check("st-x", "a", "a-1", &b).is_err(), "a non-finite state is refused");
            }
            b.lander_state = Some(LanderStates { start: state(d, 0.0), end: state(d, 1.0) });
            agent.check("st-x", "a", "a-1", &b).expect("valid");
            agent.offer("st-x", "a", "a-1", d, b).expect("offer");
        }
        let rows: Vec<_> = agent.sac.replay().rows_oldest_first().map(|(o, _, _)| o.to_vec()).collect();
        assert_eq!(rows.len(), 80);
        assert_eq!(rows[5][..OBS_DIM], [0.9, 1.0 - 0.9_f32, 0.0, 0.0, 0.0, 0.0, 0.0], "the face first");
        assert_eq!(rows[5][OBS_DIM..], state(5, 0.0)[..], "then the lander at the decision instant");
        let policy = blendlab_agents::snapshot::Policy::from_snapshot(
            &agent.sac.policy_snapshot(),
            OBS_DIM,
            ACT_DIM,
            Device::Cpu,
        )
        .expect("the stations' policy reads the face alone");
        assert_eq!(policy.act(&[0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0]).expect("act").len(), ACT_DIM);
        let gate = agent.header("t", 0).gate.expect("a verdict with the policy");
        assert!(!gate.gated && gate.flies == GateChoice::Learner && gate.windows == 60, "{gate:?}");
    }

    #[test]
    fn a_re_run_trial_is_learnt_whole_and_the_interrupted_one_is_kept_but_tagged() {
        let text = "[study]\nid = \"t\"\n[protocol]\ntraining_trials = 2\ndecisions_per_trial = 5\n\
                    offline_gradient_steps = 3\n[learner]\nhidden = [8]\nbatch_size = 4\n\
                    learning_starts_transitions = 3\ngradient_steps_per_transition = 1\n\
                    [[subjects]]\nid = \"a\"\nprofile = \"stoic\"\n";
        let study = Study::parse(text, "t.toml", None).expect("study");
        let mut agent = AgentLearner::new("a", AgentSettings::from_study(&study, "a"), Device::Cpu).expect("agent");
        let send = |agent: &mut AgentLearner, session: &str, seq: u64, decision: u64| {
            let mut b = body(decision, "a");
            b.agent = "a".into();
            b.truncated = decision % 5 == 4;
            agent.check("st-x", "a", session, &b).expect("valid");
            agent.offer("st-x", "a", session, seq, b).expect("offer")
        };
        assert!(!agent.resume("st-x", "a", "a-1", 0).expect("first registration"), "nothing to rewind");
        for d in 0..7 {
            send(&mut agent, "a-1", d, d);
        }
        assert_eq!((agent.offline_done_trials(), agent.header("t", 0).ingested_through), (1, Some(6)));
        assert_eq!(
            agent.resume("st-x", "a", "a-2", 2).expect_err("ahead").to_string(),
            "agent `a` has the offline phases of 1 training trials; cannot resume at trial 2"
        );
        assert!(agent.resume("st-x", "a", "a-2", 1).expect("re-run of trial 1"));
        assert!(!agent.resume("st-x", "a", "a-2", 1).expect("again"), "idempotent");
        assert_eq!(agent.header("t", 0).ingested_through, Some(4), "rounds rewound to the trial's start");
        assert_eq!(
            agent.partial_trials(),
            &[PartialTrial { subject: "a".into(), session: "a-1".into(), trial: 1, transitions: 2 }]
        );
        // A straggler of the old session is learnt from and tagged, and moves no round.
        send(&mut agent, "a-1", 7, 7);
        assert_eq!(agent.partial_trials()[0].transitions, 3);
        assert_eq!(agent.header("t", 0).ingested_through, Some(4));
        for (seq, d) in (5..10).enumerate() {
            send(&mut agent, "a-2", seq as u64, d);
        }
        assert!(agent.finished());
        assert_eq!(agent.ingested_from("a", "a-2", 1), 5, "the re-run is one whole trial");
        assert_eq!(agent.header("t", 0).transitions_ingested, 5 + 3 + 5);
    }
}
