//! The synthetic face: a source of emotion samples driven by the subject's latent state, which
//! the station fills from the game (so this crate still knows no game). Each subject has a
//! profile (data, see [`FaceProfile`]): a baseline expression mix, how each latent state moves
//! it, onset and offset latency, smoothing, per-sample noise, slow drift over a session, and
//! frames with no face. Samples come at a fixed rate (3 Hz by default, like the paper's model).
//!
//! The model, in logit space: `target = ln(baseline) + expressiveness * shift[state] * (1 -
//! difficulty)`; the displayed logits follow the target with time constant `smoothing_s`; each
//! sample adds drift (a random walk) and Gaussian noise scaled by `1 + 2 * difficulty`, then a
//! softmax. A state takes effect `onset_s` after it begins, and the return to `in_control`
//! `offset_s` after it does. Habituation shrinks every shift as the face's time goes on, by
//! `exp(-habituation_per_min * minutes)`.
//!
//! Some states are confounders: expressions the face shows when the operator is *not* lost, so
//! that a face is not a copy of the fog: `just_crashed` and `just_landed` (relief) after an
//! ending, and `near_miss` (fear or surprise at a hard landing or a near-crash in clear weather).

use std::collections::VecDeque;

use blendlab_rng::Rng;
use serde::{Deserialize, Serialize};

use crate::emotion_probs::EmotionProbs;

/// What the subject is going through, as the station knows it from the game.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LatentState {
    InControl,
    LostInFog,
    JustCrashed,
    JustLanded,
    WatchingAutopilot,
    /// Low and fast or steeply tilted near the ground while the operator can see: a hard
    /// landing or a near-crash, a scare that has nothing to do with the fog.
    NearMiss,
}

/// A subject's face, as data. Shifts are added to the baseline's logits, one value per class in
/// canonical order (angry, disgust, fear, happy, sad, surprise, neutral).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FaceProfile {
    pub name: String,
    pub description: String,
    /// Expression mix while in control (normalised on load).
    pub baseline: [f64; 7],
    pub lost_in_fog: [f64; 7],
    pub just_crashed: [f64; 7],
    pub just_landed: [f64; 7],
    pub watching_autopilot: [f64; 7],
    /// The shift of a near miss in clear weather; zero (the default) shows nothing.
    pub near_miss: [f64; 7],
    /// Habituation: every shift shrinks by this fraction per minute of the face's time,
    /// compounded (0: none).
    pub habituation_per_min: f64,
    /// Scales every shift.
    pub expressiveness: f64,
    pub onset_s: f64,
    pub offset_s: f64,
    pub smoothing_s: f64,
    /// Standard deviation of per-sample logit noise.
    pub noise_logit: f64,
    /// Random walk of the baseline, logit units per sqrt(minute).
    pub drift_logit_per_sqrt_min: f64,
    /// Share of samples in which no face is found.
    pub no_face_fraction: f64,
}

impl Default for FaceProfile {
    fn default() -> Self {
        Self {
            name: "default".into(),
            description: String::new(),
            baseline: [0.05, 0.01, 0.04, 0.15, 0.1, 0.05, 0.6],
            lost_in_fog: [0.3, 0.0, 1.5, -0.8, 0.6, 1.2, -0.8],
            just_crashed: [1.0, 0.3, 0.8, -1.0, 1.2, 0.8, -1.0],
            just_landed: [-0.5, 0.0, -0.5, 1.8, -0.5, 0.3, -0.5],
            watching_autopilot: [0.0, 0.0, 0.0, 0.0, 0.0, 0.2, 0.3],
            near_miss: [0.0; 7],
            habituation_per_min: 0.0,
            expressiveness: 1.0,
            onset_s: 0.6,
            offset_s: 1.5,
            smoothing_s: 0.8,
            noise_logit: 0.3,
            drift_logit_per_sqrt_min: 0.05,
            no_face_fraction: 0.02,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("face profile `{profile}`: {reason}")]
pub struct FaceProfileError {
    pub profile: String,
    pub reason: String,
}

impl FaceProfile {
    pub fn validate(&self) -> Result<(), FaceProfileError> {
        let bad = |reason: String| FaceProfileError { profile: self.name.clone(), reason };
        if self.baseline.iter().any(|p| !(p.is_finite() && *p > 0.0)) {
            return Err(bad("baseline: every class needs a positive share".into()));
        }
        for (name, v) in [
            ("expressiveness", self.expressiveness),
            ("onset_s", self.onset_s),
            ("offset_s", self.offset_s),
            ("smoothing_s", self.smoothing_s),
            ("noise_logit", self.noise_logit),
            ("drift_logit_per_sqrt_min", self.drift_logit_per_sqrt_min),
            ("habituation_per_min", self.habituation_per_min),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(format!("{name} = {v} must be finite and non-negative")));
            }
        }
        if !(0.0..1.0).contains(&self.no_face_fraction) {
            return Err(bad(format!("no_face_fraction = {} must lie in [0, 1)", self.no_face_fraction)));
        }
        let shifts =
            [&self.lost_in_fog, &self.just_crashed, &self.just_landed, &self.watching_autopilot, &self.near_miss];
        if shifts.iter().any(|s| s.iter().any(|v| !v.is_finite())) {
            return Err(bad("shifts must be finite".into()));
        }
        Ok(())
    }

    fn shift(&self, state: LatentState) -> [f64; 7] {
        match state {
            LatentState::InControl => [0.0; 7],
            LatentState::LostInFog => self.lost_in_fog,
            LatentState::JustCrashed => self.just_crashed,
            LatentState::JustLanded => self.just_landed,
            LatentState::WatchingAutopilot => self.watching_autopilot,
            LatentState::NearMiss => self.near_miss,
        }
    }
}

/// One sample of the synthetic face.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaceSample {
    /// Seconds since the subject's session began.
    pub t_s: f64,
    /// `None`: no face this time.
    pub probs: Option<EmotionProbs>,
}

#[derive(Debug, Clone)]
pub struct SyntheticFace {
    profile: FaceProfile,
    difficulty: f64,
    period_s: f64,
    rng: Rng,
    logits: [f64; 7],
    drift: [f64; 7],
    /// State changes not yet shown, with the time they show.
    pending: VecDeque<(f64, LatentState)>,
    shown: LatentState,
    latest: LatentState,
    next_sample_s: f64,
    samples: u64,
    last_t_s: f64,
}

impl SyntheticFace {
    /// `difficulty` in [0, 1]: 0 is the profile as written; 1 shrinks its shifts to nothing and
    /// triples its noise.
    pub fn new(profile: FaceProfile, rate_hz: f64, difficulty: f64, seed: u64) -> Result<Self, FaceProfileError> {
        profile.validate()?;
        let bad = |reason: String| FaceProfileError { profile: profile.name.clone(), reason };
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(bad(format!("rate {rate_hz} Hz must be positive")));
        }
        if !(0.0..=1.0).contains(&difficulty) {
            return Err(bad(format!("difficulty {difficulty} must lie in [0, 1]")));
        }
        let total: f64 = profile.baseline.iter().sum();
        let logits = profile.baseline.map(|p| (p / total).ln());
        Ok(Self {
            profile,
            difficulty,
            period_s: 1.0 / rate_hz,
            rng: Rng::derived(seed, 0xFACE),
            logits,
            drift: [0.0; 7],
            pending: VecDeque::new(),
            shown: LatentState::InControl,
            latest: LatentState::InControl,
            next_sample_s: 0.0,
            samples: 0,
            last_t_s: 0.0,
        })
    }

    pub fn profile(&self) -> &FaceProfile {
        &self.profile
    }

    fn normal(&mut self) -> f64 {
        self.rng.normal()
    }

    fn target(&self, t_s: f64) -> [f64; 7] {
        let total: f64 = self.profile.baseline.iter().sum();
        let shift = self.profile.shift(self.shown);
        let habituation = (-self.profile.habituation_per_min * t_s / 60.0).exp();
        let scale = self.profile.expressiveness * (1.0 - self.difficulty) * habituation;
        std::array::from_fn(|i| (self.profile.baseline[i] / total).ln() + scale * shift[i] + self.drift[i])
    }

    /// Advances the face to `t_s` (non-decreasing) in `latent`; returns the samples due by then.
    pub fn advance(&mut self, t_s: f64, latent: LatentState) -> Vec<FaceSample> {
        if latent != self.latest {
            let latency = if latent == LatentState::InControl { self.profile.offset_s } else { self.profile.onset_s };
            self.pending.push_back((t_s + latency, latent));
            self.latest = latent;
        }
        let mut out = Vec::new();
        while self.next_sample_s <= t_s {
            let at = self.next_sample_s;
            while self.pending.front().is_some_and(|(when, _)| *when <= at) {
                if let Some((_, state)) = self.pending.pop_front() {
                    self.shown = state;
                }
            }
            let dt = (at - self.last_t_s).max(0.0);
            self.last_t_s = at;
            let walk = self.profile.drift_logit_per_sqrt_min * (dt / 60.0).sqrt();
            for i in 0..7 {
                let n = self.normal();
                self.drift[i] += walk * n;
            }
            let target = self.target(at);
            let follow =
                if self.profile.smoothing_s > 0.0 { 1.0 - (-dt / self.profile.smoothing_s).exp() } else { 1.0 };
            for (logit, goal) in self.logits.iter_mut().zip(target) {
                *logit += (goal - *logit) * follow;
            }
            let noise = self.profile.noise_logit * (1.0 + 2.0 * self.difficulty);
            let no_face = self.rng.bernoulli(self.profile.no_face_fraction);
            let noisy: [f64; 7] = std::array::from_fn(|i| self.logits[i]);
            let mut noisy = noisy;
            for v in &mut noisy {
                *v += noise * self.normal();
            }
            let max = noisy.iter().copied().fold(f64::MIN, f64::max);
            let exp = noisy.map(|v| (v - max).exp());
            let sum: f64 = exp.iter().sum();
            let probs = EmotionProbs(exp.map(|e| (e / sum) as f32));
            out.push(FaceSample { t_s: at, probs: (!no_face).then_some(probs) });
            self.samples += 1;
            self.next_sample_s = self.samples as f64 * self.period_s;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stream(seed: u64) -> Vec<FaceSample> {
        let mut face = SyntheticFace::new(FaceProfile::default(), 3.0, 0.0, seed).expect("face");
        let mut out = Vec::new();
        for i in 1..=600 {
            let t = f64::from(i) * 0.1;
            let latent = if (20.0..35.0).contains(&t) { LatentState::LostInFog } else { LatentState::InControl };
            out.extend(face.advance(t, latent));
        }
        out
    }

    #[test]
    fn same_seed_same_stream_at_the_configured_rate() {
        let a = stream(3);
        assert_eq!(a, stream(3));
        assert_ne!(a, stream(4));
        assert!((180..=181).contains(&a.len()), "3 Hz over 60 s: {}", a.len());
        for s in a.iter().filter_map(|s| s.probs) {
            assert!((s.0.iter().sum::<f32>() - 1.0).abs() < 1e-4);
        }
    }

    #[test]
    fn fear_rises_after_the_onset_latency_and_falls_after_the_offset() {
        let profile = FaceProfile {
            noise_logit: 0.0,
            drift_logit_per_sqrt_min: 0.0,
            no_face_fraction: 0.0,
            ..FaceProfile::default()
        };
        let mut face = SyntheticFace::new(profile.clone(), 10.0, 0.0, 1).expect("face");
        let fear_at = |face: &mut SyntheticFace, t: f64, latent| {
            face.advance(t, latent).last().and_then(|s| s.probs).map(|p| p.get("fear").unwrap_or(0.0)).unwrap_or(0.0)
        };
        let calm = fear_at(&mut face, 5.0, LatentState::InControl);
        let early = fear_at(&mut face, 5.0 + profile.onset_s * 0.5, LatentState::LostInFog);
        let late = fear_at(&mut face, 10.0, LatentState::LostInFog);
        assert!((early - calm).abs() < 1e-3, "not before the onset latency: {calm} {early}");
        assert!(late > 3.0 * calm, "fear shows when lost: {calm} -> {late}");
        fear_at(&mut face, 20.0, LatentState::InControl);
        let back = fear_at(&mut face, 30.0, LatentState::InControl);
        assert!((back - calm).abs() < 0.01, "and goes: {back} vs {calm}");
    }

    /// Mean fear over the samples of `latent` between `from_s` and `to_s`, noise-free.
    fn mean_fear(profile: FaceProfile, latent: LatentState, from_s: f64, to_s: f64) -> f64 {
        let quiet = FaceProfile { noise_logit: 0.0, drift_logit_per_sqrt_min: 0.0, no_face_fraction: 0.0, ..profile };
        let mut face = SyntheticFace::new(quiet, 3.0, 0.0, 1).expect("face");
        let (mut sum, mut n) = (0.0, 0);
        for i in 1..=(to_s * 10.0) as u32 {
            let t = f64::from(i) * 0.1;
            for s in face.advance(t, latent) {
                if s.t_s >= from_s {
                    sum += f64::from(s.probs.and_then(|p| p.get("fear")).unwrap_or(0.0));
                    n += 1;
                }
            }
        }
        sum / f64::from(n.max(1))
    }

    #[test]
    fn a_near_miss_shows_only_where_the_profile_gives_it_a_shift() {
        let calm = mean_fear(FaceProfile::default(), LatentState::InControl, 5.0, 10.0);
        let unshifted = mean_fear(FaceProfile::default(), LatentState::NearMiss, 5.0, 10.0);
        assert!((unshifted - calm).abs() < 1e-6, "the default near miss shows nothing: {calm} {unshifted}");
        let startled = FaceProfile { near_miss: [0.0, 0.0, 1.5, -0.5, 0.0, 1.0, -0.5], ..FaceProfile::default() };
        let scared = mean_fear(startled, LatentState::NearMiss, 5.0, 10.0);
        assert!(scared > 2.0 * calm, "a startled face fears a near miss: {calm} -> {scared}");
    }

    #[test]
    fn habituation_shrinks_the_same_expression_over_time() {
        let habituating = FaceProfile { habituation_per_min: 0.5, ..FaceProfile::default() };
        let calm = mean_fear(habituating.clone(), LatentState::InControl, 5.0, 10.0);
        let early = mean_fear(habituating.clone(), LatentState::LostInFog, 5.0, 10.0);
        let late = mean_fear(habituating.clone(), LatentState::LostInFog, 235.0, 240.0);
        assert!(early > late && late > calm, "fear fades but stays: {calm} {early} {late}");
        let steady = mean_fear(FaceProfile::default(), LatentState::LostInFog, 235.0, 240.0);
        let steady_early = mean_fear(FaceProfile::default(), LatentState::LostInFog, 5.0, 10.0);
        assert!((steady - steady_early).abs() < 1e-3, "no habituation by default: {steady_early} {steady}");
        let bad = FaceProfile { habituation_per_min: -0.1, ..FaceProfile::default() };
        assert!(
            SyntheticFace::new(bad, 3.0, 0.0, 0).expect_err("negative").to_string().contains("habituation_per_min")
        );
    }

    #[test]
    fn a_bad_profile_names_itself_and_the_field() {
        let bad = FaceProfile { name: "x".into(), no_face_fraction: 1.5, ..FaceProfile::default() };
        let err = SyntheticFace::new(bad, 3.0, 0.0, 0).expect_err("fraction");
        assert!(err.to_string().contains("`x`") && err.to_string().contains("no_face_fraction"), "{err}");
    }
}
