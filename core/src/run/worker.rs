//! A station worker's side of the orchestrator's command protocol (`worker/<worker>/command`):
//! what each [`WorkerCommand`] does to the worker's [`WorkerState`]. Network-free, so that the
//! rules (one session at a time, kept until released, only the study's subjects and seeds) are
//! tested without a router; `orchestrator::station::worker` serves it.

use crate::wire::protocol::{self, WorkerCommand, WorkerState, valid_id};

/// What the orchestrator handed a worker to run.
#[derive(Debug, Clone)]
pub enum Assignment {
    /// A session: its id, its subject, the stage it starts at, and the learner seed it flies
    /// where the study has several.
    Session { session: String, subject: String, first_stage: u32, learner_seed: Option<u64> },
    /// One learner seed's whole run of a sweep variant, over memory in the worker's process.
    Job { job: String, study: Box<crate::study::Study>, run: crate::wire::protocol::SeedJob },
}

impl PartialEq for Assignment {
    fn eq(&self, other: &Self) -> bool {
        match (self, other) {
            (
                Self::Session { session, subject, first_stage, learner_seed },
                Self::Session { session: s, subject: j, first_stage: f, learner_seed: l },
            ) => (session, subject, first_stage, learner_seed) == (s, j, f, l),
            (Self::Job { job, study, run }, Self::Job { job: j, study: s, run: r }) => {
                (job, run) == (j, r) && study.resolved_toml() == s.resolved_toml()
            }
            _ => false,
        }
    }
}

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
        job_results: None,
        transitions: Vec::new(),
        transitions_total: None,
    }
}

/// What one command does to the worker's state; the session to fly when it assigns one.
pub fn answer_command(
    state: &mut WorkerState,
    command: WorkerCommand,
    study_id: &str,
    worker: &str,
    (subjects, seeds): (&[String], &[u64]),
    base_dir: Option<&std::path::Path>,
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
                Ok(Some(Assignment::Session { session, subject, first_stage, learner_seed }))
            }
        }
        WorkerCommand::RunJob { job, study_toml, run } => {
            if state.session.as_deref() == Some(job.as_str()) {
                return Ok(None);
            }
            if state.state != "idle" {
                return Err(format!(
                    "worker `{worker}` is {} with {}",
                    state.state,
                    state.session.as_deref().unwrap_or("-")
                ));
            }
            if !valid_id(&job) {
                return Err(format!("job id `{job}` is not 1-64 of A-Z a-z 0-9 _ -"));
            }
            let study = crate::study::Study::parse(&study_toml, &format!("job {job}'s study file"), base_dir)
                .map_err(|e| e.to_string())?;
            if study.id() != study_id {
                return Err(format!("job {job} is of study `{}`, this worker serves `{study_id}`", study.id()));
            }
            *state = WorkerState { state: "running".into(), session: Some(job.clone()), ..idle(study_id, worker) };
            Ok(Some(Assignment::Job { job, study: Box::new(study), run }))
        }
        WorkerCommand::Release { session } => {
            if state.session.as_deref() == Some(session.as_str()) && state.state != "running" {
                *state = idle(study_id, worker);
            }
            Ok(None)
        }
        // The server fills the answer in from what the session published.
        WorkerCommand::Transitions { session, .. } => {
            if state.session.as_deref() == Some(session.as_str()) {
                Ok(None)
            } else {
                Err(format!("worker `{worker}` holds no session {session}"))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assign(session: &str, subject: &str) -> WorkerCommand {
        WorkerCommand::Assign { session: session.into(), subject: subject.into(), first_stage: 0, learner_seed: None }
    }

    /// Only the session a worker holds can be asked for its transitions (the server fills them in).
    #[test]
    fn transitions_are_asked_of_the_session_the_worker_holds() {
        let subjects = vec!["s01".to_string()];
        let mut state = idle("fog", "w1");
        let answer = |state: &mut WorkerState, c| answer_command(state, c, "fog", "w1", (&subjects, &[1]), None);
        let ask = |session: &str| WorkerCommand::Transitions { session: session.into(), from: 0 };
        let none = answer(&mut state, ask("s01-1")).expect_err("idle");
        assert!(none.contains("holds no session s01-1"), "{none}");
        answer(&mut state, assign("s01-1", "s01")).expect("assigned");
        assert_eq!(answer(&mut state, ask("s01-1")), Ok(None));
        assert_eq!(state.state, "running", "asking changes nothing");
        assert!(answer(&mut state, ask("s01-2")).is_err());
        let wire = serde_json::to_string(&ask("s01-1")).expect("json");
        assert_eq!(wire, r#"{"command":"transitions","session":"s01-1","from":0}"#);
    }

    #[test]
    fn a_worker_takes_one_session_at_a_time_and_keeps_it_until_released() {
        let subjects = vec!["s01".to_string()];
        let mut state = idle("fog", "w1");
        let answer = |state: &mut WorkerState, c| answer_command(state, c, "fog", "w1", (&subjects, &[1]), None);
        assert_eq!(
            answer(&mut state, assign("s01-1", "s01")),
            Ok(Some(Assignment::Session {
                session: "s01-1".into(),
                subject: "s01".into(),
                first_stage: 0,
                learner_seed: None
            }))
        );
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
        let several = |state: &mut WorkerState, c| answer_command(state, c, "fog", "w1", (&subjects, &[1, 2]), None);
        assert!(several(&mut state, seeded(3)).is_err(), "3 is not one of the seeds");
        let job = |toml: &str| WorkerCommand::RunJob {
            job: "v01-s1".into(),
            study_toml: toml.into(),
            run: crate::wire::protocol::SeedJob { learner: None, seed: 1 },
        };
        let other = "[study]\nid = \"other\"\n[[subjects]]\nid = \"s01\"\nprofile = \"stoic\"\n";
        let mut fresh = idle("fog", "w1");
        let refused = answer(&mut fresh, job(other)).expect_err("another study's job");
        assert!(refused.contains("of study `other`, this worker serves `fog`"), "{refused}");
        let refused = answer(&mut fresh, job("[study\n")).expect_err("not a study file");
        assert!(refused.contains("job v01-s1's study file"), "{refused}");
        let own = other.replace("other", "fog");
        assert!(matches!(answer(&mut fresh, job(&own)), Ok(Some(Assignment::Job { .. }))));
        assert_eq!((fresh.state.as_str(), fresh.session.as_deref()), ("running", Some("v01-s1")));
        assert_eq!(answer(&mut fresh, job(&own)), Ok(None), "the same job again is no new one");
        assert_eq!(
            several(&mut state, seeded(2)),
            Ok(Some(Assignment::Session {
                session: "s01-seed2-a1".into(),
                subject: "s01".into(),
                first_stage: 0,
                learner_seed: Some(2)
            }))
        );
    }
}
