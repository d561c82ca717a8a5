//! `blendlab study power`: how many subjects a study needs before anyone is recruited. A pool
//! of simulated runs (every shipped profile, or a profiles file's, flown with the study's
//! protocol and learner over its learner seeds) is resampled into many simulated studies of N
//! subjects each: every subject a profile drawn from the pool, one learner seed of its runs (a
//! person trains one agent), the evaluation trials drawn again. Each study's paired test asks
//! whether the learner beats the subject's better fixed policy (always-human or
//! always-autopilot, on the same trials): a one-sided t-test over the subjects' mean advantages
//! at `alpha`. The power at N is the share of studies that find it, with its Wilson interval
//! (the Monte Carlo's error); studies of several sizes share their draws (the study of 8 is the
//! study of 4 and four more subjects), so the curve's steps are the sizes', not the draws'.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use blendlab_env::rng::Rng;
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::findings::plots::Plot;
use crate::run::results::{StudyResults, SubjectResult, resampled_bound};
use crate::study::{Study, StudyError};

const POWER_STREAM: u64 = 0x90E5;
const POOL_STREAM: u64 = 0x90E6;

#[derive(Debug, thiserror::Error)]
pub enum PowerError {
    #[error("--subjects: {0}")]
    Sizes(String),
    #[error("--alpha {0}: a level in (0, 0.5)")]
    Alpha(f64),
    #[error("--minutes {0}: a positive number of training minutes per subject")]
    Minutes(f64),
    #[error("the pool: {0}")]
    Pool(String),
    #[error(transparent)]
    Study(#[from] StudyError),
}

/// What a power analysis is asked.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PowerSettings {
    pub subjects: Vec<usize>,
    pub alpha: f64,
    /// Simulated studies per size.
    pub studies: usize,
}

impl PowerSettings {
    pub fn check(&self) -> Result<(), PowerError> {
        if self.subjects.is_empty() || self.subjects.iter().any(|&n| n < 2) {
            return Err(PowerError::Sizes(format!(
                "{:?}: study sizes of at least 2 subjects (a t-test needs two)",
                self.subjects
            )));
        }
        if !(self.alpha > 0.0 && self.alpha < 0.5) {
            return Err(PowerError::Alpha(self.alpha));
        }
        if self.studies < 10 {
            return Err(PowerError::Sizes(format!("{} simulated studies per size: at least 10", self.studies)));
        }
        Ok(())
    }
}

/// The study the pool is flown with: `study`'s protocol and primary learner, one subject per
/// profile of `profiles_file` (every profile it holds), or of the shipped set when `None`, and
/// with `minutes` the training decisions per trial that make that many minutes per subject.
pub fn pool_study(
    study_text: &str,
    source: &str,
    base_dir: Option<&Path>,
    profiles_file: Option<&Path>,
    minutes: Option<f64>,
) -> Result<Study, PowerError> {
    let mut table: toml::Table =
        study_text.parse().map_err(|e| PowerError::Pool(format!("{source}: not TOML: {e}")))?;
    let profiles = match profiles_file {
        Some(path) => {
            let absolute =
                std::path::absolute(path).map_err(|e| PowerError::Pool(format!("{}: {e}", path.display())))?;
            table.insert("profiles_file".into(), toml::Value::String(absolute.display().to_string()));
            crate::subjects::load_profiles(&absolute).map_err(|e| PowerError::Pool(e.to_string()))?
        }
        None => {
            table.remove("profiles_file");
            crate::subjects::builtin_profiles().map_err(|e| PowerError::Pool(e.to_string()))?
        }
    };
    let subjects = profiles
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let mut s = toml::Table::new();
            s.insert("id".into(), toml::Value::String(format!("pool{:02}", i + 1)));
            s.insert("profile".into(), toml::Value::String(p.name.clone()));
            toml::Value::Table(s)
        })
        .collect();
    table.insert("subjects".into(), toml::Value::Array(subjects));
    // The pool flies the primary learner alone; cross-subject jobs name the file's subjects.
    table.remove("learners");
    table.remove("cross_subject");
    let text = toml::to_string(&table).map_err(|e| PowerError::Pool(e.to_string()))?;
    let mut study = Study::parse(&text, &format!("{source} (the power analysis's pool)"), base_dir)?;
    if let Some(m) = minutes {
        if !(m.is_finite() && m > 0.0) {
            return Err(PowerError::Minutes(m));
        }
        let p = &mut study.file.protocol;
        let decisions = m * 60.0 * p.steps_per_s / (f64::from(p.training_trials) * f64::from(p.decision_period_steps));
        p.decisions_per_trial = (decisions.round() as u32).max(1);
    }
    Ok(study)
}

/// Whether `run` (a study already flown, with its `results`) can stand for the pool `pool` would
/// fly: the same protocol, stations, timing and primary learner, and one subject per pool
/// profile, each with the pool's profile. The subjects' ids, and so their trials' seeds, may
/// differ: the pool is then another draw of the same population, as a second pool run would be.
pub fn check_reused_pool(pool: &Study, run: &Study, results: &StudyResults) -> Result<(), PowerError> {
    let scored: Vec<&str> = results.subjects.iter().map(|s| s.subject.as_str()).collect();
    check_reused_design(pool, run, &scored)
}

/// [`check_reused_pool`] with the ids of the subjects the run's results score.
fn check_reused_design(pool: &Study, run: &Study, scored: &[&str]) -> Result<(), PowerError> {
    let differs = |what: &str| {
        PowerError::Pool(format!(
            "{}: its {what} differs from the pool's, {}, so its sessions are not the pool's (without --pool the pool is flown)",
            run.source, pool.source
        ))
    };
    if run.file.protocol != pool.file.protocol {
        return Err(differs("[protocol]"));
    }
    if run.file.station != pool.file.station {
        return Err(differs("[station]"));
    }
    if run.file.learner != pool.file.learner {
        return Err(differs("[learner]"));
    }
    if run.file.study.timing != pool.file.study.timing {
        return Err(differs("timing"));
    }
    let (wanted, flown) = (profile_names(&pool.subjects), profile_names(&run.subjects));
    if wanted != flown {
        return Err(PowerError::Pool(format!(
            "{}: its subjects' profiles {flown:?} are not the pool's, one subject per profile {wanted:?}",
            run.source
        )));
    }
    for subject in &run.subjects {
        let expected = pool.subjects.iter().find(|p| p.profile.name == subject.profile.name).map(|p| &p.profile);
        if expected != Some(&subject.profile) {
            return Err(PowerError::Pool(format!(
                "{}: subject {}'s profile `{}` is not the pool's profile of that name",
                run.source, subject.id, subject.profile.name
            )));
        }
    }
    if let Some(missing) = run.subjects.iter().find(|s| !scored.contains(&s.id.as_str())) {
        return Err(PowerError::Pool(format!("{}: no results for subject {}", run.source, missing.id)));
    }
    Ok(())
}

fn profile_names(subjects: &[crate::study::ResolvedSubject]) -> Vec<&str> {
    let mut names: Vec<&str> = subjects.iter().map(|s| s.profile.name.as_str()).collect();
    names.sort_unstable();
    names
}

/// One size's power.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PowerPoint {
    pub subjects: usize,
    /// Share of simulated studies whose test found the learner above the better fixed policy.
    pub power: f64,
    /// Its 95% Wilson interval over the simulated studies.
    pub low: f64,
    pub high: f64,
    pub studies: usize,
    /// The median over the studies of the subjects' mean advantage (reward per 1000 steps).
    pub median_mean_advantage: f64,
    /// The power's 95% interval over the pool itself: each of `POOL_RESAMPLES` pools draws every
    /// profile's sessions again with replacement and gives the power at this size over a
    /// quarter of `studies` simulated studies (at least 10). `low`/`high` count only the Monte Carlo's error; these
    /// count that the pool is a few sessions of each profile, the larger error: two pools of the
    /// same design (the demo's sessions and `study power`'s, 2026-12-25) put 80% at 16 and at 8.
    pub pool_low: f64,
    pub pool_high: f64,
}

/// Pools drawn again for each size's `pool_low` and `pool_high`.
pub const POOL_RESAMPLES: usize = 100;

/// What each pool profile contributes: its advantage over its better fixed policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoolProfile {
    pub profile: String,
    /// Mean over the learner seeds and the evaluation trials.
    pub mean_advantage: f64,
    pub learner_seeds: usize,
    pub evaluation_trials: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PowerReport {
    pub file: String,
    pub study: String,
    pub settings: PowerSettings,
    pub training_minutes_per_subject: f64,
    pub test: String,
    pub pool: Vec<PoolProfile>,
    pub curve: Vec<PowerPoint>,
    /// The smallest size whose power reaches 0.8; `None` when none of those asked does.
    pub smallest_subjects_for_80_percent: Option<usize>,
    /// The smallest size whose power is 0.8 or more in 97.5% of the pools drawn again
    /// (`pool_low`): the size a lab can plan on, as far as the pool's own sessions tell.
    pub smallest_subjects_for_80_percent_pool_low: Option<usize>,
    /// `--pool DIR`: the run whose results were the pool (nothing flown); `None`: flown here,
    /// into `pool/`.
    pub pool_from: Option<String>,
    pub wall_s: f64,
}

/// One simulated subject's mean advantage: learner seed `seed`'s evaluation rewards less the
/// better floor's, over the drawn trials.
fn advantage(s: &SubjectResult, seed: usize, trials: &[usize]) -> Option<f64> {
    let rewards = s.evaluation_rewards_by_seed.get(seed)?;
    let mut sum = 0.0;
    for &t in trials {
        sum += rewards.get(t)? - s.better_floor_trials.get(t)?;
    }
    Some(sum / trials.len() as f64)
}

/// The one-sided p-value of a t-test that the values' mean is above zero; 1 where they do not
/// vary (no evidence either way).
pub fn one_sided_p(values: &[f64]) -> f64 {
    use statrs::distribution::{ContinuousCDF as _, StudentsT};
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    if var.is_nan() || var <= 0.0 || n < 2.0 {
        return 1.0;
    }
    let t = mean / (var / n).sqrt();
    StudentsT::new(0.0, 1.0, n - 1.0).map_or(1.0, |d| 1.0 - d.cdf(t))
}

/// The 95% Wilson interval of `k` successes in `n`.
fn wilson(k: usize, n: usize) -> (f64, f64) {
    let (k, n, z) = (k as f64, n as f64, 1.959_963_984_540_054);
    let p = k / n;
    let centre = (p + z * z / (2.0 * n)) / (1.0 + z * z / n);
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / (1.0 + z * z / n);
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// The power curve from the pool's results (`study power`'s analysis, without the runs).
pub fn analyse(
    pool: &StudyResults,
    settings: &PowerSettings,
    seed: u64,
) -> Result<(Vec<PoolProfile>, Vec<PowerPoint>), PowerError> {
    settings.check()?;
    let subjects: Vec<&SubjectResult> = pool.subjects.iter().collect();
    let shape = |s: &SubjectResult| (s.evaluation_rewards_by_seed.len(), s.better_floor_trials.len());
    let (seeds, trials) = subjects.first().map(|s| shape(s)).ok_or_else(|| PowerError::Pool("no subjects".into()))?;
    if seeds == 0 || trials == 0 || subjects.iter().any(|s| shape(s) != (seeds, trials)) {
        return Err(PowerError::Pool(format!(
            "every profile needs its last stage's rewards over the same seeds and trials ({seeds} x {trials} in the first)"
        )));
    }
    let all_trials: Vec<usize> = (0..trials).collect();
    let profiles = subjects
        .iter()
        .map(|s| PoolProfile {
            profile: s.name.clone(),
            mean_advantage: (0..seeds).filter_map(|k| advantage(s, k, &all_trials)).sum::<f64>() / seeds as f64,
            learner_seeds: seeds,
            evaluation_trials: trials,
        })
        .collect();
    let identity: Vec<Vec<usize>> = subjects.iter().map(|_| (0..seeds).collect()).collect();
    let mut rng = Rng::derived(seed, POWER_STREAM);
    let (found, means) = simulate(&subjects, &identity, settings, settings.studies, trials, &mut rng);
    let resample_studies = (settings.studies / 4).max(10);
    let mut pool_rng = Rng::derived(seed, POOL_STREAM);
    let mut pooled: Vec<Vec<f64>> = vec![Vec::with_capacity(POOL_RESAMPLES); settings.subjects.len()];
    for _ in 0..POOL_RESAMPLES {
        let sessions: Vec<Vec<usize>> = subjects
            .iter()
            .map(|_| (0..seeds).map(|_| pool_rng.integers(0, seeds as i64) as usize).collect())
            .collect();
        let (found, _) = simulate(&subjects, &sessions, settings, resample_studies, trials, &mut pool_rng);
        for (i, k) in found.into_iter().enumerate() {
            pooled[i].push(k as f64 / resample_studies as f64);
        }
    }
    let curve = settings
        .subjects
        .iter()
        .zip(found)
        .zip(means)
        .zip(pooled)
        .map(|(((&n, k), m), mut pool)| {
            let (low, high) = wilson(k, settings.studies);
            pool.sort_by(f64::total_cmp);
            PowerPoint {
                subjects: n,
                power: k as f64 / settings.studies as f64,
                low,
                high,
                studies: settings.studies,
                median_mean_advantage: crate::run::results::median(&m),
                pool_low: resampled_bound(&pool, 0.025).unwrap_or(f64::NAN),
                pool_high: resampled_bound(&pool, 0.975).unwrap_or(f64::NAN),
            }
        })
        .collect();
    Ok((profiles, curve))
}

/// `studies` simulated studies of each size, each subject a profile, one of `sessions[profile]`
/// and the trials drawn from `rng`: per size, the studies that found the learner better and
/// each study's mean advantage.
fn simulate(
    subjects: &[&SubjectResult],
    sessions: &[Vec<usize>],
    settings: &PowerSettings,
    studies: usize,
    trials: usize,
    rng: &mut Rng,
) -> (Vec<usize>, Vec<Vec<f64>>) {
    let largest = settings.subjects.iter().copied().max().unwrap_or(2);
    let mut found = vec![0_usize; settings.subjects.len()];
    let mut means: Vec<Vec<f64>> = vec![Vec::new(); settings.subjects.len()];
    for _ in 0..studies {
        // One draw of the largest study; each smaller one is its first subjects.
        let mut advantages = Vec::with_capacity(largest);
        for _ in 0..largest {
            let profile = rng.integers(0, subjects.len() as i64) as usize;
            let k = sessions[profile][rng.integers(0, sessions[profile].len() as i64) as usize];
            let drawn: Vec<usize> = (0..trials).map(|_| rng.integers(0, trials as i64) as usize).collect();
            advantages.push(advantage(subjects[profile], k, &drawn).unwrap_or(f64::NAN));
        }
        for (i, &n) in settings.subjects.iter().enumerate() {
            let sample = &advantages[..n];
            if one_sided_p(sample) < settings.alpha {
                found[i] += 1;
            }
            means[i].push(sample.iter().sum::<f64>() / n as f64);
        }
    }
    (found, means)
}

/// The smallest size of the curve whose power reaches 0.8.
pub fn smallest_for_80_percent(curve: &[PowerPoint]) -> Option<usize> {
    curve.iter().filter(|p| p.power >= 0.8).map(|p| p.subjects).min()
}

/// The smallest size whose power reaches 0.8 in 97.5% of the pools drawn again.
pub fn smallest_for_80_percent_pool_low(curve: &[PowerPoint]) -> Option<usize> {
    curve.iter().filter(|p| p.pool_low >= 0.8).map(|p| p.subjects).min()
}

pub fn power_markdown(r: &PowerReport) -> String {
    let mut md = format!("# Power of `{}` ({})\n\n", r.study, r.file);
    let _ = writeln!(
        md,
        "{}; {} simulated studies per size, {:.1} training minutes per subject, alpha {}. The pool: every profile \
         flown with the study's protocol and learner over {} learner seeds and {} evaluation trials ({}).\n",
        r.test,
        r.settings.studies,
        r.training_minutes_per_subject,
        r.settings.alpha,
        r.pool.first().map_or(0, |p| p.learner_seeds),
        r.pool.first().map_or(0, |p| p.evaluation_trials),
        r.pool_from.as_ref().map_or_else(|| format!("{:.0} s", r.wall_s), |dir| format!("the run in {dir}, reused"))
    );
    let _ = writeln!(
        md,
        "| subjects | power | 95% interval | over the pool, drawn again | median mean advantage |\n|---|---|---|---|---|"
    );
    for p in &r.curve {
        let _ = writeln!(
            md,
            "| {} | {:.3} | [{:.3}, {:.3}] | [{:.3}, {:.3}] | {:.1} |",
            p.subjects, p.power, p.low, p.high, p.pool_low, p.pool_high, p.median_mean_advantage
        );
    }
    let none = || "none of the sizes asked".to_string();
    let _ = writeln!(
        md,
        "\nSmallest number of subjects reaching 80% power: {}; in 97.5% of the pools drawn again: {}.\n",
        r.smallest_subjects_for_80_percent.map_or_else(none, |n| n.to_string()),
        r.smallest_subjects_for_80_percent_pool_low.map_or_else(none, |n| n.to_string())
    );
    let _ = writeln!(md, "| pool profile | mean advantage over its better fixed policy |\n|---|---|");
    for p in &r.pool {
        let _ = writeln!(md, "| {} | {:.1} |", p.profile, p.mean_advantage);
    }
    let _ = writeln!(
        md,
        "\n![the power curve](plots/power.svg)\n\nThe power at each size with its interval; the line at 0.8."
    );
    md
}

struct PowerPlot<'a>(&'a PowerReport);

impl Plot for PowerPlot<'_> {
    fn size_px(&self) -> (u32, u32) {
        (720, 480)
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), String> {
        area.fill(&WHITE).map_err(|e| e.to_string())?;
        let largest = self.0.curve.iter().map(|p| p.subjects).max().unwrap_or(2) as f64;
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!("{}: power against subjects (alpha {})", self.0.study, self.0.settings.alpha),
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..largest * 1.05, 0.0..1.0)
            .map_err(|e| e.to_string())?;
        chart.configure_mesh().x_desc("subjects").y_desc("power").draw().map_err(|e| e.to_string())?;
        let colour = RGBColor(0, 90, 200);
        let line: Vec<(f64, f64)> = self.0.curve.iter().map(|p| (p.subjects as f64, p.power)).collect();
        chart.draw_series(LineSeries::new(line, colour.stroke_width(2))).map_err(|e| e.to_string())?;
        let marks = self.0.curve.iter().map(|p| (p.subjects as f64, p.power, p.low, p.high));
        crate::findings::plots::interval_marks(&mut chart, marks, 0.8, (0.0, largest * 1.05))
    }
}

/// Writes `power.json`, `power.md`, `power.html` and `plots/power.{svg,png}` into `dir`.
pub fn write_power(dir: &Path, report: &PowerReport) -> Result<PathBuf, String> {
    crate::findings::report::write_page(
        dir,
        "power",
        &format!("power of {}", report.study),
        report,
        &power_markdown(report),
        &PowerPlot(report),
    )
}

/// How the test is described in reports.
pub const TEST: &str = "one-sided paired t-test over subjects of the learner's mean evaluation reward less the \
                        better fixed policy's on the same trials";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_t_test_and_the_wilson_interval_agree_with_their_textbook_values() {
        // t on 3 degrees of freedom has a closed form: F(t) = 1/2 + (x / (1 + x^2) + atan x) / pi,
        // x = t / sqrt 3. [1, 2, 3, 2]: t = 4.899, p = 0.00814; [0.5, 1.5, 2.5, 3.5]: t = 3.098,
        // p = 0.02668.
        assert!((one_sided_p(&[1.0, 2.0, 3.0, 2.0]) - 0.008_14).abs() < 5e-5);
        assert!((one_sided_p(&[0.5, 1.5, 2.5, 3.5]) - 0.026_68).abs() < 5e-5);
        assert_eq!(one_sided_p(&[0.0, 0.0, 0.0]), 1.0, "no variation, no evidence");
        let (lo, hi) = wilson(8, 10);
        assert!((lo - 0.490).abs() < 1e-3 && (hi - 0.943).abs() < 1e-3, "{lo} {hi}");
        assert!(wilson(0, 50).0 < 1e-12, "no successes: from 0");
    }

    const POOL_STUDY: &str = "[study]\nid = \"p\"\nseed = 5\n[protocol]\ntraining_trials = 1\n\
                              [learner]\nseeds = [1, 2]\n[[subjects]]\nid = \"a\"\nprofile = \"stoic\"\n";

    fn reused_check(pool_text: &str, run_text: &str) -> Result<(), PowerError> {
        let pool = pool_study(pool_text, "file.toml", None, None, None).expect("pool");
        let run = Study::parse(run_text, "run/study.toml", None).expect("run");
        let scored: Vec<&str> = run.subjects.iter().map(|s| s.id.as_str()).collect();
        check_reused_design(&pool, &run, &scored)
    }

    /// A run of every shipped profile under `learner`, as `study run` would have flown it.
    fn run_text(learner: &str) -> String {
        let mut text =
            format!("[study]\nid = \"demo\"\nseed = 9\n[protocol]\ntraining_trials = 1\n[learner]\n{learner}\n");
        for (i, p) in crate::subjects::builtin_profiles().expect("profiles").iter().enumerate() {
            text += &format!("[[subjects]]\nid = \"s{i}\"\nprofile = \"{}\"\n", p.name);
        }
        text
    }

    #[test]
    fn a_run_stands_for_the_pool_only_with_its_protocol_learner_and_every_profile() {
        reused_check(POOL_STUDY, &run_text("seeds = [1, 2]")).expect("the same design, other subject ids and seed");
        let err = reused_check(POOL_STUDY, &run_text("seeds = [1, 2, 3]")).expect_err("another learner");
        assert!(err.to_string().contains("[learner]") && err.to_string().contains("run/study.toml"), "{err}");
        let other_protocol = run_text("seeds = [1, 2]").replace("training_trials = 1", "training_trials = 2");
        let err = reused_check(POOL_STUDY, &other_protocol).expect_err("another protocol");
        assert!(err.to_string().contains("[protocol]"), "{err}");
        let err = reused_check(POOL_STUDY, &POOL_STUDY.replace("id = \"p\"", "id = \"q\"")).expect_err("one profile");
        assert!(err.to_string().contains("profiles") && err.to_string().contains("stoic"), "{err}");
        let pool = pool_study(POOL_STUDY, "file.toml", None, None, None).expect("pool");
        let run = Study::parse(&run_text("seeds = [1, 2]"), "run/study.toml", None).expect("run");
        let err = check_reused_design(&pool, &run, &["s0", "s1"]).expect_err("a subject without results");
        assert!(err.to_string().contains("no results for subject s2"), "{err}");
    }

    #[test]
    fn sizes_and_levels_are_checked() {
        let ok = PowerSettings { subjects: vec![4, 8], alpha: 0.05, studies: 100 };
        assert!(ok.check().is_ok());
        assert!(PowerSettings { subjects: vec![1, 4], ..ok.clone() }.check().is_err());
        assert!(PowerSettings { alpha: 0.7, ..ok.clone() }.check().is_err());
        assert!(PowerSettings { subjects: vec![], ..ok }.check().is_err());
    }
}
