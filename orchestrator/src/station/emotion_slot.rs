//! The station's newest-sample slot for emotion vectors from another process (`blendlab
//! perceive --publish`): every valid sample on the station's emotion key replaces the last; the
//! session reads the newest and its age at every step.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use blendlab_perception::emotion::EMOTION_CLASSES;
use zenoh::Wait as _;

use blendlab_core::wire::protocol::{self, EmotionBody, Envelope, StudyKeys, limits};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlotSample {
    pub probs: [f32; 7],
    pub seq: u64,
    pub arrived: Instant,
}

#[derive(Debug, Default)]
struct Inner {
    newest: Mutex<Option<SlotSample>>,
    arrived: Condvar,
    rejected: AtomicU64,
}

pub struct EmotionSlot {
    inner: Arc<Inner>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl std::fmt::Debug for EmotionSlot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EmotionSlot").finish_non_exhaustive()
    }
}

/// The seven probabilities in canonical order, or why not.
fn probs_of(body: &EmotionBody) -> Result<Option<[f32; 7]>, &'static str> {
    let Some(map) = &body.probs else { return Ok(None) };
    let mut out = [0.0; 7];
    for (slot, class) in out.iter_mut().zip(EMOTION_CLASSES) {
        *slot = *map.get(class).ok_or("schema")?;
        if !slot.is_finite() || !(0.0..=1.0).contains(slot) {
            return Err("bad_probability");
        }
    }
    Ok(Some(out))
}

impl EmotionSlot {
    /// Subscribes to `key` (a station's emotion key of `study`).
    pub fn subscribe(session: &zenoh::Session, study: &str, key: &str) -> Result<Self, zenoh::Error> {
        let inner = Arc::new(Inner::default());
        let (sink, study, label) = (inner.clone(), study.to_string(), key.to_string());
        let subscriber = session
            .declare_subscriber(key)
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                let parsed = protocol::decode::<EmotionBody>(&study, &bytes, limits::EMOTION)
                    .map_err(|e| e.reason())
                    .and_then(|env| probs_of(&env.body).map(|p| (p, env.seq)));
                match parsed {
                    Ok((Some(probs), seq)) => {
                        if let Ok(mut newest) = sink.newest.lock() {
                            *newest = Some(SlotSample { probs, seq, arrived: Instant::now() });
                            sink.arrived.notify_all();
                        }
                    }
                    // No face in the frame: the slot keeps its sample and ages.
                    Ok((None, _)) => {}
                    Err(reason) => {
                        let n = sink.rejected.fetch_add(1, Ordering::Relaxed) + 1;
                        if n <= 10 || n.is_multiple_of(1000) {
                            tracing::warn!("emotion slot {label}: rejected a sample ({reason}); {n} so far");
                        }
                    }
                }
            })
            .wait()?;
        Ok(Self { inner, _subscriber: subscriber })
    }

    pub fn newest(&self) -> Option<SlotSample> {
        self.inner.newest.lock().ok().and_then(|n| *n)
    }

    pub fn rejected(&self) -> u64 {
        self.inner.rejected.load(Ordering::Relaxed)
    }

    /// Waits until the sample numbered `seq` (or a later one) is in the slot.
    pub fn wait_for(&self, seq: u64, timeout: Duration) -> Option<SlotSample> {
        let deadline = Instant::now() + timeout;
        let mut newest = self.inner.newest.lock().ok()?;
        loop {
            if let Some(sample) = *newest
                && sample.seq >= seq
            {
                return Some(sample);
            }
            let now = Instant::now();
            if now >= deadline {
                return None;
            }
            newest = self.inner.arrived.wait_timeout(newest, deadline - now).ok()?.0;
        }
    }
}

/// The sending side: a perception process publishing its samples on a station's emotion key.
pub struct EmotionPublisher {
    session: zenoh::Session,
    key: String,
    envelope: Envelope<()>,
}

impl std::fmt::Debug for EmotionPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EmotionPublisher").field("key", &self.key).finish_non_exhaustive()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    #[error(transparent)]
    Wire(#[from] protocol::WireError),
    #[error("put on {key}: {message}")]
    Put { key: String, message: String },
}

impl EmotionPublisher {
    pub fn new(
        session: &zenoh::Session,
        study: &str,
        station: &str,
        subject: &str,
        session_id: &str,
    ) -> Result<Self, PublishError> {
        let keys = StudyKeys::new(study).map_err(protocol::WireError::from)?;
        for id in [subject, session_id] {
            if !protocol::valid_id(id) {
                return Err(protocol::WireError::BadId(id.into()).into());
            }
        }
        let envelope = Envelope {
            protocol_version: protocol::PROTOCOL_VERSION,
            study: study.into(),
            session: session_id.into(),
            subject: subject.into(),
            station: station.into(),
            seq: 0,
            t_unix_s: 0.0,
            body: (),
        };
        Ok(Self { session: session.clone(), key: keys.emotion(station).map_err(protocol::WireError::from)?, envelope })
    }

    /// Publishes one sample (`None`: no face in the frame) taken at `captured_at_s`.
    pub fn publish(&mut self, probs: Option<[f32; 7]>, model_id: &str, captured_at_s: f64) -> Result<(), PublishError> {
        let body = EmotionBody {
            probs: probs.map(|p| EMOTION_CLASSES.iter().zip(p).map(|(c, v)| ((*c).to_string(), v)).collect()),
            model_id: model_id.into(),
        };
        let e = &self.envelope;
        let message = Envelope {
            protocol_version: e.protocol_version,
            study: e.study.clone(),
            session: e.session.clone(),
            subject: e.subject.clone(),
            station: e.station.clone(),
            seq: e.seq,
            t_unix_s: captured_at_s,
            body,
        };
        self.envelope.seq += 1;
        let bytes = serde_json::to_vec(&message).unwrap_or_default();
        self.session
            .put(&self.key, bytes)
            .wait()
            .map_err(|err| PublishError::Put { key: self.key.clone(), message: err.to_string() })
    }
}
