//! The orchestrator's persisted state (`state.json` in the study directory): every session,
//! its attempts (which station, how each ended), and the stages it has finished. Written
//! atomically after every change, so a killed orchestrator restarts exactly where it was; a
//! session's stages are keyed by stage, so nothing can be counted twice.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::wire::record::{SessionResult, StageRecord};

pub const STATE_FORMAT_VERSION: u32 = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SessionStatus {
    Pending,
    Running,
    Done,
    /// Ended without its results: attempts exhausted, or the study's policy on station loss.
    Failed,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttemptOutcome {
    Running,
    Done,
    /// Its station disappeared (or restarted) in the middle of it.
    Interrupted,
    /// The station ran it and reported an error.
    Failed,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Attempt {
    /// The session id on the wire: `<subject>-a<attempt>`.
    pub session: String,
    pub station: String,
    pub first_stage: u32,
    pub started_unix_s: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ended_unix_s: Option<f64>,
    pub outcome: AttemptOutcome,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionState {
    pub subject: String,
    /// The learner's agent it trains (with several learner seeds, that seed's copy).
    pub agent: String,
    /// The learner seed it flies, where the study has several (one session per subject and
    /// seed); absent with one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learner_seed: Option<u64>,
    pub status: SessionStatus,
    pub attempts: Vec<Attempt>,
    /// Finished stages by index, from whichever attempt finished them first.
    pub stages: BTreeMap<u32, StageRecord>,
    /// The last attempt's own report (its counters and latencies).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<SessionResult>,
}

impl SessionState {
    /// A session of `subject` not yet run, for each learner seed where the study has several.
    pub fn planned(study: &crate::study::Study, subject: &crate::study::ResolvedSubject) -> Vec<Self> {
        let seeds: Vec<Option<u64>> = match study.learner_seeds() {
            seeds if seeds.len() > 1 => seeds.into_iter().map(Some).collect(),
            _ => vec![None],
        };
        seeds
            .into_iter()
            .map(|learner_seed| Self {
                subject: subject.id.clone(),
                agent: learner_seed
                    .map_or_else(|| subject.agent.clone(), |seed| study.seeded_agent(&subject.agent, seed)),
                learner_seed,
                status: SessionStatus::Pending,
                attempts: Vec::new(),
                stages: BTreeMap::new(),
                result: None,
            })
            .collect()
    }

    /// The session id of its next attempt.
    pub fn next_attempt_id(&self) -> String {
        crate::study::session_attempt_id(&self.subject, self.learner_seed, self.attempts.len() + 1)
    }

    /// Stages finished from the first on without a gap: where a re-run starts.
    pub fn contiguous_stages(&self) -> u32 {
        (0..).take_while(|i| self.stages.contains_key(i)).count() as u32
    }

    pub fn running(&self) -> Option<&Attempt> {
        self.attempts.last().filter(|a| a.outcome == AttemptOutcome::Running)
    }

    pub fn is_finished(&self) -> bool {
        matches!(self.status, SessionStatus::Done | SessionStatus::Failed)
    }

    /// The session's result over all its attempts: every stage once, from the attempt that
    /// finished it, with the last attempt's counters.
    pub fn merged_result(&self) -> Option<SessionResult> {
        let mut result = self.result.clone()?;
        result.first_stage = 0;
        result.stage_means.clear();
        result.stage_trial_rewards.clear();
        result.evaluation_policy_versions.clear();
        result.training_rewards.clear();
        for record in self.stages.values() {
            crate::wire::record::push_stage(&mut result, record);
        }
        Some(result)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudyState {
    pub format_version: u32,
    pub study: String,
    pub started_unix_s: f64,
    /// Orchestrator processes that have run this study (1 + restarts).
    pub orchestrator_starts: u32,
    /// The sessions in the order they are scheduled (see `assignment.json`).
    pub sessions: Vec<SessionState>,
    pub complete: bool,
    /// Subjects withdrawn with `blendlab study forget`, and what each machine deleted.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub forgotten: Vec<ForgottenSubject>,
}

/// A withdrawn subject: their recordings are gone from the study directory, and the machines
/// that answered deleted what they held; `agents_marked` learnt from them and cannot un-learn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ForgottenSubject {
    pub subject: String,
    pub at_unix_s: f64,
    pub sessions: Vec<String>,
    pub recording_files_removed: u64,
    pub machines: Vec<crate::wire::protocol::ForgetReply>,
    pub agents_marked: Vec<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum StateError {
    #[error("{path}: {reason}")]
    Io { path: String, reason: String },
}

impl StudyState {
    pub fn load(path: &Path) -> Result<Option<Self>, StateError> {
        if !path.exists() {
            return Ok(None);
        }
        let fail = |reason: String| StateError::Io { path: path.display().to_string(), reason };
        let text = std::fs::read_to_string(path).map_err(|e| fail(e.to_string()))?;
        let state: Self = serde_json::from_str(&text).map_err(|e| fail(format!("not a study state: {e}")))?;
        if state.format_version != STATE_FORMAT_VERSION {
            return Err(fail(format!(
                "state format {} (this build reads {STATE_FORMAT_VERSION})",
                state.format_version
            )));
        }
        Ok(Some(state))
    }

    /// Writes to a temporary file, syncs it, and renames it over `path`.
    pub fn save(&self, path: &Path) -> Result<(), StateError> {
        write_atomically(path, &serde_json::to_vec_pretty(self).unwrap_or_default())
    }

    /// The session of `subject` flying `learner_seed` (`None`: the study's one seed).
    pub fn session_mut(&mut self, subject: &str, learner_seed: Option<u64>) -> Option<&mut SessionState> {
        self.sessions.iter_mut().find(|s| s.subject == subject && s.learner_seed == learner_seed)
    }

    pub fn remaining(&self) -> usize {
        self.sessions.iter().filter(|s| !s.is_finished()).count()
    }
}

pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), StateError> {
    use std::io::Write as _;
    let fail = |e: std::io::Error| StateError::Io { path: path.display().to_string(), reason: e.to_string() };
    let tmp = path.with_extension("tmp");
    let mut file = std::fs::File::create(&tmp).map_err(fail)?;
    file.write_all(bytes).map_err(fail)?;
    file.sync_all().map_err(fail)?;
    std::fs::rename(&tmp, path).map_err(fail)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stage(stage: u32, reward: f64) -> StageRecord {
        StageRecord {
            stage,
            training_reward: Some(reward),
            evaluation_rewards: vec![reward, reward + 2.0],
            policy_version: 1,
            gate: None,
        }
    }

    #[test]
    fn a_session_counts_each_stage_once_whichever_attempt_finished_it() {
        let mut session = SessionState {
            subject: "s01".into(),
            agent: "s01".into(),
            learner_seed: None,
            status: SessionStatus::Running,
            attempts: Vec::new(),
            stages: BTreeMap::new(),
            result: None,
        };
        session.stages.insert(0, stage(0, 1.0));
        session.stages.insert(2, stage(2, 5.0));
        assert_eq!(session.contiguous_stages(), 1, "a gap ends the contiguous run");
        session.stages.entry(0).or_insert_with(|| stage(0, 100.0));
        session.stages.insert(1, stage(1, 3.0));
        assert_eq!(session.contiguous_stages(), 3);
        let dir = tempfile::tempdir().expect("dir");
        let state = StudyState {
            format_version: STATE_FORMAT_VERSION,
            study: "x".into(),
            started_unix_s: 1.0,
            orchestrator_starts: 1,
            sessions: vec![session],
            complete: false,
            forgotten: Vec::new(),
        };
        let path = dir.path().join("state.json");
        state.save(&path).expect("save");
        let back = StudyState::load(&path).expect("load").expect("present");
        assert_eq!(back, state);
        assert_eq!(back.sessions[0].stages[&0].training_reward, Some(1.0), "the first record stays");
        std::fs::write(&path, "{").expect("write");
        assert!(StudyState::load(&path).expect_err("broken").to_string().contains("not a study state"));
    }
}
