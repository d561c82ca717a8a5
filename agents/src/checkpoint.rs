//! SAC checkpoints: everything a learner needs to continue exactly where it stopped.
//!
//! A checkpoint is a directory holding `sac.safetensors` (actor, critics, target critics,
//! log-alpha, and the moment estimates of the three optimisers), `replay.safetensors`, and
//! `sac.json`, a sidecar with the format version, the configuration (dimensions and
//! hyperparameters), the step counters and the generator's state.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor, nn};

use crate::optim::OptimError;
use crate::replay::{ReplayBuffer, ReplayError};
use crate::sac::{Sac, SacConfig, SacError};

// 2: the critics became one batched ensemble (`critic/q.lN.weight` of shape [N, in, out]).
pub const CHECKPOINT_FORMAT_VERSION: u32 = 2;
const WEIGHTS: &str = "sac.safetensors";
const REPLAY: &str = "replay.safetensors";
const SIDECAR: &str = "sac.json";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
    #[error("{path}: checkpoint of a {got_obs}->{got_act} agent, a {want_obs}->{want_act} one was expected")]
    Dimensions { path: PathBuf, got_obs: usize, got_act: usize, want_obs: usize, want_act: usize },
    #[error("{path}: format version {got}, this build reads {CHECKPOINT_FORMAT_VERSION}")]
    Version { path: PathBuf, got: u32 },
    #[error(transparent)]
    Sac(#[from] SacError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Sidecar {
    format_version: u32,
    kind: String,
    config: SacConfig,
    env_steps: u64,
    gradient_steps: u64,
    rng: blendlab_env::rng::Rng,
}

fn file_err(path: &Path, reason: impl ToString) -> CheckpointError {
    CheckpointError::File { path: path.to_path_buf(), reason: reason.to_string() }
}

fn prefixed(prefix: &str, named: Vec<(String, Tensor)>) -> Vec<(String, Tensor)> {
    named.into_iter().map(|(n, t)| (format!("{prefix}/{n}"), t)).collect()
}

fn store_tensors(prefix: &str, vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    prefixed(prefix, vs.variables().into_iter().map(|(n, t)| (n, t.detach().copy())).collect())
}

/// The entries of `saved` under `prefix/`, with the prefix removed.
fn under(prefix: &str, saved: &[(String, Tensor)]) -> Vec<(String, Tensor)> {
    let p = format!("{prefix}/");
    saved.iter().filter_map(|(n, t)| n.strip_prefix(&p).map(|rest| (rest.to_string(), t.shallow_clone()))).collect()
}

fn load_store(path: &Path, prefix: &str, vs: &nn::VarStore, saved: &[(String, Tensor)]) -> Result<(), CheckpointError> {
    let entries = under(prefix, saved);
    tch::no_grad(|| {
        for (name, var) in vs.variables() {
            let source = entries
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, t)| t)
                .ok_or_else(|| file_err(path, format!("`{prefix}/{name}` is missing")))?;
            if source.size() != var.size() {
                return Err(file_err(
                    path,
                    format!("`{prefix}/{name}` has shape {:?}, {:?} expected", source.size(), var.size()),
                ));
            }
            let mut var = var.shallow_clone();
            var.copy_(&source.to_device(var.device()));
        }
        Ok(())
    })
}

impl Sac {
    /// Writes the checkpoint into `dir` (created if needed).
    pub fn save_checkpoint(&self, dir: &Path) -> Result<(), CheckpointError> {
        std::fs::create_dir_all(dir).map_err(|e| file_err(dir, e))?;
        let parts = self.parts();
        let mut tensors = store_tensors("actor", parts.actor_vs);
        tensors.extend(store_tensors("critic", parts.critic_vs));
        tensors.extend(store_tensors("target", parts.target_vs));
        tensors.push(("log_alpha".into(), parts.log_alpha.detach().copy()));
        tensors.extend(prefixed("actor_opt", parts.actor_opt.state()));
        tensors.extend(prefixed("critic_opt", parts.critic_opt.state()));
        tensors.extend(prefixed("alpha_opt", parts.alpha_opt.state()));
        let weights = dir.join(WEIGHTS);
        let cpu: Vec<(String, Tensor)> = tensors.into_iter().map(|(n, t)| (n, t.to_device(Device::Cpu))).collect();
        Tensor::write_safetensors(&cpu, &weights).map_err(|e| file_err(&weights, e))?;
        self.replay().save(&dir.join(REPLAY))?;
        let sidecar = Sidecar {
            format_version: CHECKPOINT_FORMAT_VERSION,
            kind: "sac".into(),
            config: self.config().clone(),
            env_steps: self.env_steps(),
            gradient_steps: self.gradient_steps(),
            rng: parts.rng.clone(),
        };
        let path = dir.join(SIDECAR);
        let text = serde_json::to_string_pretty(&sidecar).map_err(|e| file_err(&path, e))?;
        std::fs::write(&path, text).map_err(|e| file_err(&path, e))
    }

    /// Reads a checkpoint written by [`save_checkpoint`](Self::save_checkpoint); it must be of
    /// an `obs_dim -> act_dim` agent.
    pub fn load_checkpoint(
        dir: &Path,
        obs_dim: usize,
        act_dim: usize,
        device: Device,
    ) -> Result<Self, CheckpointError> {
        let path = dir.join(SIDECAR);
        let text = std::fs::read_to_string(&path).map_err(|e| file_err(&path, e))?;
        let sidecar: Sidecar = serde_json::from_str(&text).map_err(|e| file_err(&path, e))?;
        if sidecar.format_version != CHECKPOINT_FORMAT_VERSION {
            return Err(CheckpointError::Version { path, got: sidecar.format_version });
        }
        if sidecar.kind != "sac" {
            return Err(file_err(&path, format!("a `{}` checkpoint, not a SAC one", sidecar.kind)));
        }
        let (got_obs, got_act) = (sidecar.config.obs_dim, sidecar.config.act_dim);
        if (got_obs, got_act) != (obs_dim, act_dim) {
            return Err(CheckpointError::Dimensions { path, got_obs, got_act, want_obs: obs_dim, want_act: act_dim });
        }
        let stored_obs_dim = obs_dim + sidecar.config.privileged_dim;
        let mut agent = Sac::new(sidecar.config, device)?;
        let weights = dir.join(WEIGHTS);
        let saved = Tensor::read_safetensors(&weights).map_err(|e| file_err(&weights, e))?;
        let opt_err = |e: OptimError| file_err(&weights, e);
        {
            let parts = agent.parts_mut();
            load_store(&weights, "actor", parts.actor_vs, &saved)?;
            load_store(&weights, "critic", parts.critic_vs, &saved)?;
            load_store(&weights, "target", parts.target_vs, &saved)?;
            let log_alpha = saved
                .iter()
                .find(|(n, _)| n == "log_alpha")
                .map(|(_, t)| t)
                .ok_or_else(|| file_err(&weights, "`log_alpha` is missing"))?;
            tch::no_grad(|| parts.log_alpha.copy_(&log_alpha.to_device(device)));
            parts.actor_opt.load_state(&under("actor_opt", &saved)).map_err(opt_err)?;
            parts.critic_opt.load_state(&under("critic_opt", &saved)).map_err(opt_err)?;
            parts.alpha_opt.load_state(&under("alpha_opt", &saved)).map_err(opt_err)?;
            *parts.rng = sidecar.rng;
            *parts.replay = ReplayBuffer::load(&dir.join(REPLAY), stored_obs_dim, act_dim)?;
            *parts.env_steps = sidecar.env_steps;
            *parts.gradient_steps = sidecar.gradient_steps;
        }
        Ok(agent)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::probes::IdentityTask;
    use crate::sac::{ActionSpace, SacLosses};

    fn config() -> SacConfig {
        SacConfig {
            obs_dim: 1,
            act_dim: 1,
            hidden: vec![32, 32],
            batch_size: 64,
            learning_starts_steps: 20,
            seed: 9,
            ..Default::default()
        }
    }

    fn run(agent: &mut Sac, task: &mut IdentityTask, steps: u32) -> Vec<SacLosses> {
        crate::probes::train_on_identity(agent, task, steps).expect("train").0
    }

    fn bits(losses: &[SacLosses]) -> Vec<[u64; 3]> {
        losses.iter().map(|l| [l.critic.to_bits(), l.actor.to_bits(), l.alpha.to_bits()]).collect()
    }

    #[test]
    fn a_resumed_learner_continues_exactly() {
        for action_space in [ActionSpace::Continuous, ActionSpace::Binary] {
            let dir = tempfile::tempdir().expect("tempdir");
            let mut agent = Sac::new(SacConfig { action_space, ..config() }, Device::Cpu).expect("agent");
            let mut task = IdentityTask::new(9);
            run(&mut agent, &mut task, 60);
            agent.save_checkpoint(dir.path()).expect("save");
            let mut task_copy = task.clone();
            let uninterrupted = run(&mut agent, &mut task, 30);

            let mut resumed = Sac::load_checkpoint(dir.path(), 1, 1, Device::Cpu).expect("load");
            assert_eq!(resumed.config().action_space, action_space);
            assert_eq!((resumed.env_steps(), resumed.gradient_steps()), (60, 41));
            let after_resume = run(&mut resumed, &mut task_copy, 30);
            assert_eq!(bits(&after_resume), bits(&uninterrupted), "{action_space:?}");
        }
    }

    #[test]
    fn a_checkpoint_keeps_the_privileged_part_of_its_replay() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut agent = Sac::new(SacConfig { privileged_dim: 2, ..config() }, Device::Cpu).expect("agent");
        for i in 0..30 {
            let obs = [i as f32 / 30.0, 1.0, -1.0];
            let t = crate::replay::Transition {
                obs: &obs,
                action: &[0.5],
                reward: 1.0,
                next_obs: &obs,
                terminated: false,
                truncated: false,
            };
            agent.observe(t).expect("observe");
        }
        agent.save_checkpoint(dir.path()).expect("save");
        let resumed = Sac::load_checkpoint(dir.path(), 1, 1, Device::Cpu).expect("load");
        assert_eq!(resumed.replay().len(), 30);
        let probe = [0.2_f32, 1.0, -1.0];
        assert_eq!(resumed.q_values(&probe, &[0.5]).expect("q"), agent.q_values(&probe, &[0.5]).expect("q"));
    }

    #[test]
    fn a_mismatched_or_corrupt_checkpoint_is_refused_clearly() {
        let dir = tempfile::tempdir().expect("tempdir");
        let agent = Sac::new(config(), Device::Cpu).expect("agent");
        agent.save_checkpoint(dir.path()).expect("save");
        let err = Sac::load_checkpoint(dir.path(), 7, 1, Device::Cpu).expect_err("dims");
        assert!(err.to_string().contains("1->1 agent, a 7->1 one was expected"), "{err}");

        let sidecar = dir.path().join("sac.json");
        let text = std::fs::read_to_string(&sidecar).expect("read");
        std::fs::write(
            &sidecar,
            text.replace(&format!("\"format_version\": {CHECKPOINT_FORMAT_VERSION}"), "\"format_version\": 99"),
        )
        .expect("write");
        let err = Sac::load_checkpoint(dir.path(), 1, 1, Device::Cpu).expect_err("version");
        assert!(err.to_string().contains("format version 99"), "{err}");

        std::fs::write(&sidecar, text.replace("\"hidden\": [\n      32,", "\"hidden\": [\n      33,")).expect("write");
        let err = Sac::load_checkpoint(dir.path(), 1, 1, Device::Cpu).expect_err("shapes");
        assert!(err.to_string().contains("sac.safetensors") && err.to_string().contains("shape"), "{err}");

        std::fs::write(&sidecar, text).expect("write");
        std::fs::write(dir.path().join("sac.safetensors"), b"garbage").expect("write");
        let err = Sac::load_checkpoint(dir.path(), 1, 1, Device::Cpu).expect_err("corrupt");
        assert!(err.to_string().contains("sac.safetensors"), "{err}");
    }
}
