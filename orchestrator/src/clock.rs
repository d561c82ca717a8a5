//! Clock alignment across machines, NTP-style over a Zenoh queryable: the study's reference
//! process (the learner, until the orchestrator exists) answers on the study's clock key with its
//! receive and send times; a station asks several times in a row, keeps the exchange with the
//! smallest round trip, and from then on stamps its messages with its own clock plus that offset.
//!
//! For one exchange (client send t0, server receive t1, server send t2, client receive t3):
//! round trip `(t3 - t0) - (t2 - t1)`, offset of the server's clock `((t1 - t0) + (t2 - t3)) / 2`,
//! wrong by at most half the round trip.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use zenoh::Wait as _;

use blendlab_core::wire::protocol::{self, StudyKeys, limits};
use blendlab_core::wire::time::unix_now_s;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClockRequest {
    pub protocol_version: u32,
    pub t0_unix_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClockReply {
    pub protocol_version: u32,
    pub t0_unix_s: f64,
    pub t1_unix_s: f64,
    pub t2_unix_s: f64,
}

/// The best estimate so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ClockOffset {
    /// Add to this machine's clock to get the reference clock.
    pub offset_s: f64,
    /// Round trip of the exchange the offset came from: the offset is good to half of it.
    pub round_trip_s: f64,
    pub exchanges: u64,
    /// The reference's time when it was measured.
    pub measured_unix_s: f64,
}

/// One exchange's round trip and offset.
pub fn exchange_estimate(t0: f64, t1: f64, t2: f64, t3: f64) -> (f64, f64) {
    ((t3 - t0) - (t2 - t1), ((t1 - t0) + (t2 - t3)) / 2.0)
}

/// Answers clock requests on `study`'s clock key until dropped.
pub fn serve(session: &zenoh::Session, study: &str) -> Result<zenoh::query::Queryable<()>, zenoh::Error> {
    let key = StudyKeys::new(study).map_err(|e| e.to_string())?.clock();
    session
        .declare_queryable(&key)
        .callback(move |query| {
            let t1 = unix_now_s();
            let request = query
                .payload()
                .filter(|p| p.len() <= limits::CLOCK)
                .and_then(|p| serde_json::from_slice::<ClockRequest>(&p.to_bytes()).ok());
            let Some(request) = request else {
                let _ = query.reply_err("expected a ClockRequest").wait();
                return;
            };
            let reply = ClockReply {
                protocol_version: protocol::PROTOCOL_VERSION,
                t0_unix_s: request.t0_unix_s,
                t1_unix_s: t1,
                t2_unix_s: unix_now_s(),
            };
            let _ = query.reply(query.key_expr().clone(), serde_json::to_vec(&reply).unwrap_or_default()).wait();
        })
        .wait()
}

/// Runs `exchanges` exchanges against `study`'s clock key and returns the one with the smallest
/// round trip; `None` when nobody answered.
pub fn measure(session: &zenoh::Session, study: &str, exchanges: u32, timeout: Duration) -> Option<ClockOffset> {
    let key = StudyKeys::new(study).ok()?.clock();
    let mut best: Option<ClockOffset> = None;
    let mut answered = 0;
    for _ in 0..exchanges {
        let t0 = unix_now_s();
        let request = ClockRequest { protocol_version: protocol::PROTOCOL_VERSION, t0_unix_s: t0 };
        let Ok(replies) =
            session.get(&key).payload(serde_json::to_vec(&request).unwrap_or_default()).timeout(timeout).wait()
        else {
            continue;
        };
        let Ok(reply) = replies.recv() else { continue };
        let t3 = unix_now_s();
        let Ok(sample) = reply.result() else { continue };
        let Ok(r) = serde_json::from_slice::<ClockReply>(&sample.payload().to_bytes()) else { continue };
        if r.t0_unix_s != t0 {
            continue;
        }
        answered += 1;
        let (round_trip_s, offset_s) = exchange_estimate(t0, r.t1_unix_s, r.t2_unix_s, t3);
        if best.is_none_or(|b| round_trip_s < b.round_trip_s) {
            best = Some(ClockOffset { offset_s, round_trip_s, exchanges: 0, measured_unix_s: r.t2_unix_s });
        }
    }
    best.map(|b| ClockOffset { exchanges: answered, ..b })
}

/// A station's clock offset, re-measured every `period` on a thread of its own.
#[derive(Debug)]
pub struct ClockSync {
    current: Arc<Mutex<Option<ClockOffset>>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl ClockSync {
    pub fn start(session: &zenoh::Session, study: &str, period: Duration) -> Self {
        let current = Arc::new(Mutex::new(None));
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (session, study, slot, flag) = (session.clone(), study.to_string(), current.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("clock".into())
            .spawn(move || {
                while !flag.load(std::sync::atomic::Ordering::Relaxed) {
                    if let Some(estimate) = measure(&session, &study, 8, Duration::from_millis(500))
                        && let Ok(mut current) = slot.lock()
                    {
                        *current = Some(estimate);
                    }
                    let mut waited = Duration::ZERO;
                    while waited < period && !flag.load(std::sync::atomic::Ordering::Relaxed) {
                        std::thread::sleep(Duration::from_millis(50));
                        waited += Duration::from_millis(50);
                    }
                }
            })
            .ok();
        Self { current, stop, thread }
    }

    pub fn offset(&self) -> Option<ClockOffset> {
        self.current.lock().ok().and_then(|c| *c)
    }

    /// This machine's clock corrected to the reference (uncorrected until a first estimate).
    pub fn now_unix_s(&self) -> f64 {
        unix_now_s() + self.offset().map_or(0.0, |o| o.offset_s)
    }
}

impl Drop for ClockSync {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_exchange_recovers_a_known_offset_within_half_its_round_trip() {
        // Server 2.5 s ahead; 10 ms out, 1 ms in the server, 30 ms back.
        let (t0, offset) = (100.0, 2.5);
        let t1 = t0 + 0.010 + offset;
        let t2 = t1 + 0.001;
        let t3 = t2 - offset + 0.030;
        let (rtt, est) = super::exchange_estimate(t0, t1, t2, t3);
        assert!((rtt - 0.040).abs() < 1e-9, "{rtt}");
        assert!((est - offset).abs() <= rtt / 2.0, "{est}");
    }
}
