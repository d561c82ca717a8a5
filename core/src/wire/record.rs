//! What a station's session produced: its result and the record of each finished stage. The
//! bottom of the core's record keeping: the wire protocol carries them (a worker's state), the
//! results merge them.

use serde::{Deserialize, Serialize};

use crate::wire::latency::LatencyStats;

/// What a finished session reports.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SessionResult {
    pub subject: String,
    pub profile: String,
    pub agent: String,
    pub station: String,
    /// Mean standard reward per evaluation trial after each training stage.
    pub stage_means: Vec<f64>,
    /// Every evaluation trial's reward, per stage.
    pub stage_trial_rewards: Vec<Vec<f64>>,
    /// The training stage this session started at: a re-run of an interrupted session starts
    /// at the interrupted one, and its stage lists begin there.
    #[serde(default)]
    pub first_stage: u32,
    /// Standard reward of each training trial (per 1000 steps).
    pub training_rewards: Vec<f64>,
    /// Training decisions that gave the human control.
    pub human_decisions: u64,
    pub decisions: u64,
    pub stale_steps: u64,
    pub lockstep_timeouts: u64,
    /// Policy version each evaluation block flew.
    pub evaluation_policy_versions: Vec<u64>,
    /// Incoming messages the station refused (see its log for each reason).
    pub rejected_messages: u64,
    /// Transitions the learner never acknowledged, however long the station waited at the end
    /// (0 unless the learner was gone for good).
    pub unacknowledged_transitions: u64,
    /// Transitions sent again because no acknowledgement came in time.
    pub resent_transitions: u64,
    /// From the policy's output to the game taking it (the stale check in between; the
    /// decision message goes out after the step).
    pub decision_to_applied_ms: LatencyStats,
    /// From the learner's publication of a policy to this station flying it (waits included
    /// only in lockstep, where the station is blocked on it).
    pub policy_adoption_ms: LatencyStats,
    /// From the learner's publication of each policy to its arrival at this station, decoded
    /// and ready for the next decision (the network's part of adoption; async stations then
    /// wait for their next decision to fly it). Empty where the link does not measure it.
    #[serde(default)]
    pub policy_delivery_ms: LatencyStats,
    /// The per-subject gate's verdict each evaluation block flew under (`null`: no gate).
    #[serde(default)]
    pub evaluation_gates: Vec<Option<GateVerdict>>,
}

/// One training stage as a station finished it: its training trial's reward (`None` when the
/// learner already had the trial, from an interrupted session) and its evaluation block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageRecord {
    pub stage: u32,
    pub training_reward: Option<f64>,
    pub evaluation_rewards: Vec<f64>,
    pub policy_version: u64,
    /// The gate's verdict the evaluation block flew under (absent: no gate).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate: Option<GateVerdict>,
}

/// Adds a finished stage to a session's result lists.
pub fn push_stage(result: &mut SessionResult, record: &StageRecord) {
    let rewards = &record.evaluation_rewards;
    result.stage_means.push(rewards.iter().sum::<f64>() / rewards.len().max(1) as f64);
    result.stage_trial_rewards.push(rewards.clone());
    result.evaluation_policy_versions.push(record.policy_version);
    result.evaluation_gates.push(record.gate.clone());
    if let Some(r) = record.training_reward {
        result.training_rewards.push(r);
    }
}

/// Who flies an evaluation block under the gate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GateChoice {
    /// The learnt policy: the face predicted the person's advantage on held-out windows.
    Learner,
    /// The safe controller: no such evidence (`core::run::gate` says why not the person).
    Autopilot,
}

/// The per-subject gate's test (`core::run::gate`) as published with a policy and kept with
/// each evaluation block's results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GateVerdict {
    /// The face gave no held-out evidence that it predicts the person's advantage: the
    /// autopilot flies the evaluation.
    pub gated: bool,
    pub flies: GateChoice,
    /// Training windows the person flew: the test's evidence.
    pub windows: u64,
    /// Held-out predicted against paid advantage (`null` with too few windows to test).
    pub correlation: Option<f64>,
    pub t_statistic: Option<f64>,
    /// The person's mean advantage over the autopilot per window on those windows (standard
    /// reward with the potential's change).
    pub mean_advantage: Option<f64>,
    /// The one-sided test's level.
    pub alpha: f64,
    /// `face_and_trial`: the latest training trial's reward less the autopilot's flight of the
    /// same trial on the same noise, per 1000 steps (the mean over the agent's contributors); a
    /// loss shuts the gate whatever the face test says. Absent under `face_predicts_advantage`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trial_gain_per_1000_steps: Option<f64>,
}
