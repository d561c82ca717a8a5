//! The station's Zenoh side: its streams, its liveliness token, and the policy copy it keeps
//! from its agent's policy key and the learner's register queryable.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use blendlab_perception::emotion::EMOTION_CLASSES;
use blendlab_perception::synthetic_face::FaceSample;
use serde::Serialize;
use zenoh::Wait as _;
use zenoh::qos::CongestionControl;

use super::emotion_slot::EmotionSlot;
use super::outbox::{Outbox, OutboxSettings};
use crate::clock::{ClockOffset, ClockSync};
use crate::net;
use crate::station::viewers::ViewerPublisher;
use crate::telemetry::Metrics;
use blendlab_core::run::session::{StationError, StationLink};
use blendlab_core::study::{EmotionSource, ResolvedSubject, Study};
use blendlab_core::wire::keyspace::Stream as Wire;
use blendlab_core::wire::protocol::{
    self, DecisionBody, EmotionBody, Envelope, GameStateBody, PolicyHeader, StationStatusBody, StudyKeys,
    TransitionBody,
};
use blendlab_core::wire::time::unix_now_s;

type Frame = (PolicyHeader, Vec<u8>);

#[derive(Debug, Default)]
struct PolicySlot {
    newest: Mutex<Option<Frame>>,
    arrived: Condvar,
    delivery_ms: Mutex<Vec<f64>>,
}

/// Delivery samples a slot keeps (a 50 Hz learner for a day), so that memory stays bounded.
const MAX_DELIVERY_SAMPLES: usize = 1 << 22;

impl PolicySlot {
    /// Notes how long `header`'s frame took from its publication to here.
    fn delivered(&self, header: &PolicyHeader) {
        if header.published_unix_s <= 0.0 {
            return;
        }
        if let Ok(mut samples) = self.delivery_ms.lock()
            && samples.len() < MAX_DELIVERY_SAMPLES
        {
            samples.push((unix_now_s() - header.published_unix_s) * 1e3);
        }
    }

    /// Keeps `frame` if it is newer than what the slot holds.
    fn offer(&self, frame: Frame) {
        let Ok(mut newest) = self.newest.lock() else { return };
        if newest.as_ref().is_none_or(|(h, _)| frame.0.recency() > h.recency()) {
            *newest = Some(frame);
            self.arrived.notify_all();
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum Stream {
    Emotion,
    Decision,
    Transition,
    State,
    Status,
}

impl Stream {
    fn wire(self) -> Wire {
        match self {
            Self::Emotion => Wire::Emotion,
            Self::Decision => Wire::Decision,
            Self::Transition => Wire::Transition,
            Self::State => Wire::GameState,
            Self::Status => Wire::StationStatus,
        }
    }
}

pub struct ZenohStationLink {
    session: zenoh::Session,
    keys: StudyKeys,
    study_id: String,
    session_id: String,
    subject: String,
    station: String,
    agent: String,
    model_id: String,
    seqs: [u64; 5],
    slot: Arc<PolicySlot>,
    rejected: Arc<AtomicU64>,
    emotion_slot: Option<EmotionSlot>,
    metrics: Option<Arc<Metrics>>,
    /// What the metrics last saw of the status (state, timeouts, rejections).
    last_status: (String, u64, u64),
    last_external_seq: Option<u64>,
    clock: ClockSync,
    published_offset: Option<ClockOffset>,
    outbox: Arc<Outbox>,
    /// Where every transition is also kept as published (a worker's, for its orchestrator).
    kept_transitions: Option<Arc<std::sync::Mutex<Vec<String>>>>,
    /// Training trial this session starts at (a re-run of an interrupted one), for the learner.
    first_trial: u32,
    /// The learner's answer when it refused a registration.
    register_refusal: std::sync::Mutex<Option<String>>,
    /// The learner has answered this session's registration: until then its transitions would
    /// be refused, so no policy is used, however it arrived.
    registered: std::sync::atomic::AtomicBool,
    /// Emotion samples, decisions and the game's state, put only while something watches.
    viewers: [ViewerPublisher; 3],
    faults: LinkFaults,
    _policy_subscriber: zenoh::pubsub::Subscriber<()>,
    /// Undeclared before the session closes (a token dropped after its session is gone makes
    /// zenoh log an error), and at once by a station that dies (fault injection).
    alive: Option<zenoh::liveliness::LivelinessToken>,
}

/// Faults a test injects into a link, to show that the protocol survives them.
#[derive(Debug, Clone, Default)]
pub struct LinkFaults {
    /// The first this many final statuses (put and query alike) are lost on the way.
    pub drop_final_statuses: u32,
    /// The station dies after its last transition: it never says `done`, its liveliness
    /// token goes, and every later publication fails.
    pub die_before_end: bool,
}

impl Drop for ZenohStationLink {
    fn drop(&mut self) {
        if let Some(alive) = self.alive.take() {
            let _ = alive.undeclare().wait();
        }
    }
}

impl std::fmt::Debug for ZenohStationLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZenohStationLink").field("station", &self.station).field("agent", &self.agent).finish()
    }
}

impl ZenohStationLink {
    /// A link whose outbox is in memory only: for stations that share the learner's process.
    pub fn open(
        session: &zenoh::Session,
        study: &Study,
        subject: &ResolvedSubject,
        session_id: &str,
        metrics: Option<Arc<Metrics>>,
    ) -> Result<Self, StationError> {
        let outbox = open_outbox(session, study, &subject.station, None)?;
        Self::open_with_outbox(session, study, subject, session_id, metrics, outbox)
    }

    /// A link whose transitions go through `outbox` (the station's durable one).
    pub fn open_with_outbox(
        session: &zenoh::Session,
        study: &Study,
        subject: &ResolvedSubject,
        session_id: &str,
        metrics: Option<Arc<Metrics>>,
        outbox: Arc<Outbox>,
    ) -> Result<Self, StationError> {
        let station = subject.station.clone();
        let fail = |m: String| StationError::Link { station: station.clone(), message: m };
        if outbox.station() != station {
            return Err(fail(format!("the outbox belongs to station `{}`", outbox.station())));
        }
        if outbox.recovered().iter().any(|r| r.session == session_id) {
            return Err(fail(format!(
                "session `{session_id}` has transitions left from an earlier run in the outbox: a session cannot \
                 start again under the same id (the orchestrator re-runs an interrupted one under a new attempt id)"
            )));
        }
        let keys = StudyKeys::new(study.id()).map_err(|e| fail(e.to_string()))?;
        let slot = Arc::new(PolicySlot::default());
        let rejected = Arc::new(AtomicU64::new(0));
        let policy_key = keys.policy(&subject.agent).map_err(|e| fail(e.to_string()))?;
        let subscriber = {
            let (slot, rejected) = (slot.clone(), rejected.clone());
            let (study_id, agent, station) = (study.id().to_string(), subject.agent.clone(), station.clone());
            session
                .declare_subscriber(&policy_key)
                .callback(move |sample| {
                    let bytes = sample.payload().to_bytes();
                    match accept_policy(&study_id, &agent, &bytes) {
                        Ok(frame) => {
                            slot.delivered(&frame.0);
                            slot.offer(frame);
                        }
                        Err(reason) => {
                            let n = rejected.fetch_add(1, Ordering::Relaxed);
                            if n < 10 || n % 1000 == 0 {
                                tracing::warn!(
                                    "station {station}: rejected a policy frame ({reason}); {} so far",
                                    n + 1
                                );
                            }
                        }
                    }
                })
                .wait()
                .map_err(|e| fail(format!("subscribing to {policy_key}: {e}")))?
        };
        let emotion_slot = if study.file.station.emotion_source == EmotionSource::External {
            let key = keys.emotion(&station).map_err(|e| fail(e.to_string()))?;
            Some(
                EmotionSlot::subscribe(session, study.id(), &key)
                    .map_err(|e| fail(format!("subscribing to {key}: {e}")))?,
            )
        } else {
            None
        };
        let viewer = |stream: Stream, key: Result<String, blendlab_core::wire::keyspace::KeyError>, reliable: bool| {
            let key = key.map_err(|e| fail(e.to_string()))?;
            ViewerPublisher::declare(session, key, stream.wire(), reliable).map_err(fail)
        };
        let viewers = [
            viewer(Stream::Emotion, keys.emotion(&station), false)?,
            viewer(Stream::Decision, keys.decision(&station), true)?,
            viewer(Stream::State, keys.game_state(&station), false)?,
        ];
        let alive_key = keys.alive("station", &station).map_err(|e| fail(e.to_string()))?;
        let alive =
            session.liveliness().declare_token(&alive_key).wait().map_err(|e| fail(format!("liveliness: {e}")))?;
        Ok(Self {
            session: session.clone(),
            keys,
            study_id: study.id().into(),
            session_id: session_id.into(),
            subject: subject.id.clone(),
            station,
            agent: subject.agent.clone(),
            model_id: format!("synthetic:{}", subject.profile.name),
            seqs: [0; 5],
            slot,
            rejected,
            emotion_slot,
            metrics,
            last_status: (String::new(), 0, 0),
            last_external_seq: None,
            clock: ClockSync::start(
                session,
                study.id(),
                Duration::from_secs_f64(study.file.station.clock_sync_period_s),
            ),
            published_offset: None,
            outbox,
            kept_transitions: None,
            first_trial: 0,
            register_refusal: std::sync::Mutex::new(None),
            registered: std::sync::atomic::AtomicBool::new(false),
            viewers,
            faults: LinkFaults::default(),
            _policy_subscriber: subscriber,
            alive: Some(alive),
        })
    }

    /// The viewers' publisher of `stream`, if it is one of theirs.
    fn viewer(&self, stream: Stream) -> Option<&ViewerPublisher> {
        match stream {
            Stream::Emotion => Some(&self.viewers[0]),
            Stream::Decision => Some(&self.viewers[1]),
            Stream::State => Some(&self.viewers[2]),
            Stream::Transition | Stream::Status => None,
        }
    }

    fn envelope<T>(&mut self, stream: Stream, body: T) -> Envelope<T> {
        let seq = &mut self.seqs[stream as usize];
        let envelope = Envelope {
            protocol_version: protocol::PROTOCOL_VERSION,
            study: self.study_id.clone(),
            session: self.session_id.clone(),
            subject: self.subject.clone(),
            station: self.station.clone(),
            seq: *seq,
            t_unix_s: self.clock.now_unix_s(),
            body,
        };
        *seq += 1;
        envelope
    }

    /// A viewers' stream message (emotion, decision, state): serialised and put only while
    /// something watches.
    fn show<T: Serialize>(&mut self, stream: Stream, body: T) -> Result<(), StationError> {
        match self.viewer(stream) {
            None => return Err(self.fail(format!("{stream:?} is not a viewers' stream"))),
            Some(viewer) if !viewer.watched() => return Ok(()),
            Some(_) => {}
        }
        let envelope = self.envelope(stream, body);
        let bytes = serde_json::to_vec(&envelope).map_err(|e| self.fail(e.to_string()))?;
        match self.viewer(stream) {
            Some(viewer) => viewer.put(bytes).map_err(|e| self.fail(e)),
            None => Ok(()),
        }
    }

    /// The station's status, which must arrive (transitions go through the outbox).
    fn put_status(&mut self, body: StationStatusBody) -> Result<(), StationError> {
        let key = self.keys.station_status(&self.station).map_err(|e| self.fail(e.to_string()))?;
        let envelope = self.envelope(Stream::Status, body);
        let bytes = serde_json::to_vec(&envelope).map_err(|e| self.fail(e.to_string()))?;
        self.session
            .put(&key, bytes)
            .congestion_control(CongestionControl::Block)
            .priority(net::priority(Stream::Status.wire()))
            .wait()
            .map_err(|e| self.fail(format!("put on {key}: {e}")))
    }

    fn fail(&self, message: String) -> StationError {
        StationError::Link { station: self.station.clone(), message }
    }

    /// Injects `faults` (tests of the protocol's recovery).
    pub fn with_faults(mut self, faults: LinkFaults) -> Self {
        self.faults = faults;
        self
    }

    /// Asks the learner once, within `timeout`, to acknowledge `bytes` (a final status
    /// envelope); whether it did.
    fn ask_end_heard(&self, key: &str, bytes: &[u8], timeout: Duration) -> bool {
        let Ok(replies) = self.session.get(key).payload(bytes.to_vec()).timeout(timeout).wait() else { return false };
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else { continue };
            let heard = serde_json::from_slice::<protocol::EndAckBody>(&sample.payload().to_bytes());
            if heard.is_ok_and(|a| a.session == self.session_id && a.station == self.station) {
                return true;
            }
        }
        false
    }

    /// This session re-runs an interrupted one from training trial `first_trial`: the learner
    /// is told so when the station registers (see `AgentLearner::resume`).
    pub fn starting_at_trial(mut self, first_trial: u32) -> Self {
        self.first_trial = first_trial;
        self
    }

    /// Every transition also pushed to `kept` as published.
    pub fn keeping_transitions_in(mut self, kept: Arc<std::sync::Mutex<Vec<String>>>) -> Self {
        self.kept_transitions = Some(kept);
        self
    }

    /// Registers this session with the learner's queryable and takes the policy it answers.
    fn register(&self, timeout: Duration) {
        let Ok(key) = self.keys.register(&self.agent) else { return };
        let get = self.session.get(&key).timeout(timeout);
        // Once registered, a plain get: the queryable answers its newest frame itself, without
        // a registration on the agent's thread for every re-ask of a waiting station.
        let get = if self.registered.load(Ordering::Relaxed) {
            get
        } else {
            let body = protocol::RegisterBody {
                protocol_version: protocol::PROTOCOL_VERSION,
                study: self.study_id.clone(),
                station: self.station.clone(),
                subject: self.subject.clone(),
                session: self.session_id.clone(),
                first_trial: self.first_trial,
            };
            get.payload(serde_json::to_vec(&body).unwrap_or_default())
        };
        let Ok(replies) = get.wait() else { return };
        while let Ok(reply) = replies.recv() {
            match reply.result() {
                Ok(sample) => {
                    let bytes = sample.payload().to_bytes();
                    if let Ok(frame) = accept_policy(&self.study_id, &self.agent, &bytes) {
                        self.registered.store(true, Ordering::Relaxed);
                        self.slot.offer(frame);
                    }
                }
                Err(e) => {
                    let reason = e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_default();
                    if let Ok(mut refusal) = self.register_refusal.lock() {
                        *refusal = Some(reason);
                    }
                }
            }
        }
    }
}

fn accept_policy(study: &str, agent: &str, bytes: &[u8]) -> Result<Frame, String> {
    let (header, _) = protocol::decode_policy(study, bytes).map_err(|e| e.reason().to_string())?;
    if header.agent != agent {
        return Err("wrong_agent".into());
    }
    Ok((header, bytes.to_vec()))
}

/// The outbox of `station` under `dir` (`None`: in memory), with the study's resend settings.
pub fn open_outbox(
    session: &zenoh::Session,
    study: &Study,
    station: &str,
    dir: Option<std::path::PathBuf>,
) -> Result<Arc<Outbox>, StationError> {
    let fail = |m: String| StationError::Link { station: station.into(), message: m };
    let keys = StudyKeys::new(study.id()).map_err(|e| fail(e.to_string()))?;
    let s = &study.file.station;
    let settings = OutboxSettings::new(dir, s.resend_after_s, s.resend_max_interval_s);
    Outbox::open(session, &keys, station, settings).map(Arc::new).map_err(|e| fail(e.to_string()))
}

impl StationLink for ZenohStationLink {
    fn unacknowledged(&self) -> u64 {
        self.outbox.unacknowledged(&self.session_id)
    }

    fn resent(&self) -> u64 {
        self.outbox.resent(&self.session_id)
    }

    fn policy_delivery_ms(&self) -> Vec<f64> {
        self.slot.delivery_ms.lock().map(|s| s.clone()).unwrap_or_default()
    }

    fn settle(&mut self, timeout: Duration) -> Result<u64, StationError> {
        Ok(self.outbox.settle(&self.session_id, timeout))
    }

    fn publish_emotion(&mut self, samples: &[FaceSample]) -> Result<(), StationError> {
        // With a perception process on the emotion key, the synthetic face only drives the game.
        if self.emotion_slot.is_some() {
            return Ok(());
        }
        if let Some(m) = &self.metrics {
            let with_face = samples.iter().filter(|s| s.probs.is_some()).count() as u64;
            m.station.emotion_samples.with_label_values(&[self.station.as_str()]).inc_by(with_face);
        }
        for sample in samples {
            let probs = sample
                .probs
                .map(|p| EMOTION_CLASSES.iter().zip(p.0).map(|(name, v)| ((*name).to_string(), v)).collect());
            let body = EmotionBody { probs, model_id: self.model_id.clone() };
            self.show(Stream::Emotion, body)?;
        }
        Ok(())
    }

    fn publish_decision(&mut self, body: DecisionBody) -> Result<(), StationError> {
        if let Some(m) = &self.metrics {
            m.station.decisions.with_label_values(&[self.station.as_str(), body.controller.as_str()]).inc();
        }
        self.show(Stream::Decision, body)
    }

    fn publish_transition(&mut self, body: TransitionBody) -> Result<(), StationError> {
        let key = self.keys.transition(&self.station).map_err(|e| self.fail(e.to_string()))?;
        let envelope = self.envelope(Stream::Transition, body);
        let seq = envelope.seq;
        let bytes = serde_json::to_vec(&envelope).map_err(|e| self.fail(e.to_string()))?;
        if let Some(kept) = &self.kept_transitions
            && let Ok(mut kept) = kept.lock()
        {
            kept.push(String::from_utf8_lossy(&bytes).into_owned());
        }
        self.outbox
            .send(&self.session, &self.session_id, &self.subject, seq, &key, bytes)
            .map_err(|e| self.fail(e.to_string()))?;
        if let Some(m) = &self.metrics {
            m.station.transitions_sent.with_label_values(&[self.station.as_str()]).inc();
        }
        Ok(())
    }

    fn stepped(&mut self, disturbed: bool, emotion_age_s: f64, stale: bool) {
        let Some(m) = &self.metrics else { return };
        let st = [self.station.as_str()];
        m.station.env_steps.with_label_values(&st).inc();
        m.station.disturbed.with_label_values(&st).set(i64::from(disturbed));
        m.station.emotion_age_seconds.with_label_values(&st).set(emotion_age_s.min(1e9));
        if stale {
            m.station.stale_steps.with_label_values(&st).inc();
        }
        if let Some(slot) = &self.emotion_slot {
            let seq = slot.newest().map(|s| s.seq);
            if seq.is_some() && seq != self.last_external_seq {
                let new = match (seq, self.last_external_seq) {
                    (Some(now), Some(before)) => now.saturating_sub(before),
                    _ => 1,
                };
                m.station.emotion_samples.with_label_values(&st).inc_by(new);
                self.last_external_seq = seq;
            }
        }
    }

    fn publish_state(&mut self, body: GameStateBody) -> Result<(), StationError> {
        self.show(Stream::State, body)
    }

    fn registration_refused(&self) -> Option<String> {
        self.register_refusal.lock().ok().and_then(|r| r.clone())
    }

    /// Policy frames and emotion samples refused so far.
    fn rejected(&self) -> u64 {
        self.rejected.load(Ordering::Relaxed) + self.emotion_slot.as_ref().map_or(0, EmotionSlot::rejected)
    }

    fn external_emotion(&self) -> Option<([f32; 7], f64)> {
        self.emotion_slot.as_ref()?.newest().map(|s| (s.probs, s.arrived.elapsed().as_secs_f64()))
    }

    fn publish_status(&mut self, mut body: StationStatusBody) -> Result<(), StationError> {
        if self.alive.is_none() {
            return Err(self.fail("the station has died (fault injection)".into()));
        }
        body.rejected_total = self.rejected();
        let offset = self.clock.offset();
        body.clock_offset_s = offset.map(|o| o.offset_s);
        body.clock_round_trip_s = offset.map(|o| o.round_trip_s);
        if offset.is_some() && offset != self.published_offset {
            self.published_offset = offset;
            let key = self.keys.station_clock(&self.station).map_err(|e| self.fail(e.to_string()))?;
            let bytes = serde_json::to_vec(&offset).unwrap_or_default();
            let _ = self.session.put(&key, bytes).priority(net::priority(Wire::StationClock)).wait();
        }
        if let Some(m) = &self.metrics {
            let st = [self.station.as_str()];
            let (state, timeouts, rejected) = &self.last_status;
            if *state != body.state {
                if !state.is_empty() {
                    m.station.sessions.with_label_values(&[state.as_str()]).dec();
                }
                m.station.sessions.with_label_values(&[body.state.as_str()]).inc();
            }
            m.station.lockstep_timeouts.with_label_values(&st).inc_by(body.lockstep_timeouts.saturating_sub(*timeouts));
            m.station.rejected.with_label_values(&st).inc_by(body.rejected_total.saturating_sub(*rejected));
            m.station.policy_version.with_label_values(&st).set(body.policy_version as i64);
            let newest = self.slot.newest.lock().ok().and_then(|n| n.as_ref().map(|(h, _)| h.policy_version));
            let lag = newest.map_or(0, |n| n.saturating_sub(body.policy_version));
            m.station.policy_version_lag.with_label_values(&st).set(lag as i64);
            self.last_status = (body.state.clone(), body.lockstep_timeouts, body.rejected_total);
        }
        self.put_status(body)
    }

    fn end_session(&mut self, body: StationStatusBody, timeout: Duration) -> Result<bool, StationError> {
        if self.faults.die_before_end {
            if let Some(alive) = self.alive.take() {
                let _ = alive.undeclare().wait();
            }
            return Err(self.fail("the station died before ending its session (fault injection)".into()));
        }
        let dropped = self.faults.drop_final_statuses > 0;
        if dropped {
            self.faults.drop_final_statuses -= 1;
        } else {
            // Watchers (the orchestrator's recorder, viewers) hear the end as any status.
            self.publish_status(body.clone())?;
        }
        if !self.registered.load(Ordering::Relaxed) {
            // No learner ever answered this session: nobody waits for its end.
            return Ok(false);
        }
        let key = self.keys.station_status(&self.station).map_err(|e| self.fail(e.to_string()))?;
        let bytes = serde_json::to_vec(&self.envelope(Stream::Status, body)).map_err(|e| self.fail(e.to_string()))?;
        let deadline = Instant::now() + timeout;
        let mut wait = Duration::from_millis(500);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(false);
            }
            let asked_at = Instant::now();
            if self.faults.drop_final_statuses > 0 {
                self.faults.drop_final_statuses -= 1;
            } else if self.ask_end_heard(&key, &bytes, wait.min(left)) {
                return Ok(true);
            }
            // A query that finds no learner fails at once: asking again at once would spin
            // on the network for the whole timeout.
            std::thread::sleep(wait.min(left).saturating_sub(asked_at.elapsed()));
            wait = (wait * 2).min(Duration::from_secs(5));
        }
    }

    fn await_policy(
        &mut self,
        want: &dyn Fn(&PolicyHeader) -> bool,
        timeout: Duration,
    ) -> Result<Option<(PolicyHeader, Vec<u8>)>, StationError> {
        let deadline = Instant::now() + timeout;
        // Registered stations hear new policies on the policy key; the queryable is for the
        // first one and for a policy published before the subscription was in place.
        let registered = self.registered.load(Ordering::Relaxed);
        let mut next_register = Instant::now() + if registered { Duration::from_millis(500) } else { Duration::ZERO };
        loop {
            {
                let newest = self.slot.newest.lock().map_err(|_| self.fail("policy slot poisoned".into()))?;
                if let Some((header, bytes)) = newest.as_ref()
                    && want(header)
                    && self.registered.load(Ordering::Relaxed)
                {
                    return Ok(Some((header.clone(), bytes.clone())));
                }
                let now = Instant::now();
                if now >= deadline {
                    return Ok(None);
                }
                // Between asks, sleep on the slot: a published policy wakes us at once.
                let until = deadline.min(next_register.max(now + Duration::from_millis(1)));
                if now < next_register {
                    let _ = self.slot.arrived.wait_timeout(newest, until - now);
                    continue;
                }
            }
            // Nothing suitable yet: the learner may have published before we subscribed, or
            // not started; ask its queryable, then wait on the slot for a while.
            let ask = (deadline - Instant::now()).min(Duration::from_millis(500));
            if !ask.is_zero() {
                self.register(ask);
            }
            next_register = Instant::now() + Duration::from_millis(500);
        }
    }
}
