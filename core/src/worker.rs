//! A station worker's side of the orchestrator's command protocol (`worker/<worker>/command`):
//! what each [`WorkerCommand`] does to the worker's [`WorkerState`]. Network-free, so that the
//! rules (one session at a time, kept until released, only the study's subjects and seeds) are
//! tested without a router; `orchestrator::station::worker` serves it.

use crate::protocol::{self, WorkerCommand, WorkerState, valid_id};

/// A session the orchestrator assigned: its id, its subject, the stage it starts at, and the
/// learner seed it flies where the study has several.
pub type Assignment = (String, String, u32, Option<u64>);

/// A worker with no session.
pub fn idle(study: &str, worker: &str) -> WorkerState {
    WorkerState {
        protocol_version: protocol::PROTOCOL_VERSION,
        study: study.into(),
        worker: worker.into(),
        state: "idle".into(),
        session: None,
        subject: None,
        stages: Vec::new(),
        result: None,
        error: None,
    }
}

/// What one command does to the worker's state; the session to fly when it assigns one.
pub fn answer_command(
    state: &mut WorkerState,
    command: WorkerCommand,
    study_id: &str,
    worker: &str,
    (subjects, seeds): (&[String], &[u64]),
) -> Result<Option<Assignment>, String> {
    match command {
        WorkerCommand::State => Ok(None),
        WorkerCommand::Assign { session, subject, first_stage, learner_seed } => {
            if state.session.as_deref() == Some(session.as_str()) {
                Ok(None)
            } else if state.state != "idle" {
                Err(format!(
                    "worker `{worker}` is {} with session {}",
                    state.state,
                    state.session.as_deref().unwrap_or("-")
                ))
            } else if !subjects.contains(&subject) || !valid_id(&session) {
                Err(format!("no subject `{subject}` in study `{study_id}`, or a bad session id"))
            } else if learner_seed.is_some_and(|seed| seeds.len() < 2 || !seeds.contains(&seed)) {
                Err(format!("learner seed {learner_seed:?} is not one of study `{study_id}`'s several seeds {seeds:?}"))
            } else {
                *state = WorkerState {
                    state: "running".into(),
                    session: Some(session.clone()),
                    subject: Some(subject.clone()),
                    ..idle(study_id, worker)
                };
                Ok(Some((session, subject, first_stage, learner_seed)))
            }
        }
        WorkerCommand::Release { session } => {
            if state.session.as_deref() == Some(session.as_str()) && state.state != "running" {
                *state = idle(study_id, worker);
            }
            Ok(None)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assign(session: &str, subject: &str) -> WorkerCommand {
        WorkerCommand::Assign { session: session.into(), subject: subject.into(), first_stage: 0, learner_seed: None }
    }

    #[test]
    fn a_worker_takes_one_session_at_a_time_and_keeps_it_until_released() {
        let subjects = vec!["s01".to_string()];
        let mut state = idle("fog", "w1");
        let answer = |state: &mut WorkerState, c| answer_command(state, c, "fog", "w1", (&subjects, &[1]));
        assert_eq!(answer(&mut state, assign("s01-1", "s01")), Ok(Some(("s01-1".into(), "s01".into(), 0, None))));
        assert_eq!(state.state, "running");
        // The same assignment again (the orchestrator retrying) is no new session.
        assert_eq!(answer(&mut state, assign("s01-1", "s01")), Ok(None));
        let busy = answer(&mut state, assign("s01-2", "s01")).expect_err("busy");
        assert!(busy.contains("running with session s01-1"), "{busy}");
        // A running session is not released; a finished one is.
        assert_eq!(answer(&mut state, WorkerCommand::Release { session: "s01-1".into() }), Ok(None));
        assert_eq!(state.state, "running");
        state.state = "done".into();
        assert_eq!(answer(&mut state, WorkerCommand::Release { session: "s01-1".into() }), Ok(None));
        assert_eq!(state.state, "idle");
        let unknown = answer(&mut state, assign("x-1", "nobody")).expect_err("unknown subject");
        assert!(unknown.contains("no subject `nobody`"), "{unknown}");
        let seeded = |seed| WorkerCommand::Assign {
            session: "s01-seed2-a1".into(),
            subject: "s01".into(),
            first_stage: 0,
            learner_seed: Some(seed),
        };
        let one_seed = answer(&mut state, seeded(2)).expect_err("a study of one seed");
        assert!(one_seed.contains("learner seed Some(2)"), "{one_seed}");
        let several = |state: &mut WorkerState, c| answer_command(state, c, "fog", "w1", (&subjects, &[1, 2]));
        assert!(several(&mut state, seeded(3)).is_err(), "3 is not one of the seeds");
        assert_eq!(several(&mut state, seeded(2)), Ok(Some(("s01-seed2-a1".into(), "s01".into(), 0, Some(2)))));
    }
}
