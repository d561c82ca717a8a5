//! One learner agent, without the network: a SAC blending agent fed by the transitions of its
//! contributing subjects, in lockstep order or as they come, with the study's offline phases.
//!
//! Lockstep: decision `d` of every contributor is held back until all contributors have sent
//! theirs, then ingested sorted by (station, subject); a training trial's last round is followed
//! by its offline phase before the policy is published. So the agent's numbers depend on the
//! seeds alone, whatever the timing of the stations.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use blendlab_agents::replay::Transition;
use blendlab_agents::sac::{Sac, SacConfig, SacError, SacLosses};
use serde::{Deserialize, Serialize};
use tch::Device;

use crate::protocol::{self, LearnerStatusBody, PolicyHeader, TransitionBody};
use crate::study::{Study, Timing};

/// Dimensions of the blending task: seven emotion probabilities in, one action out.
pub const OBS_DIM: usize = 7;
pub const ACT_DIM: usize = 1;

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
}

impl Refusal {
    pub fn reason(&self) -> &'static str {
        match self {
            Self::UnknownAgent(_) => "unknown_agent",
            Self::NotAContributor { .. } => "not_a_contributor",
            Self::BadTransition(_) => "bad_transition",
        }
    }
}

#[derive(Debug, Clone)]
pub struct AgentSettings {
    pub sac: SacConfig,
    pub timing: Timing,
    pub reward_scale: f64,
    pub decisions_per_trial: u64,
    pub training_trials: u32,
    pub offline_gradient_steps: u32,
    /// (station, subject) of every contributor.
    pub contributors: BTreeSet<(String, String)>,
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
                ..SacConfig::default()
            },
            timing: study.file.study.timing,
            reward_scale: l.reward_scale,
            decisions_per_trial: u64::from(p.decisions_per_trial),
            training_trials: p.training_trials,
            offline_gradient_steps: p.offline_gradient_steps,
            contributors: study.contributors(agent).iter().map(|s| (s.station.clone(), s.id.clone())).collect(),
        }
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
    /// Lockstep: transitions waiting for their round, keyed (decision, station, subject).
    pending: Vec<((u64, String, String), TransitionBody)>,
    /// Exactly-once: every (station, session) stream's accepted sequence numbers.
    seen: Vec<(String, String, Vec<u64>)>,
}

#[derive(Debug)]
pub struct AgentLearner {
    name: String,
    settings: AgentSettings,
    sac: Sac,
    progress: Progress,
    pending: BTreeMap<(u64, String, String), TransitionBody>,
    seen: protocol::SeqTracker,
    last_losses: Option<SacLosses>,
    pub duplicates: u64,
    started_unix_ms: u64,
}

fn now_unix_ms() -> u64 {
    (crate::station::link::unix_now_s() * 1e3) as u64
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
        match self.settings.timing {
            Timing::Lockstep => {
                if body.decision_index >= self.progress.next_round {
                    self.pending.insert((body.decision_index, station.into(), subject.into()), body);
                }
                self.drain_rounds()
            }
            Timing::Async => {
                let trial = (body.decision_index / self.settings.decisions_per_trial) as u32;
                let ended = body.truncated;
                self.ingest(&body)?;
                if ended {
                    let ends = self.progress.trial_ends.entry(trial).or_default();
                    ends.insert(subject.into());
                    if ends.len() == self.settings.contributors.len() {
                        self.offline_phase()?;
                    }
                }
                self.progress.version += 1;
                Ok(true)
            }
        }
    }

    /// Refusals that do not depend on the agent's state.
    pub fn check(&self, station: &str, subject: &str, body: &TransitionBody) -> Result<(), Refusal> {
        if !self.settings.contributors.contains(&(station.to_string(), subject.to_string())) {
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
        let total = self.settings.decisions_per_trial * u64::from(self.settings.training_trials);
        if body.decision_index >= total {
            return bad(format!("decision index {} beyond the study's {total}", body.decision_index));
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
                    self.ingest(&body)?;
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

    fn ingest(&mut self, body: &TransitionBody) -> Result<(), AgentError> {
        let transition = Transition {
            obs: &body.obs,
            action: &body.action,
            reward: (f64::from(body.reward) * self.settings.reward_scale) as f32,
            next_obs: &body.next_obs,
            terminated: body.terminated,
            truncated: body.truncated,
        };
        let losses =
            self.sac.observe(transition).map_err(|source| AgentError::Sac { agent: self.name.clone(), source })?;
        if let Some(last) = losses.last() {
            self.last_losses = Some(*last);
        }
        self.progress.ingested += 1;
        Ok(())
    }

    fn offline_phase(&mut self) -> Result<(), AgentError> {
        self.extra_updates(self.settings.offline_gradient_steps)?;
        self.progress.offline_done += 1;
        Ok(())
    }

    /// Gradient steps on the replay (an `offline_update` command); counts as a new version.
    pub fn extra_updates(&mut self, steps: u32) -> Result<(), AgentError> {
        if self.sac.replay().is_empty() {
            return Ok(());
        }
        let losses =
            self.sac.update(steps as usize).map_err(|source| AgentError::Sac { agent: self.name.clone(), source })?;
        if let Some(last) = losses.last() {
            self.last_losses = Some(*last);
        }
        Ok(())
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
            published_unix_s: crate::station::link::unix_now_s(),
            learner_started_unix_ms: self.started_unix_ms,
        }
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
        }
    }

    /// Writes the SAC checkpoint and the ingest progress into `dir` (atomically per file).
    pub fn save(&self, dir: &Path) -> Result<(), AgentError> {
        let fail = |reason: String| AgentError::Checkpoint {
            agent: self.name.clone(),
            path: dir.display().to_string(),
            reason,
        };
        self.sac.save_checkpoint(dir).map_err(|e| fail(e.to_string()))?;
        let mut progress = self.progress.clone();
        progress.pending = self.pending.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        progress.seen = self.seen.entries();
        let text = serde_json::to_string(&progress).map_err(|e| fail(e.to_string()))?;
        let tmp = dir.join("learner.json.tmp");
        std::fs::write(&tmp, text).map_err(|e| fail(e.to_string()))?;
        std::fs::rename(&tmp, dir.join("learner.json")).map_err(|e| fail(e.to_string()))
    }

    /// Restores an agent saved by [`save`](Self::save); `None` when `dir` holds none.
    pub fn restore(
        name: &str,
        settings: AgentSettings,
        dir: &Path,
        device: Device,
    ) -> Result<Option<Self>, AgentError> {
        let progress_path = dir.join("learner.json");
        if !progress_path.exists() {
            return Ok(None);
        }
        let fail =
            |reason: String| AgentError::Checkpoint { agent: name.into(), path: dir.display().to_string(), reason };
        let sac = Sac::load_checkpoint(dir, OBS_DIM, ACT_DIM, device).map_err(|e| fail(e.to_string()))?;
        let text = std::fs::read_to_string(&progress_path).map_err(|e| fail(e.to_string()))?;
        let mut progress: Progress = serde_json::from_str(&text).map_err(|e| fail(e.to_string()))?;
        let pending = std::mem::take(&mut progress.pending).into_iter().collect();
        let seen = protocol::SeqTracker::from_entries(std::mem::take(&mut progress.seen));
        Ok(Some(Self {
            name: name.into(),
            settings,
            sac,
            progress,
            pending,
            seen,
            last_losses: None,
            duplicates: 0,
            started_unix_ms: now_unix_ms(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        }
    }

    fn agent(study: &Study) -> AgentLearner {
        AgentLearner::new("pool", AgentSettings::from_study(study, "pool"), Device::Cpu).expect("agent")
    }

    fn offer(agent: &mut AgentLearner, decision: u64, subject: &str) -> bool {
        let station = format!("st-{subject}");
        agent.check(&station, subject, &body(decision, subject)).expect("valid");
        agent.offer(&station, subject, "s", decision, body(decision, subject)).expect("offer")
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
        let reason = |station: &str, subject: &str, b: TransitionBody| {
            agent.check(station, subject, &b).expect_err("refused").reason()
        };
        assert_eq!(reason("st-a", "b", body(0, "b")), "not_a_contributor");
        let mut long = body(0, "a");
        long.obs.push(0.0);
        assert_eq!(reason("st-a", "a", long), "bad_transition");
        let mut nan = body(0, "a");
        nan.reward = f32::NAN;
        assert_eq!(reason("st-a", "a", nan), "bad_transition");
        assert_eq!(reason("st-a", "a", body(10, "a")), "bad_transition");
    }
}
