//! The end of an orchestrated study: `results.json` (the per-subject Table 1 between the
//! baselines, every session's attempts, the cross-subject jobs) and `report.md` with its plots
//! as SVG under `plots/` (learning curves per subject, the cross-subject matrices, the
//! baselines). Plots are drawn here, by hand, so that the same results give the same bytes.

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use crate::cross_subject::{JobReport, run_job};
use crate::results::{StudyResults, subject_result};
use crate::run::study_baselines;
use crate::study::Study;
use crate::study_dir::StudyDir;
use crate::study_state::{AttemptOutcome, SessionStatus, StudyState};

use crate::plots::{CrossSubjectMap, LearningCurves, ScoreVsAuc, write_plot};

#[derive(Debug, Clone, Serialize)]
pub struct SessionSummary {
    pub subject: String,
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
    for (i, s) in study.subjects.iter().enumerate() {
        let Some(session) = state.sessions.iter().find(|x| x.subject == s.id) else { continue };
        if let (SessionStatus::Done, Some(result)) = (session.status, session.merged_result()) {
            let mut merged = subject_result(&result, &baselines[i], s.profile.separable);
            merged.learner_seeds = vec![study.file.learner.seed];
            subjects.push(merged);
        }
    }
    let timing = format!("{:?}", study.file.study.timing).to_lowercase();
    let mut results = StudyResults::new(study.id(), &timing, subjects);
    results.wall_s = crate::time::unix_now_s() - state.started_unix_s;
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
    let plots = dir.root.join("plots");
    std::fs::create_dir_all(&plots).map_err(|e| format!("{}: {e}", plots.display()))?;
    let mut svgs = vec![
        ("learning_curves".to_string(), write_plot(&LearningCurves(&all.results), &plots, "learning_curves")),
        ("score_vs_auc".to_string(), write_plot(&ScoreVsAuc(&all.results), &plots, "score_vs_auc")),
    ];
    for (i, job) in all.cross_subject.iter().enumerate() {
        let name = format!("cross_subject_{}", i + 1);
        let svg = write_plot(&CrossSubjectMap(job), &plots, &name);
        svgs.push((name, svg));
    }
    let svgs: Vec<(String, String)> = svgs
        .into_iter()
        .map(|(name, svg)| svg.map(|s| (name, s)).map_err(|e| e.to_string()))
        .collect::<Result<_, _>>()?;
    let markdown = report_markdown(study, &all);
    write(&dir.report(), markdown.as_bytes())?;
    write(&dir.root.join("report.html"), report_html(&all.results.study, &markdown, &svgs).as_bytes())?;
    tracing::info!("orchestrator: results and report written in {:.1} s", started.elapsed().as_secs_f64());
    Ok(())
}

fn report_markdown(study: &Study, all: &OrchestratedResults) -> String {
    let r = &all.results;
    let p = &study.file.protocol;
    let mut md = String::new();
    let _ = writeln!(md, "# Study `{}`\n", r.study);
    let _ = writeln!(
        md,
        "{} subjects, {} training trials of {} decisions, {} evaluation trials of {} steps after each, {} steps/s, \
         training on {:?}, evaluation on {:?}; timing {}; {} orchestrator start(s).\n",
        study.subjects.len(),
        p.training_trials,
        p.decisions_per_trial,
        p.evaluation_trials,
        p.evaluation_trial_steps,
        p.steps_per_s,
        p.disturbance,
        p.evaluation_disturbance(),
        r.timing,
        all.orchestrator_starts
    );
    let _ = writeln!(md, "## Table 1: mean evaluation reward per 1000 steps after each training stage\n");
    let mut header = String::from("| subject | profile | AUC |");
    let mut rule = String::from("|---|---|---|");
    for i in 0..r.median_stage_means.len() {
        let _ = write!(header, " stage {} |", i + 1);
        rule.push_str("---|");
    }
    header.push_str(" oracle | always human | always autopilot | random | normalised |");
    rule.push_str("---|---|---|---|---|");
    let _ = writeln!(md, "{header}\n{rule}");
    for s in &r.subjects {
        let mut line = format!("| {} | {} | {:.3} |", s.subject, s.name, s.separability_auc);
        for (m, e) in s.stage_means.iter().zip(&s.stages) {
            let _ = write!(line, " {m:.1} ± {:.1} |", e.ci95);
        }
        let _ = write!(
            line,
            " {:.1} | {:.1} | {:.1} | {:.1} | {} |",
            s.oracle.mean,
            s.always_human.mean,
            s.always_autopilot.mean,
            s.random.mean,
            s.normalised_score.map_or_else(|| "n/a".into(), |v| format!("{v:.2}"))
        );
        let _ = writeln!(md, "{line}");
    }
    let medians: Vec<String> = r.median_stage_means.iter().map(|m| format!("{m:.1}")).collect();
    let _ = writeln!(
        md,
        "\nMedian stage means: {}. Median normalised score: {} ({} subject(s) without measurable headroom: their \
         oracle is not better than their better floor, so no score).\n",
        medians.join(" / "),
        r.median_normalised_score.map_or_else(|| "n/a".into(), |v| format!("{v:.2}")),
        r.subjects_without_headroom
    );
    let _ = writeln!(
        md,
        "![learning curves](plots/learning_curves.svg)\n\nLearning curves: the learner's mean over seeds with its \
         95% interval as a band, every reference as a line (PNG beside each SVG in `plots/`).\n"
    );
    let _ = writeln!(md, "![normalised score against separability AUC](plots/score_vs_auc.svg)\n");
    let _ =
        writeln!(md, "## Sessions\n\n| subject | status | attempts | interrupted | stations |\n|---|---|---|---|---|");
    for s in &all.sessions {
        let _ = writeln!(
            md,
            "| {} | {:?} | {} | {} | {} |",
            s.subject,
            s.status,
            s.attempts,
            s.interrupted_attempts,
            s.stations.join(", ")
        );
    }
    for (i, job) in all.cross_subject.iter().enumerate() {
        let _ = writeln!(
            md,
            "\n## Cross-subject job {}: {:?}\n\nA fresh agent per fold, {} offline gradient steps on the recorded \
             transitions of its training subjects, frozen, flown on {} evaluation trials of each test subject. Cells: \
             mean reward per 1000 steps (normalised score in brackets).\n",
            i + 1,
            job.kind,
            job.gradient_steps,
            job.evaluation_trials
        );
        md.push_str(&matrix_markdown(job));
        let _ = writeln!(md, "\n![cross-subject job {}](plots/cross_subject_{}.svg)", i + 1, i + 1);
    }
    let _ = writeln!(
        md,
        "\n## The data\n\nEvery stream of every session is in `recordings/sessions/<session>/<stream>.jsonl` \
         (emotion, decision, transition, state, status, ack; one message per line, envelope included), the \
         learner's in `recordings/learner/<agent>/`. One line loads one: `pandas.read_json(path, lines=True)` or \
         `polars.read_ndjson(path)`. `state.json` is every session's attempts; `assignment.json` the recorded \
         session order; `study.toml` the resolved study file."
    );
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
                    let score = c.normalised_score.map_or_else(|| "n/a".into(), |v| format!("{v:.2}"));
                    let _ = write!(md, " {:.1} ({score}) |", c.mean);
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
fn report_html(study: &str, markdown: &str, svgs: &[(String, String)]) -> String {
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
