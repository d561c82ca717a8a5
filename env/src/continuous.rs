//! Continuous play: a study trial is a budget of steps, not one episode. When a lander lands,
//! crashes, leaves the screen or runs out of time, a new one starts at once and play goes on;
//! the step that ended an episode still says so (`terminated`/`truncated`, `info.outcome`).

use serde::Serialize;

use crate::lander::{Action, EnvError, LunarLander, ResetInfo, Step};

/// One step of continuous play.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlayStep {
    /// The step as the lander reported it; its `obs` is the final observation of the episode
    /// when it ended.
    pub step: Step,
    /// The observation to act on next: the new lander's first one after an episode ended.
    pub next_obs: [f32; 8],
    /// Index of the episode this step belonged to (0-based, within this play).
    pub episode: u64,
}

#[derive(Debug, Clone)]
pub struct ContinuousPlay {
    lander: LunarLander,
    obs: [f32; 8],
    episode: u64,
    steps: u64,
}

impl ContinuousPlay {
    /// Starts play: resets the lander with `seed`; later landers continue its generator.
    pub fn new(mut lander: LunarLander, seed: u64) -> (Self, ResetInfo) {
        let (obs, info) = lander.reset(Some(seed));
        (Self { lander, obs, episode: 0, steps: 0 }, info)
    }

    pub fn obs(&self) -> [f32; 8] {
        self.obs
    }

    pub fn lander(&self) -> &LunarLander {
        &self.lander
    }

    /// The rest of play in clear weather ([`LunarLander::clear_disturbances`]).
    pub fn clear_disturbances(&mut self) {
        self.lander.clear_disturbances();
    }

    pub fn episode(&self) -> u64 {
        self.episode
    }

    /// Steps played so far, across episodes.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    pub fn step(&mut self, action: Action) -> Result<PlayStep, EnvError> {
        let step = self.lander.step(action)?;
        self.steps += 1;
        let episode = self.episode;
        let next_obs = if step.terminated || step.truncated {
            self.episode += 1;
            self.lander.reset(None).0
        } else {
            step.obs
        };
        self.obs = next_obs;
        Ok(PlayStep { step, next_obs, episode })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{DisturbanceConfig, DisturbanceSchedule, LanderConfig};
    use blendlab_rng::Rng;

    /// A copy taken mid-play (contacts, sleeping timers, the lander's and the fog's generators)
    /// continues exactly as the original does, across landings and resets.
    #[test]
    fn a_cloned_world_continues_as_the_original_does() {
        let schedule = DisturbanceSchedule::new(DisturbanceConfig { seed: 5, ..Default::default() }).expect("fog");
        let lander = LunarLander::with_disturbances(LanderConfig::default(), schedule).expect("lander");
        let (mut play, _) = ContinuousPlay::new(lander, 9);
        let mut keys = Rng::new(1);
        for _ in 0..300 {
            play.step(Action::Discrete(keys.integers(0, 4))).expect("step");
        }
        let mut copy = play.clone();
        let mut copy_keys = keys.clone();
        let trace = |play: &mut ContinuousPlay, keys: &mut Rng| {
            (0..2000)
                .map(|_| {
                    let s = play.step(Action::Discrete(keys.integers(0, 4))).expect("step");
                    (s.next_obs.map(f32::to_bits), s.step.reward.to_bits(), s.episode, s.step.info.disturbance.active)
                })
                .collect::<Vec<_>>()
        };
        let original = trace(&mut play, &mut keys);
        assert!(original.last().expect("steps").2 > 0, "no reset inside the traced stretch");
        assert_eq!(original, trace(&mut copy, &mut copy_keys));
    }
}
