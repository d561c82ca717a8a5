//! The intervals every figure is reported with: Student-t means over one source of variance
//! (evaluation trials), and over two crossed ones (learner seeds x evaluation trials: every seed
//! flies the same trials, so a seed's score on them is itself an estimate).

use serde::{Deserialize, Serialize};

/// What an interval is over: how many learner seeds and evaluation trials stand behind it (0:
/// not a source of this interval's variance).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Over {
    pub learner_seeds: usize,
    pub evaluation_trials: usize,
}

/// Mean with a 95% confidence interval (Student's t).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub mean: f64,
    /// Half-width of the 95% interval.
    pub ci95: f64,
    /// Values behind it (seeds x trials for a crossed estimate).
    pub n: usize,
    /// What the interval is over; absent in results written before intervals said.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub over: Option<Over>,
}

/// The two-sided 95% quantile of Student's t with `dof` degrees of freedom.
pub fn t95(dof: usize) -> f64 {
    t95_fractional(dof as f64)
}

fn t95_fractional(dof: f64) -> f64 {
    use statrs::distribution::{ContinuousCDF as _, StudentsT};
    StudentsT::new(0.0, 1.0, dof.max(1.0)).map_or(f64::NAN, |t| t.inverse_cdf(0.975))
}

fn mean_of(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len().max(1) as f64
}

/// The sample variance (n - 1).
fn variance(values: &[f64]) -> f64 {
    let mean = mean_of(values);
    values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (values.len().max(2) - 1) as f64
}

/// The mean of independent values and its interval (infinite with fewer than two).
pub fn estimate(values: &[f64]) -> Estimate {
    let n = values.len();
    let mean = mean_of(values);
    if n < 2 {
        return Estimate { mean, ci95: f64::INFINITY, n, over: None };
    }
    Estimate { mean, ci95: t95(n - 1) * (variance(values) / n as f64).sqrt(), n, over: None }
}

/// [`estimate`] over evaluation trials.
pub fn over_trials(values: &[f64]) -> Estimate {
    Estimate { over: Some(Over { learner_seeds: 0, evaluation_trials: values.len() }), ..estimate(values) }
}

/// The mean of a seeds x trials table (`cells[seed][trial]`, every seed on the same trials) and
/// an interval that counts both sources: the variance of the seeds' means over the seeds plus
/// that of the trials' means over the trials (the two-way random-effects variance of the grand
/// mean with the interaction counted twice, so a little wide), with Welch-Satterthwaite's degrees
/// of freedom. With one seed it is the trials' interval, with one trial the seeds'.
pub fn crossed(cells: &[Vec<f64>]) -> Estimate {
    let seeds = cells.len();
    let trials = cells.iter().map(Vec::len).min().unwrap_or(0);
    let over = Some(Over { learner_seeds: seeds, evaluation_trials: trials });
    if seeds == 0 || trials == 0 {
        return Estimate { mean: f64::NAN, ci95: f64::INFINITY, n: 0, over };
    }
    let seed_means: Vec<f64> = cells.iter().map(|row| mean_of(&row[..trials])).collect();
    let trial_means: Vec<f64> =
        (0..trials).map(|t| cells.iter().map(|row| row[t]).sum::<f64>() / seeds as f64).collect();
    let mean = mean_of(&seed_means);
    let part = |means: &[f64]| if means.len() < 2 { 0.0 } else { variance(means) / means.len() as f64 };
    let (v_seeds, v_trials) = (part(&seed_means), part(&trial_means));
    let v = v_seeds + v_trials;
    let n = seeds * trials;
    if seeds < 2 && trials < 2 {
        return Estimate { mean, ci95: f64::INFINITY, n, over };
    }
    let term = |v: f64, k: usize| if k < 2 { 0.0 } else { v * v / (k - 1) as f64 };
    let dof = v * v / (term(v_seeds, seeds) + term(v_trials, trials)).max(f64::MIN_POSITIVE);
    let ci95 = if v == 0.0 { 0.0 } else { t95_fractional(dof) * v.sqrt() };
    Estimate { mean, ci95, n, over }
}

/// A ratio of paired means, `mean(numerator) / mean(denominator)` over a seeds x trials table of
/// numerators and one denominator per trial (every seed flies the same trials), with its
/// interval by the delta method: [`crossed`] over the linearised cells
/// `(numerator - ratio * denominator) / mean(denominator)`. A normalised score is such a ratio
/// (the learner's gain over the floor against the oracle's, trial by trial): a trial with more
/// fog gives both more room, and the interval of the ratio counts that once, not twice.
pub fn crossed_ratio(numerators: &[Vec<f64>], denominators: &[f64]) -> Estimate {
    let trials = numerators.iter().map(Vec::len).min().unwrap_or(0).min(denominators.len());
    let cells: Vec<Vec<f64>> = numerators.iter().map(|row| row[..trials].to_vec()).collect();
    let d_mean = mean_of(&denominators[..trials]);
    let n_mean = crossed(&cells).mean;
    let ratio = n_mean / d_mean;
    let linear: Vec<Vec<f64>> =
        cells.iter().map(|row| row.iter().zip(denominators).map(|(n, d)| (n - ratio * d) / d_mean).collect()).collect();
    Estimate { mean: ratio, ..crossed(&linear) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intervals_use_student_t() {
        let e = estimate(&[1.0, 2.0, 3.0]);
        assert!((e.mean - 2.0).abs() < 1e-12);
        assert!((e.ci95 - t95(2) * (1.0 / 3.0_f64).sqrt()).abs() < 1e-12, "{e:?}");
        assert!(estimate(&[5.0]).ci95.is_infinite());
        // The printed tables' values, and past 30 degrees of freedom where a table stops.
        for (dof, table) in [(1, 12.706), (2, 4.303), (10, 2.228), (30, 2.042), (39, 2.023), (120, 1.980)] {
            assert!((t95(dof) - table).abs() < 5e-4, "t95({dof}) = {} against {table}", t95(dof));
        }
    }

    #[test]
    fn a_crossed_interval_counts_both_sources() {
        // Seeds differ by a constant, trials by another: each source alone gives a narrower
        // interval than both together, and the mean is the table's.
        let seeds = [0.0, 1.0, 2.0];
        let trials = [10.0, -10.0, 5.0, -5.0];
        let cells: Vec<Vec<f64>> = seeds.iter().map(|s| trials.iter().map(|t| s + t).collect()).collect();
        let both = crossed(&cells);
        assert!((both.mean - 1.0).abs() < 1e-12, "{both:?}");
        assert_eq!(both.over, Some(Over { learner_seeds: 3, evaluation_trials: 4 }));
        // The variance of the mean is the seeds' plus the trials' (1/3 + 250/12), with
        // Welch-Satterthwaite's degrees of freedom: more than either source's alone, so the
        // half-width need not exceed each one's, but the variance must.
        let (v_seeds, v_trials): (f64, f64) = (1.0 / 3.0, 250.0 / 12.0);
        let dof = (v_seeds + v_trials).powi(2) / (v_seeds * v_seeds / 2.0 + v_trials * v_trials / 3.0);
        let expected = t95_fractional(dof) * (v_seeds + v_trials).sqrt();
        assert!((both.ci95 - expected).abs() < 1e-9, "{both:?} against {expected}");
        assert!(dof > 3.0 && (both.ci95 / t95_fractional(dof)).powi(2) > v_seeds.max(v_trials));
        // One seed: the trials' own interval; one trial: the seeds'.
        let one_seed = crossed(&cells[..1]);
        assert!((one_seed.ci95 - estimate(&cells[0]).ci95).abs() < 1e-12, "{one_seed:?}");
        let one_trial: Vec<Vec<f64>> = cells.iter().map(|r| r[..1].to_vec()).collect();
        let firsts: Vec<f64> = cells.iter().map(|r| r[0]).collect();
        assert!((crossed(&one_trial).ci95 - estimate(&firsts).ci95).abs() < 1e-12);
        // Nothing varies: a zero-width interval, not a NaN.
        assert_eq!(crossed(&[vec![2.0, 2.0], vec![2.0, 2.0]]).ci95, 0.0);
    }

    #[test]
    fn a_ratio_whose_parts_move_together_is_known_closely() {
        // A learner at 90% of the oracle on every trial, whatever the trial's own room: the
        // ratio is 0.9 with almost no doubt, while its numerator alone varies widely.
        let room = [100.0, 300.0, 50.0, 250.0, 180.0];
        let learner: Vec<Vec<f64>> = (0..3).map(|s| room.iter().map(|r| 0.9 * r + f64::from(s)).collect()).collect();
        let ratio = crossed_ratio(&learner, &room);
        assert!((ratio.mean - (0.9 + 1.0 / 176.0)).abs() < 1e-9, "{ratio:?}");
        assert!(ratio.ci95 < 0.02, "{ratio:?}");
        let unit: Vec<Vec<f64>> = learner.iter().map(|r| r.iter().map(|v| v / 176.0).collect()).collect();
        assert!(crossed(&unit).ci95 > 0.5, "the numerator alone over a fixed unit is far wider");
        assert_eq!(ratio.over, Some(Over { learner_seeds: 3, evaluation_trials: 5 }));
    }
}
