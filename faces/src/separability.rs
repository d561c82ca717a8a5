//! How well a face tells fog from clear: the held-out AUC of a logistic classifier on the seven
//! log-probabilities, trained on the first half of a session and scored on the second. An AUC
//! of 0.5 is a face that shows nothing; 1.0 one that always shows it.

use blendlab_rng::Rng;
use serde::Serialize;

use crate::synthetic_face::{FaceProfile, FaceProfileError, LatentState, SyntheticFace};

/// Area under the ROC curve of `scores` for `labels` (Mann-Whitney, ties counted half).
pub fn auc(scores: &[f64], labels: &[bool]) -> f64 {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    let mut ranks = vec![0.0; scores.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && scores[order[j + 1]] == scores[order[i]] {
            j += 1;
        }
        let rank = (i + j) as f64 / 2.0 + 1.0;
        for k in i..=j {
            ranks[order[k]] = rank;
        }
        i = j + 1;
    }
    let positives = labels.iter().filter(|l| **l).count() as f64;
    let negatives = labels.len() as f64 - positives;
    if positives == 0.0 || negatives == 0.0 {
        return 0.5;
    }
    let rank_sum: f64 = ranks.iter().zip(labels).filter(|(_, l)| **l).map(|(r, _)| r).sum();
    (rank_sum - positives * (positives + 1.0) / 2.0) / (positives * negatives)
}

/// Logistic regression by full-batch gradient descent on standardised features.
#[derive(Debug, Clone)]
pub struct Logistic {
    mean: Vec<f64>,
    std: Vec<f64>,
    weights: Vec<f64>,
    bias: f64,
}

impl Logistic {
    pub fn fit(features: &[Vec<f64>], labels: &[bool]) -> Self {
        let dim = features.first().map_or(0, Vec::len);
        let n = features.len().max(1) as f64;
        let mean: Vec<f64> = (0..dim).map(|d| features.iter().map(|f| f[d]).sum::<f64>() / n).collect();
        let std: Vec<f64> = (0..dim)
            .map(|d| (features.iter().map(|f| (f[d] - mean[d]).powi(2)).sum::<f64>() / n).sqrt().max(1e-9))
            .collect();
        let mut model = Self { mean, std, weights: vec![0.0; dim], bias: 0.0 };
        let x: Vec<Vec<f64>> = features.iter().map(|f| model.standardise(f)).collect();
        for _ in 0..400 {
            let mut grad = vec![0.0; dim];
            let mut grad_bias = 0.0;
            for (xi, &yi) in x.iter().zip(labels) {
                let err = model.probability_standardised(xi) - if yi { 1.0 } else { 0.0 };
                for d in 0..dim {
                    grad[d] += err * xi[d] / n;
                }
                grad_bias += err / n;
            }
            for (w, g) in model.weights.iter_mut().zip(&grad) {
                *w -= 0.5 * (g + 1e-3 * *w);
            }
            model.bias -= 0.5 * grad_bias;
        }
        model
    }

    fn standardise(&self, f: &[f64]) -> Vec<f64> {
        f.iter().zip(&self.mean).zip(&self.std).map(|((v, m), s)| (v - m) / s).collect()
    }

    fn probability_standardised(&self, x: &[f64]) -> f64 {
        let z: f64 = self.bias + x.iter().zip(&self.weights).map(|(a, b)| a * b).sum::<f64>();
        1.0 / (1.0 + (-z).exp())
    }

    pub fn probability(&self, f: &[f64]) -> f64 {
        self.probability_standardised(&self.standardise(f))
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Separability {
    pub auc: f64,
    pub train_samples: usize,
    pub test_samples: usize,
}

/// A session of `minutes` with fog on and off in turns (on 10-20 s, off 10-30 s, the paper's
/// pattern), the face sampled at `rate_hz`; the held-out AUC of fog-on vs fog-off samples.
pub fn face_separability(
    profile: &FaceProfile,
    rate_hz: f64,
    difficulty: f64,
    minutes: f64,
    seed: u64,
) -> Result<Separability, FaceProfileError> {
    let mut face = SyntheticFace::new(profile.clone(), rate_hz, difficulty, seed)?;
    let mut schedule = Rng::derived(seed, 0x5E9A);
    let (mut t, end) = (0.0, minutes * 60.0);
    let (mut features, mut labels) = (Vec::new(), Vec::new());
    let mut fog = false;
    while t < end {
        let length = if fog { schedule.uniform(10.0, 20.0) } else { schedule.uniform(10.0, 30.0) };
        let until = (t + length).min(end);
        let latent = if fog { LatentState::LostInFog } else { LatentState::InControl };
        // Step the face at 10 Hz so that state changes land between samples.
        while t < until {
            t = (t + 0.1).min(until);
            for sample in face.advance(t, latent) {
                if let Some(probs) = sample.probs {
                    features.push(probs.0.iter().map(|p| f64::from(p.max(1e-7)).ln()).collect());
                    labels.push(fog);
                }
            }
        }
        fog = !fog;
    }
    let split = features.len() / 2;
    let model = Logistic::fit(&features[..split], &labels[..split]);
    let scores: Vec<f64> = features[split..].iter().map(|f| model.probability(f)).collect();
    Ok(Separability { auc: auc(&scores, &labels[split..]), train_samples: split, test_samples: features.len() - split })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auc_is_the_probability_a_positive_outranks_a_negative() {
        assert_eq!(auc(&[0.1, 0.2, 0.8, 0.9], &[false, false, true, true]), 1.0);
        assert_eq!(auc(&[0.9, 0.8, 0.2, 0.1], &[false, false, true, true]), 0.0);
        assert_eq!(auc(&[0.5, 0.5], &[false, true]), 0.5);
        assert!((auc(&[0.1, 0.6, 0.4, 0.9], &[false, false, true, true]) - 0.75).abs() < 1e-12);
    }

    #[test]
    fn a_face_that_shows_nothing_is_not_separable_and_a_vivid_one_is() {
        let blank = FaceProfile { expressiveness: 0.0, ..FaceProfile::default() };
        let s = face_separability(&blank, 3.0, 0.0, 10.0, 1).expect("blank");
        assert!((s.auc - 0.5).abs() < 0.08, "{s:?}");
        let vivid = FaceProfile { expressiveness: 2.0, noise_logit: 0.1, ..FaceProfile::default() };
        let s = face_separability(&vivid, 3.0, 0.0, 10.0, 1).expect("vivid");
        assert!(s.auc > 0.9, "{s:?}");
        let harder = face_separability(&vivid, 3.0, 0.8, 10.0, 1).expect("difficulty");
        assert!(harder.auc < s.auc, "the difficulty knob makes it harder: {harder:?} vs {s:?}");
    }
}
