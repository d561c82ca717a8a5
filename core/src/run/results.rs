//! A study's results: per subject, the paper's Table 1 (mean evaluation reward after each
//! training stage) between the subject's baselines on the same evaluation trials, and the
//! normalised score (0: the better of always-human and always-autopilot, 1: the oracle).

use blendlab_env::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::stats::{crossed, crossed_ratio};
use crate::subjects::baselines::{Estimate, ProfileBaselines, Strategy, estimate};
use crate::wire::record::{GateVerdict, SessionResult};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubjectResult {
    /// The profile's name (`blendlab subjects list`).
    pub name: String,
    /// The pseudonymous subject id of the study file.
    pub subject: String,
    pub agent: String,
    pub station: String,
    pub separability_auc: f64,
    /// The face's AUC in play, confounders included (`subjects::baselines::FaceReader`).
    #[serde(default)]
    pub in_play_auc: f64,
    /// The profile is one of the separable set (`median_normalised_score_separable`).
    #[serde(default)]
    pub separable: bool,
    /// The learner seeds this subject's figures are over (one whole run each).
    #[serde(default)]
    pub learner_seeds: Vec<u64>,
    /// Mean reward per evaluation trial after each training stage (mean over the seeds).
    pub stage_means: Vec<f64>,
    /// The same for each learner seed, in `learner_seeds`' order.
    #[serde(default)]
    pub stage_means_by_seed: Vec<Vec<f64>>,
    /// Per stage, the evaluation reward over the learner seeds and the evaluation trials.
    pub stages: Vec<Estimate>,
    /// The last stage minus the first, paired by seed and evaluation trial.
    #[serde(default)]
    pub stage_rise: Option<Estimate>,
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
    /// The last stage's evaluation rewards, `[seed][trial]` in `learner_seeds`' order, and the
    /// better floor's and the oracle's on the same trials: what a sweep's and a power
    /// analysis's resampling draws from.
    #[serde(default)]
    pub evaluation_rewards_by_seed: Vec<Vec<f64>>,
    #[serde(default)]
    pub better_floor_trials: Vec<f64>,
    #[serde(default)]
    pub oracle_trials: Vec<f64>,
    /// The face ceiling's reward per evaluation trial (empty in results written before it was
    /// kept), so that an interval over trials can resample the ceiling with the learner.
    #[serde(default)]
    pub face_ceiling_trials: Vec<f64>,
    /// After the last stage, the mean over the seeds; `null` where the oracle is not measurably
    /// better than the better floor (see [`normalised`]).
    pub normalised_score: Option<f64>,
    /// Half-width of its 95% interval over the learner seeds and the evaluation trials
    /// (`null` without a score, or with one seed and one trial).
    #[serde(default)]
    pub normalised_score_ci95: Option<f64>,
    /// The same as an estimate that says what it is over.
    #[serde(default)]
    pub normalised_score_interval: Option<Estimate>,
    #[serde(default)]
    pub normalised_scores_by_seed: Vec<Option<f64>>,
    /// The last stage's reward minus the better floor's, paired by trial, over the learner
    /// seeds and the evaluation trials.
    #[serde(default)]
    pub advantage_over_floor: Option<Estimate>,
    pub normalised_stage_scores: Vec<Option<f64>>,
    /// The per-subject gate's verdict the last evaluation block flew under, per learner seed in
    /// `learner_seeds`' order (empty: the learner has no gate).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub gates_by_seed: Vec<GateVerdict>,
    /// Of those, the sessions whose face gave no evidence: the autopilot flew them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gated_sessions: Option<usize>,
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

/// The normalised score's interval over a seeds x trials table of evaluation rewards
/// (`rewards[seed][trial]`, flown on the baselines' trials): each trial's gain over the better
/// floor against the oracle's room on it ([`crossed_ratio`]); `None` where [`normalised`] gives
/// no score.
pub fn normalised_interval(rewards: &[Vec<f64>], baselines: &ProfileBaselines) -> Option<Estimate> {
    normalised(baselines.oracle.mean, baselines)?;
    let floor = baselines.trials(baselines.better_floor());
    let room: Vec<f64> = baselines.trials(Strategy::Oracle).iter().zip(floor).map(|(o, f)| o - f).collect();
    let gains: Vec<Vec<f64>> = rewards.iter().map(|r| r.iter().zip(floor).map(|(v, f)| v - f).collect()).collect();
    Some(crossed_ratio(&gains, &room))
}

/// One run's result: [`merge_seeds`] of one.
pub fn subject_result(session: &SessionResult, baselines: &ProfileBaselines, separable: bool) -> SubjectResult {
    merge_seeds(&[(0, session)], baselines, separable)
}

/// A subject's result over whole runs with different learner seeds, on the same evaluation
/// trials: stage means and scores averaged over the seeds, every interval over both the seeds
/// and the trials ([`crossed`]: a seed's score on the study's few trials is itself an estimate).
pub fn merge_seeds(runs: &[(u64, &SessionResult)], baselines: &ProfileBaselines, separable: bool) -> SubjectResult {
    let first = runs[0].1;
    let n = runs.len() as f64;
    let stages = first.stage_trial_rewards.len();
    // Per stage, the seeds x trials table of evaluation rewards.
    let table = |k: usize| -> Vec<Vec<f64>> { runs.iter().map(|(_, r)| r.stage_trial_rewards[k].clone()).collect() };
    let cells = |k: usize, f: &dyn Fn(usize, f64) -> f64| -> Vec<Vec<f64>> {
        table(k).into_iter().map(|row| row.into_iter().enumerate().map(|(t, v)| f(t, v)).collect()).collect()
    };
    let stage_means: Vec<f64> =
        (0..first.stage_means.len()).map(|k| runs.iter().map(|(_, r)| r.stage_means[k]).sum::<f64>() / n).collect();
    let normalised_stage_scores: Vec<Option<f64>> = stage_means.iter().map(|m| normalised(*m, baselines)).collect();
    let by_seed: Vec<Option<f64>> =
        runs.iter().map(|(_, r)| r.stage_means.last().and_then(|m| normalised(*m, baselines))).collect();
    let scores: Option<Vec<f64>> = by_seed.iter().copied().collect();
    let floor_trials = baselines.trials(baselines.better_floor());
    let floor_of = |t: usize| floor_trials.get(t).copied().unwrap_or(f64::NAN);
    let advantage = (stages >= 1).then(|| crossed(&cells(stages - 1, &|t, v| v - floor_of(t))));
    let score_interval = scores.as_ref().and_then(|s| {
        let e = normalised_interval(&table(stages - 1), baselines)?;
        // The ratio is the seeds' mean score up to rounding; keep the point figure the seeds
        // give, bit for bit.
        Some(Estimate { mean: estimate(s).mean, ..e })
    });
    let stage_rise = (stages >= 2).then(|| {
        let (last, first) = (table(stages - 1), table(0));
        let diffs: Vec<Vec<f64>> =
            last.iter().zip(&first).map(|(l, f)| l.iter().zip(f).map(|(a, b)| a - b).collect()).collect();
        crossed(&diffs)
    });
    let gates_by_seed: Vec<GateVerdict> =
        runs.iter().filter_map(|(_, r)| r.evaluation_gates.last().cloned().flatten()).collect();
    // A verdict for every seed or none: a learner has a gate or not.
    let gates_by_seed = if gates_by_seed.len() == runs.len() { gates_by_seed } else { Vec::new() };
    let gated_sessions = (!gates_by_seed.is_empty()).then(|| gates_by_seed.iter().filter(|g| g.gated).count());
    let mean_of = |f: &dyn Fn(&SessionResult) -> f64| runs.iter().map(|(_, r)| f(r)).sum::<f64>() / n;
    let training_rewards = (0..first.training_rewards.len())
        .map(|k| runs.iter().map(|(_, r)| r.training_rewards.get(k).copied().unwrap_or(f64::NAN)).sum::<f64>() / n)
        .collect();
    SubjectResult {
        name: first.profile.clone(),
        subject: first.subject.clone(),
        agent: first.agent.clone(),
        station: first.station.clone(),
        separability_auc: baselines.separability_auc,
        in_play_auc: baselines.in_play_auc,
        separable,
        learner_seeds: runs.iter().map(|(seed, _)| *seed).collect(),
        stages: (0..stages).map(|k| crossed(&table(k))).collect(),
        stage_means_by_seed: runs.iter().map(|(_, r)| r.stage_means.clone()).collect(),
        stage_rise,
        stage_means,
        oracle: baselines.oracle.clone(),
        always_human: baselines.always_human.clone(),
        always_autopilot: baselines.always_autopilot.clone(),
        random: baselines.random.clone(),
        hindsight: Some(baselines.hindsight.clone()),
        face_ceiling: Some(baselines.face_ceiling.clone()),
        face_ceiling_score: normalised(baselines.face_ceiling.mean, baselines),
        oracle_headroom: baselines.oracle_headroom(),
        evaluation_rewards_by_seed: if stages >= 1 { table(stages - 1) } else { Vec::new() },
        better_floor_trials: floor_trials.to_vec(),
        oracle_trials: baselines.trials(Strategy::Oracle).to_vec(),
        face_ceiling_trials: baselines.trials(Strategy::FaceCeiling).to_vec(),
        normalised_score: scores.as_ref().map(|s| estimate(s).mean),
        normalised_score_ci95: score_interval.as_ref().map(|e| e.ci95).filter(|c| c.is_finite()),
        normalised_score_interval: score_interval,
        normalised_scores_by_seed: by_seed,
        advantage_over_floor: advantage,
        normalised_stage_scores,
        gates_by_seed,
        gated_sessions,
        training_rewards,
        human_decision_fraction: mean_of(&|r| r.human_decisions as f64 / r.decisions.max(1) as f64),
        stale_steps: runs.iter().map(|(_, r)| r.stale_steps).sum(),
        lockstep_timeouts: runs.iter().map(|(_, r)| r.lockstep_timeouts).sum(),
    }
}

fn score_text(score: Option<f64>) -> String {
    score.map_or_else(|| "n/a".into(), |s| format!("{s:.2}"))
}

/// The median of `values`; `None` when there are none.
fn median_of(values: impl Iterator<Item = f64>) -> Option<f64> {
    let values: Vec<f64> = values.collect();
    (!values.is_empty()).then(|| median(&values))
}

/// The `q` quantile of bootstrap statistics `sorted` (ascending) at rank `round((n - 1) q)`, the
/// bound every interval over resamples here is read at; `None` when there are none.
pub fn resampled_bound(sorted: &[f64], q: f64) -> Option<f64> {
    sorted.get(((sorted.len().checked_sub(1)?) as f64 * q).round() as usize).copied()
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

/// Resamples behind [`SessionRatio`]'s interval.
pub const SESSION_RATIO_RESAMPLES: usize = 2000;
/// Its resampling generator's seed: the interval is a function of the results alone.
const SESSION_RATIO_STREAM: u64 = 0x5E55;

/// The per-session ratio: for each learner seed (a session of every subject under
/// `per_learner_seed`), the separable set's median normalised score over the face ceiling's
/// median; its mean over the seeds, and a 95% percentile-bootstrap interval that resamples the
/// seeds and the evaluation trials together (the trials are the same for every seed, so an
/// interval over seeds alone would leave their luck out), the ceiling recomputed on each
/// resample's trials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionRatio {
    pub mean: f64,
    pub low: f64,
    pub high: f64,
    /// Each seed's ratio, in seed order.
    pub by_session: Vec<f64>,
    pub sessions: usize,
    pub evaluation_trials: usize,
    /// Separable subjects behind each median (the scored ones).
    pub subjects: usize,
    pub resamples: usize,
}

/// A scored subject's normalised score on a resample of seeds and trials: its mean gain over
/// the better floor against the oracle's mean room, both over the drawn trials; `None` where a
/// drawn index is missing or the drawn room is empty.
pub fn resampled_score(s: &SubjectResult, seeds: &[usize], trials: &[usize]) -> Option<f64> {
    let rows: Option<Vec<&[f64]>> =
        seeds.iter().map(|&k| s.evaluation_rewards_by_seed.get(k).map(Vec::as_slice)).collect();
    resampled_gain(s, &rows?, trials)
}

/// The face ceiling's normalised score on the drawn trials; its point figure where its trials
/// were not kept.
fn resampled_ceiling(s: &SubjectResult, trials: &[usize]) -> Option<f64> {
    if s.face_ceiling_trials.is_empty() {
        return s.face_ceiling_score;
    }
    resampled_gain(s, &[&s.face_ceiling_trials], trials)
}

/// The mean gain of `rows` (rewards per trial) over the better floor against the oracle's mean
/// room, over the drawn trials.
fn resampled_gain(s: &SubjectResult, rows: &[&[f64]], trials: &[usize]) -> Option<f64> {
    let (mut gain, mut room) = (0.0, 0.0);
    for &t in trials {
        let floor = *s.better_floor_trials.get(t)?;
        room += s.oracle_trials.get(t)? - floor;
        for row in rows {
            gain += row.get(t)? - floor;
        }
    }
    let (gain, room) = (gain / (rows.len() * trials.len()) as f64, room / trials.len() as f64);
    (room > 1e-9).then_some(gain / room)
}

impl SessionRatio {
    pub fn of(subjects: &[SubjectResult]) -> Option<Self> {
        let scored: Vec<&SubjectResult> = subjects
            .iter()
            .filter(|s| s.separable && s.normalised_score.is_some() && s.face_ceiling_score.is_some())
            .collect();
        let first = scored.first()?;
        let (sessions, trials) = (first.evaluation_rewards_by_seed.len(), first.better_floor_trials.len());
        if sessions == 0 || trials == 0 {
            return None;
        }
        let ceiling = median(&scored.iter().filter_map(|s| s.face_ceiling_score).collect::<Vec<_>>());
        if ceiling.is_nan() || ceiling <= 1e-9 {
            return None;
        }
        let by_session: Vec<f64> = (0..sessions)
            .map(|k| {
                let scores: Vec<f64> = scored.iter().filter_map(|s| *s.normalised_scores_by_seed.get(k)?).collect();
                median(&scores) / ceiling
            })
            .collect();
        if by_session.iter().any(|r| !r.is_finite()) {
            return None;
        }
        let mean = by_session.iter().sum::<f64>() / sessions as f64;
        let mut rng = Rng::derived(SESSION_RATIO_STREAM, 0);
        let mut means = Vec::with_capacity(SESSION_RATIO_RESAMPLES);
        for _ in 0..SESSION_RATIO_RESAMPLES {
            let drawn: Vec<usize> = (0..sessions).map(|_| rng.integers(0, sessions as i64) as usize).collect();
            let trial_draw: Vec<usize> = (0..trials).map(|_| rng.integers(0, trials as i64) as usize).collect();
            let ceiling = median(&scored.iter().filter_map(|s| resampled_ceiling(s, &trial_draw)).collect::<Vec<_>>());
            if ceiling.is_nan() || ceiling <= 1e-9 {
                continue;
            }
            let ratios: Vec<f64> = drawn
                .iter()
                .map(|&k| {
                    let scores: Vec<f64> =
                        scored.iter().filter_map(|s| resampled_score(s, &[k], &trial_draw)).collect();
                    median(&scores) / ceiling
                })
                .filter(|r| r.is_finite())
                .collect();
            if ratios.len() == sessions {
                means.push(ratios.iter().sum::<f64>() / sessions as f64);
            }
        }
        means.sort_by(f64::total_cmp);
        Some(Self {
            mean,
            low: resampled_bound(&means, 0.025)?,
            high: resampled_bound(&means, 0.975)?,
            by_session,
            sessions,
            evaluation_trials: trials,
            subjects: scored.len(),
            resamples: means.len(),
        })
    }
}

impl std::fmt::Display for SessionRatio {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:.2} [{:.2}, {:.2}] over {} sessions x {} trials",
            self.mean, self.low, self.high, self.sessions, self.evaluation_trials
        )
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudyResults {
    pub study: String,
    pub timing: String,
    pub subjects: Vec<SubjectResult>,
    /// Over the subjects whose score is defined; `null` when none is.
    pub median_normalised_score: Option<f64>,
    /// The same over the separable set's subjects.
    #[serde(default)]
    pub median_normalised_score_separable: Option<f64>,
    /// The median `face_ceiling_score` over the separable set: what their faces allow.
    #[serde(default)]
    pub median_face_ceiling_score_separable: Option<f64>,
    /// Each learner seed's separable median over the face ceiling's, with its mean and interval
    /// over the seeds: under `training_sessions = "per_learner_seed"` a seed is a session of every
    /// subject, so this is how the learner does for a person who plays again. `null` where no
    /// separable subject is scored or their ceiling is not above the better floor.
    #[serde(default)]
    pub per_session_ratio: Option<SessionRatio>,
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
    /// What the primary learner was paid (`[learner] learning_signal`), and the potential it was
    /// shaped with (its fingerprint and the command that made it).
    #[serde(default)]
    pub learning_signal: Option<LearningSignalProvenance>,
    /// The study's other learners (`[learners.NAME]`), each with every key above, on the same
    /// subjects and evaluation trials.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub learners: std::collections::BTreeMap<String, StudyResults>,
    /// What computed these numbers: the numeric path, the CPU and the libtorch (on the top-level
    /// results of a run; the learners beside it ran in the same processes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provenance: Option<RunProvenance>,
    /// Where the run's CPU time went (on the top-level results of a run; timing, not a result).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu_split: Option<crate::cpu_split::CpuSplit>,
}

/// The software and numeric path a run's numbers came from. Two runs of one study file whose
/// provenance has the same `numerics.mode` (portable), the same `numerics.identical_on` and the
/// same versions give the same numbers bit for bit (lockstep timing).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunProvenance {
    pub blendlab_version: String,
    pub libtorch_version: Option<String>,
    pub cpu_model: Option<String>,
    /// `null` where the process never fixed one (it computed nothing with libtorch).
    pub numerics: Option<blendlab_agents::numerics::NumericPath>,
    /// `[learner] device`: a CUDA learner's kernels are cuBLAS's, chosen by the GPU and not
    /// pinned, so its numbers are that GPU's (`numerics.identical_on` says so).
    pub learner_device: String,
}

impl RunProvenance {
    /// This process's for `study`: the numeric path it fixed, its CPU, the libtorch it mapped.
    pub fn of(study: &crate::study::Study) -> Self {
        let learner_device = study.file.learner.device.clone();
        let mut numerics = blendlab_agents::numerics::current();
        if let Some(path) = numerics.as_mut().filter(|_| learner_device.starts_with("cuda")) {
            path.identical_on = format!("this GPU model only: a CUDA learner is not pinned ({learner_device})");
        }
        Self {
            blendlab_version: env!("CARGO_PKG_VERSION").into(),
            libtorch_version: blendlab_agents::torch_runtime::torch_runtime().version,
            cpu_model: blendlab_agents::numerics::cpu_model(),
            numerics,
            learner_device,
        }
    }
}

/// Where a result's learning signal came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearningSignalProvenance {
    pub learning_signal: crate::learning_signal::LearningSignal,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub autopilot_step_price: Option<f64>,
    /// The potential's weight, where the signal adds the potential and the weight is not 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub potential_weight: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub potential_fingerprint: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub potential_command: Option<String>,
}

impl LearningSignalProvenance {
    pub fn of(study: &crate::study::Study) -> Self {
        use crate::learning_signal::LearningSignal;
        let l = &study.file.learner;
        let shaped = study.potential.as_ref().filter(|_| l.learning_signal.uses_potential());
        Self {
            learning_signal: l.learning_signal,
            autopilot_step_price: (l.learning_signal == LearningSignal::TimePriced).then_some(l.autopilot_step_price),
            potential_weight: (l.learning_signal.uses_potential() && l.potential_weight != 1.0)
                .then_some(l.potential_weight),
            potential_fingerprint: shaped.map(|p| p.fingerprint()),
            potential_command: shaped.map(|p| p.provenance.command.clone()),
        }
    }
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
            median_normalised_score: median_of(subjects.iter().filter_map(|s| s.normalised_score)),
            median_normalised_score_separable: median_of(
                subjects.iter().filter(|s| s.separable).filter_map(|s| s.normalised_score),
            ),
            median_face_ceiling_score_separable: median_of(
                subjects.iter().filter(|s| s.separable).filter_map(|s| s.face_ceiling_score),
            ),
            per_session_ratio: SessionRatio::of(&subjects),
            subjects_without_headroom: subjects.iter().filter(|s| s.normalised_score.is_none()).count(),
            median_stage_means,
            subjects,
            wall_s: 0.0,
            out_dir: None,
            learner: serde_json::Value::Null,
            learning_signal: None,
            learners: std::collections::BTreeMap::new(),
            provenance: None,
            cpu_split: None,
        }
    }

    /// Every learner's [`Self::table`], named by what it was paid, and what the numbers are.
    pub fn tables(&self) -> String {
        let name = |r: &StudyResults| r.learning_signal.as_ref().map_or("learner", |p| p.learning_signal.name());
        let mut out = String::new();
        if !self.learners.is_empty() {
            out.push_str(&format!("primary learner: {}\n", name(self)));
        }
        out.push_str(&self.table());
        for (learner, r) in &self.learners {
            out.push_str(&format!("\nlearner `{learner}`: {}\n{}", name(r), r.table()));
        }
        out.push_str(&format!(
            "mean reward per 1000-step evaluation trial; normalised: 0 = the better of always-human and \
             always-autopilot, 1 = the oracle. {:.0} s. Results in {}\n",
            self.wall_s,
            self.out_dir.as_deref().unwrap_or("-")
        ));
        out
    }

    /// The paper's Table 1 per subject, beside the baselines, as text.
    pub fn table(&self) -> String {
        let stages = self.median_stage_means.len();
        let mut out = String::new();
        let mut header = format!("{:<24} {:>5} {:>5} ", "subject", "AUC", "play");
        for i in 0..stages {
            header.push_str(&format!("{:>9}", format!("stage {}", i + 1)));
        }
        header.push_str(&format!(
            " {:>8} {:>8} {:>9} {:>9} {:>9} {:>12} {:>8}\n",
            "oracle", "human", "autopilot", "hindsight", "face ceil", "normalised", "ceiling"
        ));
        out.push_str(&header);
        for s in &self.subjects {
            let subject = format!("{} ({})", s.subject, s.name);
            let mut line = format!("{subject:<24} {:>5.3} {:>5.3} ", s.separability_auc, s.in_play_auc);
            for m in &s.stage_means {
                line.push_str(&format!("{m:>9.1}"));
            }
            let mean = |e: &Option<Estimate>| e.as_ref().map_or_else(|| "n/a".into(), |e| format!("{:.1}", e.mean));
            line.push_str(&format!(
                " {:>8.1} {:>8.1} {:>9.1} {:>9} {:>9} {:>12} {:>8}\n",
                s.oracle.mean,
                s.always_human.mean,
                s.always_autopilot.mean,
                mean(&s.hindsight),
                mean(&s.face_ceiling),
                match (s.normalised_score, s.normalised_score_ci95) {
                    (Some(score), Some(ci)) => format!("{score:.2}±{ci:.2}"),
                    (score, _) => score_text(score),
                },
                score_text(s.face_ceiling_score)
            ));
            if let Some(gated) = s.gated_sessions {
                line.insert_str(line.len() - 1, &format!("  gated {gated}/{}", s.gates_by_seed.len()));
            }
            out.push_str(&line);
        }
        let mut line = format!("{:<24} {:>5} ", "median", "");
        for m in &self.median_stage_means {
            line.push_str(&format!("{m:>9.1}"));
        }
        line.push_str(&format!(
            " {:>8} {:>8} {:>9} {:>9} {:>9} {:>12} {:>8}\n",
            "",
            "",
            "",
            "",
            "",
            score_text(self.median_normalised_score),
            ""
        ));
        out.push_str(&line);
        out.push_str(&format!(
            "separable set: median normalised {}, median face ceiling {}; per-session ratio {}\n",
            score_text(self.median_normalised_score_separable),
            score_text(self.median_face_ceiling_score_separable),
            self.per_session_ratio.as_ref().map_or_else(|| "n/a".into(), |r| r.to_string())
        ));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A separable subject on four trials (floor 0, oracle 100, face ceiling 80 on each), each
    /// learner seed's reward the same on every trial.
    fn subject(name: &str, separable: bool, by_seed: &[f64]) -> SubjectResult {
        let text = include_str!("../../tests/fixtures/demo-results-two-subjects.json");
        let results: serde_json::Value = serde_json::from_str(text).expect("fixture");
        let mut s = results["subjects"][0].clone();
        let trials = 4;
        s["name"] = name.into();
        s["separable"] = separable.into();
        s["normalised_score"] = (by_seed.iter().sum::<f64>() / by_seed.len() as f64 / 100.0).into();
        s["face_ceiling_score"] = 0.8.into();
        s["normalised_scores_by_seed"] = by_seed.iter().map(|r| r / 100.0).collect::<Vec<_>>().into();
        s["evaluation_rewards_by_seed"] = by_seed.iter().map(|r| vec![*r; trials]).collect::<Vec<_>>().into();
        s["better_floor_trials"] = vec![0.0; trials].into();
        s["oracle_trials"] = vec![100.0; trials].into();
        s["face_ceiling_trials"] = vec![80.0; trials].into();
        serde_json::from_value(s).expect("a subject result")
    }

    #[test]
    fn the_per_session_ratio_is_each_seeds_separable_median_over_the_ceilings() {
        let subjects = vec![
            subject("a", true, &[80.0, 60.0, 100.0]),
            subject("b", true, &[40.0, 80.0, 60.0]),
            subject("c", true, &[0.0, 20.0, 40.0]),
            // Not separable: left out of both medians.
            subject("d", false, &[-500.0, -500.0, -500.0]),
        ];
        let ratio = SessionRatio::of(&subjects).expect("a ratio");
        let expected = [0.4 / 0.8, 0.6 / 0.8, 0.6 / 0.8];
        for (got, want) in ratio.by_session.iter().zip(expected) {
            assert!((got - want).abs() < 1e-12, "{:?}", ratio.by_session);
        }
        assert!((ratio.mean - 2.0 / 3.0).abs() < 1e-12, "{}", ratio.mean);
        assert_eq!((ratio.sessions, ratio.evaluation_trials, ratio.subjects), (3, 4, 3));
        // The trials are alike, so every resample's mean lies between the sessions' extremes.
        assert!(ratio.low >= 0.5 - 1e-12 && ratio.high <= 0.75 + 1e-12, "{ratio}");
        assert!(ratio.low < ratio.mean && ratio.mean < ratio.high, "{ratio}");
        assert_eq!(ratio.resamples, SESSION_RATIO_RESAMPLES);
        let results = StudyResults::new("t", "lockstep", subjects.clone());
        assert_eq!(results.per_session_ratio.as_ref(), Some(&ratio));
        let json = serde_json::to_value(&results).expect("json");
        assert!(json["per_session_ratio"]["mean"].as_f64().is_some(), "{}", json["per_session_ratio"]);
        assert!(results.table().contains("per-session ratio 0.67 ["), "{}", results.table());
    }

    #[test]
    fn no_per_session_ratio_without_a_separable_subject_or_a_ceiling() {
        assert_eq!(SessionRatio::of(&[subject("d", false, &[10.0, 20.0])]), None);
        let mut blank = subject("a", true, &[10.0, 20.0]);
        blank.face_ceiling_score = Some(0.0);
        assert_eq!(SessionRatio::of(&[blank]), None, "a ceiling at the floor has no ratio");
    }

    /// A trial that moves the face ceiling moves the interval: the ceiling is resampled with
    /// the learner's trials.
    /// Each seed's last verdict is kept in seed order and the shut ones counted; a learner
    /// without a gate keeps neither.
    #[test]
    fn gated_sessions_are_counted_from_each_seeds_last_verdict() {
        use crate::subjects::baselines::over_trials;
        use crate::wire::record::GateChoice;
        let trials = |v: &[f64]| v.to_vec();
        let per_trial: Vec<(Strategy, Vec<f64>)> = vec![
            (Strategy::Oracle, trials(&[100.0, 120.0, 90.0])),
            (Strategy::AlwaysHuman, trials(&[-500.0, -600.0, -400.0])),
            (Strategy::AlwaysAutopilot, trials(&[-20.0, -30.0, -25.0])),
            (Strategy::Random, trials(&[-200.0, -250.0, -150.0])),
            (Strategy::Hindsight, trials(&[110.0, 125.0, 95.0])),
            (Strategy::FaceCeiling, trials(&[60.0, 80.0, 50.0])),
        ];
        let estimate_of = |s: Strategy| over_trials(&per_trial.iter().find(|(k, _)| *k == s).expect("trials").1);
        let baselines = ProfileBaselines {
            name: "stoic".into(),
            separability_auc: 0.5,
            in_play_auc: 0.5,
            oracle: estimate_of(Strategy::Oracle),
            always_human: estimate_of(Strategy::AlwaysHuman),
            always_autopilot: estimate_of(Strategy::AlwaysAutopilot),
            random: estimate_of(Strategy::Random),
            hindsight: estimate_of(Strategy::Hindsight),
            face_ceiling: estimate_of(Strategy::FaceCeiling),
            outcomes: Default::default(),
            per_trial: per_trial.clone(),
        };
        let verdict = |gated: bool| GateVerdict {
            gated,
            flies: if gated { GateChoice::Autopilot } else { GateChoice::Learner },
            windows: 40,
            correlation: Some(if gated { 0.01 } else { 0.4 }),
            t_statistic: Some(if gated { 0.06 } else { 2.6 }),
            mean_advantage: Some(-3.0),
            alpha: 0.1,
            trial_gain_per_1000_steps: None,
        };
        let session = |rewards: [f64; 3], gates: Vec<Option<GateVerdict>>| SessionResult {
            stage_means: vec![rewards.iter().sum::<f64>() / 3.0],
            stage_trial_rewards: vec![rewards.to_vec()],
            evaluation_gates: gates,
            ..Default::default()
        };
        let shut = session([-20.0, -30.0, -25.0], vec![Some(verdict(true))]);
        let open = session([50.0, 70.0, 40.0], vec![Some(verdict(false))]);
        let merged = merge_seeds(&[(1, &shut), (2, &open)], &baselines, false);
        assert_eq!(merged.gated_sessions, Some(1));
        assert_eq!(merged.gates_by_seed, vec![verdict(true), verdict(false)]);
        assert_eq!(merged.normalised_scores_by_seed[0], Some(0.0), "a shut gate scores the autopilot's floor");
        let json = serde_json::to_value(&merged).expect("json");
        assert_eq!(json["gates_by_seed"][0]["gated"], serde_json::json!(true));
        let ungated = session([50.0, 70.0, 40.0], vec![None]);
        let plain = merge_seeds(&[(1, &ungated), (2, &ungated)], &baselines, false);
        assert!(plain.gates_by_seed.is_empty() && plain.gated_sessions.is_none());
        assert!(serde_json::to_value(&plain).expect("json").get("gated_sessions").is_none());
    }

    #[test]
    fn the_per_session_interval_counts_the_trials() {
        let mut s = subject("a", true, &[50.0, 50.0, 50.0]);
        s.face_ceiling_trials = vec![40.0, 120.0, 60.0, 100.0];
        s.evaluation_rewards_by_seed = vec![vec![10.0, 90.0, 30.0, 70.0]; 3];
        let ratio = SessionRatio::of(&[s]).expect("a ratio");
        assert!(ratio.high - ratio.low > 0.05, "{ratio}");
    }
}
