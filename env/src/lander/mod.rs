//! Gymnasium's LunarLander-v3 on rapier2d (`docs/lunar-lander.md`): the same
//! constants, observation, shaping reward, fuel costs, terminals and spaces, with the time limit
//! of `gym.make` kept apart from termination, and the study's additions: a `hover` reward
//! channel, scheduled disturbances, and rendering without a window.

pub mod constants;
pub mod hover;
pub mod outcome;
pub mod physics;

use serde::{Deserialize, Serialize};

use crate::disturbance::{DisturbanceSchedule, DisturbanceState};
use blendlab_rng::Rng;
use constants::*;
pub use hover::HoverConfig;
pub use outcome::Outcome;
use physics::{Physics, Terrain};

#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum EnvError {
    #[error("discrete action {0} is outside {{0, 1, 2, 3}}")]
    ActionOutOfRange(i64),
    #[error("action [{0}, {1}] contains NaN")]
    NanAction(f32, f32),
    #[error("a {given} action was given to a {expected} lander")]
    WrongActionKind { given: &'static str, expected: &'static str },
    #[error("gravity {0} m/s² is outside (-12, 0)")]
    BadGravity(f64),
    #[error("wind power {0} and turbulence power {1} must be finite and non-negative")]
    BadWind(f64, f64),
    #[error("max_episode_steps must be at least 1")]
    BadTimeLimit,
    #[error("step() before the first reset()")]
    NotReset,
    #[error("step() after the episode ended; reset() first")]
    EpisodeOver,
}

/// Constructor options (reference §1.14); the defaults are Gymnasium's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LanderConfig {
    pub continuous: bool,
    pub gravity_m_s2: f64,
    /// Gymnasium's `enable_wind`: wind on every step of every episode.
    pub enable_wind: bool,
    pub wind_power: f64,
    pub turbulence_power: f64,
    /// The `TimeLimit` of `gym.make`; reported as `truncated`, never as `terminated`.
    pub max_episode_steps: u32,
    pub hover: HoverConfig,
}

impl Default for LanderConfig {
    fn default() -> Self {
        Self {
            continuous: false,
            gravity_m_s2: -10.0,
            enable_wind: false,
            wind_power: 15.0,
            turbulence_power: 1.5,
            max_episode_steps: MAX_EPISODE_STEPS,
            hover: HoverConfig::default(),
        }
    }
}

impl LanderConfig {
    pub fn validate(&self) -> Result<(), EnvError> {
        if !(self.gravity_m_s2 > -12.0 && self.gravity_m_s2 < 0.0) {
            return Err(EnvError::BadGravity(self.gravity_m_s2));
        }
        let ok = |p: f64| p.is_finite() && p >= 0.0;
        if !ok(self.wind_power) || !ok(self.turbulence_power) {
            return Err(EnvError::BadWind(self.wind_power, self.turbulence_power));
        }
        if self.max_episode_steps == 0 {
            return Err(EnvError::BadTimeLimit);
        }
        Ok(())
    }
}

/// An action in either space: `Discrete` for {0 no-op, 1 left engine, 2 main, 3 right engine},
/// `Continuous` for `[main, lateral]` in [-1, 1] (clipped).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Action {
    Discrete(i64),
    Continuous([f32; 2]),
}

impl Action {
    pub const NOOP_DISCRETE: Action = Action::Discrete(0);
    pub const NOOP_CONTINUOUS: Action = Action::Continuous([0.0, 0.0]);
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepInfo {
    /// Steps taken in this episode (the reset's internal step is not counted).
    pub episode_step: u32,
    pub outcome: Option<Outcome>,
    /// The hover channel (see [`hover`]); always computed.
    pub hover_reward: f64,
    /// Main engine throttle this step: 0, or in [0.5, 1].
    pub main_power: f64,
    /// Side engine throttle: 0, or in [0.5, 1]; `side_direction` -1 (left engine) or +1.
    pub side_power: f64,
    pub side_direction: i8,
    pub leg_contact: [bool; 2],
    /// Whether wind and turbulence acted on this step.
    pub wind_applied: bool,
    /// The disturbance schedule's state on this step, as it was applied.
    pub disturbance: DisturbanceState,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Step {
    pub obs: [f32; 8],
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: StepInfo,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ResetInfo {
    pub wind_idx: Option<i64>,
    pub torque_idx: Option<i64>,
    pub disturbance: DisturbanceState,
}

/// What the renderer (and a viewer) needs to draw the last state, in world metres: the terrain,
/// the hull's and the legs' polygons (hull, legs[0], legs[1]) and the engines' throttles.
#[derive(Debug, Clone)]
pub struct Scene {
    pub terrain: Terrain,
    pub polygons: [Vec<(f64, f64)>; 3],
    pub hull_origin: (f64, f64),
    pub angle_rad: f64,
    pub main_power: f64,
    pub side_power: f64,
    pub side_direction: i8,
}

#[derive(Debug, Clone)]
pub struct LunarLander {
    config: LanderConfig,
    rng: Rng,
    physics: Option<Physics>,
    terrain: Option<Terrain>,
    prev_shaping: Option<f64>,
    episode_step: u32,
    done: bool,
    wind_idx: i64,
    torque_idx: i64,
    schedule: Option<DisturbanceSchedule>,
    disturbance: DisturbanceState,
    last_engines: (f64, f64, i8),
}

impl LunarLander {
    pub fn new(config: LanderConfig) -> Result<Self, EnvError> {
        config.validate()?;
        Ok(Self {
            config,
            rng: Rng::new(0),
            physics: None,
            terrain: None,
            prev_shaping: None,
            episode_step: 0,
            done: false,
            wind_idx: 0,
            torque_idx: 0,
            schedule: None,
            disturbance: DisturbanceState::none(),
            last_engines: (0.0, 0.0, 0),
        })
    }

    /// A lander whose disturbances follow `schedule`; its clock runs across resets.
    pub fn with_disturbances(config: LanderConfig, schedule: DisturbanceSchedule) -> Result<Self, EnvError> {
        let mut env = Self::new(config)?;
        env.disturbance = schedule.idle_state();
        env.schedule = Some(schedule);
        Ok(env)
    }

    pub fn config(&self) -> &LanderConfig {
        &self.config
    }

    pub fn noop(&self) -> Action {
        if self.config.continuous { Action::NOOP_CONTINUOUS } else { Action::NOOP_DISCRETE }
    }

    /// `reset(seed)`: `Some` re-seeds the generator, `None` continues its stream (Gymnasium's
    /// `reset()` without a seed). Performs one no-op physics step, as v3 does.
    pub fn reset(&mut self, seed: Option<u64>) -> ([f32; 8], ResetInfo) {
        if let Some(seed) = seed {
            self.rng = Rng::new(seed);
        }
        let mut heights = [0.0; CHUNKS + 1];
        for h in &mut heights {
            *h = self.rng.uniform(0.0, H_M / 2.0);
        }
        let terrain = Terrain::from_heights(heights);
        let mut physics = Physics::new(self.config.gravity_m_s2, &terrain);
        let fx = self.rng.uniform(-INITIAL_RANDOM_N, INITIAL_RANDOM_N);
        let fy = self.rng.uniform(-INITIAL_RANDOM_N, INITIAL_RANDOM_N);
        physics.apply_force_to_center(fx, fy);
        let mut info = ResetInfo { wind_idx: None, torque_idx: None, disturbance: self.disturbance };
        if self.config.enable_wind {
            self.wind_idx = self.rng.integers(-9999, 9999);
            self.torque_idx = self.rng.integers(-9999, 9999);
            info.wind_idx = Some(self.wind_idx);
            info.torque_idx = Some(self.torque_idx);
        }
        self.physics = Some(physics);
        self.terrain = Some(terrain);
        self.prev_shaping = None;
        self.done = false;
        let noop = self.noop();
        let step = self.advance(decode(noop, self.config.continuous).unwrap_or_default());
        self.episode_step = 0;
        (step.obs, info)
    }

    pub fn step(&mut self, action: Action) -> Result<Step, EnvError> {
        // Validate before touching any state: a bad action must not half-apply.
        let throttle = decode(action, self.config.continuous)?;
        if self.physics.is_none() {
            return Err(EnvError::NotReset);
        }
        if self.done {
            return Err(EnvError::EpisodeOver);
        }
        if let Some(schedule) = &mut self.schedule {
            self.disturbance = schedule.advance();
            if let Some((wind_idx, torque_idx)) = self.disturbance.wind_onset {
                self.wind_idx = wind_idx;
                self.torque_idx = torque_idx;
            }
        }
        let mut step = self.advance(throttle);
        self.episode_step += 1;
        step.info.episode_step = self.episode_step;
        if !step.terminated && self.episode_step >= self.config.max_episode_steps {
            step.truncated = true;
            step.info.outcome = Some(Outcome::TimeLimit);
        }
        self.done = step.terminated || step.truncated;
        Ok(step)
    }

    fn wind_power(&self) -> Option<(f64, f64)> {
        if self.disturbance.is_wind_active() {
            return self.schedule.as_ref().map(|s| s.wind_powers());
        }
        self.config.enable_wind.then_some((self.config.wind_power, self.config.turbulence_power))
    }

    /// One env step after action decoding, in the order of reference §1.8.
    fn advance(&mut self, throttle: Throttle) -> Step {
        let wind_powers = self.wind_power();
        let physics = self.physics.as_mut().expect("advance is only called with a world");

        // 1. Wind, only while no leg touches the ground.
        let mut wind_applied = false;
        if let Some((wind_power, turbulence_power)) = wind_powers
            && !physics.leg_contact[0]
            && !physics.leg_contact[1]
        {
            let k = self.wind_idx as f64;
            let wind_mag = ((0.02 * k).sin() + (std::f64::consts::PI * 0.01 * k).sin()).tanh() * wind_power;
            self.wind_idx += 1;
            physics.apply_force_to_center(wind_mag, 0.0);
            let k = self.torque_idx as f64;
            let torque_mag = ((0.02 * k).sin() + (std::f64::consts::PI * 0.01 * k).sin()).tanh() * turbulence_power;
            self.torque_idx += 1;
            physics.apply_torque(torque_mag);
            wind_applied = true;
        }

        // 3. Shared quantities, from the angle before the step; dispersion is always drawn.
        let angle = physics.angle_rad;
        let tip = (angle.sin(), angle.cos());
        let side_dir = (-tip.1, tip.0);
        let dispersion = [self.rng.uniform(-1.0, 1.0) / SCALE, self.rng.uniform(-1.0, 1.0) / SCALE];
        let (px, py) = physics.hull_origin();

        // 4. Main engine.
        let m_power = throttle.main.unwrap_or(0.0);
        if m_power > 0.0 {
            let a = MAIN_ENGINE_Y_LOCATION_PX / SCALE + 2.0 * dispersion[0];
            let ox = tip.0 * a + side_dir.0 * dispersion[1];
            let oy = -tip.1 * a - side_dir.1 * dispersion[1];
            let impulse = (-ox * MAIN_ENGINE_POWER * m_power, -oy * MAIN_ENGINE_POWER * m_power);
            physics.apply_impulse_at(impulse, (px + ox, py + oy));
        }

        // 5. Side engines, with the original's 17 vs 14 offset.
        let (direction, s_power) = throttle.side.unwrap_or((0, 0.0));
        if s_power > 0.0 {
            let b = 3.0 * dispersion[1] + f64::from(direction) * SIDE_ENGINE_AWAY_PX / SCALE;
            let ox = tip.0 * dispersion[0] + side_dir.0 * b;
            let oy = -tip.1 * dispersion[0] - side_dir.1 * b;
            let point = (px + ox - tip.0 * 17.0 / SCALE, py + oy + tip.1 * SIDE_ENGINE_HEIGHT_PX / SCALE);
            let impulse = (-ox * SIDE_ENGINE_POWER * s_power, -oy * SIDE_ENGINE_POWER * s_power);
            physics.apply_impulse_at(impulse, point);
        }
        self.last_engines = (m_power, s_power, direction);

        // 6. Physics.
        physics.step();

        // 7. Observation, in float64 then float32.
        let (x, y) = physics.hull_origin();
        let (vx, vy) = physics.hull_velocity();
        let state = [
            (x - W_M / 2.0) / (W_M / 2.0),
            (y - (HELIPAD_Y_M + LEG_DOWN_PX / SCALE)) / (H_M / 2.0),
            vx * (W_M / 2.0) / FPS,
            vy * (H_M / 2.0) / FPS,
            physics.angle_rad,
            20.0 * physics.hull_angular_velocity() / FPS,
            if physics.leg_contact[0] { 1.0 } else { 0.0 },
            if physics.leg_contact[1] { 1.0 } else { 0.0 },
        ];

        // 8. Reward.
        let shaping = -100.0 * (state[0] * state[0] + state[1] * state[1]).sqrt()
            - 100.0 * (state[2] * state[2] + state[3] * state[3]).sqrt()
            - 100.0 * state[4].abs()
            + 10.0 * state[6]
            + 10.0 * state[7];
        let mut reward = self.prev_shaping.map_or(0.0, |prev| shaping - prev);
        self.prev_shaping = Some(shaping);
        reward -= 0.30 * m_power;
        reward -= 0.03 * s_power;

        // 9. Termination; each rule replaces the reward.
        let mut terminated = false;
        let mut outcome = None;
        if physics.hull_touched || state[0].abs() >= 1.0 {
            terminated = true;
            reward = -100.0;
            outcome = Some(if physics.hull_touched { Outcome::Crash } else { Outcome::OutOfBounds });
        }
        if physics.at_rest() {
            terminated = true;
            reward = 100.0;
            outcome = Some(Outcome::Landed);
        }

        let hover_reward = self.config.hover.reward(&state, m_power, s_power, outcome);
        Step {
            obs: state.map(|s| s as f32),
            reward,
            terminated,
            truncated: false,
            info: StepInfo {
                episode_step: self.episode_step,
                outcome,
                hover_reward,
                main_power: m_power,
                side_power: s_power,
                side_direction: direction,
                leg_contact: physics.leg_contact,
                wind_applied,
                disturbance: self.disturbance,
            },
        }
    }

    /// The disturbance state of the last step (what a renderer must apply).
    pub fn disturbance(&self) -> DisturbanceState {
        self.disturbance
    }

    pub fn schedule(&self) -> Option<&DisturbanceSchedule> {
        self.schedule.as_ref()
    }

    /// Drops the disturbance schedule: from the next step on, the lander flies in clear weather.
    /// What a copy of a study's game needs to be flown on by a pilot who can see it (the value
    /// of a lander's state to such a pilot is fitted that way).
    pub fn clear_disturbances(&mut self) {
        self.schedule = None;
        self.disturbance = DisturbanceState::none();
    }

    /// Leg joint angles (Box2D convention), for tests and diagnostics.
    pub fn joint_angles(&self) -> Option<[f64; 2]> {
        self.physics.as_ref().map(Physics::joint_angles)
    }

    /// Drift of each leg joint's anchor from the hull origin (diagnostics of joint stiffness).
    pub fn joint_anchor_errors_m(&self) -> Option<[f64; 2]> {
        self.physics.as_ref().map(Physics::joint_anchor_errors_m)
    }

    pub fn scene(&self) -> Option<Scene> {
        let physics = self.physics.as_ref()?;
        Some(Scene {
            terrain: self.terrain.clone()?,
            polygons: physics.polygons(),
            hull_origin: physics.hull_origin(),
            angle_rad: physics.angle_rad,
            main_power: self.last_engines.0,
            side_power: self.last_engines.1,
            side_direction: self.last_engines.2,
        })
    }
}

/// Whether `action` is valid for a lander of this kind, without stepping one.
pub fn check_action(action: Action, continuous: bool) -> Result<(), EnvError> {
    decode(action, continuous).map(|_| ())
}

/// What an action asks of the engines: main throttle, and side direction (-1 left engine, +1
/// right) with throttle.
#[derive(Debug, Clone, Copy, Default)]
struct Throttle {
    main: Option<f64>,
    side: Option<(i8, f64)>,
}

/// Decodes an action into main throttle and (direction, side throttle), per reference §1.8.
fn decode(action: Action, continuous: bool) -> Result<Throttle, EnvError> {
    match (action, continuous) {
        (Action::Discrete(a), false) => match a {
            0 => Ok(Throttle::default()),
            2 => Ok(Throttle { main: Some(1.0), side: None }),
            1 | 3 => Ok(Throttle { main: None, side: Some(((a - 2) as i8, 1.0)) }),
            other => Err(EnvError::ActionOutOfRange(other)),
        },
        (Action::Continuous([m, l]), true) => {
            if m.is_nan() || l.is_nan() {
                return Err(EnvError::NanAction(m, l));
            }
            let m = f64::from(m).clamp(-1.0, 1.0);
            let l = f64::from(l).clamp(-1.0, 1.0);
            let main = (m > 0.0).then(|| (m.clamp(0.0, 1.0) + 1.0) * 0.5);
            let side = (l.abs() > 0.5).then(|| (l.signum() as i8, l.abs().clamp(0.5, 1.0)));
            Ok(Throttle { main, side })
        }
        (Action::Discrete(_), true) => Err(EnvError::WrongActionKind { given: "discrete", expected: "continuous" }),
        (Action::Continuous(_), false) => Err(EnvError::WrongActionKind { given: "continuous", expected: "discrete" }),
    }
}
