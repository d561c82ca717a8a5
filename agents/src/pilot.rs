//! The synthetic pilot: a person at the keyboard, flying from what they can see. It acts on a
//! delayed, noisy view of the lander with Gymnasium's heuristic as its skill, slips now and then,
//! and in the fog, when it cannot see the lander, it keeps acting on a belief that drifts and
//! goes wrong the ways people do: over-correcting, holding the main engine, or giving up. When
//! the fog clears it needs a moment to find the lander again.
//!
//! Time is a person's: delays and durations are seconds of game time at the study's rate
//! (`steps_per_s`, Gymnasium's 50 by default), whatever the simulation's speed. One exception:
//! the blind belief drifts with the lander's own time (1/50 s of flight a step), since what
//! makes it wrong is how far the lander moves unseen, not how long the person waits. At 50
//! steps/s the two clocks agree; at the paper's 10 steps/s a 10 s fog is 2 s of flight.

use std::collections::VecDeque;

use blendlab_env::Action;
use blendlab_env::rng::Rng;
use serde::{Deserialize, Serialize};

/// What a pilot is like. Defaults: a practised player (calibration in the tests).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PilotProfile {
    /// Time from seeing to pressing.
    pub reaction_delay_s: f64,
    /// Standard deviation of what the eye misjudges, observation units.
    pub perception_noise_obs: f64,
    /// 1: never slips; lower: a wrong key now and then.
    pub skill: f64,
    /// Wrong keys per second of flying at skill 0.
    pub slips_per_s_at_zero_skill: f64,
    /// Scale of the pilot's corrections while it sees the lander (the heuristic's is 1).
    pub steering_gain: f64,
    /// How the lost pilot goes wrong, as relative weights.
    pub over_correct_weight: f64,
    pub hold_main_weight: f64,
    pub give_up_weight: f64,
    /// Keeps flying its belief but holds the height it was at when sight went, instead of
    /// descending to land blind (what a practised player does: wait the fog out).
    pub hold_altitude_weight: f64,
    /// How much an over-correcting pilot exaggerates its corrections.
    pub over_correct_gain: f64,
    /// Share of steps a pilot holding the main engine keeps it down.
    pub hold_main_duty: f64,
    /// Random walk of the believed state while blind, observation units per sqrt(second of
    /// flight: the simulation's 1/50 s a step, whatever the study's rate).
    pub belief_drift_obs_per_sqrt_s: f64,
    /// Time to find the lander again once it is visible.
    pub reacquire_s: f64,
    /// Whether the blind pilot's belief follows its own keys and gravity (dead reckoning, as a
    /// practised player knows what a press does) rather than coasting on its last velocity.
    pub blind_dead_reckoning: bool,
    /// A synthetic-pilot corruption from the shared-autonomy literature applied to every key
    /// this pilot presses (none: the base pilot as it is).
    pub corruption: Option<Corruption>,
}

/// Reddy, Dragan and Levine, "Shared Autonomy via Deep Reinforcement Learning" (RSS 2018), §5:
/// their Lunar Lander pilots corrupt a base pilot per step. Their six actions are
/// main engine {off, on} x steering {left, none, right}; our four keys map onto them as
/// `0` = (off, none), `1` = (off, left), `2` = (on, none), `3` = (off, right), and back with the
/// main engine first (our lander fires one engine a step, as Gymnasium's discrete one does), so
/// (on, any) = `2`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Corruption {
    /// Repeats its previous key with `repeat_probability` per step (theirs: 0.8).
    Laggy { repeat_probability: f64 },
    /// The main engine flipped with `main_flip_probability` and the steering replaced by a
    /// uniformly drawn one with `steer_replace_probability`, per step (theirs: 0.15 and 0.15).
    Noisy { main_flip_probability: f64, steer_replace_probability: f64 },
}

impl Corruption {
    pub const LAGGY: Self = Self::Laggy { repeat_probability: 0.8 };
    pub const NOISY: Self = Self::Noisy { main_flip_probability: 0.15, steer_replace_probability: 0.15 };

    fn probabilities(&self) -> Vec<(&'static str, f64)> {
        match *self {
            Self::Laggy { repeat_probability } => vec![("repeat_probability", repeat_probability)],
            Self::Noisy { main_flip_probability, steer_replace_probability } => vec![
                ("main_flip_probability", main_flip_probability),
                ("steer_replace_probability", steer_replace_probability),
            ],
        }
    }

    /// The key actually pressed when the base pilot asks for `key` after pressing `previous`.
    fn apply(&self, key: i64, previous: Option<i64>, rng: &mut Rng) -> i64 {
        match *self {
            Self::Laggy { repeat_probability } => match previous {
                Some(previous) if rng.bernoulli(repeat_probability) => previous,
                _ => key,
            },
            Self::Noisy { main_flip_probability, steer_replace_probability } => {
                let mut main = key == 2;
                let mut steer = match key {
                    1 => -1,
                    3 => 1,
                    _ => 0,
                };
                if rng.bernoulli(main_flip_probability) {
                    main = !main;
                }
                if rng.bernoulli(steer_replace_probability) {
                    steer = rng.integers(-1, 2);
                }
                match (main, steer) {
                    (true, _) => 2,
                    (false, -1) => 1,
                    (false, 1) => 3,
                    _ => 0,
                }
            }
        }
    }
}

impl Default for PilotProfile {
    fn default() -> Self {
        Self {
            reaction_delay_s: 0.25,
            perception_noise_obs: 0.01,
            skill: 0.9,
            slips_per_s_at_zero_skill: 5.0,
            steering_gain: 2.0,
            over_correct_weight: 1.0,
            hold_main_weight: 1.0,
            give_up_weight: 1.0,
            hold_altitude_weight: 3.0,
            over_correct_gain: 4.0,
            hold_main_duty: 0.85,
            belief_drift_obs_per_sqrt_s: 0.05,
            reacquire_s: 0.5,
            blind_dead_reckoning: true,
            corruption: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("pilot profile: {0}")]
pub struct PilotError(String);

impl PilotProfile {
    pub fn validate(&self) -> Result<(), PilotError> {
        let finite_non_negative = [
            ("reaction_delay_s", self.reaction_delay_s),
            ("perception_noise_obs", self.perception_noise_obs),
            ("slips_per_s_at_zero_skill", self.slips_per_s_at_zero_skill),
            ("steering_gain", self.steering_gain),
            ("over_correct_weight", self.over_correct_weight),
            ("hold_main_weight", self.hold_main_weight),
            ("give_up_weight", self.give_up_weight),
            ("hold_altitude_weight", self.hold_altitude_weight),
            ("over_correct_gain", self.over_correct_gain),
            ("belief_drift_obs_per_sqrt_s", self.belief_drift_obs_per_sqrt_s),
            ("reacquire_s", self.reacquire_s),
        ];
        for (name, v) in finite_non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(PilotError(format!("{name} = {v} must be finite and non-negative")));
            }
        }
        if !(0.0..=1.0).contains(&self.skill) || !(0.0..=1.0).contains(&self.hold_main_duty) {
            return Err(PilotError("skill and hold_main_duty must lie in [0, 1]".into()));
        }
        for (name, p) in self.corruption.iter().flat_map(Corruption::probabilities) {
            if !(0.0..=1.0).contains(&p) {
                return Err(PilotError(format!("corruption {name} = {p} must lie in [0, 1]")));
            }
        }
        if self.over_correct_weight + self.hold_main_weight + self.give_up_weight + self.hold_altitude_weight <= 0.0 {
            return Err(PilotError("at least one way of getting lost needs a positive weight".into()));
        }
        Ok(())
    }
}

/// How a lost pilot goes wrong (drawn at each loss of sight).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LostMode {
    OverCorrecting,
    HoldingMain,
    GivingUp,
    HoldingAltitude,
}

/// Where the pilot's attention is.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum PilotState {
    /// Sees the lander and flies it.
    Seeing,
    /// Cannot see it.
    Lost { mode: LostMode },
    /// Sees it again but has not found it yet (until `remaining_steps` run out).
    Reacquiring { mode: LostMode, remaining_steps: u32 },
}

#[derive(Debug, Clone)]
pub struct SyntheticPilot {
    profile: PilotProfile,
    steps_per_s: f64,
    delay_steps: usize,
    rng: Rng,
    seen: VecDeque<[f64; 8]>,
    pressed: VecDeque<i64>,
    belief: [f64; 8],
    state: PilotState,
    /// The corruption's own stream, so that a corrupted pilot's base keys are the uncorrupted
    /// pilot's until the corruption first changes one.
    corruption_rng: Rng,
    /// The believed height when sight was last lost (what `HoldingAltitude` keeps).
    held_altitude: f64,
}

/// Simulated flight per step (Gymnasium's FPS), the blind belief's clock.
const FLIGHT_S_PER_STEP: f64 = blendlab_env::lander::constants::DT_S;

/// What one step of each key does to the observation's velocities, measured on the env
/// (`probe_engines`): gravity and the main engine on vy (s3), a side engine on the angular rate
/// (s5) and vx (s2). The pilot's forward model of its own keys.
const GRAVITY_VY_OBS_PER_STEP: f64 = -0.0282;
const MAIN_VY_OBS_PER_STEP: f64 = 0.0491;
const LEFT_ENGINE_PER_STEP: (f64, f64) = (0.0369, -0.0096);
const RIGHT_ENGINE_PER_STEP: (f64, f64) = (-0.0426, 0.0102);

/// One step of the pilot's forward model: what pressing `key` does to the believed state.
fn predict(b: &mut [f64; 8], key: i64, touching: bool) {
    // On its legs the ground holds the lander up: no free fall to anticipate.
    if !touching {
        b[3] += GRAVITY_VY_OBS_PER_STEP;
    }
    match key {
        2 => {
            b[3] += MAIN_VY_OBS_PER_STEP * b[4].cos();
            b[2] -= MAIN_VY_OBS_PER_STEP * 1.5 * b[4].sin();
        }
        1 | 3 => {
            let (dw, dvx) = if key == 1 { LEFT_ENGINE_PER_STEP } else { RIGHT_ENGINE_PER_STEP };
            b[5] += dw;
            b[2] += dvx;
        }
        _ => {}
    }
    b[0] += b[2] / 100.0;
    b[1] += b[3] / 44.444;
    b[4] += b[5] / 20.0;
}

/// The heuristic's controller with its corrections multiplied by `gain`.
fn steer(s: &[f64; 8], gain: f64) -> i64 {
    steer_towards(s, gain, 0.55 * s[0].abs())
}

/// [`steer`] with the height it aims for given (the heuristic's descends as it centres).
fn steer_towards(s: &[f64; 8], gain: f64, hover_targ: f64) -> i64 {
    let angle_targ = (s[0] * 0.5 + s[2]).clamp(-0.4, 0.4);
    let mut angle_todo = ((angle_targ - s[4]) * 0.5 - s[5]) * gain;
    let mut hover_todo = ((hover_targ - s[1]) * 0.5 - s[3] * 0.5) * gain;
    if s[6] != 0.0 || s[7] != 0.0 {
        angle_todo = 0.0;
        hover_todo = -s[3] * 0.5 * gain;
    }
    if hover_todo > angle_todo.abs() && hover_todo > 0.05 {
        2
    } else if angle_todo < -0.05 {
        3
    } else if angle_todo > 0.05 {
        1
    } else {
        0
    }
}

impl SyntheticPilot {
    pub fn new(profile: PilotProfile, steps_per_s: f64, seed: u64) -> Result<Self, PilotError> {
        profile.validate()?;
        if !(steps_per_s.is_finite() && steps_per_s > 0.0) {
            return Err(PilotError(format!("steps_per_s = {steps_per_s} must be positive")));
        }
        let delay_steps = (profile.reaction_delay_s * steps_per_s).round() as usize;
        Ok(Self {
            profile,
            steps_per_s,
            delay_steps,
            rng: Rng::derived(seed, 0x9170),
            seen: VecDeque::new(),
            pressed: VecDeque::new(),
            belief: [0.0; 8],
            state: PilotState::Seeing,
            corruption_rng: Rng::derived(seed, 0xC022),
            held_altitude: 0.0,
        })
    }

    pub fn profile(&self) -> &PilotProfile {
        &self.profile
    }

    pub fn state(&self) -> PilotState {
        self.state
    }

    /// Whether the pilot has lost the lander (in the fog, or not yet found again).
    pub fn is_lost(&self) -> bool {
        !matches!(self.state, PilotState::Seeing)
    }

    /// A new lander: what the pilot saw of the old one no longer counts.
    pub fn new_episode(&mut self) {
        self.seen.clear();
        if let PilotState::Reacquiring { .. } = self.state {
            self.state = PilotState::Seeing;
        }
    }

    fn noise(&mut self, std: f64) -> f64 {
        if std == 0.0 {
            return 0.0;
        }
        std * self.rng.normal()
    }

    fn draw_lost_mode(&mut self) -> LostMode {
        let p = &self.profile;
        let weights = [p.over_correct_weight, p.hold_main_weight, p.give_up_weight, p.hold_altitude_weight];
        let mut pick = self.rng.uniform(0.0, weights.iter().sum());
        let modes = [LostMode::OverCorrecting, LostMode::HoldingMain, LostMode::GivingUp, LostMode::HoldingAltitude];
        for (mode, w) in modes.into_iter().zip(weights) {
            pick -= w;
            if pick < 0.0 {
                return mode;
            }
        }
        LostMode::GivingUp
    }

    /// The key pressed this step, given the true observation and whether the lander can be seen.
    pub fn act(&mut self, obs: &[f32; 8], visible: bool) -> Action {
        let dt = 1.0 / self.steps_per_s;
        self.state = match (self.state, visible) {
            (PilotState::Seeing, false) => {
                self.held_altitude = self.belief[1];
                PilotState::Lost { mode: self.draw_lost_mode() }
            }
            (PilotState::Lost { mode }, true) => PilotState::Reacquiring {
                mode,
                remaining_steps: (self.profile.reacquire_s * self.steps_per_s).round() as u32,
            },
            (PilotState::Reacquiring { remaining_steps: 0, .. }, true) => PilotState::Seeing,
            (PilotState::Reacquiring { mode, remaining_steps }, true) => {
                PilotState::Reacquiring { mode, remaining_steps: remaining_steps - 1 }
            }
            (PilotState::Reacquiring { mode, .. }, false) => PilotState::Lost { mode },
            (state, _) => state,
        };
        if visible {
            let noise = self.profile.perception_noise_obs;
            let mut view = [0.0; 8];
            for (i, v) in view.iter_mut().enumerate() {
                // Leg contact is felt, not misjudged.
                *v = f64::from(obs[i]) + if i < 6 { self.noise(noise) } else { 0.0 };
            }
            self.seen.push_back(view);
            while self.seen.len() > self.delay_steps + 1 {
                self.seen.pop_front();
            }
        }
        if let PilotState::Seeing = self.state
            && let Some(view) = self.seen.front()
        {
            // People anticipate: the stale view is carried forward over the delay, with gravity
            // and the main-engine presses they made since (they know their own keys).
            let mut b = *view;
            let touching = obs[6] != 0.0 || obs[7] != 0.0;
            let since_seen = self.seen.len() - 1;
            for &key in self.pressed.iter().skip(self.pressed.len().saturating_sub(since_seen)) {
                predict(&mut b, key, touching);
            }
            // Touchdown is felt at once, not seen late.
            b[6] = f64::from(obs[6]);
            b[7] = f64::from(obs[7]);
            self.belief = b;
        } else {
            // Blind: the belief coasts on its own velocity (one physics step moves x by vx/(W/2)^2
            // and y by vy/(H/2)^2 in observation units) and wanders in the person's time.
            let drift = self.profile.belief_drift_obs_per_sqrt_s * FLIGHT_S_PER_STEP.sqrt();
            if self.profile.blind_dead_reckoning {
                // Touchdown is felt, even blind.
                self.belief[6] = f64::from(obs[6]);
                self.belief[7] = f64::from(obs[7]);
                let last_key = self.pressed.back().copied().unwrap_or(0);
                predict(&mut self.belief, last_key, obs[6] != 0.0 || obs[7] != 0.0);
            } else {
                self.belief[0] += self.belief[2] / 100.0;
                self.belief[1] += self.belief[3] / 44.444;
            }
            for i in 0..6 {
                let n = self.noise(drift);
                self.belief[i] += n;
            }
        }
        let key = match self.state {
            PilotState::Seeing => {
                let slips_per_step = (1.0 - self.profile.skill) * self.profile.slips_per_s_at_zero_skill * dt;
                if self.rng.bernoulli(slips_per_step.min(1.0)) {
                    self.rng.integers(0, 4)
                } else {
                    steer(&self.belief, self.profile.steering_gain)
                }
            }
            PilotState::Lost { mode } | PilotState::Reacquiring { mode, .. } => match mode {
                LostMode::OverCorrecting => steer(&self.belief, self.profile.over_correct_gain),
                LostMode::HoldingMain => {
                    if self.rng.bernoulli(self.profile.hold_main_duty) {
                        2
                    } else {
                        0
                    }
                }
                LostMode::GivingUp => 0,
                LostMode::HoldingAltitude => {
                    steer_towards(&self.belief, self.profile.steering_gain, self.held_altitude)
                }
            },
        };
        let key = match self.profile.corruption {
            Some(corruption) => corruption.apply(key, self.pressed.back().copied(), &mut self.corruption_rng),
            None => key,
        };
        self.pressed.push_back(key);
        while self.pressed.len() > self.delay_steps + 1 {
            self.pressed.pop_front();
        }
        Action::Discrete(key)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use blendlab_env::{LanderConfig, LunarLander, Outcome};

    /// One episode from `reset(seed)` at `steps_per_s` with the lander hidden during `fog`
    /// (first step, steps).
    fn fly_at(profile: &PilotProfile, steps_per_s: f64, seed: u64, fog: Option<(u32, u32)>) -> Option<Outcome> {
        let mut env = LunarLander::new(LanderConfig::default()).expect("env");
        let mut pilot = SyntheticPilot::new(profile.clone(), steps_per_s, seed).expect("pilot");
        let (mut obs, _) = env.reset(Some(seed));
        for t in 0..1000 {
            let visible = fog.is_none_or(|(start, len)| t < start || t >= start + len);
            let step = env.step(pilot.act(&obs, visible)).expect("step");
            obs = step.obs;
            if step.terminated || step.truncated {
                return step.info.outcome;
            }
        }
        None
    }

    fn outcomes(profile: &PilotProfile, fogged: bool) -> (f64, f64) {
        outcomes_at(profile, fogged, 50.0)
    }

    fn outcomes_at(profile: &PilotProfile, fogged: bool, steps_per_s: f64) -> (f64, f64) {
        let n = 100;
        let (mut landed, mut lost) = (0, 0);
        for seed in 0..n {
            let mut draw = Rng::derived(seed, 0xF06);
            // The default schedule's fog (100-200 steps), starting mid-flight.
            let fog = fogged.then(|| (draw.integers(40, 101) as u32, draw.integers(100, 201) as u32));
            match fly_at(profile, steps_per_s, seed, fog) {
                Some(Outcome::Landed) => landed += 1,
                Some(Outcome::Crash | Outcome::OutOfBounds) => lost += 1,
                _ => {}
            }
        }
        (f64::from(landed) / n as f64, f64::from(lost) / n as f64)
    }

    #[test]
    fn calibrated_like_people_land_in_the_clear_and_lose_it_in_the_fog() {
        let profile = PilotProfile::default();
        let (landed, _) = outcomes(&profile, false);
        assert!(landed >= 0.85, "no fog: {landed} landed");
        let (_, lost) = outcomes(&profile, true);
        assert!(lost >= 0.60, "fog mid-flight: {lost} crashed or left");
        eprintln!("pilot: {landed:.2} landed without fog, {lost:.2} crashed or out with fog");
    }

    /// At the paper's 10 steps/s (its 10-20 s fog is 100-200 steps, 2-4 s of flight), the
    /// default pilot lands in the clear and, lost in a fog that starts as a fresh lander
    /// descends (the hardest moment), loses it often but not always (the paper's subject had
    /// "several crashes" in a stage with random hand-overs, not one per fog).
    #[test]
    fn at_the_papers_rate_the_pilot_lands_and_crashes_sometimes_in_fog() {
        let (landed, _) = outcomes_at(&PilotProfile::default(), false, 10.0);
        assert!(landed >= 0.9, "no fog at 10 steps/s: {landed} landed");
        let (_, lost) = outcomes_at(&PilotProfile::default(), true, 10.0);
        assert!(lost <= 0.75, "fog mid-flight at 10 steps/s: {lost} crashed or left");
        eprintln!("pilot at 10 steps/s: {landed:.2} landed without fog, {lost:.2} crashed or out with fog");
    }

    /// What the lost modes are for: a pilot that waits the fog out on a dead-reckoned belief
    /// loses far fewer landers than one that gives up.
    #[test]
    fn holding_altitude_on_dead_reckoning_loses_fewer_landers_than_giving_up() {
        let only = |over_correct, hold_main, give_up, hold_altitude| PilotProfile {
            over_correct_weight: over_correct,
            hold_main_weight: hold_main,
            give_up_weight: give_up,
            hold_altitude_weight: hold_altitude,
            blind_dead_reckoning: true,
            belief_drift_obs_per_sqrt_s: 0.0,
            ..Default::default()
        };
        let (_, lost_holding) = outcomes(&only(0.0, 0.0, 0.0, 1.0), true);
        let (_, lost_giving_up) = outcomes(&only(0.0, 0.0, 1.0, 0.0), true);
        assert!(lost_holding + 0.3 < lost_giving_up, "holding {lost_holding}, giving up {lost_giving_up}");
    }

    #[test]
    fn same_seed_same_keys_and_the_fog_changes_its_state() {
        let keys = |seed| {
            let mut pilot = SyntheticPilot::new(PilotProfile::default(), 50.0, seed).expect("pilot");
            let obs = [0.1, 1.2, 0.05, -0.2, 0.02, 0.0, 0.0, 0.0];
            (0..200).map(|t| pilot.act(&obs, !(50..120).contains(&t))).collect::<Vec<_>>()
        };
        assert_eq!(keys(4), keys(4));
        assert_ne!(keys(4), keys(5));
        let mut pilot = SyntheticPilot::new(PilotProfile::default(), 50.0, 1).expect("pilot");
        let obs = [0.0; 8];
        pilot.act(&obs, true);
        assert!(!pilot.is_lost());
        pilot.act(&obs, false);
        assert!(matches!(pilot.state(), PilotState::Lost { .. }));
        pilot.act(&obs, true);
        assert!(matches!(pilot.state(), PilotState::Reacquiring { remaining_steps: 25, .. }), "{:?}", pilot.state());
    }

    /// The pilot's forward model of its keys must be the env's: measured over 10 steps from rest.
    #[test]
    fn the_forward_model_matches_what_the_keys_do() {
        let measure = |key: i64| {
            let mut env = LunarLander::new(LanderConfig::default()).expect("env");
            let (mut obs, _) = env.reset(Some(3));
            let mut d = [0.0_f64; 8];
            for _ in 0..10 {
                let s = env.step(Action::Discrete(key)).expect("step");
                for i in 0..8 {
                    d[i] += f64::from(s.obs[i] - obs[i]) / 10.0;
                }
                obs = s.obs;
            }
            d
        };
        let close = |got: f64, want: f64| (got - want).abs() <= 0.15 * want.abs() + 2e-3;
        let idle = measure(0);
        assert!(close(idle[3], GRAVITY_VY_OBS_PER_STEP), "gravity {}", idle[3]);
        let main = measure(2);
        assert!(close(main[3] - idle[3], MAIN_VY_OBS_PER_STEP), "main {}", main[3] - idle[3]);
        for (key, (dw, dvx)) in [(1, LEFT_ENGINE_PER_STEP), (3, RIGHT_ENGINE_PER_STEP)] {
            let d = measure(key);
            assert!(close(d[5], dw) && close(d[2], dvx), "key {key}: dw {} dvx {}", d[5], d[2]);
        }
    }

    /// Reddy et al.'s corruptions at their rates, on a stream of base keys: the laggy pilot
    /// repeats its previous key at least 80% of the time, the noisy one changes
    /// 0.15 + 0.85 * 0.15 * 2/3 of the keys that do not fire the main engine and 0.15 of those
    /// that do.
    #[test]
    fn the_laggy_and_noisy_pilots_corrupt_at_their_rates() {
        let mut draw = Rng::new(3);
        let base: Vec<i64> = (0..40_000).map(|_| draw.integers(0, 4)).collect();
        let corrupt = |c: Corruption| {
            let mut rng = Rng::new(9);
            let mut out: Vec<i64> = Vec::with_capacity(base.len());
            for &k in &base {
                let key = c.apply(k, out.last().copied(), &mut rng);
                out.push(key);
            }
            out
        };
        let laggy = corrupt(Corruption::LAGGY);
        let repeats = laggy.windows(2).filter(|w| w[0] == w[1]).count() as f64 / (laggy.len() - 1) as f64;
        // 0.8 + 0.2 * P(a fresh key equals the previous one) = 0.8 + 0.2 / 4.
        assert!((repeats - 0.85).abs() < 0.01, "laggy repeats {repeats}");
        let noisy = corrupt(Corruption::NOISY);
        let changed = |main: bool| {
            let pairs: Vec<_> = base.iter().zip(&noisy).filter(|(k, _)| (**k == 2) == main).collect();
            pairs.iter().filter(|(a, b)| a != b).count() as f64 / pairs.len() as f64
        };
        assert!((changed(true) - 0.15).abs() < 0.01, "main keys changed {}", changed(true));
        assert!((changed(false) - (0.15 + 0.85 * 0.1)).abs() < 0.01, "other keys changed {}", changed(false));
        let bad =
            PilotProfile { corruption: Some(Corruption::Laggy { repeat_probability: 1.2 }), ..Default::default() };
        let err = bad.validate().expect_err("probability");
        assert!(err.to_string().contains("repeat_probability"), "{err}");
        let keys = |corruption| {
            let mut pilot =
                SyntheticPilot::new(PilotProfile { corruption, ..Default::default() }, 50.0, 4).expect("pilot");
            let obs = [0.1, 1.2, 0.05, -0.2, 0.02, 0.0, 0.0, 0.0];
            (0..300).map(|_| pilot.act(&obs, true)).collect::<Vec<_>>()
        };
        assert_eq!(keys(Some(Corruption::NOISY)), keys(Some(Corruption::NOISY)));
        assert_ne!(keys(Some(Corruption::NOISY)), keys(None));
    }

    #[test]
    fn a_bad_profile_is_refused_by_field() {
        let err = SyntheticPilot::new(PilotProfile { skill: 1.5, ..Default::default() }, 50.0, 0).expect_err("skill");
        assert!(err.to_string().contains("skill"), "{err}");
        let err = SyntheticPilot::new(PilotProfile { reaction_delay_s: -1.0, ..Default::default() }, 50.0, 0)
            .expect_err("delay");
        assert!(err.to_string().contains("reaction_delay_s"), "{err}");
    }
}
