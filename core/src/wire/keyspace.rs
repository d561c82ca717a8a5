//! The key space: every Zenoh key expression blendlab uses, as one table ([`Stream::ALL`] and
//! [`Stream::spec`]). Key builders, wildcard patterns, the access-control patterns of
//! `net_security`, and the parser that recorders and viewers use ([`StudyKeys::parse`]) all
//! derive from it; the key table in `ARCHITECTURE.md` is checked against it by a test. The
//! messages on these keys are in [`crate::wire::protocol`].

/// Root of every key blendlab publishes under.
pub const ROOT: &str = "blendlab";

/// Study, station, agent and subject ids: 1-64 of `[A-Za-z0-9_-]`, so that no id can add a key
/// level or a wildcard.
pub fn valid_id(id: &str) -> bool {
    (1..=64).contains(&id.len()) && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    #[error("`{0}` is not a valid id (1-64 of A-Z a-z 0-9 _ -)")]
    BadId(String),
}

/// Largest payload of each stream, bytes; larger ones are refused before parsing.
pub mod limits {
    /// A state with its scene (terrain on a lander's first) is about 1.4 KB.
    pub const GAME_STATE: usize = 4 * 1024;
    pub const EMOTION: usize = 2 * 1024;
    pub const DECISION: usize = 2 * 1024;
    pub const TRANSITION: usize = 4 * 1024;
    pub const STATUS: usize = 8 * 1024;
    pub const COMMAND: usize = 8 * 1024;
    pub const CLOCK: usize = 1024;
    pub const ACK: usize = 1024;
    /// A worker's state: a finished session's result with every evaluation trial's reward.
    pub const WORKER_STATE: usize = 256 * 1024;
    /// A [256, 256] 7 -> 1 actor is about 270 KB; a margin for wider networks.
    pub const POLICY: usize = 4 * 1024 * 1024;
}

/// Keys of the connectivity self-check (`blendlab smoke`, `doctor`), one namespace per run so
/// that two checks on one router never see each other's traffic. Outside any study.
pub mod selfcheck {
    pub const MESSAGE: &str = "blendlab/_selfcheck/<run_id>/message";
    pub const ECHO: &str = "blendlab/_selfcheck/<run_id>/echo";

    pub fn message_key(run_id: &str) -> String {
        MESSAGE.replace("<run_id>", run_id)
    }
    pub fn echo_key(run_id: &str) -> String {
        ECHO.replace("<run_id>", run_id)
    }
}

/// Every stream of a study.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Stream {
    GameState,
    Emotion,
    Decision,
    Transition,
    StationStatus,
    Ack,
    StationClock,
    Policy,
    LearnerStatus,
    Register,
    WorkerCommand,
    Clock,
    Control,
    Forget,
    StationAlive,
    LearnerAlive,
    WorkerAlive,
}

/// How a stream is used on the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Use {
    /// Puts, heard by subscribers.
    Put,
    /// Gets, answered by a queryable.
    Query,
    /// A liveliness token.
    Liveliness,
}

/// Which messages go first when a link is busy: the study loop's own (a transition, a policy, an
/// acknowledgement, a registration) before control, and control before what only viewers and
/// recorders read (a station's 50 Hz game state, its decisions), so that the loop's latency does
/// not grow with the viewers' traffic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lane {
    Loop,
    Control,
    View,
}

/// One row of the key table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamSpec {
    /// The key with `<study>` and at most one id placeholder (`<station>`, `<agent>`, ...).
    pub template: &'static str,
    /// The payload's type in [`crate::wire::protocol`] (`Envelope<..>` where the envelope carries it).
    pub payload: &'static str,
    /// Largest payload, bytes (none for liveliness tokens).
    pub max_bytes: Option<usize>,
    pub used: Use,
    pub lane: Lane,
}

impl Stream {
    pub const ALL: [Stream; 17] = [
        Stream::GameState,
        Stream::Emotion,
        Stream::Decision,
        Stream::Transition,
        Stream::StationStatus,
        Stream::Ack,
        Stream::StationClock,
        Stream::Policy,
        Stream::LearnerStatus,
        Stream::Register,
        Stream::WorkerCommand,
        Stream::Clock,
        Stream::Control,
        Stream::Forget,
        Stream::StationAlive,
        Stream::LearnerAlive,
        Stream::WorkerAlive,
    ];

    pub const fn spec(self) -> StreamSpec {
        use limits::*;
        let (template, payload, max_bytes, used) = match self {
            Self::GameState => ("station/<station>/state", "Envelope<GameStateBody>", Some(GAME_STATE), Use::Put),
            Self::Emotion => ("station/<station>/emotion", "Envelope<EmotionBody>", Some(EMOTION), Use::Put),
            Self::Decision => ("station/<station>/decision", "Envelope<DecisionBody>", Some(DECISION), Use::Put),
            Self::Transition => {
                ("station/<station>/transition", "Envelope<TransitionBody>", Some(TRANSITION), Use::Put)
            }
            Self::StationStatus => ("station/<station>/status", "Envelope<StationStatusBody>", Some(STATUS), Use::Put),
            Self::Ack => ("station/<station>/ack", "AckBody", Some(ACK), Use::Put),
            Self::StationClock => ("station/<station>/clock", "ClockOffset", Some(CLOCK), Use::Put),
            Self::Policy => ("learner/<agent>/policy", "PolicyHeader", Some(POLICY), Use::Put),
            Self::LearnerStatus => ("learner/<agent>/status", "LearnerStatusBody", Some(STATUS), Use::Put),
            Self::Register => ("learner/<agent>/register", "RegisterBody", Some(POLICY), Use::Query),
            Self::WorkerCommand => ("worker/<worker>/command", "WorkerCommand", Some(WORKER_STATE), Use::Query),
            Self::Clock => ("clock", "ClockRequest", Some(CLOCK), Use::Query),
            Self::Control => ("control/<target>", "ControlBody", Some(COMMAND), Use::Put),
            Self::Forget => ("forget", "ForgetRequest", Some(COMMAND), Use::Query),
            Self::StationAlive => ("alive/station/<station>", "none", None, Use::Liveliness),
            Self::LearnerAlive => ("alive/learner/<agent>", "none", None, Use::Liveliness),
            Self::WorkerAlive => ("alive/worker/<worker>", "none", None, Use::Liveliness),
        };
        let lane = match self {
            Self::Transition | Self::Policy | Self::Ack | Self::Register => Lane::Loop,
            Self::GameState | Self::Decision | Self::LearnerStatus | Self::StationClock => Lane::View,
            _ => Lane::Control,
        };
        StreamSpec { template, payload, max_bytes, used, lane }
    }

    /// The key's levels below `blendlab/<study>/`, the placeholder as `None`.
    fn levels(self) -> impl Iterator<Item = Option<&'static str>> {
        self.spec().template.split('/').map(|level| if level.starts_with('<') { None } else { Some(level) })
    }

    /// The key's last level: the stream's name in file and entity paths (`state`, `policy`).
    pub fn leaf(self) -> &'static str {
        let t = self.spec().template;
        t.rsplit('/').next().unwrap_or(t)
    }

    /// Whether the key names an id (a station, an agent, a worker, a control target).
    pub fn has_id(self) -> bool {
        self.levels().any(|l| l.is_none())
    }

    /// The full key template, `blendlab/<study>/...`.
    pub fn template(self) -> String {
        format!("{ROOT}/<study>/{}", self.spec().template)
    }

    /// The streams a station publishes under its own `station/<station>/` prefix.
    pub fn station_streams() -> impl Iterator<Item = Stream> {
        Self::ALL.into_iter().filter(|s| s.spec().template.starts_with("station/"))
    }
}

/// A study key taken apart: its stream and the id it names, if any.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParsedKey<'a> {
    pub stream: Stream,
    pub id: Option<&'a str>,
}

/// The key space of one study.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StudyKeys {
    study: String,
}

impl StudyKeys {
    pub fn new(study: &str) -> Result<Self, KeyError> {
        if !valid_id(study) {
            return Err(KeyError::BadId(study.into()));
        }
        Ok(Self { study: study.into() })
    }

    pub fn study(&self) -> &str {
        &self.study
    }

    fn prefix(&self) -> String {
        format!("{ROOT}/{}", self.study)
    }

    fn fill(&self, stream: Stream, id: &str) -> String {
        let levels: Vec<&str> = stream.levels().map(|l| l.unwrap_or(id)).collect();
        format!("{}/{}", self.prefix(), levels.join("/"))
    }

    /// The key of `stream` for `id` (ignored by streams without one).
    pub fn key(&self, stream: Stream, id: &str) -> Result<String, KeyError> {
        if stream.has_id() && !valid_id(id) {
            return Err(KeyError::BadId(id.into()));
        }
        Ok(self.fill(stream, id))
    }

    /// Every key of `stream`: its id level as `*`.
    pub fn all(&self, stream: Stream) -> String {
        self.fill(stream, "*")
    }

    /// Every key of the study (recorders, viewers).
    pub fn everything(&self) -> String {
        format!("{}/**", self.prefix())
    }

    /// Which stream `key` is on and the id it names; `None` for a key outside this study's
    /// table (or with an id that is not one).
    pub fn parse<'a>(&self, key: &'a str) -> Option<ParsedKey<'a>> {
        let rest = key.strip_prefix(&self.prefix())?.strip_prefix('/')?;
        let levels: Vec<&'a str> = rest.split('/').collect();
        Stream::ALL.into_iter().find_map(|stream| {
            let pattern: Vec<Option<&str>> = stream.levels().collect();
            if pattern.len() != levels.len() {
                return None;
            }
            let mut id = None;
            for (want, got) in pattern.iter().zip(&levels) {
                match want {
                    Some(fixed) if fixed == got => {}
                    Some(_) => return None,
                    None if valid_id(got) => id = Some(*got),
                    None => return None,
                }
            }
            Some(ParsedKey { stream, id })
        })
    }

    pub fn game_state(&self, station: &str) -> Result<String, KeyError> {
        self.key(Stream::GameState, station)
    }
    pub fn emotion(&self, station: &str) -> Result<String, KeyError> {
        self.key(Stream::Emotion, station)
    }
    pub fn decision(&self, station: &str) -> Result<String, KeyError> {
        self.key(Stream::Decision, station)
    }
    pub fn transition(&self, station: &str) -> Result<String, KeyError> {
        self.key(Stream::Transition, station)
    }
    pub fn station_status(&self, station: &str) -> Result<String, KeyError> {
        self.key(Stream::StationStatus, station)
    }
    /// The learner's acknowledgements of a station's transitions.
    pub fn ack(&self, station: &str) -> Result<String, KeyError> {
        self.key(Stream::Ack, station)
    }
    /// A station's clock offset to the reference, as it measures it.
    pub fn station_clock(&self, station: &str) -> Result<String, KeyError> {
        self.key(Stream::StationClock, station)
    }
    pub fn policy(&self, agent: &str) -> Result<String, KeyError> {
        self.key(Stream::Policy, agent)
    }
    pub fn learner_status(&self, agent: &str) -> Result<String, KeyError> {
        self.key(Stream::LearnerStatus, agent)
    }
    /// Queryable: a station registers and gets the current policy back.
    pub fn register(&self, agent: &str) -> Result<String, KeyError> {
        self.key(Stream::Register, agent)
    }
    pub fn control(&self, target: &str) -> Result<String, KeyError> {
        self.key(Stream::Control, target)
    }
    /// Queryable of a station worker (`blendlab station --worker`): the orchestrator's
    /// `WorkerCommand`s, answered with a `WorkerState`.
    pub fn worker_command(&self, worker: &str) -> Result<String, KeyError> {
        self.key(Stream::WorkerCommand, worker)
    }
    /// Liveliness tokens: `kind` is `station`, `learner` or `worker`.
    pub fn alive(&self, kind: &str, id: &str) -> Result<String, KeyError> {
        let stream = match kind {
            "station" => Stream::StationAlive,
            "learner" => Stream::LearnerAlive,
            "worker" => Stream::WorkerAlive,
            _ => return Err(KeyError::BadId(format!("{kind}/{id}"))),
        };
        self.key(stream, id)
    }
    /// Queryable of the study's reference clock (clock alignment).
    pub fn clock(&self) -> String {
        self.fill(Stream::Clock, "")
    }
    /// Queryable of every machine that holds a subject's data (the learner, station workers):
    /// `blendlab study forget` asks with a `ForgetRequest`; each answers a `ForgetReply`.
    pub fn forget(&self) -> String {
        self.fill(Stream::Forget, "")
    }
    /// Every transition of the study, for a learner's subscriber.
    pub fn all_transitions(&self) -> String {
        self.all(Stream::Transition)
    }
    /// Every agent's register queryable, for the learner that hosts them.
    pub fn all_registers(&self) -> String {
        self.all(Stream::Register)
    }
    /// Every station's status, for learners and orchestrators.
    pub fn all_station_status(&self) -> String {
        self.all(Stream::StationStatus)
    }
    /// Every station worker's liveliness token (the orchestrator's discovery).
    pub fn all_workers_alive(&self) -> String {
        self.all(Stream::WorkerAlive)
    }
    /// Every learner's liveliness token: a station resends what is waiting when one appears.
    pub fn all_learners_alive(&self) -> String {
        self.all(Stream::LearnerAlive)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_key_parses_back_to_its_stream_and_id() {
        let keys = StudyKeys::new("fog").expect("keys");
        for stream in Stream::ALL {
            let key = keys.key(stream, "st-1").expect("key");
            let parsed = keys.parse(&key).unwrap_or_else(|| panic!("{key} parses"));
            assert_eq!(parsed.stream, stream, "{key}");
            assert_eq!(parsed.id, stream.has_id().then_some("st-1"), "{key}");
        }
        assert_eq!(keys.transition("st-1").expect("key"), "blendlab/fog/station/st-1/transition");
        assert_eq!(keys.all_transitions(), "blendlab/fog/station/*/transition");
        assert_eq!(keys.alive("worker", "w1").expect("key"), "blendlab/fog/alive/worker/w1");
        assert_eq!(keys.clock(), "blendlab/fog/clock");
    }

    #[test]
    fn keys_outside_the_table_or_study_do_not_parse() {
        let keys = StudyKeys::new("fog").expect("keys");
        for key in [
            "blendlab/other/station/st-1/state",
            "blendlab/fog/station/st-1/unknown",
            "blendlab/fog/station/st*/state",
            "blendlab/fog/station/st-1/state/extra",
            "blendlab/fog",
            "blendlab/fogx/clock",
        ] {
            assert_eq!(keys.parse(key), None, "{key}");
        }
        assert!(keys.key(Stream::Policy, "a/b").is_err());
        assert!(keys.alive("router", "r").is_err());
    }

    #[test]
    fn ids_cannot_add_levels_or_wildcards() {
        for bad in ["", "a/b", "a*", "a$", &"x".repeat(65)] {
            assert!(!valid_id(bad), "{bad:?}");
        }
        assert!(valid_id("st-01_a"));
    }
}
