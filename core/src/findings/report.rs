//! The end of an orchestrated study: `results.json` (the per-subject Table 1 between the
//! baselines, every session's attempts, the cross-subject jobs) and `report.md` with its plots
//! as SVG under `plots/` (learning curves per subject, the cross-subject matrices, the
//! baselines). Plots are drawn here, by hand, so that the same results give the same bytes.

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use crate::findings::cross_subject::{JobReport, run_job};
use crate::run::results::{StudyResults, SubjectResult, merge_seeds};
use crate::run::study_baselines;
use crate::stats::Estimate;
use crate::study::{Study, TrainingSessions};
use crate::study_dir::StudyDir;
use crate::study_dir::state::{AttemptOutcome, SessionStatus, StudyState};
use crate::wire::record::SessionResult;

use crate::findings::plots::{CrossSubjectMap, LearningCurves, ScoreVsAuc, write_plot};

#[derive(Debug, Clone, Serialize)]
pub struct SessionSummary {
    pub subject: String,
    /// The learner seed it flew, where the study has several.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learner_seed: Option<u64>,
    pub status: SessionStatus,
    pub attempts: usize,
    pub interrupted_attempts: usize,
    pub stations: Vec<String>,
    /// The subject withdrew (`study forget`): no results, no recordings.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub withdrawn: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct OrchestratedResults {
    #[serde(flatten)]
    pub results: StudyResults,
    pub sessions: Vec<SessionSummary>,
    pub cross_subject: Vec<JobReport>,
    pub orchestrator_starts: u32,
}

/// Writes results, report and plots for a study whose sessions have all ended.
pub fn finish_study(study: &Study, dir: &StudyDir, state: &StudyState) -> Result<(), String> {
    let started = std::time::Instant::now();
    let baselines = study_baselines(study).map_err(|e| e.to_string())?;
    let mut subjects = Vec::new();
    // A session without a seed of its own flew the study's one seed: `seed`, or `seeds`' only one.
    let only_seed = study.learner_seeds().first().copied().unwrap_or(study.file.learner.seed);
    for (i, s) in study.subjects.iter().enumerate() {
        // One session per learner seed (one in all with a single seed); a seed whose session
        // failed is left out, and `learner_seeds` says which are in.
        let runs: Vec<(u64, SessionResult)> = state
            .sessions
            .iter()
            .filter(|x| x.subject == s.id && x.status == SessionStatus::Done)
            .filter_map(|x| Some((x.learner_seed.unwrap_or(only_seed), x.merged_result()?)))
            .collect();
        if !runs.is_empty() {
            let runs: Vec<(u64, &SessionResult)> = runs.iter().map(|(seed, r)| (*seed, r)).collect();
            subjects.push(merge_seeds(&runs, &baselines[i], s.profile.separable));
        }
    }
    let timing = format!("{:?}", study.file.study.timing).to_lowercase();
    let mut results = StudyResults::new(study.id(), &timing, subjects);
    results.wall_s = crate::wire::time::unix_now_s() - state.started_unix_s;
    results.provenance = Some(crate::run::results::RunProvenance::of(study));
    results.learning_signal = Some(crate::run::results::LearningSignalProvenance::of(study));
    results.out_dir = Some(dir.root.display().to_string());
    let mut cross_subject = Vec::new();
    let withdrawn: Vec<&str> = state.forgotten.iter().map(|f| f.subject.as_str()).collect();
    for (i, job) in study.file.cross_subject.iter().enumerate() {
        // A withdrawn subject is neither trained on nor tested on.
        let mut job = job.clone();
        let subjects = job.subjects.take().unwrap_or_else(|| study.subjects.iter().map(|s| s.id.clone()).collect());
        job.subjects = Some(subjects.into_iter().filter(|s| !withdrawn.contains(&s.as_str())).collect());
        cross_subject.push(
            run_job(study, &job, i, &dir.recordings(), &baselines)
                .map_err(|e| format!("cross_subject job {}: {e}", i + 1))?,
        );
    }
    let sessions = state
        .sessions
        .iter()
        .map(|s| SessionSummary {
            subject: s.subject.clone(),
            learner_seed: s.learner_seed,
            status: s.status,
            attempts: s.attempts.len(),
            interrupted_attempts: s.attempts.iter().filter(|a| a.outcome == AttemptOutcome::Interrupted).count(),
            stations: s.attempts.iter().map(|a| a.station.clone()).collect(),
            withdrawn: withdrawn.contains(&s.subject.as_str()),
        })
        .collect();
    let all = OrchestratedResults { results, sessions, cross_subject, orchestrator_starts: state.orchestrator_starts };
    let write = |path: &Path, bytes: &[u8]| std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()));
    write(&dir.results(), &serde_json::to_vec_pretty(&all).unwrap_or_default())?;
    let report = Report {
        study,
        results: &all.results,
        sessions: &all.sessions,
        cross_subject: &all.cross_subject,
        orchestrator_starts: Some(all.orchestrator_starts),
    };
    write_report(&dir.root, &report)?;
    tracing::info!("orchestrator: results and report written in {:.1} s", started.elapsed().as_secs_f64());
    Ok(())
}

/// A run written into `dir` (`study run`, `demo`, each variant of `study sweep`): `results.json`,
/// the resolved `study.toml` and the report ([`write_report`]); returns the report's path.
pub fn write_run(dir: &Path, study: &Study, results: &StudyResults) -> Result<std::path::PathBuf, String> {
    let write = |path: &Path, bytes: &[u8]| std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()));
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    write(&dir.join("study.toml"), study.resolved_toml().as_bytes())?;
    write(&dir.join("results.json"), serde_json::to_string_pretty(results).unwrap_or_default().as_bytes())?;
    let report = Report { study, results, sessions: &[], cross_subject: &[], orchestrator_starts: None };
    write_report(dir, &report)
}

/// What a report is written from: a study's results (its compared learners among them) and what
/// an orchestrated study adds (its sessions, its cross-subject jobs). `blendlab demo`, `study
/// run` and the orchestrator all write theirs with [`write_report`].
#[derive(Debug, Clone, Copy)]
pub struct Report<'a> {
    pub study: &'a Study,
    pub results: &'a StudyResults,
    pub sessions: &'a [SessionSummary],
    pub cross_subject: &'a [JobReport],
    /// Orchestrated studies: how many times the orchestrator started.
    pub orchestrator_starts: Option<u32>,
}

/// Writes `report.md`, `report.html` (the same page with its plots inline) and `plots/` (each
/// plot as SVG and PNG) into `dir`; returns the report's path.
pub fn write_report(dir: &Path, report: &Report<'_>) -> Result<std::path::PathBuf, String> {
    let write = |path: &Path, bytes: &[u8]| std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()));
    let plots = dir.join("plots");
    std::fs::create_dir_all(&plots).map_err(|e| format!("{}: {e}", plots.display()))?;
    let mut svgs = vec![
        ("learning_curves".to_string(), write_plot(&LearningCurves(report.results), &plots, "learning_curves")),
        ("score_vs_auc".to_string(), write_plot(&ScoreVsAuc(report.results), &plots, "score_vs_auc")),
    ];
    for (i, job) in report.cross_subject.iter().enumerate() {
        let name = format!("cross_subject_{}", i + 1);
        let svg = write_plot(&CrossSubjectMap(job), &plots, &name);
        svgs.push((name, svg));
    }
    let svgs: Vec<(String, String)> = svgs
        .into_iter()
        .map(|(name, svg)| svg.map(|s| (name, s)).map_err(|e| e.to_string()))
        .collect::<Result<_, _>>()?;
    let markdown = report_markdown(report);
    let path = dir.join("report.md");
    write(&path, markdown.as_bytes())?;
    write(&dir.join("report.html"), report_html(&report.results.study, &markdown, &svgs).as_bytes())?;
    Ok(path)
}

/// An estimate as `mean ± half-width`, or the mean alone where there is no interval (fewer than
/// three values behind it).
fn with_interval(e: &Estimate) -> String {
    if e.ci95.is_finite() && e.n >= 3 { format!("{:.1} ± {:.1}", e.mean, e.ci95) } else { format!("{:.1}", e.mean) }
}

/// What the intervals of `results` are over, in words.
fn intervals_over(results: &StudyResults) -> String {
    let over = results.subjects.iter().find_map(|s| s.stages.first().and_then(|e| e.over));
    match over {
        Some(o) if o.learner_seeds > 1 => format!(
            "{} learner seeds x {} evaluation trials (both sources of variance)",
            o.learner_seeds, o.evaluation_trials
        ),
        Some(o) => format!("{} evaluation trials of one learner seed", o.evaluation_trials),
        None => "the evaluation trials".into(),
    }
}

fn score_with_interval(s: &SubjectResult) -> String {
    match (s.normalised_score, s.normalised_score_ci95) {
        (Some(v), Some(ci)) => format!("{v:.2} ± {ci:.2}"),
        (Some(v), None) => format!("{v:.2}"),
        (None, _) => "n/a".into(),
    }
}

fn learner_label(results: &StudyResults) -> String {
    results.learning_signal.as_ref().map_or_else(|| "learner".into(), |p| format!("`{}`", p.learning_signal.name()))
}

fn two_places(v: Option<f64>) -> String {
    v.map_or_else(|| "n/a".into(), |v| format!("{v:.2}"))
}

/// The per-session ratio in words, saying whether its seeds are sessions.
fn per_session_text(r: &StudyResults, sessions: TrainingSessions) -> String {
    let Some(ratio) = &r.per_session_ratio else {
        return "Per-session ratio: n/a (no scored separable subject with a ceiling above its floor).".into();
    };
    let what = match sessions {
        TrainingSessions::PerLearnerSeed => "each learner seed a training session of its own",
        TrainingSessions::Shared => {
            "the learner seeds share one training session per subject, so this counts the learner's luck, not a \
             session's"
        }
    };
    format!(
        "Per-session ratio (each learner seed's separable median over the face ceiling's; {what}): {:.2}, 95% \
         interval [{:.2}, {:.2}] resampling the {} seeds and the {} evaluation trials together; by seed {}.",
        ratio.mean,
        ratio.low,
        ratio.high,
        ratio.sessions,
        ratio.evaluation_trials,
        ratio.by_session.iter().map(|v| format!("{v:.2}")).collect::<Vec<_>>().join(", ")
    )
}

/// How many of each subject's sessions the per-subject gate kept on the better fixed policy
/// (empty for a learner without a gate).
fn gate_text(r: &StudyResults) -> String {
    let gated: Vec<String> = r
        .subjects
        .iter()
        .filter_map(|s| {
            let n = s.gated_sessions?;
            let alpha = s.gates_by_seed.first().map_or(f64::NAN, |g| g.alpha);
            Some(format!("{} {n} of {} (alpha {alpha})", s.subject, s.gates_by_seed.len()))
        })
        .collect();
    if gated.is_empty() {
        return String::new();
    }
    format!(
        "\nGated sessions (the training windows gave no held-out evidence that the face predicts the person's \
         advantage, so the autopilot flew the evaluation): {}.\n",
        gated.join(", ")
    )
}

/// Table 1 of one learner: every subject's stage means between the references.
fn table_one(md: &mut String, r: &StudyResults, sessions: TrainingSessions) {
    let mut header = String::from("| subject | profile | in-play AUC |");
    let mut rule = String::from("|---|---|---|");
    for i in 0..r.median_stage_means.len() {
        let _ = write!(header, " stage {} |", i + 1);
        rule.push_str("---|");
    }
    header.push_str(" rise | oracle | always human | always autopilot | random | face ceiling | normalised |");
    rule.push_str("---|---|---|---|---|---|---|");
    let _ = writeln!(md, "{header}\n{rule}");
    for s in &r.subjects {
        let mut line = format!("| {} | {} | {:.3} |", s.subject, s.name, s.in_play_auc);
        for e in &s.stages {
            let _ = write!(line, " {} |", with_interval(e));
        }
        let _ = write!(
            line,
            " {} | {} | {} | {} | {} | {} | {} |",
            s.stage_rise.as_ref().map_or_else(|| "n/a".into(), with_interval),
            with_interval(&s.oracle),
            with_interval(&s.always_human),
            with_interval(&s.always_autopilot),
            with_interval(&s.random),
            s.face_ceiling.as_ref().map_or_else(|| "n/a".into(), with_interval),
            score_with_interval(s)
        );
        let _ = writeln!(md, "{line}");
    }
    let medians: Vec<String> = r.median_stage_means.iter().map(|m| format!("{m:.1}")).collect();
    let _ = writeln!(
        md,
        "\nMedian stage means: {}. Median normalised score: {}; over the separable set {} against a face ceiling of \
         {} ({} subject(s) without measurable headroom: their oracle is not better than their better floor, so no \
         score). {}\n",
        medians.join(" / "),
        two_places(r.median_normalised_score),
        two_places(r.median_normalised_score_separable),
        two_places(r.median_face_ceiling_score_separable),
        r.subjects_without_headroom,
        per_session_text(r, sessions)
    );
    md.push_str(&gate_text(r));
}

/// Every learner's normalised score per subject, one column each, the primary first.
fn side_by_side(md: &mut String, r: &StudyResults) {
    let _ = writeln!(md, "## The learners side by side\n");
    let mut header = format!("| subject | profile | face ceiling | {} (primary) |", learner_label(r));
    let mut rule = String::from("|---|---|---|---|");
    for (name, l) in &r.learners {
        let _ = write!(header, " {name}: {} |", learner_label(l));
        rule.push_str("---|");
    }
    let _ = writeln!(md, "{header}\n{rule}");
    for (k, s) in r.subjects.iter().enumerate() {
        let mut line = format!(
            "| {} | {} | {} | {} |",
            s.subject,
            s.name,
            two_places(s.face_ceiling_score),
            score_with_interval(s)
        );
        for l in r.learners.values() {
            let _ = write!(line, " {} |", l.subjects.get(k).map_or_else(|| "n/a".into(), score_with_interval));
        }
        let _ = writeln!(md, "{line}");
    }
    let mut line = format!(
        "| separable median | | {} | {} |",
        two_places(r.median_face_ceiling_score_separable),
        two_places(r.median_normalised_score_separable)
    );
    for l in r.learners.values() {
        let _ = write!(line, " {} |", two_places(l.median_normalised_score_separable));
    }
    let ratio = |r: &StudyResults| {
        r.per_session_ratio
            .as_ref()
            .map_or_else(|| "n/a".into(), |p| format!("{:.2} [{:.2}, {:.2}]", p.mean, p.low, p.high))
    };
    let _ = write!(line, "\n| per-session ratio | | 1 | {} |", ratio(r));
    for l in r.learners.values() {
        let _ = write!(line, " {} |", ratio(l));
    }
    let _ = writeln!(
        md,
        "{line}\n\nNormalised score after the last stage, with its interval; the per-session ratio is each learner \
         seed's separable median over the face ceiling's, its mean with a 95% interval over the seeds and the \
         evaluation trials.\n"
    );
}

fn report_markdown(report: &Report<'_>) -> String {
    let (study, r) = (report.study, report.results);
    let p = &study.file.protocol;
    let mut md = String::new();
    let _ = writeln!(md, "# Study `{}`\n", r.study);
    let starts = report.orchestrator_starts.map_or_else(String::new, |n| format!("; {n} orchestrator start(s)"));
    let _ = writeln!(
        md,
        "{} subjects, {} training trials of {} decisions, {} evaluation trials of {} steps after each, {} steps/s, \
         training on {:?}, evaluation on {:?}; timing {}{starts}. Rewards are per 1000 steps; every interval is a 95% \
         interval: the learner's (stages, rise, normalised score) over {}, the references' (oracle, always human, \
         always autopilot, random, face ceiling) over the {} evaluation trials, which every learner seed flies alike; \
         none is drawn from fewer than three values. The normalised score is 0 at the better of always-human and \
         always-autopilot and 1 at the oracle.\n",
        study.subjects.len(),
        p.training_trials,
        p.decisions_per_trial,
        p.evaluation_trials,
        p.evaluation_trial_steps,
        p.steps_per_s,
        p.disturbance,
        p.evaluation_disturbance(),
        r.timing,
        intervals_over(r),
        p.evaluation_trials
    );
    if !r.learners.is_empty() {
        side_by_side(&mut md, r);
    }
    let _ = writeln!(
        md,
        "## Table 1: {} (primary), mean evaluation reward per 1000 steps after each training stage\n",
        learner_label(r)
    );
    table_one(&mut md, r, p.training_sessions);
    for (name, l) in &r.learners {
        let _ = writeln!(md, "## Table 1: {name}, {}\n", learner_label(l));
        table_one(&mut md, l, p.training_sessions);
    }
    let _ = writeln!(
        md,
        "![learning curves](plots/learning_curves.svg)\n\nLearning curves: each learner's normalised score after each \
         stage (0 = the better fixed policy, 1 = the oracle) with its 95% interval as a band (over what, in the \
         legend; no band over fewer than three values), the face ceiling as a line (PNG beside each SVG in `plots/`).\n"
    );
    let _ = writeln!(md, "![normalised score against in-play AUC](plots/score_vs_auc.svg)\n");
    if !report.sessions.is_empty() {
        let _ = writeln!(
            md,
            "## Sessions\n\n| subject | learner seed | status | attempts | interrupted | stations |\n|---|---|---|---|---|---|"
        );
        for s in report.sessions {
            let _ = writeln!(
                md,
                "| {} | {} | {:?} | {} | {} | {} |",
                s.subject,
                s.learner_seed.map_or_else(|| "-".to_string(), |seed| seed.to_string()),
                s.status,
                s.attempts,
                s.interrupted_attempts,
                s.stations.join(", ")
            );
        }
    }
    for (i, job) in report.cross_subject.iter().enumerate() {
        let _ = writeln!(
            md,
            "\n## Cross-subject job {}: {:?}\n\nA fresh agent per fold, {} offline gradient steps on the recorded \
             transitions of its training subjects, frozen, flown on {} evaluation trials of each test subject, once per \
             learner seed. Cells: mean reward per 1000 steps with its 95% interval over {} learner seed(s) x {} \
             evaluation trials, both sources of variance (normalised score in brackets, with its interval; `decides as` \
             where every seed's agent gave every window to the same controller).\n",
            i + 1,
            job.kind,
            job.gradient_steps,
            job.evaluation_trials,
            job.cells.first().map_or(0, |c| c.learner_seeds.len()),
            job.evaluation_trials
        );
        md.push_str(&matrix_markdown(job));
        let _ = writeln!(md, "\n![cross-subject job {}](plots/cross_subject_{}.svg)", i + 1, i + 1);
    }
    let data = if report.orchestrator_starts.is_some() {
        "Every stream of every session is in `recordings/sessions/<session>/<stream>.jsonl` (emotion, decision, \
         transition, state, status, ack; one message per line, envelope included), the learner's in \
         `recordings/learner/<agent>/`. One line loads one: `pandas.read_json(path, lines=True)` or \
         `polars.read_ndjson(path)`. `state.json` is every session's attempts; `assignment.json` the recorded session \
         order; `study.toml` the resolved study file."
    } else {
        "`results.json` holds every figure above (the primary learner's at the top level, the others' under \
         `learners`), `study.toml` the resolved study file, `checkpoints/` the agents."
    };
    let _ = writeln!(md, "\n## The data\n\n{data}");
    md
}

/// Rows: the training set; columns: the test subject.
fn matrix_markdown(job: &JobReport) -> String {
    let tests: Vec<String> = job.cells.iter().map(|c| c.test.clone()).fold(Vec::new(), |mut v, t| {
        if !v.contains(&t) {
            v.push(t);
        }
        v
    });
    let rows: Vec<Vec<String>> = job.cells.iter().map(|c| c.train.clone()).fold(Vec::new(), |mut v, t| {
        if !v.contains(&t) {
            v.push(t);
        }
        v
    });
    let mut md = String::from("| trained on \\ tested on |");
    for t in &tests {
        let _ = write!(md, " {t} |");
    }
    md.push_str("\n|---|");
    md.push_str(&"---|".repeat(tests.len()));
    md.push('\n');
    for row in &rows {
        let label = if row.len() > 3 { format!("{} subjects (all but the tested)", row.len()) } else { row.join(", ") };
        let _ = write!(md, "| {label} |");
        for t in &tests {
            match job.cells.iter().find(|c| &c.train == row && &c.test == t) {
                Some(c) => {
                    let score = match (c.normalised_score, c.normalised_score_ci95) {
                        (Some(v), Some(ci)) => format!("{v:.2} ± {ci:.2}"),
                        (Some(v), None) => format!("{v:.2}"),
                        (None, _) => "no headroom".into(),
                    };
                    let mean = c.interval.as_ref().map_or_else(|| format!("{:.1}", c.mean), with_interval);
                    let fixed = c.decides_like.as_deref().map_or_else(String::new, |f| format!("; decides as {f}"));
                    let _ = write!(md, " {mean} ({score}{fixed}) |");
                }
                None => md.push_str(" |"),
            }
        }
        md.push('\n');
    }
    md
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// `report.md` as one self-contained page: the same text, its plots inline.
/// Writes a one-plot page `<name>.json` (`value`), `<name>.md` (`markdown`, naming
/// `plots/<name>.svg`), `<name>.html` (the same with the plot inline) and `plots/<name>.{svg,png}`
/// into `dir` (`study sweep`'s and `study power`'s); returns the markdown's path.
pub(crate) fn write_page(
    dir: &Path,
    name: &str,
    title: &str,
    value: &impl Serialize,
    markdown: &str,
    plot: &impl crate::findings::plots::Plot,
) -> Result<std::path::PathBuf, String> {
    let write = |path: &Path, bytes: &[u8]| std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()));
    let plots = dir.join("plots");
    std::fs::create_dir_all(&plots).map_err(|e| format!("{}: {e}", plots.display()))?;
    write(&dir.join(format!("{name}.json")), &serde_json::to_vec_pretty(value).map_err(|e| e.to_string())?)?;
    let svg = write_plot(plot, &plots, name).map_err(|e| e.to_string())?;
    let path = dir.join(format!("{name}.md"));
    write(&path, markdown.as_bytes())?;
    write(&dir.join(format!("{name}.html")), report_html(title, markdown, &[(name.to_string(), svg)]).as_bytes())?;
    Ok(path)
}

/// `markdown` as one page with the plots' SVGs inline (where it names `plots/<name>.svg`).
pub(crate) fn report_html(study: &str, markdown: &str, svgs: &[(String, String)]) -> String {
    let parser = pulldown_cmark::Parser::new_ext(markdown, pulldown_cmark::Options::ENABLE_TABLES);
    let mut body = String::new();
    pulldown_cmark::html::push_html(&mut body, parser);
    for (name, svg) in svgs {
        let svg = svg.trim_start_matches(|c| c != '<');
        let svg = svg.strip_prefix("<?xml").map_or(svg, |rest| rest.split_once("?>").map_or(rest, |(_, after)| after));
        let pattern = format!("src=\"plots/{name}.svg\"");
        if let Some(at) = body.find(&pattern) {
            let start = body[..at].rfind("<img").unwrap_or(at);
            let end = body[at..].find("/>").map_or(body.len(), |e| at + e + 2);
            body.replace_range(start..end, &format!("<figure class=\"plot\" id=\"{name}\">{svg}</figure>"));
        }
    }
    format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>Study {}</title>\n<style>\
         body{{font-family:sans-serif;max-width:1400px;margin:2em auto;padding:0 1em}}\
         table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #ccc;padding:2px 6px;text-align:right}}\
         figure.plot svg{{max-width:100%;height:auto}}</style></head>\n<body>\n{body}</body></html>\n",
        escape(study)
    )
}
