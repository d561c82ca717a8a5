//! The end of an orchestrated study: `results.json` (the per-subject Table 1 between the
//! baselines, every session's attempts, the cross-subject jobs) and `report.md` with its plots
//! as SVG under `plots/` (learning curves per subject, the cross-subject matrices, the
//! baselines). Plots are drawn here, by hand, so that the same results give the same bytes.

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use crate::jobs::cross_subject::{JobReport, run_job};
use crate::scheduler::state::{AttemptOutcome, SessionStatus, StudyState};
use crate::study_dir::StudyDir;
use blendlab_core::results::{StudyResults, subject_result};
use blendlab_core::run::study_baselines;
use blendlab_core::study::Study;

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
    results.wall_s = blendlab_core::time::unix_now_s() - state.started_unix_s;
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
    write(&plots.join("learning_curves.svg"), learning_curves_svg(&all.results).as_bytes())?;
    for (i, job) in all.cross_subject.iter().enumerate() {
        write(&plots.join(format!("cross_subject_{}.svg", i + 1)), matrix_svg(job).as_bytes())?;
    }
    write(&dir.report(), report_markdown(study, &all).as_bytes())?;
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
    let _ = writeln!(md, "![learning curves](plots/learning_curves.svg)\n");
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

const PALETTE: [&str; 8] = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f"];

/// Stage means per subject (solid) with the subject's oracle (dashed) and better floor (dotted).
fn learning_curves_svg(r: &StudyResults) -> String {
    let (w, h, left, right, top, bottom) = (640.0, 400.0, 60.0, 150.0, 30.0, 40.0);
    let stages = r.median_stage_means.len().max(1);
    let values: Vec<f64> = r
        .subjects
        .iter()
        .flat_map(|s| {
            s.stage_means.iter().copied().chain([s.oracle.mean, s.always_human.mean.max(s.always_autopilot.mean)])
        })
        .filter(|v| v.is_finite())
        .collect();
    let (lo, hi) = values.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
    let (lo, hi) = if lo.is_finite() && hi > lo { (lo, hi) } else { (lo.min(0.0) - 1.0, hi.max(0.0) + 1.0) };
    let x = |i: usize| left + (w - left - right) * if stages > 1 { i as f64 / (stages - 1) as f64 } else { 0.5 };
    let y = |v: f64| top + (h - top - bottom) * (hi - v) / (hi - lo);
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"11\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <text x=\"{left}\" y=\"18\" font-size=\"13\">Mean evaluation reward after each stage (dashed: oracle, dotted: better floor)</text>\n"
    );
    for v in [lo, (lo + hi) / 2.0, hi] {
        let yy = y(v);
        let _ = writeln!(
            svg,
            "<line x1=\"{left}\" x2=\"{}\" y1=\"{yy:.1}\" y2=\"{yy:.1}\" stroke=\"#ddd\"/><text x=\"4\" y=\"{:.1}\">{v:.0}</text>",
            w - right,
            yy + 4.0
        );
    }
    for i in 0..stages {
        let _ =
            writeln!(svg, "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">stage {}</text>", x(i), h - 15.0, i + 1);
    }
    for (k, s) in r.subjects.iter().enumerate() {
        let colour = PALETTE[k % PALETTE.len()];
        let points: Vec<String> =
            s.stage_means.iter().enumerate().map(|(i, v)| format!("{:.1},{:.1}", x(i), y(*v))).collect();
        let _ = writeln!(
            svg,
            "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\" points=\"{}\"/>",
            points.join(" ")
        );
        for (value, dash) in [(s.oracle.mean, "6,3"), (s.always_human.mean.max(s.always_autopilot.mean), "2,3")] {
            let _ = writeln!(
                svg,
                "<line x1=\"{left}\" x2=\"{}\" y1=\"{:.1}\" y2=\"{:.1}\" stroke=\"{colour}\" stroke-dasharray=\"{dash}\" opacity=\"0.6\"/>",
                w - right,
                y(value),
                y(value)
            );
        }
        let _ = writeln!(
            svg,
            "<text x=\"{}\" y=\"{}\" fill=\"{colour}\">{} ({})</text>",
            w - right + 8.0,
            top + 14.0 * k as f64 + 10.0,
            escape(&s.subject),
            escape(&s.name)
        );
    }
    svg.push_str("</svg>\n");
    svg
}

/// The job's cells as a heat map of normalised scores (grey: no score), means written in.
fn matrix_svg(job: &JobReport) -> String {
    let tests: Vec<&str> = job.cells.iter().map(|c| c.test.as_str()).fold(Vec::new(), |mut v, t| {
        if !v.contains(&t) {
            v.push(t);
        }
        v
    });
    let rows: Vec<&Vec<String>> = job.cells.iter().map(|c| &c.train).fold(Vec::new(), |mut v, t| {
        if !v.contains(&t) {
            v.push(t);
        }
        v
    });
    let (cell_w, cell_h, left, top) = (80.0, 28.0, 160.0, 50.0);
    let (w, h) = (left + cell_w * tests.len() as f64 + 10.0, top + cell_h * rows.len() as f64 + 10.0);
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"11\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"4\" y=\"16\" font-size=\"13\">{:?}: rows trained on, columns tested on</text>\n",
        job.kind
    );
    for (j, t) in tests.iter().enumerate() {
        let _ = writeln!(
            svg,
            "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{}</text>",
            left + cell_w * (j as f64 + 0.5),
            top - 8.0,
            escape(t)
        );
    }
    for (i, row) in rows.iter().enumerate() {
        let label = if row.len() > 3 { format!("all but the tested ({})", row.len()) } else { row.join(", ") };
        let yy = top + cell_h * i as f64;
        let _ = writeln!(svg, "<text x=\"4\" y=\"{:.1}\">{}</text>", yy + cell_h * 0.6, escape(&label));
        for (j, t) in tests.iter().enumerate() {
            let Some(c) = job.cells.iter().find(|c| &c.train == *row && c.test == *t) else { continue };
            let fill = c.normalised_score.map_or_else(
                || "#cccccc".to_string(),
                |s| {
                    let v = s.clamp(0.0, 1.0);
                    format!(
                        "rgb({},{},{})",
                        (255.0 * (1.0 - v)) as u8,
                        (120.0 + 100.0 * v) as u8,
                        (255.0 * (1.0 - v)) as u8
                    )
                },
            );
            let xx = left + cell_w * j as f64;
            let _ = writeln!(
                svg,
                "<rect x=\"{xx:.1}\" y=\"{yy:.1}\" width=\"{cell_w}\" height=\"{cell_h}\" fill=\"{fill}\" stroke=\"white\"/>\
                 <text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{:.0}</text>",
                xx + cell_w / 2.0,
                yy + cell_h * 0.62,
                c.mean
            );
        }
    }
    svg.push_str("</svg>\n");
    svg
}
