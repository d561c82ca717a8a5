//! The value of a lander's state to a pilot who can see it: the potential Φ of the learner's
//! shaped reward ([`super::LearningSignal::PotentialShaped`]).
//!
//! Φ(s) is the differential value of `s` under a seeing pilot in clear weather: the expected sum
//! of `r - ρ` over the rest of the lander's flight, where ρ is that pilot's reward per step in
//! continuous play. A lander about to touch down gently is worth its +100 and what is left of
//! the approach; a lander high up and tumbling is worth less than a fresh one. It is a small
//! ReLU network fitted in simulation ([`super::fit`]) on the tuning profiles' pilots, committed
//! as `core/profiles/lander-potential.json` with how it was made, and evaluated here in `f64`
//! in a fixed order, so every station computes the same bits on every platform (Rust never
//! contracts to FMA, and no library call is involved).

use blendlab_env::DisturbanceKind;
use serde::{Deserialize, Serialize};

pub const POTENTIAL_FORMAT_VERSION: u32 = 1;
/// The committed potentials (`blendlab subjects fit-potential`): at the paper's 10 steps/s, and
/// at Gymnasium's 50 (the human station's rate), both under the default fog with 50-step
/// decisions.
pub const BUILTIN_POTENTIALS: [(&str, &str); 2] = [
    ("core/profiles/lander-potential.json", include_str!("../../profiles/lander-potential.json")),
    ("core/profiles/lander-potential-50hz.json", include_str!("../../profiles/lander-potential-50hz.json")),
];

/// The lander's observation: x, y, vx, vy, angle, angular velocity, left and right contact.
pub const LANDER_OBS_DIM: usize = 8;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DenseLayer {
    /// `[outputs][inputs]`, as `nn.Linear` stores it.
    pub weight: Vec<Vec<f64>>,
    pub bias: Vec<f64>,
}

/// How a potential was made: enough to make it again and to judge it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PotentialProvenance {
    /// The command that reproduces the file.
    pub command: String,
    /// The pilots it was fitted on (profile names) and the file they came from.
    pub profiles: Vec<String>,
    pub profiles_file: String,
    pub seed: u64,
    /// ρ: the seeing pilots' standard reward per step in continuous clear play.
    pub reward_rate_per_step: f64,
    /// States the network was fitted on, and the held-out ones it was scored on.
    pub samples: usize,
    pub held_out_samples: usize,
    /// Coefficient of determination of the differential return-to-go on the held-out states
    /// (single Monte Carlo returns: their own noise bounds it well below 1).
    pub held_out_r2: f64,
    /// The same over the held-out decision instants alone (the states shaping evaluates).
    pub held_out_r2_decision_states: f64,
    /// Held-out states in tenths by predicted Φ: `[mean Φ, mean return]` of each.
    #[serde(default)]
    pub held_out_calibration: Vec<[f64; 2]>,
    /// What the settings of the fit were, as JSON.
    pub settings: serde_json::Value,
}

/// The game a potential values states of: a study of another rate, disturbance or decision
/// period needs a potential of its own (the pilots' delays are seconds, the fog's spells are
/// seconds, and the oracle decides every period).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FittedFor {
    pub steps_per_s: f64,
    pub disturbance: DisturbanceKind,
    pub decision_period_steps: u32,
    /// Who flies on from a state in the rollouts that value it.
    pub continuation: Continuation,
}

/// Who flies on from a state in the rollouts that value it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Continuation {
    /// A fresh pilot who can see, in clear weather from then on.
    SeeingPilot,
    /// The same game on (its disturbance and its pilot's state), the oracle deciding every
    /// window: the person flies unless lost, as a good blend does.
    Oracle,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LanderPotential {
    pub format_version: u32,
    pub fitted_for: FittedFor,
    /// The network's output times this is Φ, in standard reward.
    pub output_scale: f64,
    pub layers: Vec<DenseLayer>,
    pub provenance: PotentialProvenance,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PotentialError {
    #[error("{source_name}: {reason}")]
    Invalid { source_name: String, reason: String },
}

impl LanderPotential {
    /// The committed potential at the paper's 10 steps/s.
    pub fn builtin() -> Result<Self, PotentialError> {
        let (name, text) = BUILTIN_POTENTIALS[0];
        Self::parse(text, &format!("{name} (built in)"))
    }

    /// The committed potential fitted for `wanted`'s rate, disturbance and decision period, if
    /// there is one.
    pub fn builtin_for(
        steps_per_s: f64,
        disturbance: DisturbanceKind,
        decision_period_steps: u32,
    ) -> Result<Option<Self>, PotentialError> {
        for (name, text) in BUILTIN_POTENTIALS {
            let p = Self::parse(text, &format!("{name} (built in)"))?;
            if p.fits(steps_per_s, disturbance, decision_period_steps).is_none() {
                return Ok(Some(p));
            }
        }
        Ok(None)
    }

    /// Why this potential does not value a study of this rate, disturbance and decision period
    /// (`None`: it does).
    pub fn fits(&self, steps_per_s: f64, disturbance: DisturbanceKind, decision_period_steps: u32) -> Option<String> {
        let f = &self.fitted_for;
        if (f.steps_per_s - steps_per_s).abs() > 1e-9 {
            Some(format!("{} steps/s, the study runs at {steps_per_s}", f.steps_per_s))
        } else if f.disturbance != disturbance {
            Some(format!("the {:?} disturbance, the study trains under {disturbance:?}", f.disturbance))
        } else if f.decision_period_steps != decision_period_steps {
            Some(format!("{}-step decisions, the study's are {decision_period_steps}", f.decision_period_steps))
        } else {
            None
        }
    }

    pub fn load(path: &std::path::Path) -> Result<Self, PotentialError> {
        let text = std::fs::read_to_string(path).map_err(|e| PotentialError::Invalid {
            source_name: path.display().to_string(),
            reason: format!("cannot read it: {e}"),
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    pub fn parse(text: &str, source_name: &str) -> Result<Self, PotentialError> {
        let fail = |reason: String| PotentialError::Invalid { source_name: source_name.into(), reason };
        let potential: Self = serde_json::from_str(text).map_err(|e| fail(e.to_string()))?;
        potential.validate().map_err(fail)?;
        Ok(potential)
    }

    /// Shapes that chain from the lander's 8 observations to one value, every number finite.
    fn validate(&self) -> Result<(), String> {
        if self.format_version != POTENTIAL_FORMAT_VERSION {
            return Err(format!(
                "format_version {} (this build reads {POTENTIAL_FORMAT_VERSION})",
                self.format_version
            ));
        }
        let rate = self.fitted_for.steps_per_s;
        if !(rate.is_finite() && rate > 0.0) {
            return Err(format!("fitted_for.steps_per_s = {rate} must be positive"));
        }
        if !(self.output_scale.is_finite() && self.output_scale > 0.0) {
            return Err(format!("output_scale = {} must be positive", self.output_scale));
        }
        let mut width = LANDER_OBS_DIM;
        for (i, layer) in self.layers.iter().enumerate() {
            if layer.weight.is_empty() || layer.weight.len() != layer.bias.len() {
                return Err(format!("layer {i}: {} weight rows for {} biases", layer.weight.len(), layer.bias.len()));
            }
            if let Some(row) = layer.weight.iter().position(|r| r.len() != width) {
                return Err(format!("layer {i}: row {row} has {} inputs, {width} expected", layer.weight[row].len()));
            }
            if layer.weight.iter().flatten().chain(&layer.bias).any(|v| !v.is_finite()) {
                return Err(format!("layer {i}: a value is not finite"));
            }
            width = layer.bias.len();
        }
        if self.layers.is_empty() || width != 1 {
            return Err(format!("the network must end in one output, not {width}"));
        }
        Ok(())
    }

    /// Φ(s), in standard reward.
    pub fn value(&self, obs: &[f32; LANDER_OBS_DIM]) -> f64 {
        let mut h: Vec<f64> = obs.iter().map(|&v| f64::from(v)).collect();
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer
                .weight
                .iter()
                .zip(&layer.bias)
                .map(|(row, b)| {
                    let z = row.iter().zip(&h).fold(*b, |acc, (w, x)| acc + w * x);
                    if i < last { z.max(0.0) } else { z }
                })
                .collect();
        }
        h[0] * self.output_scale
    }

    /// A short fingerprint of the network (FNV-1a over its numbers' bits): which potential a
    /// result was shaped with, in its provenance.
    pub fn fingerprint(&self) -> String {
        let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
        let numbers = self.layers.iter().flat_map(|l| l.weight.iter().flatten().chain(&l.bias));
        for v in numbers.chain([&self.fitted_for.steps_per_s, &self.output_scale]) {
            for byte in v.to_bits().to_le_bytes() {
                hash ^= u64::from(byte);
                hash = hash.wrapping_mul(0x0100_0000_01b3);
            }
        }
        format!("{hash:016x}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> LanderPotential {
        LanderPotential {
            format_version: POTENTIAL_FORMAT_VERSION,
            fitted_for: FittedFor {
                steps_per_s: 10.0,
                disturbance: DisturbanceKind::Fog,
                decision_period_steps: 50,
                continuation: Continuation::Oracle,
            },
            output_scale: 100.0,
            layers: vec![
                DenseLayer { weight: vec![vec![1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]; 2], bias: vec![0.0, 0.5] },
                DenseLayer { weight: vec![vec![2.0, -1.0]], bias: vec![0.25] },
            ],
            provenance: PotentialProvenance {
                command: "test".into(),
                profiles: vec![],
                profiles_file: String::new(),
                seed: 0,
                reward_rate_per_step: 0.0,
                samples: 0,
                held_out_samples: 0,
                held_out_r2: 0.0,
                held_out_r2_decision_states: 0.0,
                held_out_calibration: Vec::new(),
                settings: serde_json::Value::Null,
            },
        }
    }

    #[test]
    fn the_forward_pass_is_relu_then_linear() {
        let p = tiny();
        // x - y = 0.5: hidden [0.5, 1.0], out 2*0.5 - 1.0 + 0.25 = 0.25, times 100.
        let obs = [1.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(p.value(&obs), 25.0);
        // x - y = -1: both hidden units' inputs below zero but the second's bias: [0, 0] -> 0.25.
        let obs = [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(p.value(&obs), 25.0);
        let obs = [0.0, 0.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(p.value(&obs), 100.0 * (0.25 - 0.25));
    }

    #[test]
    fn bad_files_are_refused_naming_what_is_wrong() {
        let mut p = tiny();
        p.layers[1].weight[0].push(1.0);
        let text = serde_json::to_string(&p).expect("json");
        let err = LanderPotential::parse(&text, "x.json").expect_err("a row too long");
        assert!(err.to_string().contains("x.json: layer 1: row 0 has 3 inputs, 2 expected"), "{err}");
        let mut p = tiny();
        p.layers[0].bias[0] = f64::NAN;
        assert!(p.validate().expect_err("NaN").contains("layer 0: a value is not finite"));
        let err = LanderPotential::parse("{}", "z.json").expect_err("empty");
        assert!(err.to_string().starts_with("z.json: missing field"), "{err}");
    }

    #[test]
    fn the_committed_potential_is_fitted_for_the_papers_protocol_and_follows_its_returns() {
        let p = LanderPotential::builtin().expect("the committed potential");
        let fitted = &p.fitted_for;
        assert_eq!(
            (fitted.steps_per_s, fitted.disturbance, fitted.decision_period_steps),
            (10.0, DisturbanceKind::Fog, 50)
        );
        assert_eq!(fitted.continuation, Continuation::Oracle);
        assert!(p.provenance.profiles.iter().all(|name| name.starts_with("tune-")), "tuning pilots only");
        // Held out: the returns rise with the prediction, tenth by tenth, and each tenth's mean
        // return is near its mean prediction.
        let c = &p.provenance.held_out_calibration;
        assert_eq!(c.len(), 10, "{c:?}");
        assert!(c.windows(2).all(|w| w[1][0] > w[0][0]) && c.last().expect("top")[1] > c[0][1] + 50.0, "{c:?}");
        for [predicted, returned] in c {
            assert!((predicted - returned).abs() < 20.0, "a tenth predicted {predicted} returned {returned}: {c:?}");
        }
        // Resting on its legs is worth more than tumbling low and fast.
        let resting = p.value(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0]);
        let tumbling = p.value(&[0.3, 0.15, 0.5, -1.2, 0.8, 0.5, 0.0, 0.0]);
        assert!(resting > tumbling + 50.0, "resting {resting}, tumbling {tumbling}");
    }

    #[test]
    fn every_committed_potential_is_found_for_what_it_was_fitted_for() {
        for rate in [10.0, 50.0] {
            let p = LanderPotential::builtin_for(rate, DisturbanceKind::Fog, 50).expect("parses").expect("built in");
            assert_eq!(p.fitted_for.steps_per_s, rate);
            // Tenth by tenth, the held-out returns rise with the prediction.
            let c = &p.provenance.held_out_calibration;
            assert!(c.windows(2).all(|w| w[1][0] > w[0][0] && w[1][1] > w[0][1] - 5.0), "{rate}: {c:?}");
        }
        assert!(LanderPotential::builtin_for(20.0, DisturbanceKind::Fog, 50).expect("parses").is_none());
        assert!(LanderPotential::builtin_for(10.0, DisturbanceKind::Blur, 50).expect("parses").is_none());
        assert!(LanderPotential::builtin_for(10.0, DisturbanceKind::Fog, 25).expect("parses").is_none());
    }

    #[test]
    fn the_fingerprint_follows_the_numbers() {
        let (a, mut b) = (tiny(), tiny());
        assert_eq!(a.fingerprint(), b.fingerprint());
        b.layers[0].weight[1][0] = 1.0 + f64::EPSILON;
        assert_ne!(a.fingerprint(), b.fingerprint());
    }
}
