//! One subject's trial of continuous play, window by window: the operator (the synthetic pilot,
//! or a person at the keyboard) flies unless the autopilot has the window, the fog follows the
//! default schedule (its seconds at the study's rate), and the synthetic face reacts to the
//! latent state the game implies. The sync core of a station, shared by the baselines, the
//! in-process blending probe and the human station.

use blendlab_agents::a2c::A2cPolicy;
use blendlab_agents::autopilot::discrete_actions;
use blendlab_agents::pilot::SyntheticPilot;
use blendlab_env::continuous::ContinuousPlay;
use blendlab_env::{
    Action, DisturbanceConfig, DisturbanceKind, DisturbanceSchedule, LanderConfig, LunarLander, Outcome, ScheduleConfig,
};
use blendlab_faces::synthetic_face::{LatentState, SyntheticFace};

use super::SubjectProfile;
use super::error::SubjectError;
use crate::cpu_split::{Laps, Part, STEP_SAMPLE_EVERY};

/// How long after a landing or a crash the face shows it.
const AFTERMATH_S: f64 = 2.0;

/// A near miss as the operator sees one, in the lander's observation units (Gymnasium's: height
/// over the pad in half-viewports, 6.7 m; speed in the same per 1/50 s): below about 2 m and
/// coming down faster than about 3 m/s (a hard landing, where a controlled one touches at about
/// 1 m/s), or tilted past 0.5 rad that low, legs off the ground.
const NEAR_MISS_HEIGHT: f32 = 0.3;
const NEAR_MISS_DESCENT: f32 = 0.4;
const NEAR_MISS_TILT_RAD: f32 = 0.5;

fn near_miss(obs: &[f32; 8]) -> bool {
    let (height, descent, tilt) = (obs[1], -obs[3], obs[4].abs());
    let airborne = obs[6] < 0.5 && obs[7] < 0.5;
    height < NEAR_MISS_HEIGHT && airborne && (descent > NEAR_MISS_DESCENT || tilt > NEAR_MISS_TILT_RAD)
}

/// Who flies when the autopilot does not: a person's keys, read once per step.
pub trait HumanInput: Send + std::fmt::Debug {
    /// The action the person's held keys ask for at game step `step`.
    fn action(&mut self, step: u64) -> Action;
}

#[derive(Debug)]
pub enum Operator {
    Synthetic(Box<SyntheticPilot>),
    Human(Box<dyn HumanInput>),
}

impl Operator {
    fn act(&mut self, obs: &[f32; 8], visible: bool, step: u64) -> Action {
        match self {
            Self::Synthetic(pilot) => pilot.act(obs, visible),
            Self::Human(input) => input.action(step),
        }
    }

    /// Only the synthetic pilot has a belief to lose; a person's state is read from the face.
    fn is_lost(&self) -> bool {
        matches!(self, Self::Synthetic(pilot) if pilot.is_lost())
    }

    fn new_episode(&mut self) {
        if let Self::Synthetic(pilot) = self {
            pilot.new_episode();
        }
    }

    /// A synthetic pilot copies (its generator and belief included); a person does not.
    fn try_clone(&self) -> Option<Self> {
        match self {
            Self::Synthetic(pilot) => Some(Self::Synthetic(pilot.clone())),
            Self::Human(_) => None,
        }
    }
}

/// The study's disturbance of `kind` on its default schedule (the paper's seconds at
/// `steps_per_s`), drawn from `seed`: what every station's trials use.
pub fn default_disturbance(kind: DisturbanceKind, steps_per_s: f64, seed: u64) -> DisturbanceConfig {
    DisturbanceConfig { kind, schedule: ScheduleConfig::default_at(steps_per_s), seed, ..DisturbanceConfig::default() }
}

#[derive(Debug)]
pub struct BlendingTrial {
    play: ContinuousPlay,
    pilot: Operator,
    face: SyntheticFace,
    steps_per_s: f64,
    step: u64,
    last_outcome: Option<(Outcome, u64)>,
    outcomes: OutcomeCounts,
    newest_probs: [f32; 7],
    /// Game time of the newest sample that had a face (the staleness clock of a station).
    newest_face_t_s: f64,
    /// Samples the face produced since the last [`take_face_samples`](Self::take_face_samples).
    fresh_samples: Vec<blendlab_faces::synthetic_face::FaceSample>,
    /// What the subject went through on the last step (the face shows it after its latency).
    latent: LatentState,
}

/// How the trial's landers ended so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct OutcomeCounts {
    pub landed: u32,
    /// Crashes and flights out of bounds.
    pub crashed: u32,
    /// Landers that crashed or left while the disturbance was on.
    pub crashed_disturbed: u32,
    pub time_limit: u32,
    /// Disturbance spells begun.
    pub disturbances: u32,
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrialStep {
    pub reward: f64,
    pub outcome: Option<Outcome>,
}

impl BlendingTrial {
    /// A trial under the default fog schedule.
    pub fn new(profile: &SubjectProfile, steps_per_s: f64, face_rate_hz: f64, seed: u64) -> Result<Self, SubjectError> {
        Self::with_disturbance(profile, DisturbanceKind::Fog, steps_per_s, face_rate_hz, seed)
    }

    /// A trial under the default schedule of `kind`. The synthetic pilot loses sight of the
    /// lander only in fog; blur and wind it flies through with what it sees.
    pub fn with_disturbance(
        profile: &SubjectProfile,
        kind: DisturbanceKind,
        steps_per_s: f64,
        face_rate_hz: f64,
        seed: u64,
    ) -> Result<Self, SubjectError> {
        let config = default_disturbance(kind, steps_per_s, seed);
        let pilot = Operator::Synthetic(Box::new(SyntheticPilot::new(profile.pilot.clone(), steps_per_s, seed)?));
        Self::with_operator(profile, config, pilot, steps_per_s, face_rate_hz, seed)
    }

    /// A trial flown by `pilot` under the disturbances of `disturbance`.
    pub fn with_operator(
        profile: &SubjectProfile,
        disturbance: DisturbanceConfig,
        pilot: Operator,
        steps_per_s: f64,
        face_rate_hz: f64,
        seed: u64,
    ) -> Result<Self, SubjectError> {
        let schedule = DisturbanceSchedule::new(disturbance)?;
        let lander = LunarLander::with_disturbances(LanderConfig::default(), schedule)?;
        let mut face = SyntheticFace::new(profile.face.clone(), face_rate_hz, 0.0, seed)
            .map_err(|e| SubjectError::Face(e.to_string()))?;
        let first = face.advance(0.0, LatentState::InControl);
        let newest_probs = first.iter().rev().find_map(|s| s.probs).map_or([0.0; 7], |p| p.0);
        Ok(Self {
            play: ContinuousPlay::new(lander, seed).0,
            pilot,
            face,
            steps_per_s,
            step: 0,
            last_outcome: None,
            outcomes: OutcomeCounts::default(),
            newest_probs,
            newest_face_t_s: 0.0,
            fresh_samples: first,
            latent: LatentState::InControl,
        })
    }

    /// Whether the lander is hidden right now.
    pub fn fogged(&self) -> bool {
        self.play.lander().disturbance().is_fog()
    }

    /// Whether the disturbance is on right now.
    pub fn disturbed(&self) -> bool {
        self.play.lander().disturbance().active
    }

    /// The truth the oracle decides by: the operator cannot fly now, because the disturbance is
    /// on or the pilot has not found the lander again since it cleared.
    pub fn operator_lost(&self) -> bool {
        self.disturbed() || self.pilot.is_lost()
    }

    /// A copy of the whole trial (game, fog, pilot and face, generators included) that goes on
    /// exactly as this one would; `None` when a person flies. The hindsight reference flies
    /// both arms of a decision from it.
    pub fn fork(&self) -> Option<Self> {
        Some(Self {
            play: self.play.clone(),
            pilot: self.pilot.try_clone()?,
            face: self.face.clone(),
            steps_per_s: self.steps_per_s,
            step: self.step,
            last_outcome: self.last_outcome,
            outcomes: self.outcomes,
            newest_probs: self.newest_probs,
            newest_face_t_s: self.newest_face_t_s,
            fresh_samples: self.fresh_samples.clone(),
            latent: self.latent,
        })
    }

    /// The newest emotion sample the face produced (the blending agent's state).
    pub fn newest_probs(&self) -> [f32; 7] {
        self.newest_probs
    }

    fn latent(&self, autopilot_flies: bool) -> LatentState {
        let aftermath = (AFTERMATH_S * self.steps_per_s) as u64;
        match self.last_outcome {
            Some((Outcome::Crash | Outcome::OutOfBounds, at)) if self.step - at < aftermath => LatentState::JustCrashed,
            Some((Outcome::Landed, at)) if self.step - at < aftermath => LatentState::JustLanded,
            _ if self.pilot.is_lost() => LatentState::LostInFog,
            _ if !self.fogged() && near_miss(&self.play.obs()) => LatentState::NearMiss,
            _ if autopilot_flies => LatentState::WatchingAutopilot,
            _ => LatentState::InControl,
        }
    }

    /// What the subject went through on the last step.
    pub fn latent_state(&self) -> LatentState {
        self.latent
    }

    /// Game time, seconds at the study's rate.
    pub fn time_s(&self) -> f64 {
        self.step as f64 / self.steps_per_s
    }

    pub fn game_step(&self) -> u64 {
        self.step
    }

    /// How the landers of this trial ended so far.
    pub fn outcomes(&self) -> OutcomeCounts {
        self.outcomes
    }

    /// Seconds since the face last showed (game time): what a station's stale limit checks.
    pub fn emotion_age_s(&self) -> f64 {
        self.time_s() - self.newest_face_t_s
    }

    /// The face's samples since the last call, for publishing on the station's emotion key.
    pub fn take_face_samples(&mut self) -> Vec<blendlab_faces::synthetic_face::FaceSample> {
        std::mem::take(&mut self.fresh_samples)
    }

    /// The frame the operator sees now (the visual disturbance applied), into `frame`.
    pub fn render_into(&self, frame: &mut blendlab_env::frame::Frame) {
        blendlab_env::render::render_into(self.play.lander(), frame);
    }

    /// The game itself (lander, terrain, the disturbance's clock), to copy from.
    pub fn play(&self) -> &ContinuousPlay {
        &self.play
    }

    /// The lander's observation (what the game-state stream carries).
    pub fn lander_obs(&self) -> [f32; 8] {
        self.play.obs()
    }

    /// The game as a viewer draws it; the terrain only with `with_terrain` (a lander's first state).
    pub fn scene(&self, with_terrain: bool) -> Option<crate::wire::protocol::SceneBody> {
        let scene = self.play.lander().scene()?;
        let mm = |v: f64| (v * 1000.0).round() / 1000.0;
        let points = |p: &[(f64, f64)]| p.iter().map(|(x, y)| [mm(*x), mm(*y)]).collect::<Vec<_>>();
        let [hull, right, left] = &scene.polygons;
        let t = &scene.terrain;
        let terrain =
            with_terrain.then(|| t.chunk_x_m.iter().zip(&t.smooth_y_m).map(|(x, y)| [mm(*x), mm(*y)]).collect());
        Some(crate::wire::protocol::SceneBody {
            scene_version: crate::wire::protocol::SCENE_VERSION,
            episode: self.play.episode(),
            terrain,
            hull: points(hull),
            legs: [points(right), points(left)],
            main_power: mm(scene.main_power),
            side_power: mm(scene.side_power),
            side_direction: scene.side_direction,
        })
    }

    /// The trial's lander (0-based): continuous play restarts one when a flight ends.
    pub fn episode(&self) -> u64 {
        self.play.episode()
    }

    /// One step with the autopilot or the person flying.
    pub fn step(&mut self, autopilot_flies: bool, autopilot: &A2cPolicy) -> Result<TrialStep, SubjectError> {
        let mut laps = self.step.is_multiple_of(STEP_SAMPLE_EVERY).then(|| Laps::sampled(STEP_SAMPLE_EVERY));
        let mut lap = |part| {
            if let Some(laps) = laps.as_mut() {
                laps.lap(part);
            }
        };
        let obs = self.play.obs();
        // The person keeps watching (and pressing) while the autopilot flies.
        let human = self.pilot.act(&obs, !self.fogged(), self.step);
        lap(Part::SyntheticPilot);
        let action = if autopilot_flies {
            let a = discrete_actions(autopilot, &obs).map_err(|e| SubjectError::Autopilot(e.to_string()))?;
            lap(Part::Autopilot);
            Action::Discrete(a.first().copied().unwrap_or(0))
        } else {
            human
        };
        let step = self.play.step(action)?;
        lap(Part::Game);
        self.step += 1;
        let outcome = step.step.info.outcome;
        let disturbance = step.step.info.disturbance;
        let counts = &mut self.outcomes;
        counts.disturbances += u32::from(disturbance.onset);
        match outcome {
            Some(Outcome::Landed) => counts.landed += 1,
            Some(Outcome::Crash | Outcome::OutOfBounds) => {
                counts.crashed += 1;
                counts.crashed_disturbed += u32::from(disturbance.active);
            }
            Some(Outcome::TimeLimit) => counts.time_limit += 1,
            None => {}
        }
        if let Some(outcome) = outcome {
            self.last_outcome = Some((outcome, self.step));
            self.pilot.new_episode();
        }
        let latent = self.latent(autopilot_flies);
        self.latent = latent;
        let samples = self.face.advance(self.time_s(), latent);
        lap(Part::SyntheticFace);
        for sample in &samples {
            if let Some(p) = sample.probs {
                self.newest_probs = p.0;
                self.newest_face_t_s = sample.t_s;
            }
        }
        // Bounded: a station that never publishes keeps only the last minute of samples.
        if self.fresh_samples.len() > 1024 {
            self.fresh_samples.drain(..512);
        }
        self.fresh_samples.extend(samples);
        Ok(TrialStep { reward: step.step.reward, outcome })
    }

    /// The window the autopilot would fly from here: `steps` steps on a copy of the game alone
    /// (its landers, terrain, wind and disturbance draws go on exactly as this trial's would
    /// under the autopilot), returning the summed standard reward and the lander's observation
    /// at its end. Neither the person nor the face is consulted or advanced, so it needs no
    /// copy of a person and works whoever flies; the station that runs the game can afford it
    /// at every decision.
    pub fn autopilot_window(&self, steps: u32, autopilot: &A2cPolicy) -> Result<(f64, [f32; 8]), SubjectError> {
        let (total, end, _) = self.autopilot_flight(steps, 0, autopilot)?;
        Ok((total, end))
    }

    /// [`autopilot_window`](Self::autopilot_window), then `then_steps` more steps of the autopilot
    /// on the same copy: the window's reward, the lander at the window's end, and the reward of
    /// the steps after it. From the trial as it stands after a window, `autopilot_flight(0, n, ..)`
    /// is the autopilot flying on from where that window left the lander, on the same noise as
    /// the counterfactual's continuation (the game's draws follow the step count, not the pilot).
    pub fn autopilot_flight(
        &self,
        steps: u32,
        then_steps: u32,
        autopilot: &A2cPolicy,
    ) -> Result<(f64, [f32; 8], f64), SubjectError> {
        let mut play = self.play.clone();
        let window = fly_autopilot(&mut play, steps, autopilot)?;
        let end = play.obs();
        let continuation = fly_autopilot(&mut play, then_steps, autopilot)?;
        Ok((window, end, continuation))
    }

    /// `steps` steps with the autopilot or the person flying; the summed standard reward.
    pub fn window(&mut self, steps: u32, autopilot_flies: bool, autopilot: &A2cPolicy) -> Result<f64, SubjectError> {
        let mut total = 0.0;
        for _ in 0..steps {
            total += self.step(autopilot_flies, autopilot)?.reward;
        }
        Ok(total)
    }
}

/// `steps` steps of the autopilot on `play`; their summed standard reward.
fn fly_autopilot(play: &mut ContinuousPlay, steps: u32, autopilot: &A2cPolicy) -> Result<f64, SubjectError> {
    let mut total = 0.0;
    for _ in 0..steps {
        let obs = play.obs();
        let a = discrete_actions(autopilot, &obs).map_err(|e| SubjectError::Autopilot(e.to_string()))?;
        total += play.step(Action::Discrete(a.first().copied().unwrap_or(0)))?.step.reward;
    }
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::subjects::builtin_profiles;

    /// Steps of `profile` flown by the person alone at the paper's 10 steps/s, counted by what
    /// the subject went through while the fog was off.
    fn clear_latents(name: &str, steps: u32) -> std::collections::HashMap<LatentState, u32> {
        let profiles = builtin_profiles().expect("profiles");
        let profile = profiles.iter().find(|p| p.name == name).expect("profile");
        let autopilot = blendlab_agents::autopilot::builtin_policy(tch::Device::Cpu).expect("autopilot");
        let mut trial = BlendingTrial::new(profile, 10.0, 3.0, 11).expect("trial");
        let mut counts = std::collections::HashMap::new();
        for _ in 0..steps {
            trial.step(false, &autopilot).expect("step");
            if !trial.fogged() {
                *counts.entry(trial.latent_state()).or_insert(0) += 1;
            }
        }
        counts
    }

    /// The autopilot's counterfactual window is what the trial itself would fly under the
    /// autopilot from that instant, bit for bit, and leaves the trial where it was.
    #[test]
    fn the_autopilot_window_is_the_trials_own_under_the_autopilot() {
        let profiles = builtin_profiles().expect("profiles");
        let autopilot = blendlab_agents::autopilot::builtin_policy(tch::Device::Cpu).expect("autopilot");
        let mut trial = BlendingTrial::new(&profiles[0], 10.0, 3.0, 5).expect("trial");
        for window in 0..12 {
            let (reward, end) = trial.autopilot_window(50, &autopilot).expect("counterfactual");
            let before = (trial.game_step(), trial.lander_obs());
            let mut copy = trial.fork().expect("a synthetic trial forks");
            let flown = copy.window(50, true, &autopilot).expect("window");
            assert_eq!(reward.to_bits(), flown.to_bits(), "window {window}");
            assert_eq!(end, copy.lander_obs(), "window {window}");
            assert_eq!(before, (trial.game_step(), trial.lander_obs()), "the trial did not move");
            // Flying on after the window is the trial's own autopilot flight on, too.
            let (again, again_end, continuation) = trial.autopilot_flight(50, 30, &autopilot).expect("flight");
            assert_eq!((again.to_bits(), again_end), (reward.to_bits(), end), "window {window}");
            let flown_on = copy.window(30, true, &autopilot).expect("window");
            assert_eq!(continuation.to_bits(), flown_on.to_bits(), "window {window}");
            // Go on with the person flying every other window, so the windows start anywhere.
            trial.window(50, window % 2 == 0, &autopilot).expect("window");
        }
    }

    #[test]
    fn near_misses_are_a_minority_of_clear_weather_and_do_happen() {
        let counts = clear_latents("smiler", 20_000);
        let clear: u32 = counts.values().sum();
        let near = counts.get(&LatentState::NearMiss).copied().unwrap_or(0);
        let fraction = f64::from(near) / f64::from(clear.max(1));
        eprintln!("near misses: {near} of {clear} clear steps ({fraction:.3}); {counts:?}");
        assert!((0.005..0.15).contains(&fraction), "near-miss fraction of clear steps {fraction}");
    }
}
