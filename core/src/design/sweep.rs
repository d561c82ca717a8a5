//! `blendlab study sweep`: a grid of study-file overrides (`--set learner.gamma=0.5,0.9`), each
//! variant checked like `study check` and resolved before anything runs, and what each scored:
//! every subject's normalised score with its interval, the separable set's median with a
//! bootstrap interval over the learner seeds and the evaluation trials, the wall time. The runs
//! themselves are the caller's (`study run`'s in-process path, so that a variant's numbers are
//! `study run`'s on the same file); this module is the grid, the overrides and the report.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use blendlab_env::rng::Rng;
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::findings::plots::Plot;
use crate::run::results::{StudyResults, SubjectResult, resampled_score};
use crate::stats::{Estimate, Over};
use crate::study::{Study, StudyError};

/// Resamples behind a separable median's bootstrap interval.
const BOOTSTRAP_RESAMPLES: usize = 2000;
const BOOTSTRAP_STREAM: u64 = 0x5EE9;

#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    #[error("--set `{arg}`: {reason}")]
    Axis { arg: String, reason: String },
    #[error("variant {variant} ({label}): {reason}")]
    Override { variant: usize, label: String, reason: String },
    #[error("variant {variant} ({label}): {source}")]
    Study {
        variant: usize,
        label: String,
        #[source]
        source: StudyError,
    },
    #[error("{file}: {reason}")]
    File { file: String, reason: String },
}

/// One `--set KEY=V1,V2,...`: a dotted key of the study file and the values it takes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Axis {
    pub key: String,
    pub values: Vec<String>,
}

impl std::str::FromStr for Axis {
    type Err = SweepError;

    fn from_str(arg: &str) -> Result<Self, SweepError> {
        let fail = |reason: &str| SweepError::Axis { arg: arg.into(), reason: reason.into() };
        let (key, values) = arg.split_once('=').ok_or_else(|| fail("not KEY=V1,V2,..."))?;
        let key = key.trim();
        let segments_ok =
            key.split('.').all(|s| !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'));
        if key.is_empty() || !segments_ok {
            return Err(fail("the key is dotted names of the study file (`learner.gamma`, `subjects.0.profile`)"));
        }
        let values = split_top_level(values);
        if values.iter().any(String::is_empty) {
            return Err(fail("an empty value"));
        }
        Ok(Self { key: key.into(), values })
    }
}

/// Splits at commas outside brackets and quotes, so that `hidden=[64,64],[32,32]` is two values.
fn split_top_level(text: &str) -> Vec<String> {
    let (mut parts, mut current, mut depth, mut quoted) = (Vec::new(), String::new(), 0_i32, false);
    for c in text.chars() {
        match c {
            '"' => quoted = !quoted,
            '[' | '{' if !quoted => depth += 1,
            ']' | '}' if !quoted => depth -= 1,
            ',' if !quoted && depth == 0 => {
                parts.push(current.trim().to_string());
                current.clear();
                continue;
            }
            _ => {}
        }
        current.push(c);
    }
    parts.push(current.trim().to_string());
    parts
}

/// One point of the grid: the value of every axis.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Variant {
    /// 1-based, in grid order (the first axis varies slowest).
    pub index: usize,
    pub overrides: Vec<(String, String)>,
}

impl Variant {
    pub fn label(&self) -> String {
        self.overrides.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join(", ")
    }

    /// The directory name of its run under the sweep's output.
    pub fn dir_name(&self) -> String {
        format!("variant-{:02}", self.index)
    }
}

/// Every combination of the axes' values.
pub fn grid(axes: &[Axis]) -> Vec<Variant> {
    let mut points: Vec<Vec<(String, String)>> = vec![Vec::new()];
    for axis in axes {
        points = points
            .into_iter()
            .flat_map(|p| {
                axis.values.iter().map(move |v| {
                    let mut q = p.clone();
                    q.push((axis.key.clone(), v.clone()));
                    q
                })
            })
            .collect();
    }
    points.into_iter().enumerate().map(|(i, overrides)| Variant { index: i + 1, overrides }).collect()
}

/// A value as TOML reads it (`0.5`, `true`, `[64, 64]`, `"fog"`), else as a bare string (`fog`).
fn parse_value(raw: &str) -> toml::Value {
    format!("v = {raw}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()))
}

/// Sets `key` (dotted; a number indexes an array of tables, `subjects.0.profile`) under `root`.
fn set_key(root: &mut toml::Value, key: &str, value: toml::Value) -> Result<(), String> {
    let segments: Vec<&str> = key.split('.').collect();
    let (leaf, path) = segments.split_last().ok_or("an empty key")?;
    let mut here = root;
    let mut walked = String::new();
    for segment in path {
        walked = if walked.is_empty() { (*segment).to_string() } else { format!("{walked}.{segment}") };
        here = match here {
            toml::Value::Table(t) => {
                t.entry((*segment).to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()))
            }
            toml::Value::Array(items) => {
                let i: usize = segment.parse().map_err(|_| format!("`{walked}`: an array takes an index"))?;
                let len = items.len();
                items.get_mut(i).ok_or_else(|| format!("`{walked}`: index {i} of {len} entries"))?
            }
            _ => return Err(format!("`{walked}` is a value, not a table")),
        };
    }
    match here {
        toml::Value::Table(t) => {
            t.insert((*leaf).to_string(), value);
            Ok(())
        }
        _ => Err(format!("`{key}`: its parent is not a table")),
    }
}

/// The study file `text` with `variant`'s overrides, checked and resolved as `study check`
/// would (a bad key or value names itself and the variant).
pub fn variant_study(
    text: &str,
    source: &str,
    base_dir: Option<&Path>,
    variant: &Variant,
) -> Result<Study, SweepError> {
    let label = variant.label();
    let table: toml::Table =
        text.parse().map_err(|e| SweepError::File { file: source.into(), reason: format!("not TOML: {e}") })?;
    let mut root = toml::Value::Table(table);
    for (key, raw) in &variant.overrides {
        set_key(&mut root, key, parse_value(raw)).map_err(|reason| SweepError::Override {
            variant: variant.index,
            label: label.clone(),
            reason,
        })?;
    }
    let edited = toml::to_string(&root).map_err(|e| SweepError::Override {
        variant: variant.index,
        label: label.clone(),
        reason: e.to_string(),
    })?;
    Study::parse(&edited, &format!("{source} with {label}"), base_dir).map_err(|source| SweepError::Study {
        variant: variant.index,
        label,
        source,
    })
}

/// Every seed job of every variant, for the workers (`study sweep --connect`): the variants must
/// keep the file's study id (the workers' key space) and fit a worker command.
pub fn pool_jobs(variants: &[Variant], studies: &[Study]) -> Result<Vec<crate::run::job_pool::PoolJob>, SweepError> {
    let mut jobs = Vec::new();
    let id = studies.first().map(|s| s.id().to_string()).unwrap_or_default();
    for (variant, study) in variants.iter().zip(studies) {
        let fail = |reason: String| SweepError::Override { variant: variant.index, label: variant.label(), reason };
        if study.id() != id {
            return Err(fail(format!(
                "study id `{}`: on the workers every variant keeps the file's `{id}`",
                study.id()
            )));
        }
        let toml = study.resolved_toml();
        if toml.len() > crate::wire::protocol::limits::COMMAND - 512 {
            return Err(fail(format!(
                "a resolved study file of {} bytes is too long for a worker command",
                toml.len()
            )));
        }
        let learners: Vec<Option<String>> = crate::run::learner_studies(study).into_iter().map(|(l, _)| l).collect();
        for run in crate::wire::protocol::SeedJob::all(study) {
            let l = learners.iter().position(|x| *x == run.learner).unwrap_or(0);
            jobs.push(crate::run::job_pool::PoolJob {
                id: format!("v{:02}-l{l}-s{}", variant.index, run.seed),
                variant: variant.index,
                study_toml: toml.clone(),
                run,
                subjects: study.subjects.len(),
            });
        }
    }
    Ok(jobs)
}

/// A variant's results from its jobs' sessions (`sessions[i]` job `jobs[i]`'s), with its
/// baselines computed here: the numbers `study run` gives.
pub fn variant_results(
    study: &Study,
    variant: &Variant,
    jobs: &[crate::run::job_pool::PoolJob],
    sessions: &[Vec<crate::wire::record::SessionResult>],
) -> Result<StudyResults, String> {
    let baselines = crate::run::study_baselines(study).map_err(|e| e.to_string())?;
    let by_learner: Vec<Vec<Vec<crate::wire::record::SessionResult>>> = crate::run::learner_studies(study)
        .into_iter()
        .map(|(learner, s)| {
            s.learner_seeds()
                .into_iter()
                .map(|seed| {
                    jobs.iter()
                        .zip(sessions)
                        .find(|(j, _)| j.variant == variant.index && j.run.learner == learner && j.run.seed == seed)
                        .map(|(_, r)| r.clone())
                        .ok_or_else(|| format!("variant {}: no job for {learner:?} seed {seed}", variant.index))
                })
                .collect::<Result<Vec<_>, String>>()
        })
        .collect::<Result<_, _>>()?;
    Ok(crate::run::merged_results(study, &by_learner, &baselines))
}

/// One subject's score in a variant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubjectScore {
    pub subject: String,
    pub profile: String,
    pub separable: bool,
    pub normalised_score: Option<f64>,
    pub normalised_score_interval: Option<Estimate>,
}

/// A median with a percentile-bootstrap interval.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MedianInterval {
    pub median: f64,
    pub low: f64,
    pub high: f64,
    pub resamples: usize,
    /// Seeds and trials resampled (each resample draws both, the same for every subject: the
    /// subjects fly the same evaluation trials, each seed's agents the same ones).
    pub over: Over,
    /// Subjects behind it (the separable set's scored ones).
    pub subjects: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VariantResult {
    pub index: usize,
    pub overrides: Vec<(String, String)>,
    pub label: String,
    pub subjects: Vec<SubjectScore>,
    pub separable_median: Option<MedianInterval>,
    /// Its run's wall time; `null` where its jobs ran on the workers, interleaved with others'.
    pub wall_s: Option<f64>,
    /// Its results.json, resolved study.toml and report, under the sweep's output.
    pub out_dir: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepReport {
    pub file: String,
    pub study: String,
    pub axes: Vec<Axis>,
    pub variants: Vec<VariantResult>,
    pub wall_s: f64,
    /// With `--connect`: every seed job, the workers it was given to and the one whose results
    /// were taken (each job once).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub jobs: Vec<crate::run::job_pool::JobRecord>,
}

/// The separable set's median normalised score with its 95% percentile-bootstrap interval over
/// learner seeds and evaluation trials; `None` where no separable subject is scored.
pub fn separable_median(results: &StudyResults, seed: u64) -> Option<MedianInterval> {
    let scored: Vec<&SubjectResult> =
        results.subjects.iter().filter(|s| s.separable && s.normalised_score.is_some()).collect();
    let first = scored.first()?;
    let (n_seeds, n_trials) = (first.evaluation_rewards_by_seed.len(), first.better_floor_trials.len());
    if n_seeds == 0 || n_trials == 0 {
        return None;
    }
    let median = crate::run::results::median(&scored.iter().filter_map(|s| s.normalised_score).collect::<Vec<_>>());
    let mut rng = Rng::derived(seed, BOOTSTRAP_STREAM);
    let mut medians = Vec::with_capacity(BOOTSTRAP_RESAMPLES);
    for _ in 0..BOOTSTRAP_RESAMPLES {
        let seeds: Vec<usize> = (0..n_seeds).map(|_| rng.integers(0, n_seeds as i64) as usize).collect();
        let trials: Vec<usize> = (0..n_trials).map(|_| rng.integers(0, n_trials as i64) as usize).collect();
        let scores: Vec<f64> = scored.iter().filter_map(|s| resampled_score(s, &seeds, &trials)).collect();
        if !scores.is_empty() {
            medians.push(crate::run::results::median(&scores));
        }
    }
    medians.sort_by(f64::total_cmp);
    Some(MedianInterval {
        median,
        low: crate::run::results::resampled_bound(&medians, 0.025)?,
        high: crate::run::results::resampled_bound(&medians, 0.975)?,
        resamples: medians.len(),
        over: Over { learner_seeds: n_seeds, evaluation_trials: n_trials },
        subjects: scored.len(),
    })
}

/// What a variant's run scored.
pub fn summarise(
    variant: &Variant,
    study: &Study,
    results: &StudyResults,
    wall_s: Option<f64>,
    out_dir: &Path,
) -> VariantResult {
    VariantResult {
        index: variant.index,
        overrides: variant.overrides.clone(),
        label: variant.label(),
        subjects: results
            .subjects
            .iter()
            .map(|s| SubjectScore {
                subject: s.subject.clone(),
                profile: s.name.clone(),
                separable: s.separable,
                normalised_score: s.normalised_score,
                normalised_score_interval: s.normalised_score_interval.clone(),
            })
            .collect(),
        separable_median: separable_median(results, study.file.study.seed),
        wall_s,
        out_dir: out_dir.display().to_string(),
    }
}

fn score_text(s: &SubjectScore) -> String {
    match (s.normalised_score, &s.normalised_score_interval) {
        (Some(v), Some(e)) if e.ci95.is_finite() && e.n >= 3 => format!("{v:.2} ± {:.2}", e.ci95),
        (Some(v), _) => format!("{v:.2}"),
        (None, _) => "n/a".into(),
    }
}

fn median_text(m: Option<&MedianInterval>) -> String {
    m.map_or_else(|| "n/a".into(), |m| format!("{:.2} [{:.2}, {:.2}]", m.median, m.low, m.high))
}

/// The sweep as markdown: what was swept, a table of every variant, the plot.
pub fn sweep_markdown(report: &SweepReport) -> String {
    let mut md = format!("# Sweep of `{}` ({})\n\n", report.study, report.file);
    let axes: Vec<String> = report.axes.iter().map(|a| format!("`{}` over {}", a.key, a.values.join(", "))).collect();
    let _ = writeln!(
        md,
        "{} variants ({}), each a whole `study run` of the file with its overrides, {:.0} s in all. Normalised \
         scores: 0 at the better of always-human and always-autopilot, 1 at the oracle, each with its 95% interval \
         over the learner seeds and the evaluation trials; the separable median with its 95% percentile-bootstrap \
         interval ({BOOTSTRAP_RESAMPLES} resamples of seeds and trials).\n",
        report.variants.len(),
        axes.join("; "),
        report.wall_s
    );
    let subjects: Vec<String> = report
        .variants
        .first()
        .map(|v| v.subjects.iter().map(|s| format!("{} ({})", s.subject, s.profile)).collect())
        .unwrap_or_default();
    let _ = write!(md, "| variant | overrides | separable median |");
    for s in &subjects {
        let _ = write!(md, " {s} |");
    }
    let _ = writeln!(md, " wall s |");
    let _ = writeln!(md, "|---|---|---|{}---|", "---|".repeat(subjects.len()));
    for v in &report.variants {
        let _ = write!(md, "| {} | `{}` | {} |", v.index, v.label, median_text(v.separable_median.as_ref()));
        for s in &v.subjects {
            let _ = write!(md, " {} |", score_text(s));
        }
        let _ = writeln!(md, " {} |", v.wall_s.map_or_else(|| "-".into(), |w| format!("{w:.0}")));
    }
    let _ = writeln!(
        md,
        "\n![each variant's separable median](plots/sweep.svg)\n\nEach variant's separable median with its interval \
         (PNG beside the SVG in `plots/`); each variant's own report is in its directory (`variant-NN/report.md`)."
    );
    md
}

/// Each variant's separable median with its bootstrap interval.
struct SweepPlot<'a>(&'a SweepReport);

impl Plot for SweepPlot<'_> {
    fn size_px(&self) -> (u32, u32) {
        (160 + 90 * self.0.variants.len().max(1) as u32, 480)
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), String> {
        area.fill(&WHITE).map_err(|e| e.to_string())?;
        let points: Vec<(usize, &MedianInterval)> = self
            .0
            .variants
            .iter()
            .enumerate()
            .filter_map(|(i, v)| v.separable_median.as_ref().map(|m| (i, m)))
            .collect();
        let (lo, hi) = points.iter().fold((0.0_f64, 1.0_f64), |(lo, hi), (_, m)| (lo.min(m.low), hi.max(m.high)));
        let n = self.0.variants.len().max(1);
        let mut chart = ChartBuilder::on(area)
            .caption(format!("{}: separable median normalised score per variant", self.0.study), ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(0.5..(n as f64 + 0.5), (lo - 0.1)..(hi + 0.1))
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_labels(n)
            .x_label_formatter(&|x| format!("{}", x.round() as i64))
            .x_desc("variant (see the table)")
            .y_desc("normalised score")
            .draw()
            .map_err(|e| e.to_string())?;
        let marks = points.iter().map(|(i, m)| (*i as f64 + 1.0, m.median, m.low, m.high));
        crate::findings::plots::interval_marks(&mut chart, marks, 0.0, (0.5, n as f64 + 0.5))
    }
}

/// Writes `sweep.json`, `sweep.md`, `sweep.html` (its plot inline) and `plots/sweep.{svg,png}`
/// into `dir`; returns the markdown's path.
pub fn write_sweep(dir: &Path, report: &SweepReport) -> Result<PathBuf, String> {
    crate::findings::report::write_page(
        dir,
        "sweep",
        &format!("sweep of {}", report.study),
        report,
        &sweep_markdown(report),
        &SweepPlot(report),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axes_split_at_top_level_commas_and_the_grid_takes_every_combination() {
        let a: Axis = "learner.hidden=[64, 64],[32,32]".parse().expect("axis");
        assert_eq!(a.values, ["[64, 64]", "[32,32]"]);
        let b: Axis = "protocol.decisions_per_trial=60,120,240".parse().expect("axis");
        let variants = grid(&[a, b]);
        assert_eq!(variants.len(), 6);
        assert_eq!(variants[1].label(), "learner.hidden=[64, 64], protocol.decisions_per_trial=120");
        assert_eq!(variants[5].index, 6);
        for bad in ["gamma", "=1", "learner..gamma=1", "learner.gamma=1,,2", "learner gamma=1"] {
            assert!(bad.parse::<Axis>().is_err(), "{bad}");
        }
    }

    #[test]
    fn an_override_resolves_like_the_file_and_a_bad_one_names_itself_and_its_variant() {
        let text = "[study]\nid = \"x\"\n[learner]\ngamma = 0.9\n[[subjects]]\nid = \"a\"\nprofile = \"stoic\"\n";
        let variants = grid(&[
            "learner.gamma=0.5".parse().expect("axis"),
            "subjects.0.profile=smiler,stoic".parse().expect("axis"),
        ]);
        let study = variant_study(text, "x.toml", None, &variants[0]).expect("variant 1");
        assert_eq!(study.file.learner.gamma, 0.5);
        assert_eq!(study.subjects[0].profile.name, "smiler");
        let bad = grid(&["learner.gama=0.5".parse().expect("axis")]);
        let err = variant_study(text, "x.toml", None, &bad[0]).expect_err("unknown field");
        assert!(err.to_string().contains("variant 1 (learner.gama=0.5)") && err.to_string().contains("gama"), "{err}");
        let bad = grid(&["learner.gamma=fast".parse().expect("axis")]);
        let err = variant_study(text, "x.toml", None, &bad[0]).expect_err("a string for a number");
        assert!(err.to_string().contains("learner.gamma=fast"), "{err}");
        let bad = grid(&["subjects.3.profile=stoic".parse().expect("axis")]);
        let err = variant_study(text, "x.toml", None, &bad[0]).expect_err("no fourth subject");
        assert!(err.to_string().contains("index 3 of 1"), "{err}");
    }
}
