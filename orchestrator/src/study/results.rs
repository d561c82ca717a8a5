//! A study's results: per subject, the paper's Table 1 (mean evaluation reward after each
//! training stage) between the subject's baselines on the same evaluation trials, and the
//! normalised score (0: the better of always-human and always-autopilot, 1: the oracle).

use serde::{Deserialize, Serialize};

use crate::station::session::SessionResult;
use crate::subjects::baselines::{Estimate, ProfileBaselines, estimate};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubjectResult {
    /// The profile's name (`blendlab subjects list`).
    pub name: String,
    /// The pseudonymous subject id of the study file.
    pub subject: String,
    pub agent: String,
    pub station: String,
    pub separability_auc: f64,
    /// Mean reward per evaluation trial after each training stage.
    pub stage_means: Vec<f64>,
    pub stages: Vec<Estimate>,
    pub oracle: Estimate,
    pub always_human: Estimate,
    pub always_autopilot: Estimate,
    pub random: Estimate,
    /// The oracle improved by rollout (`subjects::baselines`); absent in results written before it.
    #[serde(default)]
    pub hindsight: Option<Estimate>,
    /// What a logistic reader of the newest face sample achieves: the learner's ceiling.
    #[serde(default)]
    pub face_ceiling: Option<Estimate>,
    /// `face_ceiling` on the normalised scale (0 the better floor, 1 the oracle).
    #[serde(default)]
    pub face_ceiling_score: Option<f64>,
    /// The oracle minus the better floor, paired by trial.
    pub oracle_headroom: Estimate,
    /// After the last stage; `null` where the oracle is not measurably better than the better
    /// floor (see [`normalised`]).
    pub normalised_score: Option<f64>,
    pub normalised_stage_scores: Vec<Option<f64>>,
    pub training_rewards: Vec<f64>,
    /// Fraction of training decisions that gave the human control.
    pub human_decision_fraction: f64,
    pub stale_steps: u64,
    pub lockstep_timeouts: u64,
}

/// 0 at the better floor, 1 at the oracle. `None` where the oracle's paired headroom over the
/// better floor is not significant (its 95% interval reaches 0): with the evaluation's few
/// trials such a subject has nothing measurable to learn, and dividing by the headroom would
/// only amplify noise.
pub fn normalised(value: f64, baselines: &ProfileBaselines) -> Option<f64> {
    let floor = baselines.always_human.mean.max(baselines.always_autopilot.mean);
    let headroom = baselines.oracle_headroom();
    let span = baselines.oracle.mean - floor;
    (span > 1e-9 && headroom.mean - headroom.ci95 > 0.0).then(|| (value - floor) / span)
}

pub fn subject_result(session: &SessionResult, baselines: &ProfileBaselines) -> SubjectResult {
    let normalised_stage_scores: Vec<Option<f64>> =
        session.stage_means.iter().map(|m| normalised(*m, baselines)).collect();
    SubjectResult {
        name: session.profile.clone(),
        subject: session.subject.clone(),
        agent: session.agent.clone(),
        station: session.station.clone(),
        separability_auc: baselines.separability_auc,
        stage_means: session.stage_means.clone(),
        stages: session.stage_trial_rewards.iter().map(|r| estimate(r)).collect(),
        oracle: baselines.oracle.clone(),
        always_human: baselines.always_human.clone(),
        always_autopilot: baselines.always_autopilot.clone(),
        random: baselines.random.clone(),
        hindsight: Some(baselines.hindsight.clone()),
        face_ceiling: Some(baselines.face_ceiling.clone()),
        face_ceiling_score: normalised(baselines.face_ceiling.mean, baselines),
        oracle_headroom: baselines.oracle_headroom(),
        normalised_score: normalised_stage_scores.last().copied().flatten(),
        normalised_stage_scores,
        training_rewards: session.training_rewards.clone(),
        human_decision_fraction: session.human_decisions as f64 / session.decisions.max(1) as f64,
        stale_steps: session.stale_steps,
        lockstep_timeouts: session.lockstep_timeouts,
    }
}

fn score_text(score: Option<f64>) -> String {
    score.map_or_else(|| "n/a".into(), |s| format!("{s:.2}"))
}

pub fn median(values: &[f64]) -> f64 {
    let mut sorted: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f64::total_cmp);
    match sorted.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => sorted[n / 2],
        n => (sorted[n / 2 - 1] + sorted[n / 2]) / 2.0,
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudyResults {
    pub study: String,
    pub timing: String,
    pub subjects: Vec<SubjectResult>,
    /// Over the subjects whose score is defined; `null` when none is.
    pub median_normalised_score: Option<f64>,
    /// Subjects whose oracle is not measurably better than their better floor (score `null`).
    pub subjects_without_headroom: usize,
    /// The median over subjects of each stage's mean reward (the paper's learning curve).
    pub median_stage_means: Vec<f64>,
    pub wall_s: f64,
    /// Where the results, the resolved study file and the checkpoints were written.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub out_dir: Option<String>,
    /// What the learner was offered (received, accepted, duplicates, rejected by reason).
    pub learner: serde_json::Value,
}

impl StudyResults {
    pub fn new(study: &str, timing: &str, subjects: Vec<SubjectResult>) -> Self {
        let stages = subjects.iter().map(|s| s.stage_means.len()).max().unwrap_or(0);
        let median_stage_means = (0..stages)
            .map(|i| median(&subjects.iter().filter_map(|s| s.stage_means.get(i).copied()).collect::<Vec<_>>()))
            .collect();
        Self {
            study: study.into(),
            timing: timing.into(),
            median_normalised_score: {
                let scores: Vec<f64> = subjects.iter().filter_map(|s| s.normalised_score).collect();
                (!scores.is_empty()).then(|| median(&scores))
            },
            subjects_without_headroom: subjects.iter().filter(|s| s.normalised_score.is_none()).count(),
            median_stage_means,
            subjects,
            wall_s: 0.0,
            out_dir: None,
            learner: serde_json::Value::Null,
        }
    }

    /// The paper's Table 1 per subject, beside the baselines, as text.
    pub fn table(&self) -> String {
        let stages = self.median_stage_means.len();
        let mut out = String::new();
        let mut header = format!("{:<24} {:>5} ", "subject", "AUC");
        for i in 0..stages {
            header.push_str(&format!("{:>9}", format!("stage {}", i + 1)));
        }
        header.push_str(&format!(
            " {:>8} {:>8} {:>9} {:>9} {:>9} {:>10} {:>8}\n",
            "oracle", "human", "autopilot", "hindsight", "face ceil", "normalised", "ceiling"
        ));
        out.push_str(&header);
        for s in &self.subjects {
            let mut line = format!("{:<24} {:>5.3} ", format!("{} ({})", s.subject, s.name), s.separability_auc);
            for m in &s.stage_means {
                line.push_str(&format!("{m:>9.1}"));
            }
            let mean = |e: &Option<Estimate>| e.as_ref().map_or_else(|| "n/a".into(), |e| format!("{:.1}", e.mean));
            line.push_str(&format!(
                " {:>8.1} {:>8.1} {:>9.1} {:>9} {:>9} {:>10} {:>8}\n",
                s.oracle.mean,
                s.always_human.mean,
                s.always_autopilot.mean,
                mean(&s.hindsight),
                mean(&s.face_ceiling),
                score_text(s.normalised_score),
                score_text(s.face_ceiling_score)
            ));
            out.push_str(&line);
        }
        let mut line = format!("{:<24} {:>5} ", "median", "");
        for m in &self.median_stage_means {
            line.push_str(&format!("{m:>9.1}"));
        }
        line.push_str(&format!(
            " {:>8} {:>8} {:>9} {:>9} {:>9} {:>10} {:>8}\n",
            "",
            "",
            "",
            "",
            "",
            score_text(self.median_normalised_score),
            ""
        ));
        out.push_str(&line);
        out
    }
}
