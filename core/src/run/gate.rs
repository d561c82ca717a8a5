//! The per-subject gate (`[learner] gate = "face_predicts_advantage"`): before an evaluation
//! block, the agent asks its own training windows whether the face predicts the person's
//! advantage over the autopilot at all. Without that evidence the stations fly the autopilot
//! instead of the learnt policy, and the results say so (`gated: true`): a face that says nothing
//! must not be read, however confident the critics happen to be after one session.
//!
//! The evidence is every training window the agent gave the person, with the advantage over the
//! autopilot on the same noise that the agent was paid for it (`autopilot_rollout`: both
//! windows with the autopilot flying on after them; `autopilot_relative`: their
//! potential-shaped rewards). A window is given to the person by the agent's reading of the
//! face alone, so among those windows the advantage's mean given the face is the population's:
//! a regression of one on the other is unbiased however the agent chose. The test is held out:
//! a ridge regression of the advantage on the face's log-probabilities (the synthetic faces, like
//! a classifier's logits, move linearly there), fitted on the other folds, predicts each fold's
//! advantages, and within each fold the predictions must rank the windows as they were paid: the
//! held-out predictions and the advantages, each less its fold's mean, must correlate positively
//! (one-sided Student t at `gate_alpha`).
//!
//! The folds are blocks of `BLOCK_WINDOWS` consecutive windows dealt round the folds, so that a
//! fog episode (a few windows, their faces and advantages alike) stays in one fold, while every
//! fold spans the whole session. Contiguous folds were tried first and fail a face that reads
//! perfectly: what the agent gives the person changes as it learns (the first windows are drawn
//! at random, fog among them; the later ones mostly where the face says clear), so only the
//! first fold held the fog windows, and a model fitted without them could not predict them: the
//! tuning set's tune-frowner was shut in 3 of 10 sessions (held-out r = -0.28, -0.15, 0.01)
//! where the learnt policy scored 0.95-1.01. Within-fold means are taken out for the same
//! drift: the folds' mean advantages differ, and a model fitted on the other folds predicts a
//! fold's mean the wrong way round.
//!
//! A shut gate flies the autopilot, the safe controller, not whichever fixed policy the windows
//! favour: a window's advantage does not count what the person's flying leaves for the windows
//! after it, and on the tuning set a face that says nothing had a mean window advantage of +25
//! in a session where always-human scores -1.1 on the normalised scale.
//!
//! What it cannot do is correct the credit it tests: `autopilot_relative`'s potential credits a
//! window with progress the learner's later windows may never cash, and on the paper at study
//! seed 2026 two of stoic's sessions whose evaluations lost 263 and 219 per 1000 steps were
//! paid +26 per window on average and passed (held-out r 0.18 and 0.31).
//!
//! Every sum is a plain loop in a fixed order and the normal equations are solved by a
//! hand-written Cholesky: a linear-algebra crate's kernels choose their instructions by the CPU
//! (matrixmultiply's dispatch), and the verdict must be the same bits on every x86-64 machine.

use crate::wire::protocol::{GateChoice, GateVerdict};

/// Fewer windows the person flew than this: no evidence, gated.
pub const MIN_WINDOWS: usize = 20;
/// Held-out folds of the test.
pub const FOLDS: usize = 5;
/// Consecutive windows kept in one fold: 30 s of play at the paper's 5 s decisions, longer
/// than a fog episode (10-20 s).
pub const BLOCK_WINDOWS: usize = 6;
/// The log-probability of a class the face shows not at all (a softmax in f32 can round to 0).
const LOG_FLOOR: f64 = -13.815_510_557_964_274; // ln(1e-6)
/// Ridge penalty on the standardised features: the seven class log-probabilities are tied by
/// the softmax's normalisation, so the unpenalised normal equations are near singular.
const RIDGE: f64 = 1.0;

/// One window the person flew: the face the agent read and the advantage it was paid for it.
#[derive(Debug, Clone, PartialEq)]
pub struct Evidence {
    pub face: Vec<f32>,
    pub advantage: f64,
}

/// The gate's verdict on `windows` (oldest first).
pub fn verdict(windows: &[Evidence], alpha: f64) -> GateVerdict {
    let n = windows.len();
    let mean_advantage = (n > 0).then(|| windows.iter().map(|w| w.advantage).sum::<f64>() / n as f64);
    let decided = |flies: GateChoice, correlation: Option<f64>, t_statistic: Option<f64>| GateVerdict {
        gated: flies != GateChoice::Learner,
        flies,
        windows: n as u64,
        correlation,
        t_statistic,
        mean_advantage,
        alpha,
        trial_gain_per_1000_steps: None,
    };
    if n < MIN_WINDOWS {
        return decided(GateChoice::Autopilot, None, None);
    }
    let predicted = held_out_predictions(windows);
    let advantages: Vec<f64> = windows.iter().map(|w| w.advantage).collect();
    let Some(r) = within_fold_correlation(&predicted, &advantages) else {
        return decided(GateChoice::Autopilot, None, None);
    };
    // Each fold's mean is fitted away: FOLDS degrees of freedom, and one for the slope.
    let dof = (n - FOLDS - 1) as f64;
    let t = if r >= 1.0 { f64::INFINITY } else { r * dof.sqrt() / (1.0 - r * r).sqrt() };
    let flies = if t > critical_t(alpha, dof) { GateChoice::Learner } else { GateChoice::Autopilot };
    decided(flies, Some(r), Some(t))
}

/// `face_and_trial`: the face test's verdict `face`, shut as well unless the latest training
/// trial (`trial_gain_per_1000_steps`: its reward less the autopilot's flight of the same trial
/// on the same noise) did not lose. No trial measured is no evidence.
pub fn with_trial_check(face: GateVerdict, trial_gain_per_1000_steps: Option<f64>) -> GateVerdict {
    let trial_passes = trial_gain_per_1000_steps.is_some_and(|gain| gain >= 0.0);
    let flies =
        if face.flies == GateChoice::Learner && trial_passes { GateChoice::Learner } else { GateChoice::Autopilot };
    GateVerdict { gated: flies != GateChoice::Learner, flies, trial_gain_per_1000_steps, ..face }
}

/// The one-sided `1 - alpha` quantile of Student's t.
fn critical_t(alpha: f64, dof: f64) -> f64 {
    use statrs::distribution::{ContinuousCDF as _, StudentsT};
    StudentsT::new(0.0, 1.0, dof.max(1.0)).map_or(f64::INFINITY, |t| t.inverse_cdf(1.0 - alpha))
}

/// The fold window `i` is held out in.
fn fold_of(i: usize) -> usize {
    (i / BLOCK_WINDOWS) % FOLDS
}

/// Each window's advantage as predicted by a ridge regression fitted on the other folds.
fn held_out_predictions(windows: &[Evidence]) -> Vec<f64> {
    let features: Vec<Vec<f64>> = windows.iter().map(|w| log_face(&w.face)).collect();
    let mut predicted = vec![0.0; windows.len()];
    for k in 0..FOLDS {
        let train: Vec<(&[f64], f64)> = (0..windows.len())
            .filter(|&i| fold_of(i) != k)
            .map(|i| (features[i].as_slice(), windows[i].advantage))
            .collect();
        let model = Ridge::fit(&train);
        for i in (0..windows.len()).filter(|&i| fold_of(i) == k) {
            predicted[i] = model.predict(&features[i]);
        }
    }
    predicted
}

fn log_face(face: &[f32]) -> Vec<f64> {
    face.iter().map(|p| if *p > 0.0 { f64::from(*p).ln().max(LOG_FLOOR) } else { LOG_FLOOR }).collect()
}

/// A linear model of the advantage on standardised features, with an unpenalised intercept.
struct Ridge {
    mean: Vec<f64>,
    scale: Vec<f64>,
    weights: Vec<f64>,
    intercept: f64,
}

impl Ridge {
    fn fit(train: &[(&[f64], f64)]) -> Self {
        let d = train.first().map_or(0, |(x, _)| x.len());
        let n = train.len().max(1) as f64;
        let mut mean = vec![0.0; d];
        for (x, _) in train {
            for (m, v) in mean.iter_mut().zip(x.iter()) {
                *m += v / n;
            }
        }
        let mut scale = vec![0.0; d];
        for (x, _) in train {
            for ((s, v), m) in scale.iter_mut().zip(x.iter()).zip(&mean) {
                *s += (v - m).powi(2) / n;
            }
        }
        // A feature that never moved carries nothing: standardise it to 0, not to infinity.
        let scale: Vec<f64> = scale.iter().map(|v| if *v > 1e-12 { v.sqrt() } else { f64::INFINITY }).collect();
        let intercept = train.iter().map(|(_, a)| a).sum::<f64>() / n;
        let mut gram = vec![vec![0.0; d]; d];
        let mut moment = vec![0.0; d];
        for (x, advantage) in train {
            let z: Vec<f64> = x.iter().zip(&mean).zip(&scale).map(|((v, m), s)| (v - m) / s).collect();
            for i in 0..d {
                moment[i] += z[i] * (advantage - intercept);
                for j in 0..=i {
                    gram[i][j] += z[i] * z[j];
                }
            }
        }
        for (i, row) in gram.iter_mut().enumerate() {
            row[i] += RIDGE;
        }
        let weights = cholesky_solve(&gram, &moment);
        Self { mean, scale, weights, intercept }
    }

    fn predict(&self, x: &[f64]) -> f64 {
        let mut y = self.intercept;
        for (((v, m), s), w) in x.iter().zip(&self.mean).zip(&self.scale).zip(&self.weights) {
            y += (v - m) / s * w;
        }
        y
    }
}

/// Solves `a x = b` for a symmetric positive definite `a` of which the lower triangle is read.
fn cholesky_solve(a: &[Vec<f64>], b: &[f64]) -> Vec<f64> {
    let d = b.len();
    let mut l = vec![vec![0.0; d]; d];
    for i in 0..d {
        for j in 0..=i {
            let sum = l[i][..j].iter().zip(&l[j][..j]).fold(a[i][j], |s, (x, y)| s - x * y);
            l[i][j] = if i == j { sum.max(f64::MIN_POSITIVE).sqrt() } else { sum / l[j][j] };
        }
    }
    let mut y = vec![0.0; d];
    for i in 0..d {
        y[i] = l[i][..i].iter().zip(&y[..i]).fold(b[i], |s, (x, v)| s - x * v) / l[i][i];
    }
    let mut x = vec![0.0; d];
    for i in (0..d).rev() {
        x[i] = (i + 1..d).fold(y[i], |s, k| s - l[k][i] * x[k]) / l[i][i];
    }
    x
}

/// Pearson's correlation of `a` and `b` after each fold's own means are taken out; `None` when
/// either side does not vary within the folds.
fn within_fold_correlation(a: &[f64], b: &[f64]) -> Option<f64> {
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for k in 0..FOLDS {
        let members: Vec<usize> = (0..a.len()).filter(|&i| fold_of(i) == k).collect();
        if members.is_empty() {
            continue;
        }
        let size = members.len() as f64;
        let ma = members.iter().map(|&i| a[i]).sum::<f64>() / size;
        let mb = members.iter().map(|&i| b[i]).sum::<f64>() / size;
        for &i in &members {
            sab += (a[i] - ma) * (b[i] - mb);
            saa += (a[i] - ma).powi(2);
            sbb += (b[i] - mb).powi(2);
        }
    }
    (saa > 0.0 && sbb > 0.0).then(|| (sab / (saa * sbb).sqrt()).clamp(-1.0, 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use blendlab_env::rng::Rng;

    /// `n` windows of a face drawn as a softmax of standard normal logits (as the synthetic
    /// faces are), the advantage `signal` per unit of the first class's logit plus noise, the
    /// person better than the autopilot on average by `offset`.
    fn windows(n: usize, signal: f64, offset: f64, seed: u64) -> Vec<Evidence> {
        let mut rng = Rng::new(seed);
        (0..n)
            .map(|_| {
                let logits: Vec<f64> = (0..7).map(|_| rng.normal()).collect();
                let total: f64 = logits.iter().map(|z| z.exp()).sum();
                let face: Vec<f32> = logits.iter().map(|z| (z.exp() / total) as f32).collect();
                let advantage = signal * logits[0] + offset + rng.normal() * 10.0;
                Evidence { face, advantage }
            })
            .collect()
    }

    #[test]
    fn a_face_that_predicts_the_advantage_opens_the_gate() {
        let v = verdict(&windows(150, 20.0, -5.0, 1), 0.05);
        assert!(!v.gated, "{v:?}");
        assert_eq!(v.flies, GateChoice::Learner);
        assert!(v.correlation.is_some_and(|r| r > 0.5), "{v:?}");
        assert_eq!(v.windows, 150);
    }

    #[test]
    fn a_face_that_says_nothing_keeps_the_autopilot() {
        // Over many sessions the gate opens for a face without signal at about alpha.
        let opened = (0..200).filter(|s| !verdict(&windows(120, 0.0, -30.0, 100 + s), 0.05).gated).count();
        assert!(opened <= 20, "{opened} of 200 sessions without signal opened the gate");
        // A person who looks better window by window still leaves the autopilot flying: a window's
        // advantage does not count what it leaves for the next.
        for offset in [-30.0, 30.0] {
            let v = verdict(&windows(120, 0.0, offset, 7), 0.05);
            assert!(v.gated && v.flies == GateChoice::Autopilot, "{v:?}");
            assert!(v.mean_advantage.is_some_and(|m| (m - offset).abs() < 5.0), "{v:?}");
        }
    }

    /// The agent gives the person ever clearer windows as it learns, so the folds' mean
    /// advantages climb; a face that reads well within each fold must still open the gate.
    #[test]
    fn a_drifting_mean_across_folds_does_not_shut_a_face_that_reads() {
        let mut w = windows(150, 20.0, 0.0, 5);
        for (i, e) in w.iter_mut().enumerate() {
            e.advantage += i as f64 * 0.8 - 60.0;
        }
        let v = verdict(&w, 0.05);
        assert!(!v.gated, "{v:?}");
    }

    /// What the agent does to its own evidence: at first it gives the person windows at random,
    /// fog among them, and then almost only clear ones, where the face no longer varies with
    /// the advantage. The early fog windows must still count, in every fold.
    #[test]
    fn a_face_read_only_while_the_agent_explored_still_opens_the_gate() {
        let mut w = windows(40, 20.0, 0.0, 21);
        w.extend(windows(100, 0.0, 40.0, 22));
        let v = verdict(&w, 0.1);
        assert!(!v.gated, "{v:?}");
    }

    #[test]
    fn too_few_windows_are_no_evidence() {
        let v = verdict(&windows(MIN_WINDOWS - 1, 50.0, 10.0, 3), 0.05);
        assert!(v.gated && v.correlation.is_none() && v.flies == GateChoice::Autopilot, "{v:?}");
        let none = verdict(&[], 0.05);
        assert!(none.gated && none.mean_advantage.is_none() && none.flies == GateChoice::Autopilot);
    }

    #[test]
    fn the_verdict_is_a_function_of_the_windows() {
        let w = windows(90, 5.0, 0.0, 11);
        assert_eq!(verdict(&w, 0.05), verdict(&w, 0.05));
        // Ridge on a relation linear in the log-probabilities recovers it: the held-out
        // predictions track it.
        let exact: Vec<Evidence> = windows(60, 1.0, 0.0, 12)
            .into_iter()
            .map(|mut e| {
                e.advantage = f64::from(e.face[0]).ln() * 100.0 - f64::from(e.face[3]).ln() * 50.0;
                e
            })
            .collect();
        let v = verdict(&exact, 0.05);
        assert!(v.correlation.is_some_and(|r| r > 0.95), "{v:?}");
    }

    #[test]
    fn a_trial_that_lost_to_the_autopilot_shuts_a_gate_the_face_opened() {
        let open = verdict(&windows(150, 20.0, -5.0, 1), 0.05);
        assert!(!open.gated);
        let kept = with_trial_check(open.clone(), Some(12.5));
        assert!(!kept.gated && kept.flies == GateChoice::Learner, "{kept:?}");
        assert_eq!(kept.trial_gain_per_1000_steps, Some(12.5));
        assert_eq!(kept.correlation, open.correlation, "the face test's figures stay");
        assert!(with_trial_check(open.clone(), Some(0.0)).flies == GateChoice::Learner, "a tie is not a loss");
        for gain in [Some(-0.5), None, Some(f64::NAN)] {
            let shut = with_trial_check(open.clone(), gain);
            assert!(shut.gated && shut.flies == GateChoice::Autopilot, "{gain:?}: {shut:?}");
        }
        // A trial that gained opens nothing the face test shut.
        let blank = verdict(&windows(120, 0.0, -30.0, 7), 0.05);
        assert!(with_trial_check(blank, Some(80.0)).gated);
    }
}
