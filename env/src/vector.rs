//! N independent landers stepped together (A2C training, evaluation), each deterministic by its
//! own seed whatever the number of threads. Episodes reset automatically, as in continuous play.

use crate::continuous::{ContinuousPlay, PlayStep};
use crate::lander::{Action, EnvError, LanderConfig, LunarLander, check_action};

#[derive(Debug)]
pub struct VecLander {
    envs: Vec<ContinuousPlay>,
    threads: usize,
}

impl VecLander {
    /// `seeds[i]` seeds env i; `threads` 1 steps them in a loop, more splits them across
    /// scoped threads.
    pub fn new(config: &LanderConfig, seeds: &[u64], threads: usize) -> Result<Self, EnvError> {
        let envs = seeds
            .iter()
            .map(|&seed| LunarLander::new(config.clone()).map(|lander| ContinuousPlay::new(lander, seed).0))
            .collect::<Result<_, _>>()?;
        Ok(Self { envs, threads: threads.max(1) })
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn observations(&self) -> Vec<[f32; 8]> {
        self.envs.iter().map(ContinuousPlay::obs).collect()
    }

    /// Steps env i with `actions[i]`; all actions are validated before any env moves.
    pub fn step(&mut self, actions: &[Action]) -> Result<Vec<PlayStep>, EnvError> {
        assert_eq!(actions.len(), self.envs.len(), "one action per env");
        let continuous = self.envs.first().is_some_and(|e| e.lander().config().continuous);
        for action in actions {
            check_action(*action, continuous)?;
        }
        crate::parallel::map_mut_grain(&mut self.envs, self.threads, crate::parallel::LANDER_STEP_GRAIN, |i, env| {
            env.step(actions[i])
        })
        .into_iter()
        .collect()
    }
}
