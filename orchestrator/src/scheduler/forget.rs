//! `blendlab study forget`: a subject withdraws. Every machine of the study that holds their
//! data is asked, on the forget key, to delete it (the learner its replay entries, station
//! workers their outboxes); the study directory loses the subject's recordings; `state.json`
//! records who answered and which agents learnt from the subject (they cannot un-learn, so a
//! study that must not use them retrains without them). Run it again when a machine was down:
//! every step is idempotent, and the answers add up in `state.json`.

use std::time::Duration;

use zenoh::Wait as _;
use zenoh::query::{ConsolidationMode, QueryTarget};

use super::OrchestratorError;
use blendlab_core::study_dir::StudyDir;
use blendlab_core::study_dir::state::{ForgottenSubject, SessionState, SessionStatus, StudyState};
use blendlab_core::wire::protocol::{self, ForgetReply, ForgetRequest, StudyKeys};
use blendlab_core::wire::time::unix_now_s;

/// What one `forget` did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ForgetOutcome {
    pub subject: String,
    pub sessions: Vec<String>,
    pub recording_files_removed: u64,
    /// Every machine that answered this time.
    pub machines: Vec<ForgetReply>,
    /// Refusals and errors machines answered with.
    pub errors: Vec<String>,
    /// A learner answered: the replay is clean.
    pub learner_answered: bool,
    pub agents_marked: Vec<String>,
    /// The study was complete: results.json, report.md and the plots were written again
    /// without the subject.
    pub report_rewritten: bool,
}

/// Withdraws `subject` from the study in `dir`, asking the machines reachable on `session`
/// (none: the directory only) for up to `wait`.
pub fn forget_subject(
    session: Option<&zenoh::Session>,
    dir: &StudyDir,
    subject: &str,
    wait: Duration,
) -> Result<ForgetOutcome, OrchestratorError> {
    let _lock = dir.lock()?;
    let fail = |m: String| OrchestratorError::Study(format!("{}: {m}", dir.root.display()));
    let Some(mut state) = StudyState::load(&dir.state())? else {
        return Err(fail("no state.json: not a study directory".into()));
    };
    // Every session of theirs: one per learner seed where the study has several.
    let entries: Vec<&mut SessionState> = state.sessions.iter_mut().filter(|s| s.subject == subject).collect();
    if entries.is_empty() {
        return Err(fail(format!("no subject `{subject}` in study `{}`", state.study)));
    }
    if let Some(running) = entries.iter().find_map(|e| e.running()) {
        return Err(fail(format!(
            "`{subject}`'s session {} is running on {}: let it end or stop its station first",
            running.session, running.station
        )));
    }
    let mut sessions: Vec<String> = Vec::new();
    for entry in entries {
        if entry.status == SessionStatus::Pending {
            // Never to be scheduled: nothing of a withdrawn subject is taken again.
            entry.status = SessionStatus::Failed;
        }
        // Their results go with their data: a report written from here on leaves them out.
        entry.stages.clear();
        entry.result = None;
        sessions.extend(entry.attempts.iter().map(|a| a.session.clone()));
    }
    let (mut machines, mut errors) = (Vec::new(), Vec::new());
    if let Some(session) = session {
        ask(session, &state.study, subject, wait, &mut machines, &mut errors)?;
    }
    let mut removed = 0;
    for id in &sessions {
        // Session ids were checked when the orchestrator made them; a hostile state file could
        // still hold another.
        if !protocol::valid_id(id) {
            continue;
        }
        let path = dir.recordings().join("sessions").join(id);
        removed += remove_tree(&path).map_err(|e| fail(format!("{}: {e}", path.display())))?;
    }
    let learner_answered = machines.iter().any(|m| m.machine == "learner" && m.error.is_none());
    let mut agents_marked: Vec<String> = machines.iter().flat_map(|m| m.agents_marked.clone()).collect();
    agents_marked.sort();
    agents_marked.dedup();
    let record = match state.forgotten.iter_mut().find(|f| f.subject == subject) {
        Some(f) => f,
        None => {
            state.forgotten.push(ForgottenSubject {
                subject: subject.into(),
                at_unix_s: unix_now_s(),
                sessions: sessions.clone(),
                recording_files_removed: 0,
                machines: Vec::new(),
                agents_marked: Vec::new(),
            });
            state.forgotten.last_mut().ok_or_else(|| fail("state".into()))?
        }
    };
    record.recording_files_removed += removed;
    record.machines.extend(machines.iter().cloned());
    record.agents_marked.extend(agents_marked.iter().cloned());
    record.agents_marked.sort();
    record.agents_marked.dedup();
    state.save(&dir.state())?;
    let report_rewritten = state.complete && dir.results().exists();
    if report_rewritten {
        let study = blendlab_core::study::Study::load(&dir.study_file()).map_err(|e| fail(e.to_string()))?;
        blendlab_core::findings::report::finish_study(&study, dir, &state).map_err(fail)?;
    }
    Ok(ForgetOutcome {
        report_rewritten,
        subject: subject.into(),
        sessions,
        recording_files_removed: removed,
        machines,
        errors,
        learner_answered,
        agents_marked,
    })
}

/// Every machine's answer on the forget key within `wait`.
fn ask(
    session: &zenoh::Session,
    study: &str,
    subject: &str,
    wait: Duration,
    machines: &mut Vec<ForgetReply>,
    errors: &mut Vec<String>,
) -> Result<(), OrchestratorError> {
    let keys = StudyKeys::new(study).map_err(|e| OrchestratorError::Study(e.to_string()))?;
    let request =
        ForgetRequest { protocol_version: protocol::PROTOCOL_VERSION, study: study.into(), subject: subject.into() };
    let replies = session
        .get(keys.forget())
        .payload(serde_json::to_vec(&request).unwrap_or_default())
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(wait)
        .wait()
        .map_err(|e| OrchestratorError::Zenoh(format!("asking on {}: {e}", keys.forget())))?;
    while let Ok(reply) = replies.recv() {
        match reply.result() {
            Ok(sample) => {
                let bytes = sample.payload().to_bytes();
                match serde_json::from_slice::<ForgetReply>(&bytes) {
                    Ok(answer) if answer.subject == subject && answer.study == study => {
                        if let Some(e) = &answer.error {
                            errors.push(format!("{}: {e}", answer.machine));
                        }
                        machines.push(answer);
                    }
                    Ok(answer) => errors.push(format!("{}: answered for another subject or study", answer.machine)),
                    Err(e) => errors.push(format!("an unreadable answer: {e}")),
                }
            }
            Err(e) => errors.push(e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_default()),
        }
    }
    machines.sort_by(|a, b| a.machine.cmp(&b.machine));
    Ok(())
}

/// Removes `path` and everything below it; how many files went (0 when it was not there).
fn remove_tree(path: &std::path::Path) -> std::io::Result<u64> {
    if !path.exists() {
        return Ok(0);
    }
    let mut files = 0;
    for entry in std::fs::read_dir(path)? {
        let entry = entry?;
        if entry.file_type()?.is_dir() {
            files += remove_tree(&entry.path())?;
        } else {
            files += 1;
        }
    }
    std::fs::remove_dir_all(path)?;
    Ok(files)
}
