//! `blendlab study bench`: the study loop's latencies over a Zenoh router on 127.0.0.1, each
//! part on its own client session (so every message crosses the loopback TCP link twice, as it
//! would through a study's router): an emotion sample from its publication to the station's
//! newest-sample slot; a decision from the policy's output to the first step flown under it;
//! a transition from its publication to the learner's agent; a policy from its publication to
//! the station flying it.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use serde::Serialize;
use zenoh::Wait as _;
use zenoh::qos::CongestionControl;

use super::run::RunError;
use crate::learner::service::{LearnerOptions, run_learner};
use crate::net;
use crate::station::emotion_slot::EmotionSlot;
use blendlab_core::study::Study;
use blendlab_core::wire::latency::{LatencyStats, summarise};
use blendlab_core::wire::protocol::{self, EmotionBody, Envelope, StudyKeys};
use blendlab_core::wire::time::unix_now_s;

#[derive(Debug, Clone, Serialize)]
pub struct LoopLatency {
    pub stage: String,
    pub target_p99_ms: f64,
    pub stats: LatencyStats,
    pub meets_target: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct LoopBench {
    pub endpoint: String,
    pub policy_frame_bytes: usize,
    /// Where the stations' outbox was: `disk` (each transition written as it is sent and
    /// fsynced within 50 ms, as deployed stations run) or `memory`.
    pub outbox: String,
    pub latencies: Vec<LoopLatency>,
}

fn bench_study(hidden: &[i64], decisions: u32) -> Result<Study, blendlab_core::study::StudyError> {
    let text = format!(
        "[study]\nid = \"bench\"\nseed = 3\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = {decisions}\n\
         offline_gradient_steps = 1\nevaluation_trials = 1\nevaluation_trial_steps = 50\n[learner]\n\
         hidden = {hidden:?}\ngradient_steps_per_transition = 1\nlearning_starts_transitions = 10\nbatch_size = 32\n\
         [[subjects]]\nid = \"b1\"\nprofile = \"expressive\"\n[[subjects]]\nid = \"b2\"\nprofile = \"stoic\"\n"
    );
    Study::parse(&text, "bench study (built in)", None)
}

/// A client session of the router at `endpoint`.
pub(super) fn client(endpoint: &str) -> Result<zenoh::Session, RunError> {
    let config = net::client_config(&[endpoint.to_string()], Duration::from_secs(5))?;
    Ok(zenoh::open(config).wait().map_err(net::zenoh_err(format!("a client of {endpoint}")))?)
}

/// A router on a free port of 127.0.0.1, and its endpoint.
pub(super) fn loopback_router() -> Result<(zenoh::Session, String), RunError> {
    let endpoint = net::tcp_endpoint(net::free_local_port()?);
    let router = zenoh::open(net::router_config(std::slice::from_ref(&endpoint))?)
        .wait()
        .map_err(net::zenoh_err(format!("a router on {endpoint}")))?;
    Ok((router, endpoint))
}

/// Measures every stage with `samples` emotion samples and `decisions` decisions per station.
/// The loop's latencies; `durable_outbox`: the stations write every transition ahead to disk
/// (a temporary directory) as deployed stations do.
pub fn run(samples: usize, decisions: u32, hidden: &[i64], durable_outbox: bool) -> Result<LoopBench, RunError> {
    let study = bench_study(hidden, decisions).map_err(|e| RunError::Thread(e.to_string()))?;
    let (router, endpoint) = loopback_router()?;
    let (perception, station, learner_session) = (client(&endpoint)?, client(&endpoint)?, client(&endpoint)?);

    let keys = StudyKeys::new(study.id()).map_err(|e| RunError::Thread(e.to_string()))?;
    let key = keys.emotion("st-b1").map_err(|e| RunError::Thread(e.to_string()))?;
    let slot = EmotionSlot::subscribe(&station, study.id(), &key).map_err(net::zenoh_err("the emotion slot"))?;
    // Let the subscription reach the router before the first sample.
    std::thread::sleep(Duration::from_millis(300));
    let mut emotion_ms = Vec::with_capacity(samples);
    let probs: std::collections::BTreeMap<String, f32> =
        blendlab_perception::emotion::EMOTION_CLASSES.iter().map(|c| ((*c).to_string(), 1.0 / 7.0)).collect();
    for seq in 0..samples as u64 {
        let envelope = Envelope {
            protocol_version: protocol::PROTOCOL_VERSION,
            study: study.id().into(),
            session: "bench".into(),
            subject: "b1".into(),
            station: "st-b1".into(),
            seq,
            t_unix_s: unix_now_s(),
            body: EmotionBody { probs: Some(probs.clone()), model_id: "bench".into() },
        };
        let bytes = serde_json::to_vec(&envelope).unwrap_or_default();
        let sent = Instant::now();
        perception
            .put(&key, bytes)
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(net::zenoh_err("put"))?;
        if let Some(sample) = slot.wait_for(seq, Duration::from_secs(2)) {
            emotion_ms.push(sample.arrived.duration_since(sent).as_secs_f64() * 1e3);
        }
        // Perception publishes at camera rate, not back to back.
        std::thread::sleep(Duration::from_millis(2));
    }

    let stop = Arc::new(AtomicBool::new(false));
    let options = LearnerOptions { checkpoint_dir: None, until_done: true, metrics: None };
    let outbox = tempfile::tempdir().map_err(|e| RunError::Thread(format!("a temporary outbox: {e}")))?;
    let root = durable_outbox.then_some(outbox.path());
    let (sessions, report) = std::thread::scope(|scope| {
        let learner = scope.spawn(|| run_learner(&learner_session, &study, &options, stop.clone()));
        let sessions = super::run::run_stations_durable(&station, &study, &study.subjects, None, root, &|_| {});
        if sessions.is_err() {
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
        }
        (sessions, learner.join())
    });
    let sessions = sessions?;
    let report = report.map_err(|_| RunError::Thread("the learner panicked".into()))??;
    for session in [perception, station, learner_session, router] {
        let _ = session.close().wait();
    }
    let merge = |pick: &dyn Fn(&blendlab_core::wire::record::SessionResult) -> &LatencyStats| -> LatencyStats {
        // Sessions report summaries; the bench keeps the worse of the two stations.
        sessions.iter().map(pick).max_by(|a, b| a.p99_ms.total_cmp(&b.p99_ms)).cloned().unwrap_or_default()
    };
    let frame_bytes = {
        let agent = blendlab_core::run::agent::AgentLearner::new(
            "b1",
            blendlab_core::run::agent::AgentSettings::from_study(&study, "b1"),
            tch::Device::Cpu,
        )
        .map_err(|e| RunError::Thread(e.to_string()))?;
        agent.policy_frame(study.id()).len()
    };
    let stage = |name: &str, target: f64, stats: LatencyStats| LoopLatency {
        stage: name.into(),
        target_p99_ms: target,
        meets_target: stats.n > 0 && stats.p99_ms < target,
        stats,
    };
    Ok(LoopBench {
        endpoint,
        policy_frame_bytes: frame_bytes,
        outbox: if durable_outbox { "disk" } else { "memory" }.into(),
        latencies: vec![
            stage("emotion_published_to_station_slot", 5.0, summarise(&emotion_ms)),
            stage("decision_computed_to_applied", 1.0, merge(&|s| &s.decision_to_applied_ms)),
            stage("transition_published_to_learner_ingest", 10.0, report.transition_to_ingest_ms.clone()),
            stage("policy_published_to_station_adoption", 50.0, merge(&|s| &s.policy_adoption_ms)),
        ],
    })
}
