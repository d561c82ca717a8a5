//! `blendlab study bench --stations N`: how the network loop scales with the number of
//! stations. N asynchronous stations fly in real time at 50 steps/s, each publishing its game
//! state every step, emotion samples, decisions and a transition a second, to one learner over a
//! Zenoh router on 127.0.0.1; the learner trains on what it ingests as a study's learner does.
//! Measured: transitions lost (sent and never ingested), ingest latency (publication to the
//! agent taking it), policy delivery (publication to the station's slot) and the learner's CPU.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde::Serialize;
use zenoh::Wait as _;

use super::bench::{client, loopback_router};
use super::run::{RunError, run_stations_staggered};
use crate::bench::cpu::{CpuSampler, process_cpu_s};
use crate::learner::service::{LearnerOptions, run_learner};
use blendlab_core::study::{ResolvedSubject, Study};
use blendlab_core::subjects::builtin_profiles;

/// How a scale run is set up; every field has the default `blendlab study bench` documents.
#[derive(Debug, Clone)]
pub struct ScaleSettings {
    /// Decisions (one a second, one transition each) every station flies.
    pub decisions: u32,
    /// Stations that share one Zenoh client session (a station machine).
    pub stations_per_session: usize,
    /// The learner's networks and update ratio: the paper's study unless told otherwise.
    pub hidden: Vec<i64>,
    pub gradient_steps_per_transition: u32,
    pub batch_size: u32,
    /// Each transition written to disk as it is sent and fsynced within 50 ms, as deployed.
    pub durable_outbox: bool,
    /// Every station starts flying at the same instant, so that all of them decide (and send
    /// a transition) in the same millisecond every decision period: the worst case. Otherwise
    /// each starts after an offset of its own, uniform over one decision period (seeded by the
    /// study's seed), as independent stations do.
    pub aligned_starts: bool,
}

impl Default for ScaleSettings {
    fn default() -> Self {
        Self {
            decisions: 20,
            stations_per_session: 8,
            hidden: vec![64, 64],
            gradient_steps_per_transition: 20,
            batch_size: 128,
            durable_outbox: true,
            aligned_starts: false,
        }
    }
}

/// One run with `stations` stations. `stations`, `sent`, `ingested`, `lost`, `ingest_p99_ms` and
/// `adoption_p99_ms` are the command's contract; the others extend it.
#[derive(Debug, Clone, Serialize)]
pub struct ScaleRow {
    pub stations: usize,
    /// `independent` (each station's decisions at a phase of its own) or `aligned` (all at once).
    pub start_phases: &'static str,
    /// Transitions the stations published (each once; resends not counted).
    pub sent: u64,
    /// Transitions the learner's agents took into their replay (each once).
    pub ingested: u64,
    /// Sent and never ingested.
    pub lost: u64,
    pub ingest_p50_ms: f64,
    pub ingest_p99_ms: f64,
    /// The network's part of ingest: publication to the learner's dispatcher.
    pub dispatch_p99_ms: f64,
    /// Policy delivery: publication to arrival at the station, p99 over every delivery.
    pub adoption_p99_ms: f64,
    pub adoption_p50_ms: f64,
    /// The station's own adoption figure: publication to the first decision flown with the
    /// policy (it waits in the slot for the next decision, up to a second).
    pub flown_p99_ms: f64,
    pub duplicates: u64,
    pub resent: u64,
    pub game_state_hz_per_station: f64,
    pub gradient_steps: u64,
    /// CPU seconds of the learner's threads per wall-clock second (1.0 = one core).
    pub learner_cpu_cores: f64,
    /// CPU of the whole process (stations, learner, router) per wall-clock second.
    pub process_cpu_cores: f64,
    pub wall_s: f64,
}

/// The stations' study: `stations` subjects over the built-in profiles, each with an agent of
/// its own, asynchronous and in real time.
fn scale_study(stations: usize, s: &ScaleSettings) -> Result<Study, RunError> {
    let profiles: Vec<String> =
        builtin_profiles().map_err(|e| RunError::Thread(e.to_string()))?.into_iter().map(|p| p.name).collect();
    let mut text = format!(
        "[study]\nid = \"scale\"\nseed = 5\ntiming = \"async\"\n[protocol]\ntraining_trials = 1\n\
         decisions_per_trial = {}\noffline_gradient_steps = 10\nevaluation_trials = 1\nevaluation_trial_steps = 50\n\
         decision_period_steps = 50\nsteps_per_s = 50.0\n[station]\npace = \"real_time\"\ngame_state_period_steps = 1\n\
         register_timeout_s = 120.0\n[learner]\nhidden = {:?}\ngradient_steps_per_transition = {}\nbatch_size = {}\n\
         learning_starts_transitions = 4\n",
        s.decisions, s.hidden, s.gradient_steps_per_transition, s.batch_size
    );
    for i in 0..stations {
        text.push_str(&format!("[[subjects]]\nid = \"c{i:03}\"\nprofile = \"{}\"\n", profiles[i % profiles.len()]));
    }
    Study::parse(&text, "scale bench study (built in)", None).map_err(|e| RunError::Thread(e.to_string()))
}

/// Runs `stations` stations against one learner and measures the loop.
pub fn run(stations: usize, settings: &ScaleSettings) -> Result<ScaleRow, RunError> {
    let study = scale_study(stations, settings)?;
    let (router, endpoint) = loopback_router()?;
    let learner_session = client(&endpoint)?;
    let machines: Vec<zenoh::Session> = (0..stations.div_ceil(settings.stations_per_session.max(1)))
        .map(|_| client(&endpoint))
        .collect::<Result<_, _>>()?;
    let outbox = tempfile::tempdir().map_err(|e| RunError::Thread(format!("a temporary outbox: {e}")))?;
    let root = settings.durable_outbox.then_some(outbox.path());
    let stop = Arc::new(AtomicBool::new(false));
    let options = LearnerOptions { checkpoint_dir: None, until_done: true, metrics: None };
    let offsets = blendlab_core::run::start_offsets(&study, settings.aligned_starts);
    let start_offset = |subject: &ResolvedSubject| offsets.get(&subject.station).copied().unwrap_or(Duration::ZERO);
    let sampler = CpuSampler::start("learner");
    let (cpu_before, started) = (process_cpu_s(), Instant::now());
    let (study_ref, options_ref, stop_ref) = (&study, &options, &stop);
    let learner_ref = &learner_session;
    let (sessions, report) = std::thread::scope(|scope| {
        let learner = std::thread::Builder::new()
            .name("learner-dispatch".into())
            .spawn_scoped(scope, move || run_learner(learner_ref, study_ref, options_ref, stop_ref.clone()));
        let groups = study_ref.subjects.chunks(settings.stations_per_session.max(1)).zip(&machines);
        let handles: Vec<_> = groups
            .map(|(group, machine)| {
                scope.spawn(move || {
                    run_stations_staggered(machine, study_ref, group, None, root, &start_offset, &|_| {})
                })
            })
            .collect();
        let sessions: Result<Vec<_>, RunError> = handles
            .into_iter()
            .map(|h| h.join().map_err(|_| RunError::Thread("a station machine panicked".into()))?)
            .collect::<Result<Vec<_>, _>>()
            .map(|groups| groups.into_iter().flatten().collect());
        if sessions.is_err() {
            stop.store(true, Ordering::Relaxed);
        }
        let report = match learner {
            Ok(handle) => handle.join().map_err(|_| RunError::Thread("the learner panicked".into())),
            Err(e) => Err(RunError::Thread(format!("starting the learner: {e}"))),
        };
        (sessions, report)
    });
    let wall_s = started.elapsed().as_secs_f64();
    let process_cpu_cores = (process_cpu_s() - cpu_before) / wall_s;
    let learner_cpu_cores = sampler.stop() / wall_s;
    let sessions = sessions?;
    let report = report??;
    for session in machines.into_iter().chain([learner_session, router]) {
        let _ = session.close().wait();
    }

    let sent: u64 = sessions.iter().map(|s| s.decisions).sum();
    let ingested: u64 = report.agents.iter().map(|a| a.transitions_ingested).sum();
    let worst = |pick: &dyn Fn(&blendlab_core::wire::record::SessionResult) -> f64| {
        sessions.iter().map(pick).fold(0.0_f64, f64::max)
    };
    // Sessions report summaries: the p99 over deliveries is bounded by the worst station's.
    Ok(ScaleRow {
        stations,
        start_phases: if settings.aligned_starts { "aligned" } else { "independent" },
        sent,
        ingested,
        lost: sent.saturating_sub(ingested),
        ingest_p50_ms: report.transition_to_ingest_ms.p50_ms,
        ingest_p99_ms: report.transition_to_ingest_ms.p99_ms,
        dispatch_p99_ms: report.transition_to_dispatch_ms.p99_ms,
        adoption_p99_ms: worst(&|s| s.policy_delivery_ms.p99_ms),
        adoption_p50_ms: median(sessions.iter().map(|s| s.policy_delivery_ms.p50_ms).collect()),
        flown_p99_ms: worst(&|s| s.policy_adoption_ms.p99_ms),
        duplicates: report.counts.duplicates,
        resent: sessions.iter().map(|s| s.resent_transitions).sum(),
        game_state_hz_per_station: study.file.protocol.steps_per_s
            / f64::from(study.file.station.game_state_period_steps),
        gradient_steps: report.agents.iter().map(|a| a.gradient_steps).sum(),
        learner_cpu_cores,
        process_cpu_cores,
        wall_s,
    })
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values.get(values.len() / 2).copied().unwrap_or(0.0)
}

/// The smallest station count whose ingest p99 passes `limit_ms`, if any did.
pub fn knee(rows: &[ScaleRow], limit_ms: f64) -> Option<usize> {
    rows.iter().filter(|r| r.ingest_p99_ms > limit_ms).map(|r| r.stations).min()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn independent_stations_start_spread_over_one_decision_period_and_aligned_ones_at_once() {
        use blendlab_core::run::start_offsets;
        let study = scale_study(16, &ScaleSettings::default()).expect("study");
        let period = Duration::from_secs(1);
        let offsets = start_offsets(&study, false);
        assert_eq!(offsets.len(), 16);
        assert!(offsets.values().all(|&d| d < period), "{offsets:?}");
        let (earliest, latest) =
            (offsets.values().min().expect("16 offsets"), offsets.values().max().expect("16 offsets"));
        assert!(*latest - *earliest > period / 2, "spread over the period: {offsets:?}");
        assert_eq!(offsets, start_offsets(&study, false), "the study's seed decides them");
        assert!(start_offsets(&study, true).values().all(|d| d.is_zero()));
    }

    #[test]
    fn the_knee_is_the_first_count_past_the_limit() {
        let row = |stations, p99| ScaleRow {
            stations,
            start_phases: "independent",
            sent: 0,
            ingested: 0,
            lost: 0,
            ingest_p50_ms: 0.0,
            ingest_p99_ms: p99,
            dispatch_p99_ms: 0.0,
            adoption_p99_ms: 0.0,
            adoption_p50_ms: 0.0,
            flown_p99_ms: 0.0,
            duplicates: 0,
            resent: 0,
            game_state_hz_per_station: 50.0,
            gradient_steps: 0,
            learner_cpu_cores: 0.0,
            process_cpu_cores: 0.0,
            wall_s: 0.0,
        };
        let rows = [row(8, 3.0), row(16, 60.0), row(32, 40.0), row(64, 80.0)];
        assert_eq!(knee(&rows, 50.0), Some(16));
        assert_eq!(knee(&rows[..1], 50.0), None);
    }
}
