//! `study sweep --connect`: the seed jobs of a sweep run on the station workers the router
//! knows, one at a time each, through the same command queryable as sessions. The bookkeeping
//! (what runs where, what is left, a lost worker's job run again) is the core's `JobPool`; this
//! is its loop over the network.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use blendlab_core::run::job_pool::JobPool;
use blendlab_core::wire::protocol::{StudyKeys, WorkerCommand};

use super::{OrchestratorError, alive_workers, ask};

/// Runs every job of `pool` on the workers of study `keys`, polling every `poll`; a worker unseen
/// for `lost_after` has its job run again elsewhere. `progress` hears each job's end.
pub fn run_pool(
    session: &zenoh::Session,
    keys: &StudyKeys,
    pool: &mut JobPool,
    (poll, lost_after): (Duration, Duration),
    progress: &dyn Fn(&str),
) -> Result<(), OrchestratorError> {
    let mut last_seen: HashMap<String, Instant> = HashMap::new();
    while pool.remaining() > 0 {
        let now = Instant::now();
        let alive = alive_workers(session, keys)?;
        for w in &alive {
            last_seen.insert(w.clone(), now);
        }
        for (worker, job) in pool.running() {
            if !alive.contains(&worker) {
                if now.duration_since(*last_seen.entry(worker.clone()).or_insert(now)) >= lost_after {
                    pool.lost(&worker);
                    progress(&format!("worker {worker} lost: job {job} goes to another"));
                }
                continue;
            }
            let Ok(state) = ask(session, keys, &worker, &WorkerCommand::State) else { continue };
            if let Some(done) = pool.on_state(&worker, state).map_err(OrchestratorError::Finish)? {
                let _ = ask(session, keys, &worker, &WorkerCommand::Release { session: done.clone() });
                progress(&format!("job {done} done on {worker}"));
            }
        }
        let free: Vec<&String> = alive.iter().filter(|w| !pool.is_running_on(w)).collect();
        for worker in free {
            let Ok(state) = ask(session, keys, worker, &WorkerCommand::State) else { continue };
            if let ("done" | "failed", Some(ended)) = (state.state.as_str(), state.session.clone()) {
                // Something it ran that the pool has taken, or given up on: free it.
                let _ = ask(session, keys, worker, &WorkerCommand::Release { session: ended });
                continue;
            }
            if state.state != "idle" {
                continue;
            }
            if let Some(command) = pool.next_for(worker)
                && ask(session, keys, worker, &command).is_err()
            {
                pool.lost(worker);
            }
        }
        std::thread::sleep(poll);
    }
    Ok(())
}
