//! Disturbances: seeded schedules of fog (the study's), blur and wind, reported truthfully.
//!
//! A schedule has its own clock and generator, independent of the lander's: its clock runs
//! across lander resets (a study trial is continuous play), and its draws never shift the
//! physics stream. Visual kinds change only the rendered frame; only `wind` changes physics.

use serde::{Deserialize, Serialize};

use crate::frame::Frame;
use blendlab_rng::Rng;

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
    /// On every step while nothing is on, start one with `onset_probability_per_step`, lasting a
    /// uniform number of steps in [`min_steps`, `max_steps`]. Memoryless: onsets fall uniformly
    /// over any other clock of the game (the study's decision windows above all), as the paper's
    /// fog timer ran apart from its 50-step decisions. The default.
    Memoryless { onset_probability_per_step: f64, min_steps: u64, max_steps: u64 },
    /// Every `check_every_steps`, while nothing is on, start one with `onset_probability`,
    /// lasting a uniform number of steps in [`min_steps`, `max_steps`]. Onsets then fall on
    /// multiples of `check_every_steps`: in a study whose decision period divides it, every fog
    /// starts exactly as a window does, which no face can show in time. Kept for study files
    /// that name it; new studies should not.
    Random { check_every_steps: u64, onset_probability: f64, min_steps: u64, max_steps: u64 },
    /// On during each `[start, end)` of the schedule clock, in steps.
    Intervals { intervals_steps: Vec<[u64; 2]> },
}

/// The rate the default schedule's steps are counted at (the paper's protocol).
pub const DEFAULT_SCHEDULE_STEPS_PER_S: f64 = 10.0;

impl ScheduleConfig {
    /// The default schedule's timing in seconds, counted in steps of a study at `steps_per_s`
    /// (at Gymnasium's 50 steps/s: a 1/750 chance per clear step of 500-1000 steps of fog).
    pub fn default_at(steps_per_s: f64) -> Self {
        let scale = steps_per_s / DEFAULT_SCHEDULE_STEPS_PER_S;
        let steps = |s: u64| ((s as f64) * scale).round().max(1.0) as u64;
        match Self::default() {
            // The mean clear gap, 1/p steps, is kept in seconds.
            Self::Memoryless { onset_probability_per_step, min_steps, max_steps } => Self::Memoryless {
                onset_probability_per_step: (onset_probability_per_step / scale).min(1.0),
                min_steps: steps(min_steps),
                max_steps: steps(max_steps),
            },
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

/// The default fog's mean clear gap at [`DEFAULT_SCHEDULE_STEPS_PER_S`]: 15 s, so that fog is on
/// about half of the time, as it was under the earlier "50% chance every 10 s" timer (its mean
/// gap: half a check period to the next check, then a geometric number of checks, 5 + 10 s).
pub const DEFAULT_MEAN_CLEAR_STEPS: f64 = 150.0;

impl Default for ScheduleConfig {
    /// The paper's fog at its observed ~10 steps/s: "roughly every 10 seconds" on a clock of its
    /// own, 10-20 s of fog after a memoryless clear gap of 15 s on average.
    fn default() -> Self {
        Self::Memoryless { onset_probability_per_step: 1.0 / DEFAULT_MEAN_CLEAR_STEPS, min_steps: 100, max_steps: 200 }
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
        let lengths = |min_steps: u64, max_steps: u64| {
            if min_steps > max_steps || min_steps == 0 {
                return Err(DisturbanceError::Invalid(format!(
                    "need 1 <= min_steps <= max_steps, got {min_steps} and {max_steps}"
                )));
            }
            Ok(())
        };
        match &config.schedule {
            ScheduleConfig::Memoryless { onset_probability_per_step, min_steps, max_steps } => {
                if !(0.0..=1.0).contains(onset_probability_per_step) {
                    return invalid(format!(
                        "onset_probability_per_step {onset_probability_per_step} is outside [0, 1]"
                    ));
                }
                lengths(*min_steps, *max_steps)?;
            }
            ScheduleConfig::Random { check_every_steps, onset_probability, min_steps, max_steps } => {
                if *check_every_steps == 0 {
                    return invalid("check_every_steps must be at least 1".into());
                }
                if !(0.0..=1.0).contains(onset_probability) {
                    return invalid(format!("onset_probability {onset_probability} is outside [0, 1]"));
                }
                lengths(*min_steps, *max_steps)?;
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

    fn start(&mut self, t: u64, min_steps: u64, max_steps: u64) {
        let length = self.rng.integers(min_steps as i64, max_steps as i64 + 1) as u64;
        self.active_from = t;
        self.active_until = t + length;
    }

    /// Moves the clock one step and says what holds on that step.
    pub fn advance(&mut self) -> DisturbanceState {
        let t = self.clock;
        self.clock += 1;
        let mut onset = false;
        let on = t >= self.active_from && t < self.active_until;
        match &self.config.schedule {
            ScheduleConfig::Memoryless { onset_probability_per_step, min_steps, max_steps } => {
                if !on && self.rng.bernoulli(*onset_probability_per_step) {
                    self.start(t, *min_steps, *max_steps);
                    onset = true;
                }
            }
            ScheduleConfig::Random { check_every_steps, onset_probability, min_steps, max_steps } => {
                if !on && t.is_multiple_of(*check_every_steps) && self.rng.bernoulli(*onset_probability) {
                    self.start(t, *min_steps, *max_steps);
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

    /// Every (onset step, length) of `states`.
    fn runs(states: &[DisturbanceState]) -> Vec<(u64, u64)> {
        let mut runs = Vec::new();
        let mut start = None;
        for st in states {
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
        runs
    }

    fn on_fraction(states: &[DisturbanceState]) -> f64 {
        states.iter().filter(|s| s.active).count() as f64 / states.len() as f64
    }

    /// Pearson's chi-square of `values` against the uniform distribution over `0..bins`.
    fn chi_square_uniform(values: &[u64], bins: u64) -> f64 {
        let mut counts = vec![0_u64; bins as usize];
        for v in values {
            counts[(*v % bins) as usize] += 1;
        }
        let expected = values.len() as f64 / bins as f64;
        counts.iter().map(|&c| (c as f64 - expected).powi(2) / expected).sum()
    }

    #[test]
    fn the_checked_schedule_starts_on_checks_only_while_clear_and_lasts_within_bounds() {
        let checked =
            ScheduleConfig::Random { check_every_steps: 100, onset_probability: 0.5, min_steps: 100, max_steps: 200 };
        let mut s = schedule(checked, 11);
        let states: Vec<DisturbanceState> = (0..20_000).map(|_| s.advance()).collect();
        let runs = runs(&states);
        assert!(runs.len() > 30, "{} fogs", runs.len());
        for (onset, length) in &runs {
            assert_eq!(onset % 100, 0, "onset at {onset}");
            assert!((100..=200).contains(length), "length {length}");
        }
        let on_fraction = on_fraction(&states);
        assert!((0.35..0.75).contains(&on_fraction), "{on_fraction}");
        let remaining: Vec<u64> = states.iter().skip_while(|s| !s.active).take(3).map(|s| s.remaining_steps).collect();
        assert!(remaining[0] > remaining[1] && remaining[1] > remaining[2]);
    }

    #[test]
    fn the_default_fog_is_on_half_the_time_in_10_to_20_s_spells() {
        let mut s = schedule(ScheduleConfig::default(), 11);
        let states: Vec<DisturbanceState> = (0..200_000).map(|_| s.advance()).collect();
        let runs = runs(&states);
        assert!(runs.len() > 500, "{} fogs", runs.len());
        assert!(runs.iter().all(|(_, length)| (100..=200).contains(length)), "a length outside 100..=200");
        let mean_length = runs.iter().map(|(_, l)| *l as f64).sum::<f64>() / runs.len() as f64;
        assert!((145.0..155.0).contains(&mean_length), "mean length {mean_length}");
        let on_fraction = on_fraction(&states);
        assert!((0.47..0.53).contains(&on_fraction), "{on_fraction}");
    }

    /// Onsets fall uniformly over a 50-step decision window *within* one trial: each trial's own
    /// onsets, differenced pairwise, spread over the whole window. A schedule with a per-trial
    /// phase (every onset of a trial at the same offset) would pass a test of onsets pooled over
    /// trials and fail this one.
    #[test]
    fn the_default_fog_starts_anywhere_in_a_decision_window_within_each_trial() {
        const WINDOW: u64 = 50;
        // df 9 at p = 0.001.
        const CHI2_CRITICAL: f64 = 27.88;
        let mut within_trial = Vec::new();
        for seed in 0..400 {
            let mut s = schedule(ScheduleConfig::default(), seed);
            let states: Vec<DisturbanceState> = (0..1000).map(|_| s.advance()).collect();
            let onsets: Vec<u64> = states.iter().filter(|st| st.onset).map(|st| st.clock_step).collect();
            for (i, a) in onsets.iter().enumerate() {
                for b in &onsets[i + 1..] {
                    within_trial.push((b - a) % WINDOW / 5);
                }
            }
        }
        assert!(within_trial.len() > 500, "{} pairs", within_trial.len());
        let chi2 = chi_square_uniform(&within_trial, WINDOW / 5);
        assert!(chi2 < CHI2_CRITICAL, "within-trial phase differences are not uniform: chi2 {chi2}");
        // One long trial: its onsets' phases themselves.
        let mut s = schedule(ScheduleConfig::default(), 3);
        let phases: Vec<u64> =
            (0..200_000).map(|_| s.advance()).filter(|st| st.onset).map(|st| st.clock_step % WINDOW / 5).collect();
        let chi2 = chi_square_uniform(&phases, WINDOW / 5);
        assert!(chi2 < CHI2_CRITICAL, "onset phases of one trial are not uniform: chi2 {chi2}");
        // The test can fail: the checked schedule's onsets all share one phase.
        let checked =
            ScheduleConfig::Random { check_every_steps: 100, onset_probability: 0.5, min_steps: 100, max_steps: 200 };
        let mut s = schedule(checked, 3);
        let phases: Vec<u64> =
            (0..200_000).map(|_| s.advance()).filter(|st| st.onset).map(|st| st.clock_step % WINDOW / 5).collect();
        assert!(chi_square_uniform(&phases, WINDOW / 5) > CHI2_CRITICAL);
    }

    #[test]
    fn the_default_keeps_its_seconds_at_any_rate() {
        let ScheduleConfig::Memoryless { onset_probability_per_step, min_steps, max_steps } =
            ScheduleConfig::default_at(50.0)
        else {
            panic!("the default is memoryless");
        };
        assert_eq!((min_steps, max_steps), (500, 1000));
        assert!((1.0 / onset_probability_per_step - 5.0 * DEFAULT_MEAN_CLEAR_STEPS).abs() < 1e-9);
        assert_eq!(ScheduleConfig::default_at(DEFAULT_SCHEDULE_STEPS_PER_S), ScheduleConfig::default());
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
        let bad = DisturbanceSchedule::new(DisturbanceConfig {
            schedule: ScheduleConfig::Memoryless { onset_probability_per_step: 1.5, min_steps: 1, max_steps: 2 },
            ..Default::default()
        });
        assert!(bad.expect_err("p > 1").to_string().contains("onset_probability_per_step"));
    }
}
