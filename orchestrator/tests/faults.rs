//! Faults a study must survive. Perception stops delivering: the station hands the lander to
//! the autopilot at the first step past its stale limit and says so in its status and metrics.

use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use blendlab_orchestrator::learner::service::{LearnerOptions, run_learner};
use blendlab_orchestrator::net;
use blendlab_orchestrator::protocol::{self, StationStatusBody, StudyKeys, limits};
use blendlab_orchestrator::station::emotion_slot::EmotionPublisher;
use blendlab_orchestrator::station::link::unix_now_s;
use blendlab_orchestrator::study::Study;
use blendlab_orchestrator::study::run::run_stations_with_metrics;
use blendlab_orchestrator::telemetry::Metrics;
use zenoh::Wait as _;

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
    let endpoint = net::tcp_endpoint(net::free_local_port().expect("port"));
    let router = zenoh::open(net::router_config(std::slice::from_ref(&endpoint)).expect("cfg")).wait().expect("router");
    let client = || {
        zenoh::open(net::client_config(std::slice::from_ref(&endpoint), Duration::from_secs(5)).expect("cfg"))
            .wait()
            .expect("client")
    };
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
