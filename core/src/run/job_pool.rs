//! `study sweep --connect`: a sweep's seed jobs (every variant x learner x learner seed) handed
//! to the orchestrator's station workers with the same command protocol as sessions
//! (`WorkerCommand::RunJob`, answered with the worker's state). The pool is the bookkeeping, no
//! network: which job runs where, which are left, what came back. A job whose worker disappears
//! (or restarts) goes back to the queue and runs again elsewhere; a job's results are taken
//! once, from the attempt that finished it, so a worker given up on that finishes after all is
//! released and not counted.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::wire::protocol::SeedJob;
use crate::wire::protocol::{WorkerCommand, WorkerState};
use crate::wire::record::SessionResult;

/// One seed job of one variant.
#[derive(Debug, Clone)]
pub struct PoolJob {
    /// Its id on the wire: `v<variant>-l<learner index>-s<seed>`.
    pub id: String,
    pub variant: usize,
    /// The variant's resolved study file.
    pub study_toml: String,
    pub run: SeedJob,
    /// Sessions its result must hold (the variant's subjects).
    pub subjects: usize,
}

/// What became of a job: every worker it was given to, and which one's results were taken.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    pub job: String,
    pub variant: usize,
    pub learner: Option<String>,
    pub seed: u64,
    pub attempts: Vec<String>,
    pub completed_by: Option<String>,
}

#[derive(Debug, Default)]
pub struct JobPool {
    jobs: Vec<PoolJob>,
    records: Vec<JobRecord>,
    results: Vec<Option<Vec<SessionResult>>>,
    /// Worker -> the job it runs.
    running: BTreeMap<String, usize>,
}

impl JobPool {
    pub fn new(jobs: Vec<PoolJob>) -> Self {
        let records = jobs
            .iter()
            .map(|j| JobRecord {
                job: j.id.clone(),
                variant: j.variant,
                learner: j.run.learner.clone(),
                seed: j.run.seed,
                attempts: Vec::new(),
                completed_by: None,
            })
            .collect();
        let results = vec![None; jobs.len()];
        Self { jobs, records, results, running: BTreeMap::new() }
    }

    pub fn remaining(&self) -> usize {
        self.results.iter().filter(|r| r.is_none()).count()
    }

    /// (worker, job id) of every job running now.
    pub fn running(&self) -> Vec<(String, String)> {
        self.running.iter().map(|(w, &j)| (w.clone(), self.jobs[j].id.clone())).collect()
    }

    pub fn is_running_on(&self, worker: &str) -> bool {
        self.running.contains_key(worker)
    }

    /// The command that gives `worker` the next job nobody runs and nobody finished.
    pub fn next_for(&mut self, worker: &str) -> Option<WorkerCommand> {
        if self.running.contains_key(worker) {
            return None;
        }
        let busy: Vec<usize> = self.running.values().copied().collect();
        let next = (0..self.jobs.len()).find(|j| self.results[*j].is_none() && !busy.contains(j))?;
        self.running.insert(worker.to_string(), next);
        self.records[next].attempts.push(worker.to_string());
        let job = &self.jobs[next];
        Some(WorkerCommand::RunJob { job: job.id.clone(), study_toml: job.study_toml.clone(), run: job.run.clone() })
    }

    /// `worker` is gone, refused its job, or runs something else now: its job goes back.
    pub fn lost(&mut self, worker: &str) -> Option<String> {
        self.running.remove(worker).map(|j| self.jobs[j].id.clone())
    }

    /// What `worker` says of itself. Returns the id of a job it finished (to release it), or
    /// the worker's error where its job failed (a job fails the same way wherever it runs).
    pub fn on_state(&mut self, worker: &str, state: WorkerState) -> Result<Option<String>, String> {
        let Some(&j) = self.running.get(worker) else { return Ok(None) };
        let id = self.jobs[j].id.clone();
        if state.session.as_deref() != Some(id.as_str()) {
            self.lost(worker);
            return Ok(None);
        }
        match state.state.as_str() {
            "done" => {
                let sessions = state.job_results.unwrap_or_default();
                if sessions.len() != self.jobs[j].subjects {
                    return Err(format!(
                        "job {id} from worker `{worker}`: {} sessions, {} subjects",
                        sessions.len(),
                        self.jobs[j].subjects
                    ));
                }
                self.running.remove(worker);
                if self.results[j].is_none() {
                    self.results[j] = Some(sessions);
                    self.records[j].completed_by = Some(worker.to_string());
                }
                Ok(Some(id))
            }
            "failed" => Err(format!("job {id} failed on worker `{worker}`: {}", state.error.unwrap_or_default())),
            _ => Ok(None),
        }
    }

    /// Every job's sessions, in the order the jobs were given, and their records; `None` while
    /// any is missing.
    pub fn finish(self) -> Option<(Vec<Vec<SessionResult>>, Vec<JobRecord>)> {
        let results = self.results.into_iter().collect::<Option<Vec<_>>>()?;
        Some((results, self.records))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(id: &str) -> PoolJob {
        PoolJob {
            id: id.into(),
            variant: 1,
            study_toml: String::new(),
            run: SeedJob { learner: None, seed: 1 },
            subjects: 1,
        }
    }

    fn state(session: &str, state: &str, results: usize) -> WorkerState {
        WorkerState {
            session: Some(session.into()),
            state: state.into(),
            job_results: Some(vec![SessionResult::default(); results]),
            ..crate::run::worker::idle("s", "w")
        }
    }

    #[test]
    fn a_lost_workers_job_runs_again_elsewhere_and_is_counted_once() {
        let mut pool = JobPool::new(vec![job("a"), job("b")]);
        assert!(matches!(pool.next_for("w1"), Some(WorkerCommand::RunJob { ref job, .. }) if job == "a"));
        assert!(pool.next_for("w1").is_none(), "one job at a time");
        assert!(matches!(pool.next_for("w2"), Some(WorkerCommand::RunJob { ref job, .. }) if job == "b"));
        assert_eq!(pool.lost("w1"), Some("a".into()));
        assert!(matches!(pool.next_for("w3"), Some(WorkerCommand::RunJob { ref job, .. }) if job == "a"));
        // w1 comes back having finished `a` after all: it runs nothing of the pool's now.
        assert_eq!(pool.on_state("w1", state("a", "done", 1)), Ok(None));
        assert_eq!(pool.on_state("w3", state("a", "running", 0)), Ok(None));
        assert_eq!(pool.on_state("w3", state("a", "done", 1)), Ok(Some("a".into())));
        assert_eq!(pool.remaining(), 1);
        let short = pool.on_state("w2", state("b", "done", 0)).expect_err("a result without its sessions");
        assert!(short.contains("0 sessions, 1 subjects"), "{short}");
        assert_eq!(pool.on_state("w2", state("b", "done", 1)), Ok(Some("b".into())));
        let (results, records) = pool.finish().expect("every job");
        assert_eq!(results.len(), 2);
        assert_eq!(records[0].attempts, ["w1", "w3"]);
        assert_eq!(records[0].completed_by.as_deref(), Some("w3"));
        let mut failing = JobPool::new(vec![job("c")]);
        let _ = failing.next_for("w1");
        let err = failing.on_state("w1", WorkerState { error: Some("boom".into()), ..state("c", "failed", 0) });
        assert!(err.expect_err("failed").contains("job c failed on worker `w1`: boom"));
    }
}
