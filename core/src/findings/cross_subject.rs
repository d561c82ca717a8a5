//! Cross-subject evaluation jobs (`[[cross_subject]]`, `blendlab eval cross-subject`): does an
//! agent trained on some people work for others? Each fold trains a fresh agent offline on the
//! recorded transitions of its training subjects (every transition a study directory holds,
//! tagged partial ones included: they are real experience), freezes it, and flies it live
//! against each test subject on the study's evaluation trials, between that subject's
//! baselines. Leave-one-subject-out, k-fold by subject (seeded folds), and the
//! train-on-one / test-on-every matrix.

use crate::learning_signal::learning_reward;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use blendlab_agents::replay::Transition;
use blendlab_agents::sac::Sac;
use blendlab_agents::snapshot::Policy;
use blendlab_env::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::run::agent::AgentSettings;
use crate::run::results::{normalised, normalised_interval};
use crate::run::{cores, evaluation_settings, map_in_threads};
use crate::stats::{Estimate, crossed};
use crate::study::{CrossSubjectJob, CrossSubjectKind, Study};
use crate::study_dir::recordings::read_lines;
use crate::subjects::baselines::ProfileBaselines;
use crate::subjects::policy_eval::evaluate_policy;
use crate::wire::protocol::{ACT_DIM, OBS_DIM};
use crate::wire::protocol::{Envelope, TransitionBody};

const FOLD_STREAM: u64 = 0xF01D;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub train: Vec<String>,
    pub test: String,
    /// Mean reward per 1000 steps over the learner seeds and the evaluation trials, and the
    /// half-width of its 95% interval over both.
    pub mean: f64,
    pub ci95: f64,
    /// The same as an estimate that says what it is over.
    #[serde(default)]
    pub interval: Option<Estimate>,
    /// Per evaluation trial, the mean over the learner seeds.
    pub trial_rewards: Vec<f64>,
    /// 0 at the test subject's better floor, 1 at its oracle; `null` without headroom.
    pub normalised_score: Option<f64>,
    /// Half-width of its 95% interval over the learner seeds and the evaluation trials.
    #[serde(default)]
    pub normalised_score_ci95: Option<f64>,
    /// Fraction of the evaluation windows given to the person, over every seed's agent.
    pub human_window_fraction: f64,
    /// `always_autopilot` or `always_human` when every seed's agent decided so on every
    /// evaluation window: the fold's agent is a fixed policy, whatever the face shows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decides_like: Option<String>,
    /// The learner seeds a fresh agent was trained with (one whole fold each).
    #[serde(default)]
    pub learner_seeds: Vec<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobReport {
    pub kind: CrossSubjectKind,
    pub gradient_steps: u32,
    pub evaluation_trials: u32,
    /// Distinct recorded transitions per subject the folds trained on.
    pub transitions: BTreeMap<String, u64>,
    pub cells: Vec<Cell>,
}

/// The recorded transitions of every subject, each (station, session, seq) once (a resent
/// transition is recorded each time it was sent).
pub fn recorded_transitions(recordings: &Path) -> Result<BTreeMap<String, Vec<TransitionBody>>, String> {
    let sessions = recordings.join("sessions");
    let mut by_subject: BTreeMap<String, Vec<TransitionBody>> = BTreeMap::new();
    let mut seen = BTreeSet::new();
    let mut entries: Vec<_> = match std::fs::read_dir(&sessions) {
        Ok(e) => e.flatten().map(|e| e.path()).collect(),
        Err(e) => return Err(format!("{}: {e} (no recorded sessions)", sessions.display())),
    };
    entries.sort();
    for dir in entries {
        let (rows, _) = read_lines::<Envelope<TransitionBody>>(&dir.join("transition.jsonl"));
        for row in rows {
            if seen.insert((row.station.clone(), row.session.clone(), row.seq)) {
                by_subject.entry(row.subject.clone()).or_default().push(row.body);
            }
        }
    }
    Ok(by_subject)
}

/// (training subjects, test subjects) of each fold.
pub fn folds(job: &CrossSubjectJob, subjects: &[String], seed: u64) -> Vec<(Vec<String>, Vec<String>)> {
    let others = |held: &[String]| subjects.iter().filter(|s| !held.contains(s)).cloned().collect::<Vec<_>>();
    match job.kind {
        CrossSubjectKind::LeaveOneOut => {
            subjects.iter().map(|s| (others(std::slice::from_ref(s)), vec![s.clone()])).collect()
        }
        CrossSubjectKind::Matrix => subjects.iter().map(|s| (vec![s.clone()], subjects.to_vec())).collect(),
        CrossSubjectKind::KFold => {
            let k = job.k.unwrap_or(2).max(1) as usize;
            let mut shuffled = subjects.to_vec();
            Rng::derived(seed, FOLD_STREAM).shuffle(&mut shuffled);
            (0..k)
                .map(|f| {
                    let held: Vec<String> = shuffled.iter().skip(f).step_by(k).cloned().collect();
                    (others(&held), held)
                })
                .collect()
        }
    }
}

/// Runs one job on the transitions recorded under `recordings`.
pub fn run_job(
    study: &Study,
    job: &CrossSubjectJob,
    index: usize,
    recordings: &Path,
    baselines: &[ProfileBaselines],
) -> Result<JobReport, String> {
    let data = recorded_transitions(recordings)?;
    let subjects: Vec<String> =
        job.subjects.clone().unwrap_or_else(|| study.subjects.iter().map(|s| s.id.clone()).collect());
    let l = &study.file.learner;
    let p = &study.file.protocol;
    let personal_budget = study.total_decisions() * u64::from(l.gradient_steps_per_transition)
        + u64::from(p.training_trials) * u64::from(p.offline_gradient_steps);
    let gradient_steps = job.gradient_steps.unwrap_or(personal_budget.min(u64::from(u32::MAX)) as u32);
    let mut settings = evaluation_settings(study);
    settings.trials = job.evaluation_trials.unwrap_or(p.evaluation_trials);
    let transitions = subjects.iter().map(|s| (s.clone(), data.get(s).map_or(0, |t| t.len() as u64))).collect();
    let seeds = study.learner_seeds();
    let folds = folds(job, &subjects, study.file.study.seed);
    // Every fold agent (fold x learner seed) trained and flown on its fold's test subjects, one
    // per core at a time: each is seeded by its fold and seed alone.
    let flown = map_in_threads(study, cores(), folds.len() * seeds.len(), |i| {
        let (f, seed) = (i / seeds.len(), seeds[i % seeds.len()]);
        let (train, test) = &folds[f];
        let policy = train_fold(study, &data, train, (index, f), seed, gradient_steps)?;
        // Per job: a libtorch module is not shared between threads.
        let autopilot = blendlab_agents::autopilot::builtin_policy(tch::Device::Cpu).map_err(|e| e.to_string())?;
        test.iter()
            .map(|subject| {
                let s = study.subject(subject).ok_or_else(|| format!("no subject `{subject}`"))?;
                evaluate_policy(&s.profile, &autopilot, &policy, &settings, study.file.station.stale_emotion_s)
                    .map_err(|e| format!("{subject}: {e}"))
            })
            .collect::<Result<Vec<(Vec<f64>, f64)>, String>>()
    })
    .map_err(|e| e.to_string())?
    .into_iter()
    .collect::<Result<Vec<_>, String>>()?;
    let mut cells = Vec::new();
    for (f, (train, test)) in folds.iter().enumerate() {
        let by_fold_seed = &flown[f * seeds.len()..(f + 1) * seeds.len()];
        for (t, subject) in test.iter().enumerate() {
            let (by_seed, human): (Vec<Vec<f64>>, Vec<f64>) =
                by_fold_seed.iter().map(|per_subject| per_subject[t].clone()).unzip();
            let base = study.subjects.iter().position(|x| &x.id == subject).and_then(|i| baselines.get(i));
            cells.push(cell(
                train.clone(),
                subject.clone(),
                &by_seed,
                &human,
                &seeds,
                base.filter(|_| settings.trials == p.evaluation_trials),
            ));
        }
    }
    Ok(JobReport { kind: job.kind, gradient_steps, evaluation_trials: settings.trials, transitions, cells })
}

/// A fresh agent of the study's learner, seeded by the learner seed and the fold, trained
/// offline on the recorded transitions of `train`; its policy, frozen.
fn train_fold(
    study: &Study,
    data: &BTreeMap<String, Vec<TransitionBody>>,
    train: &[String],
    (job, fold): (usize, usize),
    seed: u64,
    gradient_steps: u32,
) -> Result<Policy, String> {
    let l = &study.file.learner;
    let first = study.subjects.first().map(|s| s.agent.clone()).unwrap_or_default();
    let mut config = AgentSettings::from_study(study, &first).sac;
    config.seed = Rng::derived(seed, (job as u64) << 32 | fold as u64).next_u64();
    let mut sac = Sac::new(config, tch::Device::Cpu).map_err(|e| e.to_string())?;
    let mut pushed = 0;
    for subject in train {
        // With several learner seeds each seed's fold trains on that seed's sessions.
        let agent = study.subject(subject).map(|s| study.seeded_agent(&s.agent, seed));
        for t in data.get(subject).into_iter().flatten().filter(|t| Some(&t.agent) == agent.as_ref()) {
            let reward = learning_reward(l.learning_signal, l.signal_settings(), &t.into()) * l.reward_scale;
            let transition = Transition {
                obs: &t.obs,
                action: &t.action,
                reward: reward as f32,
                next_obs: &t.next_obs,
                terminated: t.terminated,
                truncated: t.truncated,
            };
            sac.replay_push(transition).map_err(|e| e.to_string())?;
            pushed += 1;
        }
    }
    if pushed == 0 {
        return Err(format!("fold {}: no recorded transitions of {}", fold + 1, train.join(", ")));
    }
    sac.update(gradient_steps as usize).map_err(|e| format!("fold {}: {e}", fold + 1))?;
    Policy::from_snapshot(&sac.policy_snapshot(), OBS_DIM, ACT_DIM, tch::Device::Cpu).map_err(|e| e.to_string())
}

/// One cell from every seed's evaluation rewards (`by_seed[seed][trial]`), scored against the
/// test subject's baselines when they were flown on the same trials.
fn cell(
    train: Vec<String>,
    test: String,
    by_seed: &[Vec<f64>],
    human: &[f64],
    seeds: &[u64],
    baselines: Option<&ProfileBaselines>,
) -> Cell {
    let e = crossed(by_seed);
    let trials = by_seed.iter().map(Vec::len).min().unwrap_or(0);
    let trial_rewards =
        (0..trials).map(|t| by_seed.iter().map(|r| r[t]).sum::<f64>() / by_seed.len().max(1) as f64).collect();
    let score = baselines.and_then(|b| Some((normalised(e.mean, b)?, normalised_interval(by_seed, b)?.ci95)));
    let decides_like = if human.iter().all(|h| *h == 0.0) {
        Some("always_autopilot".to_string())
    } else if human.iter().all(|h| *h == 1.0) {
        Some("always_human".to_string())
    } else {
        None
    };
    Cell {
        train,
        test,
        mean: e.mean,
        ci95: e.ci95,
        interval: Some(e),
        trial_rewards,
        normalised_score: score.map(|s| s.0),
        normalised_score_ci95: score.map(|s| s.1).filter(|c| c.is_finite()),
        human_window_fraction: human.iter().sum::<f64>() / human.len().max(1) as f64,
        decides_like,
        learner_seeds: seeds.to_vec(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(kind: CrossSubjectKind, k: Option<u32>) -> CrossSubjectJob {
        CrossSubjectJob { kind, subjects: None, k, gradient_steps: None, evaluation_trials: None }
    }

    #[test]
    fn every_subject_is_held_out_exactly_once() {
        let subjects: Vec<String> = (1..=7).map(|i| format!("s{i}")).collect();
        for j in [job(CrossSubjectKind::LeaveOneOut, None), job(CrossSubjectKind::KFold, Some(3))] {
            let folds = folds(&j, &subjects, 9);
            let mut held: Vec<String> = folds.iter().flat_map(|(_, t)| t.clone()).collect();
            held.sort();
            assert_eq!(held, subjects, "{:?}", j.kind);
            for (train, test) in &folds {
                assert!(train.iter().all(|s| !test.contains(s)), "no subject both trains and tests");
                assert_eq!(train.len() + test.len(), subjects.len());
            }
        }
        assert_eq!(
            folds(&job(CrossSubjectKind::KFold, Some(3)), &subjects, 9),
            folds(&job(CrossSubjectKind::KFold, Some(3)), &subjects, 9)
        );
        let matrix = folds(&job(CrossSubjectKind::Matrix, None), &subjects, 0);
        assert_eq!(matrix.len(), 7);
        assert!(matrix.iter().all(|(train, test)| train.len() == 1 && test.len() == 7));
    }
}
