//! The wire protocol: every Zenoh key expression and message type blendlab puts on the network.
//!
//! The keys are spelled in [`crate::wire::keyspace`] only (re-exported here for the messages' users);
//! messages are versioned JSON (serde_json). A Python user of Zenoh reads our streams from the
//! table in `ARCHITECTURE.md`, which a test checks against the key space.

use serde::{Deserialize, Serialize};

pub use crate::wire::keyspace::{KeyError, ROOT, StudyKeys, limits, selfcheck, valid_id};
pub use crate::wire::record::{GateChoice, GateVerdict};

/// Version of the message schemas below; bumped on any incompatible change.
pub const PROTOCOL_VERSION: u32 = 1;

/// Dimensions of the blending task: seven emotion probabilities in, one action out.
pub const OBS_DIM: usize = 7;
pub const ACT_DIM: usize = 1;

/// Sent by a client, on [`selfcheck::message_key`] and as the payload of a get on
/// [`selfcheck::echo_key`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelfcheckPing {
    pub protocol_version: u32,
    pub run_id: String,
    pub seq: u64,
    pub text: String,
}

/// The queryable's reply on [`selfcheck::echo_key`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelfcheckEcho {
    pub protocol_version: u32,
    pub ping: SelfcheckPing,
    /// Zenoh id of the session that answered.
    pub served_by: String,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    #[error("`{0}` is not a valid id (1-64 of A-Z a-z 0-9 _ -)")]
    BadId(String),
    #[error("payload of {len} bytes exceeds the {max}-byte limit of this key")]
    Oversized { len: usize, max: usize },
    #[error("payload is not JSON: {0}")]
    NotJson(String),
    #[error("protocol version {got}, this build speaks {PROTOCOL_VERSION}")]
    WrongVersion { got: u64 },
    #[error("message of study `{got}` on a key of study `{want}`")]
    UnknownStudy { got: String, want: String },
    #[error("message does not match its schema: {0}")]
    Schema(String),
    #[error("policy payload: {0}")]
    BadPolicyFrame(String),
}

impl From<KeyError> for WireError {
    fn from(e: KeyError) -> Self {
        match e {
            KeyError::BadId(id) => Self::BadId(id),
        }
    }
}

impl WireError {
    /// A stable label for the rejection counter of each reason.
    pub fn reason(&self) -> &'static str {
        match self {
            Self::BadId(_) => "bad_id",
            Self::Oversized { .. } => "oversized",
            Self::NotJson(_) => "not_json",
            Self::WrongVersion { .. } => "wrong_version",
            Self::UnknownStudy { .. } => "unknown_study",
            Self::Schema(_) => "schema",
            Self::BadPolicyFrame(_) => "bad_policy_frame",
        }
    }
}

/// What every study message carries, flattened beside its body. Unknown fields are ignored
/// (serde cannot deny them through `flatten`), so a newer sender's additions pass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Envelope<T> {
    pub protocol_version: u32,
    pub study: String,
    pub session: String,
    pub subject: String,
    pub station: String,
    /// Per stream and station, from 0, without gaps.
    pub seq: u64,
    /// Sender's clock, seconds since the Unix epoch (Zenoh's timestamps order across machines).
    pub t_unix_s: f64,
    #[serde(flatten)]
    pub body: T,
}

/// One emotion sample of a station's operator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmotionBody {
    /// Seven probabilities keyed by class (angry, disgust, fear, happy, sad, surprise, neutral);
    /// `None`: no face in the frame.
    pub probs: Option<std::collections::BTreeMap<String, f32>>,
    pub model_id: String,
}

/// A blending decision, published when it is applied.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionBody {
    pub decision_index: u64,
    pub game_step: u64,
    pub action: f32,
    /// `human` or `autopilot`.
    pub controller: String,
    pub policy_version: u64,
    /// The emotion sample was older than the station's limit: the autopilot took over.
    pub stale_emotion: bool,
}

/// One window's transition for the learner.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransitionBody {
    pub agent: String,
    pub decision_index: u64,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    /// The window's summed standard reward.
    pub reward: f32,
    pub next_obs: Vec<f32>,
    pub terminated: bool,
    pub truncated: bool,
    /// From a trial that was interrupted and is re-run (kept, but not counted in results).
    #[serde(default)]
    pub partial_trial: bool,
    /// Steps of the window the autopilot flew (its decision, or a stale face): what
    /// `time_priced` charges for.
    #[serde(default)]
    pub autopilot_steps: u32,
    /// The lander potential at the decision instant and at the window's end, from the game the
    /// station runs (0 when the study has no potential): what `potential_shaped` adds.
    #[serde(default)]
    pub potential_start: f64,
    #[serde(default)]
    pub potential_end: f64,
    /// The disturbance was on at the decision instant (the experiment software's own record):
    /// the label a calibrated learner is paid by; no learner's policy reads it.
    #[serde(default)]
    pub disturbed: bool,
    /// What the autopilot would have made of the same window, flown by the station on a copy of
    /// its game from the decision instant (the same landers, wind and fog): what
    /// `autopilot_relative` subtracts. Sent when the session's learner is paid by it; absent
    /// otherwise and from stations before it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub autopilot_window: Option<AutopilotWindow>,
    /// `autopilot_rollout`: the autopilot's reward flying on from where this window left the
    /// lander, for `autopilot_rollout_steps` (fewer at the trial's end), on a copy of the game.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub continuation_reward: Option<f64>,
    /// On a training trial's last transition, under `gate = "face_and_trial"`: the trial as
    /// flown against the autopilot's flight of the same trial on the same noise, which the
    /// station flies on a copy of its game when the trial starts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trial_check: Option<TrialCheck>,
    /// The lander's observation at the decision instant and at the window's end, from the game
    /// the station runs: what the critics also read under `critics_read_lander_state`. Absent
    /// otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lander_state: Option<LanderStates>,
}

/// A window's lander observations (`LANDER_OBS_DIM` values each) for critics that read them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LanderStates {
    pub start: Vec<f32>,
    pub end: Vec<f32>,
}

/// A training trial's standard reward per 1000 steps as the blend flew it, and the autopilot's
/// alone on the same trial (its landers, terrain, wind and fog): what the trial gained by
/// handing windows to the person, a real one included, measured without simulating them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrialCheck {
    pub reward_per_1000_steps: f64,
    pub autopilot_reward_per_1000_steps: f64,
}

impl TrialCheck {
    pub fn gain_per_1000_steps(&self) -> f64 {
        self.reward_per_1000_steps - self.autopilot_reward_per_1000_steps
    }
}

/// The autopilot's counterfactual window: its summed standard reward and the lander potential
/// at its end (0 when the study has no potential); under `autopilot_rollout`, also the
/// autopilot's reward flying on from that end for the same steps as the transition's own
/// `continuation_reward`, on the same noise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AutopilotWindow {
    pub reward: f64,
    pub potential_end: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub continuation_reward: Option<f64>,
}

/// A station's game, every few steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GameStateBody {
    /// `training` or `evaluation`.
    pub phase: String,
    pub trial: u32,
    pub game_step: u64,
    /// The lander's observation: x, y, vx, vy, angle, angular velocity, left and right contact.
    pub lander: Vec<f32>,
    /// The true disturbance state (never shown to the blending agent).
    pub disturbed: bool,
    /// `human` or `autopilot`.
    pub controller: String,
    /// Standard reward of the trial so far.
    pub trial_reward: f64,
    /// Set on the step a flight ended: `landed`, `crash` or `out_of_bounds`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outcome: Option<String>,
    /// What a viewer draws the game from (absent from senders before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<SceneBody>,
}

/// The version of [`SceneBody`]'s meaning; bumped on any incompatible change of it.
pub const SCENE_VERSION: u32 = 1;

/// The game as drawn: world metres, y up, rounded to the millimetre.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneBody {
    pub scene_version: u32,
    /// The trial's lander (0-based): each new one flies over new terrain.
    pub episode: u64,
    /// The terrain's points, on a lander's first state only (it does not change in flight).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub terrain: Option<Vec<[f64; 2]>>,
    /// The hull's polygon.
    pub hull: Vec<[f64; 2]>,
    /// Each leg's polygon (legs[0] on the right, legs[1] on the left).
    pub legs: [Vec<[f64; 2]>; 2],
    /// Throttles this step: main engine, side engine (0: off) and its direction (-1 left, +1 right).
    pub main_power: f64,
    pub side_power: f64,
    pub side_direction: i8,
}

/// A station's state, on every change and at the end with its results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StationStatusBody {
    /// `registering`, `training`, `offline_wait`, `evaluating`, `done` or `failed`.
    pub state: String,
    pub agent: String,
    pub trial: u32,
    pub decision_index: u64,
    pub policy_version: u64,
    /// The newest emotion sample is older than the station's limit right now.
    pub stale_emotion: bool,
    pub stale_steps_total: u64,
    /// Lockstep waits that ran past their timeout (the station went on with its last policy).
    pub lockstep_timeouts: u64,
    pub rejected_total: u64,
    /// On `done`: mean standard reward per evaluation trial after each training stage.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage_means: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Add to the station's clock to get the study's reference clock (its `t_unix_s` already
    /// has it added); good to half of `clock_round_trip_s`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_offset_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_round_trip_s: Option<f64>,
}

impl StationStatusBody {
    /// A station in `state` for `agent`, with nothing counted yet.
    pub fn new(state: &str, agent: &str) -> Self {
        Self {
            state: state.into(),
            agent: agent.into(),
            trial: 0,
            decision_index: 0,
            policy_version: 0,
            stale_emotion: false,
            stale_steps_total: 0,
            lockstep_timeouts: 0,
            rejected_total: 0,
            stage_means: None,
            error: None,
            clock_offset_s: None,
            clock_round_trip_s: None,
        }
    }
}

/// A learner agent's state, after every ingest and offline phase.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnerStatusBody {
    pub agent: String,
    pub policy_version: u64,
    pub transitions_ingested: u64,
    pub gradient_steps: u64,
    pub replay_size: u64,
    pub offline_done_trials: u32,
    pub alpha: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic_loss: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor_loss: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub entropy: Option<f64>,
    pub duplicates_total: u64,
    /// Rejected messages by reason (`WireError::reason` and the learner's own checks).
    pub rejected: std::collections::BTreeMap<String, u64>,
    /// Training trials interrupted and re-run: their transitions stay in the replay, tagged.
    #[serde(default)]
    pub partial_trials: Vec<PartialTrial>,
    /// Subjects withdrawn (`study forget`) after this agent learnt from them: their replay
    /// entries are gone, what the networks learnt is not.
    #[serde(default)]
    pub trained_on_forgotten: Vec<String>,
}

/// A training trial that was interrupted (its station lost) and re-run in another session:
/// the transitions the agent took from it are real experience and stay in the replay, but
/// they are not the trial the results count.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PartialTrial {
    pub subject: String,
    pub session: String,
    pub trial: u32,
    pub transitions: u64,
}

/// The payload of a get on a register key: which session of which subject asks, and the
/// training trial it starts at (a re-run of an interrupted session starts at its interrupted
/// trial). Without a payload the learner just replies with the current policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegisterBody {
    pub protocol_version: u32,
    pub study: String,
    /// Only this station may send the session's transitions.
    pub station: String,
    pub subject: String,
    pub session: String,
    pub first_trial: u32,
}

/// A command on a control key. Learners take `offline_update`, `checkpoint` and `shutdown`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "command", rename_all = "snake_case")]
pub enum ControlBody {
    /// Extra offline gradient steps for one agent (beyond the study's own phases).
    OfflineUpdate {
        agent: String,
        gradient_steps: u32,
    },
    Checkpoint,
    Shutdown,
}

/// Parses a study message from `payload` received on a key of `study`, checking size, JSON,
/// version and study before the schema, in that order; each failure has its own reason.
pub fn decode<T: serde::de::DeserializeOwned>(
    study: &str,
    payload: &[u8],
    max: usize,
) -> Result<Envelope<T>, WireError> {
    if payload.len() > max {
        return Err(WireError::Oversized { len: payload.len(), max });
    }
    // Every station message is decoded by the learner, the recorder and the viewer bridge: read
    // the two fields that come first in the checks, skipping the rest unbuilt, then the message
    // straight from the bytes. Building a `serde_json::Value` of the whole message and
    // deserialising the message from it took most of the viewer bridge's time.
    match serde_json::from_slice::<Checked>(payload) {
        Ok(checked) => {
            checked.judge(study)?;
            serde_json::from_slice(payload).map_err(|e| WireError::Schema(e.to_string()))
        }
        // Valid JSON that is not an object (`[1]`, `5`): the general path gives it the reason it
        // always had.
        Err(e) if e.is_data() => decode_through_value(study, payload),
        Err(e) => Err(WireError::NotJson(e.to_string())),
    }
}

/// The fields a message is judged by before its schema; all others are skipped, not built.
/// Read from an object only (a derived struct would take `[1, "fog"]` too); a key given twice
/// passes here, its last value judged, and is refused by the message's schema.
#[derive(Default)]
struct Checked {
    protocol_version: Option<serde_json::Value>,
    study: Option<serde_json::Value>,
}

impl<'de> Deserialize<'de> for Checked {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(field_identifier, rename_all = "snake_case")]
        enum Field {
            ProtocolVersion,
            Study,
            #[serde(other)]
            Other,
        }
        struct ObjectOnly;
        impl<'de> serde::de::Visitor<'de> for ObjectOnly {
            type Value = Checked;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("a message object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<Checked, A::Error> {
                let mut checked = Checked::default();
                while let Some(field) = map.next_key::<Field>()? {
                    match field {
                        Field::ProtocolVersion => checked.protocol_version = Some(map.next_value()?),
                        Field::Study => checked.study = Some(map.next_value()?),
                        Field::Other => {
                            map.next_value::<serde::de::IgnoredAny>()?;
                        }
                    }
                }
                Ok(checked)
            }
        }
        deserializer.deserialize_map(ObjectOnly)
    }
}

impl Checked {
    fn judge(&self, study: &str) -> Result<(), WireError> {
        let version = self.protocol_version.as_ref().and_then(serde_json::Value::as_u64).unwrap_or(0);
        if version != u64::from(PROTOCOL_VERSION) {
            return Err(WireError::WrongVersion { got: version });
        }
        let got = self.study.as_ref().and_then(serde_json::Value::as_str).unwrap_or_default();
        if got != study {
            return Err(WireError::UnknownStudy { got: got.into(), want: study.into() });
        }
        Ok(())
    }
}

fn decode_through_value<T: serde::de::DeserializeOwned>(study: &str, payload: &[u8]) -> Result<Envelope<T>, WireError> {
    let value: serde_json::Value = serde_json::from_slice(payload).map_err(|e| WireError::NotJson(e.to_string()))?;
    let field = |name: &str| value.get(name).cloned();
    Checked { protocol_version: field("protocol_version"), study: field("study") }.judge(study)?;
    serde_json::from_value(value).map_err(|e| WireError::Schema(e.to_string()))
}

/// Header of a policy payload: `u32` little-endian header length, this JSON, then the snapshot
/// bytes (`BLPS`, see `blendlab_agents::snapshot`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyHeader {
    pub protocol_version: u32,
    pub study: String,
    pub agent: String,
    /// Counts up from 0 with every snapshot the agent publishes.
    pub policy_version: u64,
    pub snapshot_bytes: u64,
    /// Lockstep: every contributor's transitions up to this decision index are in the policy.
    #[serde(default)]
    pub ingested_through: Option<u64>,
    /// Training trials whose offline phase is behind this policy.
    #[serde(default)]
    pub offline_done_trials: u32,
    /// The agent has not reached its learning start: stations act uniformly at random.
    #[serde(default)]
    pub warmup: bool,
    #[serde(default)]
    pub transitions_ingested: u64,
    #[serde(default)]
    pub gradient_steps: u64,
    /// The learner's clock when it published this frame (adoption latency, across machines
    /// with the clock offset of the telemetry issue).
    #[serde(default)]
    pub published_unix_s: f64,
    /// When the publishing learner process started (ms since the epoch): a restarted learner
    /// resumes from a checkpoint with lower versions, and its frames still supersede.
    #[serde(default)]
    pub learner_started_unix_ms: u64,
    /// The per-subject gate's verdict on the agent's training windows (`[learner] gate`):
    /// stations fly `flies` in evaluation. Taken at each offline phase; absent when the learner
    /// has no gate, or before its first offline phase.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate: Option<GateVerdict>,
}

impl PolicyHeader {
    /// Orders frames: a later learner process first, then a later version.
    pub fn recency(&self) -> (u64, u64) {
        (self.learner_started_unix_ms, self.policy_version)
    }
}

/// What the orchestrator asks a station worker (the payload of a get on its command key).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "command", rename_all = "snake_case")]
pub enum WorkerCommand {
    /// Report what you are doing.
    State,
    /// Run `session` of `subject` from training stage `first_stage`. Repeating the assignment
    /// the worker already runs is harmless; a different one while busy is refused.
    /// `learner_seed`: the seed whose copy of the subject's agent it trains, in a study with
    /// several (absent with one, and from orchestrators before it).
    Assign {
        session: String,
        subject: String,
        first_stage: u32,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        learner_seed: Option<u64>,
    },
    /// Run one learner seed's whole study (`study sweep --connect`): `study_toml` is the
    /// variant's resolved file (the worker's own study id), `job` names it on the wire. Its
    /// results come back in the worker state's `job_results`; repeating it is harmless.
    RunJob { job: String, study_toml: String, run: SeedJob },
    /// The orchestrator has recorded `session`'s end: forget it and be free.
    Release { session: String },
    /// `session`'s transitions as the worker published them, from the `from`-th on (as many as
    /// fit one answer, in `WorkerState::transitions`; `transitions_total` says how many there
    /// are): what an orchestrator that was down, or killed before it wrote them, did not record.
    Transitions { session: String, from: u64 },
}

/// One learner seed's whole run of a study, as a worker is handed it: which learner (`None`:
/// the primary `[learner]`, else a `[learners.NAME]`), which seed (`SeedJob::run`, in `memory`, runs it).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SeedJob {
    pub learner: Option<String>,
    pub seed: u64,
}

/// A station worker's answer to every command.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkerState {
    pub protocol_version: u32,
    pub study: String,
    pub worker: String,
    /// `idle`, `running`, `done` or `failed`.
    pub state: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub session: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subject: Option<String>,
    /// Stages the session has finished so far (training trial and evaluation block).
    #[serde(default)]
    pub stages: Vec<crate::wire::record::StageRecord>,
    /// On `done`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<Box<crate::wire::record::SessionResult>>,
    /// On `done` of a `RunJob`: every subject's session, in the study's order.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub job_results: Option<Vec<crate::wire::record::SessionResult>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// In the answer to `transitions` only: the session's transitions from the asked index, each
    /// the message as it was published.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub transitions: Vec<String>,
    /// In the answer to `transitions` only: how many the session published in all.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transitions_total: Option<u64>,
}

/// Withdraw a subject from the study: every machine deletes what it holds of them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ForgetRequest {
    pub protocol_version: u32,
    pub study: String,
    pub subject: String,
}

impl ForgetRequest {
    /// A forget request, checked like every other command.
    pub fn decode(study: &str, bytes: &[u8]) -> Result<Self, String> {
        if bytes.len() > limits::COMMAND {
            return Err("oversized forget request".into());
        }
        let request: Self = serde_json::from_slice(bytes).map_err(|e| format!("forget request: {e}"))?;
        if request.study != study || request.protocol_version != PROTOCOL_VERSION {
            return Err(format!("forget request for study `{}` v{}", request.study, request.protocol_version));
        }
        if !valid_id(&request.subject) {
            return Err(format!("`{}` is not a subject id", request.subject));
        }
        Ok(request)
    }
}

/// What one machine deleted for a [`ForgetRequest`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ForgetReply {
    pub protocol_version: u32,
    pub study: String,
    /// `learner`, or `worker/<id>`.
    pub machine: String,
    pub subject: String,
    /// Replay entries of the subject removed (learner).
    #[serde(default)]
    pub replay_removed: u64,
    /// Replay entries whose source is unknown (checkpoints from before sources were kept):
    /// they may hold the subject's and could not be removed.
    #[serde(default)]
    pub replay_unattributed: u64,
    /// Unacknowledged transitions of the subject dropped from a station's outbox.
    #[serde(default)]
    pub outbox_removed: u64,
    #[serde(default)]
    pub files_removed: u64,
    /// Agents that learnt from the subject: they cannot un-learn, and are marked.
    #[serde(default)]
    pub agents_marked: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// The learner's acknowledgement of a station's transitions: every sequence number up to
/// `acked_through` of `session` is durably taken (checkpointed, when the learner checkpoints),
/// so the station may forget them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AckBody {
    pub protocol_version: u32,
    pub study: String,
    pub station: String,
    pub session: String,
    pub acked_through: u64,
}

/// The learner's answer to a station's final status (a query on the station's status key
/// carrying its `done` or `failed` envelope): the end of `session` is heard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EndAckBody {
    pub protocol_version: u32,
    pub study: String,
    pub station: String,
    pub session: String,
}

impl StationStatusBody {
    /// `done` and `failed` end a session; the station asks the learner to acknowledge them.
    pub fn is_final(&self) -> bool {
        matches!(self.state.as_str(), "done" | "failed")
    }
}

pub fn encode_policy(header: &PolicyHeader, snapshot: &[u8]) -> Vec<u8> {
    let json = serde_json::to_vec(header).unwrap_or_default();
    let mut out = Vec::with_capacity(4 + json.len() + snapshot.len());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(snapshot);
    out
}

/// Splits a policy payload into its header and snapshot bytes, checked as [`decode`] checks.
pub fn decode_policy<'a>(study: &str, payload: &'a [u8]) -> Result<(PolicyHeader, &'a [u8]), WireError> {
    if payload.len() > limits::POLICY {
        return Err(WireError::Oversized { len: payload.len(), max: limits::POLICY });
    }
    let bad = |m: &str| WireError::BadPolicyFrame(m.into());
    let len = payload
        .get(..4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
        .ok_or_else(|| bad("shorter than its length prefix"))?;
    let json = payload.get(4..4 + len).ok_or_else(|| bad("header runs past the end"))?;
    let value: serde_json::Value = serde_json::from_slice(json).map_err(|e| WireError::NotJson(e.to_string()))?;
    let version = value.get("protocol_version").and_then(serde_json::Value::as_u64).unwrap_or(0);
    if version != u64::from(PROTOCOL_VERSION) {
        return Err(WireError::WrongVersion { got: version });
    }
    let header: PolicyHeader = serde_json::from_value(value).map_err(|e| WireError::Schema(e.to_string()))?;
    if header.study != study {
        return Err(WireError::UnknownStudy { got: header.study, want: study.into() });
    }
    let snapshot = &payload[4 + len..];
    if snapshot.len() as u64 != header.snapshot_bytes {
        return Err(bad("snapshot length differs from its header"));
    }
    Ok((header, snapshot))
}

/// Exactly-once ingest: remembers which sequence numbers of each (station, session) stream were
/// taken, so that a repeated or replayed message is dropped and gaps are visible.
#[derive(Debug, Default)]
pub struct SeqTracker {
    seen: std::collections::HashMap<(String, String), std::collections::BTreeSet<u64>>,
}

impl SeqTracker {
    /// `true` the first time a (station, session, seq) is offered.
    pub fn accept(&mut self, station: &str, session: &str, seq: u64) -> bool {
        self.seen.entry((station.into(), session.into())).or_default().insert(seq)
    }

    /// Every stream's accepted numbers, for saving: (station, session, numbers).
    pub fn entries(&self) -> Vec<(String, String, Vec<u64>)> {
        let mut out: Vec<_> =
            self.seen.iter().map(|((st, se), nums)| (st.clone(), se.clone(), nums.iter().copied().collect())).collect();
        out.sort();
        out
    }

    pub fn from_entries(entries: Vec<(String, String, Vec<u64>)>) -> Self {
        Self { seen: entries.into_iter().map(|(st, se, nums)| ((st, se), nums.into_iter().collect())).collect() }
    }

    /// The highest `n` such that every sequence number `0..=n` of the stream was accepted.
    pub fn contiguous_through(&self, station: &str, session: &str) -> Option<u64> {
        let seen = self.seen.get(&(station.into(), session.into()))?;
        let mut expect = 0;
        for &n in seen {
            if n != expect {
                break;
            }
            expect += 1;
        }
        expect.checked_sub(1)
    }

    /// Every (station, session) stream seen.
    pub fn streams(&self) -> Vec<(String, String)> {
        let mut out: Vec<_> = self.seen.keys().cloned().collect();
        out.sort();
        out
    }

    /// Accepted messages over all streams.
    pub fn accepted(&self) -> u64 {
        self.seen.values().map(|s| s.len() as u64).sum()
    }

    /// Sequence numbers below the highest seen that never arrived.
    pub fn missing(&self, station: &str, session: &str) -> Vec<u64> {
        self.seen.get(&(station.into(), session.into())).map_or_else(Vec::new, |s| {
            let top = s.iter().next_back().copied().unwrap_or(0);
            (0..top).filter(|q| !s.contains(q)).collect()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn transition(study: &str, seq: u64) -> Envelope<TransitionBody> {
        Envelope {
            protocol_version: PROTOCOL_VERSION,
            study: study.into(),
            session: "s1".into(),
            subject: "p01".into(),
            station: "st-a".into(),
            seq,
            t_unix_s: 1.5,
            body: TransitionBody {
                agent: "p01".into(),
                decision_index: seq,
                obs: vec![0.1; 7],
                action: vec![0.5],
                reward: -3.0,
                next_obs: vec![0.2; 7],
                terminated: false,
                truncated: true,
                partial_trial: false,
                ..Default::default()
            },
        }
    }

    #[test]
    fn keys_are_rooted_per_study_and_ids_cannot_add_levels() {
        let keys = StudyKeys::new("fog-2026").expect("study");
        assert_eq!(keys.transition("st-a").expect("key"), "blendlab/fog-2026/station/st-a/transition");
        assert_eq!(keys.policy("p01").expect("key"), "blendlab/fog-2026/learner/p01/policy");
        assert_eq!(keys.all_transitions(), "blendlab/fog-2026/station/*/transition");
        for bad in ["", "a/b", "*", "**", "a b", &"x".repeat(65)] {
            assert!(keys.emotion(bad).is_err(), "{bad:?}");
        }
        assert!(StudyKeys::new("a/b").is_err());
    }

    #[test]
    fn messages_round_trip_and_bad_input_is_refused_with_its_reason() {
        let msg = transition("fog", 3);
        let bytes = serde_json::to_vec(&msg).expect("json");
        assert!(bytes.len() < limits::TRANSITION);
        let back: Envelope<TransitionBody> = decode("fog", &bytes, limits::TRANSITION).expect("decode");
        assert_eq!(back, msg);
        let mut checked = msg.clone();
        checked.body.trial_check =
            Some(TrialCheck { reward_per_1000_steps: -40.25, autopilot_reward_per_1000_steps: 112.5 });
        let checked_bytes = serde_json::to_vec(&checked).expect("json");
        assert!(checked_bytes.len() < limits::TRANSITION);
        assert_eq!(decode::<TransitionBody>("fog", &checked_bytes, limits::TRANSITION).expect("decode"), checked);
        let reason = |payload: &[u8], study: &str| {
            decode::<TransitionBody>(study, payload, limits::TRANSITION).expect_err("refused").reason()
        };
        assert_eq!(reason(b"\x00\xff garbage", "fog"), "not_json");
        assert_eq!(reason(&bytes, "other"), "unknown_study");
        assert_eq!(reason(&vec![b' '; limits::TRANSITION + 1], "fog"), "oversized");
        let old =
            String::from_utf8(bytes.clone()).expect("utf8").replace("\"protocol_version\":1", "\"protocol_version\":0");
        assert_eq!(reason(old.as_bytes(), "fog"), "wrong_version");
        let broken = String::from_utf8(bytes.clone()).expect("utf8").replace("\"reward\":-3.0", "\"reward\":\"lots\"");
        assert_eq!(reason(broken.as_bytes(), "fog"), "schema");
        // JSON that is not a message object: judged by its (missing) version, as it always was.
        for not_an_object in [&b"5"[..], b"[1, 2]", b"\"text\"", b"null"] {
            assert_eq!(reason(not_an_object, "fog"), "wrong_version", "{:?}", String::from_utf8_lossy(not_an_object));
        }
        let text = String::from_utf8(bytes).expect("utf8");
        assert_eq!(reason(format!("{text} trailing").as_bytes(), "fog"), "not_json");
        assert_eq!(reason(&text.as_bytes()[..text.len() - 1], "fog"), "not_json", "cut short");
        let as_text = text.replace("\"protocol_version\":1", "\"protocol_version\":\"1\"");
        assert_eq!(reason(as_text.as_bytes(), "fog"), "wrong_version", "a version must be a number");
        let study_number = text.replace("\"study\":\"fog\"", "\"study\":7");
        assert_eq!(reason(study_number.as_bytes(), "fog"), "unknown_study");
        // A key given twice is refused by the schema (a `serde_json::Value` kept the last silently).
        let twice = text.replacen('{', "{\"study\":\"other\",", 1);
        assert_eq!(reason(twice.as_bytes(), "fog"), "schema");
    }

    #[test]
    fn policy_frames_carry_a_json_header_and_the_snapshot_bytes() {
        let snapshot = b"BLPS....weights";
        let header = PolicyHeader {
            protocol_version: PROTOCOL_VERSION,
            study: "fog".into(),
            agent: "p01".into(),
            policy_version: 41,
            snapshot_bytes: snapshot.len() as u64,
            ingested_through: Some(40),
            offline_done_trials: 0,
            warmup: false,
            transitions_ingested: 41,
            gradient_steps: 820,
            published_unix_s: 1.0,
            learner_started_unix_ms: 2,
            gate: Some(GateVerdict {
                gated: true,
                flies: GateChoice::Autopilot,
                windows: 31,
                correlation: Some(-0.05),
                t_statistic: Some(-0.27),
                mean_advantage: Some(-12.5),
                alpha: 0.05,
                trial_gain_per_1000_steps: Some(-12.5),
            }),
        };
        let frame = encode_policy(&header, snapshot);
        let (h, s) = decode_policy("fog", &frame).expect("decode");
        assert_eq!((h, s), (header, &snapshot[..]));
        assert_eq!(decode_policy("other", &frame).expect_err("study").reason(), "unknown_study");
        assert_eq!(decode_policy("fog", &frame[..frame.len() - 1]).expect_err("cut").reason(), "bad_policy_frame");
        assert_eq!(decode_policy("fog", b"\x01").expect_err("short").reason(), "bad_policy_frame");
    }

    #[test]
    fn a_sequence_is_taken_once_and_gaps_show() {
        let mut seen = SeqTracker::default();
        assert!(seen.accept("st-a", "s1", 0));
        assert!(seen.accept("st-a", "s1", 2));
        assert!(!seen.accept("st-a", "s1", 2));
        assert!(seen.accept("st-b", "s1", 2), "streams are per station");
        assert_eq!(seen.missing("st-a", "s1"), vec![1]);
    }
}
