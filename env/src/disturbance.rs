//! Disturbances: seeded schedules of fog (the study's), blur and wind, reported truthfully.
//!
//! A schedule has its own clock and generator, independent of the lander's: its clock runs
//! across lander resets (a study trial is continuous play), and its draws never shift the
//! physics stream. Visual kinds change only the rendered frame; only `wind` changes physics.

use serde::{Deserialize, Serialize};

use crate::render::Frame;
use crate::rng::Rng;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DisturbanceKind {
    /// The frame is replaced by noise: the lander cannot be found (the paper's disturbance).
    Fog,
    /// The frame is box-blurred: the lander is still findable, but hard to judge.
    Blur,
    /// Gymnasium's wind and turbulence act on the lander while on.
    Wind,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ScheduleConfig {
    /// Every `check_every_steps`, while nothing is on, start one with `onset_probability`,
    /// lasting a uniform number of steps in [`min_steps`, `max_steps`].
    Random { check_every_steps: u64, onset_probability: f64, min_steps: u64, max_steps: u64 },
    /// On during each `[start, end)` of the schedule clock, in steps.
    Intervals { intervals_steps: Vec<[u64; 2]> },
}

/// The rate the default schedule's steps are counted at (the paper's protocol).
pub const DEFAULT_SCHEDULE_STEPS_PER_S: f64 = 10.0;

impl ScheduleConfig {
    /// The default schedule's timing in seconds, counted in steps of a study at `steps_per_s`
    /// (at Gymnasium's 50 steps/s: a 50% chance every 500 steps of 500-1000 steps of fog).
    pub fn default_at(steps_per_s: f64) -> Self {
        let scale = steps_per_s / DEFAULT_SCHEDULE_STEPS_PER_S;
        let steps = |s: u64| ((s as f64) * scale).round().max(1.0) as u64;
        match Self::default() {
            Self::Random { check_every_steps, onset_probability, min_steps, max_steps } => Self::Random {
                check_every_steps: steps(check_every_steps),
                onset_probability,
                min_steps: steps(min_steps),
                max_steps: steps(max_steps),
            },
            other => other,
        }
    }
}

impl Default for ScheduleConfig {
    /// The paper's fog at its observed ~10 steps/s: a 50% chance every 10 s of 10-20 s of fog.
    fn default() -> Self {
        Self::Random { check_every_steps: 100, onset_probability: 0.5, min_steps: 100, max_steps: 200 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DisturbanceConfig {
    pub kind: DisturbanceKind,
    pub schedule: ScheduleConfig,
    pub seed: u64,
    /// Box-blur radius of `blur`, in pixels of the 600x400 frame (two passes).
    pub blur_radius_px: usize,
    /// Wind and turbulence of `wind` (Gymnasium's defaults).
    pub wind_power: f64,
    pub turbulence_power: f64,
}

impl Default for DisturbanceConfig {
    fn default() -> Self {
        Self {
            kind: DisturbanceKind::Fog,
            schedule: ScheduleConfig::default(),
            seed: 0,
            blur_radius_px: 8,
            wind_power: 15.0,
            turbulence_power: 1.5,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DisturbanceError {
    #[error("disturbance schedule: {0}")]
    Invalid(String),
}

/// What the schedule says about one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DisturbanceState {
    /// `None` when the lander has no schedule.
    pub kind: Option<DisturbanceKind>,
    pub active: bool,
    /// This step is the first of a disturbance (one may start right as another ends).
    pub onset: bool,
    /// The schedule clock of this step: steps since the schedule started, across resets.
    pub clock_step: u64,
    /// Steps of the current disturbance still to come after this one (0 when off).
    pub remaining_steps: u64,
    /// Set on the onset step of a wind: its `wind_idx` and `torque_idx`.
    #[serde(skip)]
    pub wind_onset: Option<(i64, i64)>,
    #[serde(skip)]
    seed: u64,
    #[serde(skip)]
    blur_radius_px: usize,
}

impl DisturbanceState {
    pub fn none() -> Self {
        Self {
            kind: None,
            active: false,
            onset: false,
            clock_step: 0,
            remaining_steps: 0,
            wind_onset: None,
            seed: 0,
            blur_radius_px: 0,
        }
    }

    pub fn is_fog(&self) -> bool {
        self.active && self.kind == Some(DisturbanceKind::Fog)
    }

    pub fn is_wind_active(&self) -> bool {
        self.active && self.kind == Some(DisturbanceKind::Wind)
    }

    /// Applies a visual disturbance to a rendered frame; physical ones leave it as it is.
    pub fn apply_to(&self, frame: &mut Frame) {
        if !self.active {
            return;
        }
        match self.kind {
            Some(DisturbanceKind::Fog) => fog(frame, self.seed, self.clock_step),
            Some(DisturbanceKind::Blur) => frame.box_blur(self.blur_radius_px),
            Some(DisturbanceKind::Wind) | None => {}
        }
    }
}

/// Noise that depends on the seed and the clock only, never on what was drawn underneath.
fn fog(frame: &mut Frame, seed: u64, clock_step: u64) {
    let mut rng = Rng::derived(seed, 0xF06 ^ clock_step.wrapping_mul(0x9E37_79B9));
    // Eight grey levels in 96..=255 from each draw.
    for pixels in frame.rgb.chunks_mut(24) {
        let mut bits = rng.next_u64();
        for pixel in pixels.chunks_exact_mut(3) {
            let gray = 96 + (((bits & 0xFF) * 160) >> 8) as u8;
            bits >>= 8;
            pixel.copy_from_slice(&[gray, gray, gray]);
        }
    }
}

#[derive(Debug, Clone)]
pub struct DisturbanceSchedule {
    config: DisturbanceConfig,
    rng: Rng,
    clock: u64,
    active_from: u64,
    active_until: u64,
}

impl DisturbanceSchedule {
    pub fn new(config: DisturbanceConfig) -> Result<Self, DisturbanceError> {
        let invalid = |m: String| Err(DisturbanceError::Invalid(m));
        match &config.schedule {
            ScheduleConfig::Random { check_every_steps, onset_probability, min_steps, max_steps } => {
                if *check_every_steps == 0 {
                    return invalid("check_every_steps must be at least 1".into());
                }
                if !(0.0..=1.0).contains(onset_probability) {
                    return invalid(format!("onset_probability {onset_probability} is outside [0, 1]"));
                }
                if min_steps > max_steps || *min_steps == 0 {
                    return invalid(format!("need 1 <= min_steps <= max_steps, got {min_steps} and {max_steps}"));
                }
            }
            ScheduleConfig::Intervals { intervals_steps } => {
                for (i, [start, end]) in intervals_steps.iter().enumerate() {
                    if start >= end {
                        return invalid(format!("interval {i} [{start}, {end}) is empty"));
                    }
                    if i > 0 && intervals_steps[i - 1][1] > *start {
                        return invalid(format!("interval {i} starts before interval {} ends", i - 1));
                    }
                }
            }
        }
        if !(config.wind_power.is_finite() && config.turbulence_power.is_finite()) {
            return invalid("wind powers must be finite".into());
        }
        Ok(Self { rng: Rng::derived(config.seed, 0xD157), config, clock: 0, active_from: 0, active_until: 0 })
    }

    pub fn config(&self) -> &DisturbanceConfig {
        &self.config
    }

    pub(crate) fn wind_powers(&self) -> (f64, f64) {
        (self.config.wind_power, self.config.turbulence_power)
    }

    /// The state before the first step.
    pub fn idle_state(&self) -> DisturbanceState {
        self.state(self.clock, false)
    }

    fn state(&self, clock_step: u64, active: bool) -> DisturbanceState {
        DisturbanceState {
            kind: Some(self.config.kind),
            active,
            onset: false,
            clock_step,
            remaining_steps: if active { self.active_until - clock_step - 1 } else { 0 },
            wind_onset: None,
            seed: self.config.seed,
            blur_radius_px: self.config.blur_radius_px,
        }
    }

    /// Moves the clock one step and says what holds on that step.
    pub fn advance(&mut self) -> DisturbanceState {
        let t = self.clock;
        self.clock += 1;
        let mut onset = false;
        match &self.config.schedule {
            ScheduleConfig::Random { check_every_steps, onset_probability, min_steps, max_steps } => {
                let on = t >= self.active_from && t < self.active_until;
                if !on && t.is_multiple_of(*check_every_steps) && self.rng.bernoulli(*onset_probability) {
                    let length = self.rng.integers(*min_steps as i64, *max_steps as i64 + 1) as u64;
                    self.active_from = t;
                    self.active_until = t + length;
                    onset = true;
                }
            }
            ScheduleConfig::Intervals { intervals_steps } => {
                if let Some([start, end]) = intervals_steps.iter().find(|[s, e]| (*s..*e).contains(&t)) {
                    onset = *start == t;
                    self.active_from = *start;
                    self.active_until = *end;
                }
            }
        }
        let active = t >= self.active_from && t < self.active_until;
        let mut state = self.state(t, active);
        state.onset = onset;
        if onset && self.config.kind == DisturbanceKind::Wind {
            state.wind_onset = Some((self.rng.integers(-9999, 9999), self.rng.integers(-9999, 9999)));
        }
        state
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule(schedule: ScheduleConfig, seed: u64) -> DisturbanceSchedule {
        DisturbanceSchedule::new(DisturbanceConfig { schedule, seed, ..Default::default() }).expect("valid")
    }

    #[test]
    fn intervals_are_on_exactly_on_their_steps() {
        let mut s = schedule(ScheduleConfig::Intervals { intervals_steps: vec![[3, 5], [8, 9]] }, 0);
        let on: Vec<u64> = (0..12).map(|_| s.advance()).filter(|st| st.active).map(|st| st.clock_step).collect();
        assert_eq!(on, [3, 4, 8]);
    }

    #[test]
    fn random_fog_starts_on_checks_only_while_clear_and_lasts_within_bounds() {
        let mut s = schedule(ScheduleConfig::default(), 11);
        let states: Vec<DisturbanceState> = (0..20_000).map(|_| s.advance()).collect();
        let mut runs = Vec::new();
        let mut start = None;
        for st in &states {
            if let Some(a) = start
                && (!st.active || st.onset)
            {
                runs.push((a, st.clock_step - a));
                start = None;
            }
            if st.onset {
                assert!(st.active);
                start = Some(st.clock_step);
            }
        }
        assert!(runs.len() > 30, "{} fogs", runs.len());
        for (onset, length) in &runs {
            assert_eq!(onset % 100, 0, "onset at {onset}");
            assert!((100..=200).contains(length), "length {length}");
        }
        let on_fraction = states.iter().filter(|s| s.active).count() as f64 / states.len() as f64;
        assert!((0.35..0.75).contains(&on_fraction), "{on_fraction}");
        let remaining: Vec<u64> = states.iter().skip_while(|s| !s.active).take(3).map(|s| s.remaining_steps).collect();
        assert!(remaining[0] > remaining[1] && remaining[1] > remaining[2]);
    }

    #[test]
    fn rejects_bad_schedules_naming_the_problem() {
        let bad = DisturbanceSchedule::new(DisturbanceConfig {
            schedule: ScheduleConfig::Intervals { intervals_steps: vec![[5, 9], [7, 12]] },
            ..Default::default()
        });
        assert!(bad.expect_err("overlap").to_string().contains("interval 1"));
        let bad = DisturbanceSchedule::new(DisturbanceConfig {
            schedule: ScheduleConfig::Random {
                check_every_steps: 100,
                onset_probability: 0.5,
                min_steps: 300,
                max_steps: 200,
            },
            ..Default::default()
        });
        assert!(bad.expect_err("min > max").to_string().contains("min_steps"));
    }
}
