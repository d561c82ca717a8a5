//! Faults a study must survive. Perception stops delivering: the station hands the lander to
//! the autopilot at the first step past its stale limit and says so in its status and metrics.

use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use blendlab_core::study::Study;
use blendlab_core::wire::protocol::{self, StationStatusBody, StudyKeys, limits};
use blendlab_core::wire::time::unix_now_s;
use blendlab_orchestrator::jobs::run::run_stations_with_metrics;
use blendlab_orchestrator::learner::service::{LearnerOptions, run_learner};
use blendlab_orchestrator::net;
use blendlab_orchestrator::station::emotion_slot::EmotionPublisher;
use blendlab_orchestrator::station::link::{LinkFaults, ZenohStationLink};
use blendlab_orchestrator::telemetry::Metrics;
use zenoh::Wait as _;

mod common;
use common::{blendlab, finish};

const STALE_S: f64 = 0.5;
const STEPS_PER_S: f64 = 50.0;

#[test]
fn when_perception_stops_the_autopilot_takes_over_at_the_stale_limit() {
    let text = format!(
        "[study]\nid = \"blind\"\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = 5\n\
         offline_gradient_steps = 2\nevaluation_trials = 1\nevaluation_trial_steps = 50\nsteps_per_s = {STEPS_PER_S}\n\
         [station]\npace = \"real_time\"\nemotion_source = \"external\"\nstale_emotion_s = {STALE_S}\n\
         game_state_period_steps = 1\n[learner]\nhidden = [8]\nbatch_size = 4\nlearning_starts_transitions = 2\n\
         [[subjects]]\nid = \"p\"\nprofile = \"expressive\"\n"
    );
    let study = Study::parse(&text, "blind.toml", None).expect("study");
    let (router, endpoint) = common::router();
    let client = || common::client(&endpoint);
    let (learner_session, station_session, camera_session, observer) = (client(), client(), client(), client());

    let statuses: Arc<Mutex<Vec<(f64, bool)>>> = Arc::default();
    let keys = StudyKeys::new("blind").expect("keys");
    let sink = statuses.clone();
    let _watch = observer
        .declare_subscriber(keys.station_status("st-p").expect("key"))
        .callback(move |sample| {
            if let Ok(s) = protocol::decode::<StationStatusBody>("blind", &sample.payload().to_bytes(), limits::STATUS)
                && let Ok(mut all) = sink.lock()
            {
                all.push((unix_now_s(), s.body.stale_emotion));
            }
        })
        .wait()
        .expect("subscribe");

    let learner = {
        let study = study.clone();
        std::thread::spawn(move || {
            let options = LearnerOptions { checkpoint_dir: None, until_done: true, metrics: None };
            run_learner(&learner_session, &study, &options, Arc::new(AtomicBool::new(false))).expect("learner")
        })
    };
    // A camera process that delivers at 20 Hz for 2 s, then stops.
    let camera = std::thread::spawn(move || {
        let mut publisher = EmotionPublisher::new(&camera_session, "blind", "st-p", "p", "cam-1").expect("publisher");
        let started = Instant::now();
        let mut last = 0.0;
        while started.elapsed() < Duration::from_secs(2) {
            let probs = [0.05, 0.05, 0.05, 0.6, 0.05, 0.05, 0.15];
            publisher.publish(Some(probs), "test", unix_now_s()).expect("publish");
            last = unix_now_s();
            std::thread::sleep(Duration::from_millis(50));
        }
        last
    });
    let metrics = Arc::new(Metrics::new().expect("metrics"));
    let results = run_stations_with_metrics(&station_session, &study, &study.subjects, Some(metrics.clone()), &|_| {})
        .expect("the session completes without perception");
    let last_sample = camera.join().expect("camera");
    learner.join().expect("learner");

    let statuses = statuses.lock().expect("statuses").clone();
    assert!(statuses.iter().any(|(t, stale)| *t < last_sample && !stale), "fresh while the camera ran: {statuses:?}");
    let (went_stale, _) = *statuses
        .iter()
        .find(|(t, stale)| *t > last_sample && *stale)
        .unwrap_or_else(|| panic!("no stale flag after the camera stopped: {statuses:?}"));
    let after = went_stale - last_sample;
    eprintln!("stale flag {:.1} ms after the last sample (limit {STALE_S} s, a step is 20 ms)", after * 1e3);
    // Delivery of the last sample takes about a millisecond; then the first step past the
    // limit raises the flag.
    assert!((STALE_S - 0.005..=STALE_S + 0.1).contains(&after), "{after} s");
    assert!(results[0].stale_steps > 0);
    let stale_metric = metrics.station.stale_steps.with_label_values(&["st-p"]).get();
    assert_eq!(stale_metric, results[0].stale_steps, "the metric counts what the session counted");
    for s in [observer, station_session, router] {
        let _ = s.close().wait();
    }
}

#[test]
fn a_learner_killed_mid_trial_and_restarted_loses_and_doubles_nothing() {
    const DECISIONS: u64 = 16;
    let dir = tempfile::tempdir().expect("tempdir");
    // Two real-time stations (16 s of play each) in async timing; the learner checkpoints twice
    // a second and acknowledges only what it has checkpointed.
    let text = format!(
        "[study]\nid = \"crash\"\ntiming = \"async\"\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = {DECISIONS}\n\
         offline_gradient_steps = 5\nevaluation_trials = 1\nevaluation_trial_steps = 50\nsteps_per_s = 50.0\n\
         [station]\npace = \"real_time\"\nresend_after_s = 1.0\nfinal_ack_timeout_s = 30.0\nlockstep_timeout_s = 30.0\n\
         [learner]\nhidden = [8]\nbatch_size = 4\nlearning_starts_transitions = 4\ncheckpoint_period_s = 0.5\n\
         [[subjects]]\nid = \"p0\"\nprofile = \"expressive\"\n[[subjects]]\nid = \"p1\"\nprofile = \"stoic\"\n"
    );
    let file = dir.path().join("study.toml");
    std::fs::write(&file, text).expect("write");
    let (file, checkpoints) = (file.to_str().expect("utf8").to_string(), dir.path().join("ckpt"));
    let checkpoints = checkpoints.to_str().expect("utf8").to_string();
    let endpoint = net::tcp_endpoint(net::free_local_port().expect("port"));
    let learner_args = [
        "learner",
        "--study",
        &file,
        "--connect",
        &endpoint,
        "--checkpoint-dir",
        &checkpoints,
        "--until-done",
        "--json",
    ];

    let _router = blendlab(&["router", "--listen", &endpoint], false);
    let first = blendlab(&learner_args, false);
    let outbox = dir.path().join("outbox");
    let outbox = outbox.to_str().expect("utf8");
    let station =
        blendlab(&["station", "--study", &file, "--connect", &endpoint, "--outbox-dir", outbox, "--json"], true);
    std::thread::sleep(Duration::from_secs(6));
    drop(first); // SIGKILL, mid-trial
    let killed_at = Instant::now();
    std::thread::sleep(Duration::from_secs(3));
    let second = blendlab(&learner_args, true);
    let sessions: Vec<blendlab_core::wire::record::SessionResult> =
        serde_json::from_str(&finish(station, Duration::from_secs(120))).expect("station --json");
    let report: serde_json::Value =
        serde_json::from_str(&finish(second, Duration::from_secs(60))).expect("learner --json");
    let sent: u64 = sessions.iter().map(|s| s.decisions).sum();
    let resent: u64 = sessions.iter().map(|s| s.resent_transitions).sum();
    eprintln!(
        "learner SIGKILLed 6 s in, down {:.1} s; stations sent {sent} transitions, resent {resent}; the restarted \
         learner received {}, accepted {}, dropped {} duplicates; ingested per agent: {:?}",
        killed_at.elapsed().as_secs_f64().min(3.0),
        report["counts"]["received"],
        report["counts"]["accepted"],
        report["counts"]["duplicates"],
        report["agents"].as_array().map(|a| a.iter().map(|x| x["transitions_ingested"].clone()).collect::<Vec<_>>())
    );
    assert_eq!(sessions.len(), 2);
    for s in &sessions {
        assert_eq!(s.decisions, DECISIONS, "{}: the station kept flying", s.subject);
        assert_eq!(s.unacknowledged_transitions, 0, "{}: everything was acknowledged in the end", s.subject);
        assert_eq!(s.stage_means.len(), 1, "{}: evaluated after the offline phase", s.subject);
    }
    for agent in report["agents"].as_array().expect("agents") {
        assert_eq!(agent["transitions_ingested"], DECISIONS, "each transition ingested exactly once: {agent}");
        assert_eq!(agent["replay_size"], DECISIONS, "{agent}");
        assert_eq!(agent["offline_done_trials"], 1, "{agent}");
    }
}

/// A TCP proxy on 127.0.0.1 between a station and the router that can cut the station off:
/// while partitioned it closes every connection and every new one at once.
struct Proxy {
    port: u16,
    partitioned: Arc<AtomicBool>,
}

impl Proxy {
    fn start(upstream: u16) -> Self {
        use std::net::{Shutdown, TcpListener, TcpStream};
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let port = listener.local_addr().expect("addr").port();
        let partitioned = Arc::new(AtomicBool::new(false));
        let live: Arc<Mutex<Vec<TcpStream>>> = Arc::default();
        {
            let (partitioned, live) = (partitioned.clone(), live.clone());
            std::thread::spawn(move || {
                // Cuts the live connections as soon as the partition starts.
                loop {
                    if partitioned.load(std::sync::atomic::Ordering::Relaxed)
                        && let Ok(mut live) = live.lock()
                    {
                        for s in live.drain(..) {
                            let _ = s.shutdown(Shutdown::Both);
                        }
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
            });
        }
        let cut = partitioned.clone();
        std::thread::spawn(move || {
            for client in listener.incoming().flatten() {
                if cut.load(std::sync::atomic::Ordering::Relaxed) {
                    let _ = client.shutdown(Shutdown::Both);
                    continue;
                }
                let Ok(server) = TcpStream::connect(("127.0.0.1", upstream)) else { continue };
                let pipe = |mut from: TcpStream, mut to: TcpStream| {
                    std::thread::spawn(move || {
                        let _ = std::io::copy(&mut from, &mut to);
                        let _ = to.shutdown(Shutdown::Both);
                    });
                };
                if let (Ok(c2), Ok(s2)) = (client.try_clone(), server.try_clone())
                    && let Ok(mut live) = live.lock()
                {
                    live.push(c2);
                    live.push(s2);
                }
                pipe(client.try_clone().expect("clone"), server.try_clone().expect("clone"));
                pipe(server, client);
            }
        });
        Self { port, partitioned }
    }

    fn partition(&self, on: bool) {
        self.partitioned.store(on, std::sync::atomic::Ordering::Relaxed);
    }
}

#[test]
fn a_station_cut_off_from_the_router_for_30_s_flies_on_and_loses_nothing() {
    const DECISIONS: u64 = 45;
    let text = format!(
        "[study]\nid = \"cut\"\ntiming = \"async\"\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = {DECISIONS}\n\
         offline_gradient_steps = 5\nevaluation_trials = 1\nevaluation_trial_steps = 50\nsteps_per_s = 50.0\n\
         [station]\npace = \"real_time\"\nresend_after_s = 1.0\nfinal_ack_timeout_s = 60.0\n\
         [learner]\nhidden = [8]\nbatch_size = 4\nlearning_starts_transitions = 4\n\
         [[subjects]]\nid = \"p\"\nprofile = \"smiler\"\n"
    );
    let study = Study::parse(&text, "cut.toml", None).expect("study");
    let port = net::free_local_port().expect("port");
    let endpoint = net::tcp_endpoint(port);
    let router = zenoh::open(net::router_config(std::slice::from_ref(&endpoint)).expect("cfg")).wait().expect("router");
    let proxy = Proxy::start(port);
    let client = |ep: &str| {
        zenoh::open(net::client_config(&[ep.to_string()], Duration::from_secs(5)).expect("cfg")).wait().expect("client")
    };
    let learner_session = client(&endpoint);
    let station_session = client(&net::tcp_endpoint(proxy.port));
    let learner = {
        let study = study.clone();
        std::thread::spawn(move || {
            let options = LearnerOptions { checkpoint_dir: None, until_done: true, metrics: None };
            run_learner(&learner_session, &study, &options, Arc::new(AtomicBool::new(false))).expect("learner")
        })
    };
    let partition = std::thread::spawn({
        let partitioned = proxy.partitioned.clone();
        move || {
            std::thread::sleep(Duration::from_secs(5));
            partitioned.store(true, std::sync::atomic::Ordering::Relaxed);
            std::thread::sleep(Duration::from_secs(30));
            partitioned.store(false, std::sync::atomic::Ordering::Relaxed);
        }
    });
    let started = Instant::now();
    let results = blendlab_orchestrator::jobs::run::run_stations(&station_session, &study, &study.subjects, &|_| {})
        .expect("the station finishes its session");
    partition.join().expect("partition");
    proxy.partition(false);
    let report = learner.join().expect("learner");
    let r = &results[0];
    eprintln!(
        "partitioned 30 s of a {:.0} s session: {} transitions sent, {} resent, {} unacknowledged at the end; \
         the learner received {}, accepted {}, dropped {} duplicates; lost {}",
        started.elapsed().as_secs_f64(),
        r.decisions,
        r.resent_transitions,
        r.unacknowledged_transitions,
        report.counts.received,
        report.counts.accepted,
        report.counts.duplicates,
        r.decisions.saturating_sub(report.agents[0].transitions_ingested)
    );
    assert_eq!(r.decisions, DECISIONS, "the station flew on through the partition");
    assert!(r.resent_transitions > 0, "what was sent into the partition was sent again");
    // Resends back off (1 s, 2 s, 4 s, ... up to 30 s) and pause while the learner is gone:
    // each transition is sent again a handful of times, not every check for 30 s.
    assert!(r.resent_transitions <= 8 * DECISIONS, "{} resends of {DECISIONS} transitions", r.resent_transitions);
    assert_eq!(r.unacknowledged_transitions, 0);
    assert_eq!(report.agents[0].transitions_ingested, DECISIONS, "every transition exactly once");
    assert_eq!(report.counts.accepted, DECISIONS);
    for s in [station_session, router] {
        let _ = s.close().wait();
    }
}

/// Two lockstep subjects, simulated pace; their stations wait `final_ack_s` for the learner to
/// hear their end, and the learner gives up that long after a station leaves without one.
fn ending_study(id: &str, final_ack_s: f64) -> Study {
    let text = format!(
        "[study]\nid = \"{id}\"\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = 6\noffline_gradient_steps = 2\n\
         evaluation_trials = 1\nevaluation_trial_steps = 50\n[station]\nfinal_ack_timeout_s = {final_ack_s}\n\
         [learner]\nhidden = [8]\nbatch_size = 4\nlearning_starts_transitions = 2\n\
         [[subjects]]\nid = \"p0\"\nprofile = \"expressive\"\n[[subjects]]\nid = \"p1\"\nprofile = \"stoic\"\n"
    );
    Study::parse(&text, &format!("{id}.toml"), None).expect("study")
}

/// Flies every subject of `study` on `session`, p0's link with `faults`; each session's result.
fn fly_with_faults(
    session: &zenoh::Session,
    study: &Study,
    faults: LinkFaults,
) -> Vec<Result<blendlab_core::wire::record::SessionResult, String>> {
    std::thread::scope(|scope| {
        let handles: Vec<_> = study
            .subjects
            .iter()
            .map(|subject| {
                let faults = if subject.id == "p0" { faults.clone() } else { LinkFaults::default() };
                scope.spawn(move || {
                    let autopilot = blendlab_agents::autopilot::builtin_policy(tch::Device::Cpu).expect("autopilot");
                    let id = blendlab_core::run::session_id(subject);
                    let link = ZenohStationLink::open(session, study, subject, &id, None).expect("link");
                    let mut link = link.with_faults(faults);
                    blendlab_core::run::session::run_session(study, subject, &autopilot, &mut link)
                        .map_err(|e| e.to_string())
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("station thread")).collect()
    })
}

#[test]
fn a_lost_final_status_is_asked_for_again_and_the_study_ends_once() {
    let study = ending_study("lost-end", 30.0);
    let (router, endpoint) = common::router();
    let learner = common::learner_thread(&endpoint, &study);
    let stations = common::client(&endpoint);
    // p0's `done` put and its first acknowledged ask are both lost: only the second ask tells
    // the learner that p0 has ended (a plain put, lost, left it waiting forever).
    let results = fly_with_faults(&stations, &study, LinkFaults { drop_final_statuses: 2, ..LinkFaults::default() });
    let report = learner.join().expect("the learner ends: it heard both ends");
    let _ = stations.close().wait();
    let _ = router.close().wait();
    assert_eq!(results.iter().filter(|r| r.is_ok()).count(), 2, "{results:?}");
    assert_eq!(report.agents.len(), 2);
    assert!(
        report.agents.iter().all(|a| a.offline_done_trials == 1 && a.transitions_ingested == 6),
        "{:?}",
        report.agents
    );
    assert_eq!(report.counts.accepted, 12, "each transition once: {:?}", report.counts);
}

#[test]
fn a_station_that_dies_after_its_last_transition_ends_the_learner_with_its_name() {
    let study = ending_study("dead-end", 2.0);
    let dir = tempfile::tempdir().expect("tempdir");
    let (router, endpoint) = common::router();
    let learner_session = common::client(&endpoint);
    let options = LearnerOptions { checkpoint_dir: Some(dir.path().to_path_buf()), until_done: true, metrics: None };
    let started = Instant::now();
    let stations = common::client(&endpoint);
    let (results, learner) = std::thread::scope(|scope| {
        let learner = scope.spawn(|| run_learner(&learner_session, &study, &options, Arc::new(AtomicBool::new(false))));
        let results = fly_with_faults(&stations, &study, LinkFaults { die_before_end: true, ..LinkFaults::default() });
        (results, learner.join().expect("learner thread"))
    });
    for s in [stations, learner_session, router] {
        let _ = s.close().wait();
    }
    let error = learner.expect_err("the learner must not wait for p0's end forever").to_string();
    assert!(
        error.contains("subject `p0`") && error.contains("st-p0") && error.contains("6 transitions"),
        "the error names the subject, its station and what was heard: {error}"
    );
    assert!(!error.contains("subject `p1`"), "p1 ended: {error}");
    assert!(started.elapsed() < Duration::from_secs(60), "gave up after its grace, not never");
    assert!(results[0].as_ref().is_err_and(|e| e.contains("died")), "{results:?}");
    assert!(results[1].is_ok(), "{results:?}");
    // Nothing lost: the checkpoint written on the way out holds every transition p0 sent.
    let settings = blendlab_core::run::agent::AgentSettings::from_study(&study, "p0");
    let agent =
        blendlab_core::run::agent::AgentLearner::restore("p0", settings, &dir.path().join("p0"), tch::Device::Cpu)
            .expect("restore")
            .expect("p0's checkpoint");
    assert_eq!(agent.status(Default::default()).transitions_ingested, 6);
}
