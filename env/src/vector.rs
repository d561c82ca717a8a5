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
        if self.threads == 1 || self.envs.len() < 2 {
            return self.envs.iter_mut().zip(actions).map(|(env, &a)| env.step(a)).collect();
        }
        let chunk = self.envs.len().div_ceil(self.threads);
        let mut results: Vec<Result<Vec<PlayStep>, EnvError>> = Vec::new();
        std::thread::scope(|scope| {
            let handles: Vec<_> = self
                .envs
                .chunks_mut(chunk)
                .zip(actions.chunks(chunk))
                .map(|(envs, acts)| {
                    scope.spawn(move || {
                        envs.iter_mut().zip(acts).map(|(env, &a)| env.step(a)).collect::<Result<Vec<_>, _>>()
                    })
                })
                .collect();
            results = handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)))
                .collect();
        });
        let mut out = Vec::with_capacity(self.envs.len());
        for r in results {
            out.extend(r?);
        }
        Ok(out)
    }
}
