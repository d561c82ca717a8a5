//! The study loop over real Zenoh sessions on 127.0.0.1: one process against several, 32 async
//! stations against one learner, and hostile input on every key the processes listen to.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use blendlab_core::study::Study;
use blendlab_core::wire::protocol::{self, StudyKeys};
use blendlab_core::wire::record::SessionResult;
use blendlab_orchestrator::jobs::run::{InProcessOptions, run_in_process, run_stations};
use blendlab_orchestrator::net;
use common::{blendlab, client, finish, learner_thread, router};
use zenoh::Wait as _;

const PROFILES: [&str; 6] = ["expressive", "smiler", "noisy-detections", "confused-fearful", "subtle", "stoic"];

/// A short study: `subjects` subjects cycling through the built-in profiles, `pools` of them
/// sharing an agent when `pools` is given.
fn study_text(id: &str, timing: &str, subjects: usize, pools: Option<usize>, decisions: u32) -> String {
    let mut text = format!(
        "[study]\nid = \"{id}\"\nseed = 11\ntiming = \"{timing}\"\n\n[protocol]\ntraining_trials = 2\n\
         decisions_per_trial = {decisions}\noffline_gradient_steps = 10\nevaluation_trials = 2\n\
         evaluation_trial_steps = 100\n\n[station]\nlockstep_timeout_s = 30.0\n\n[learner]\n\
         learning_starts_transitions = 4\ngradient_steps_per_transition = 1\nbatch_size = 8\nhidden = [16, 16]\n"
    );
    for i in 0..subjects {
        text.push_str(&format!("\n[[subjects]]\nid = \"p{i:02}\"\nprofile = \"{}\"\n", PROFILES[i % PROFILES.len()]));
        if let Some(pools) = pools {
            text.push_str(&format!("agent = \"pool{}\"\n", i % pools));
        }
    }
    text
}

#[test]
fn a_lockstep_study_gives_the_same_numbers_in_one_process_and_in_four() {
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("study.toml");
    // Three subjects, two of them pooled into one agent, so the lockstep order matters.
    let mut text = study_text("same-everywhere", "lockstep", 3, None, 10);
    text = text.replacen("profile = \"smiler\"\n", "profile = \"smiler\"\nagent = \"pool\"\n", 1);
    text = text.replacen("profile = \"noisy-detections\"\n", "profile = \"noisy-detections\"\nagent = \"pool\"\n", 1);
    std::fs::write(&file, text).expect("write");
    let file = file.to_str().expect("utf8");
    let out = dir.path().join("one");

    let one = finish(
        blendlab(&["study", "run", file, "--json", "--out", out.to_str().expect("utf8")], true),
        Duration::from_secs(300),
    );
    let one: serde_json::Value = serde_json::from_str(&one).expect("study run --json");
    // Again into the same directory: a fresh run, not a resumption of the last one's agents.
    let again = finish(
        blendlab(&["study", "run", file, "--json", "--out", out.to_str().expect("utf8")], true),
        Duration::from_secs(300),
    );
    let again: serde_json::Value = serde_json::from_str(&again).expect("study run --json");
    assert_eq!(again["subjects"], one["subjects"], "a second run in the same directory gives the same numbers");

    // The same file without a network, stations and agents joined by memory, against the
    // in-process Zenoh run, in this one process.
    let study = Study::parse(&std::fs::read_to_string(file).expect("read"), file, None).expect("study");
    let memory = blendlab_core::run::memory::run_study_in_memory(&study, 1).expect("the study over memory");
    let (zenoh, _) = run_in_process(&study, &InProcessOptions::default(), &|_| {}).expect("the study over Zenoh");
    let json = |r: &blendlab_core::run::results::StudyResults| serde_json::to_value(&r.subjects).expect("JSON");
    assert_eq!(json(&memory), json(&zenoh), "memory and Zenoh transports give the same numbers, bit for bit");
    assert_eq!(memory.median_stage_means, zenoh.median_stage_means);
    let sessions = |r: &serde_json::Value| {
        r.as_array().expect("subjects").iter().map(|s| s["stage_means"].clone()).collect::<Vec<_>>()
    };
    assert_eq!(sessions(&json(&memory)), sessions(&one["subjects"]), "the binary's sessions fly the same numbers");

    let port = net::free_local_port().expect("port");
    let endpoint = net::tcp_endpoint(port);
    let _router = blendlab(&["router", "--listen", &endpoint], true);
    let learner = blendlab(&["learner", "--study", file, "--connect", &endpoint, "--until-done", "--json"], true);
    let outbox = tempfile::tempdir().expect("outbox dir");
    let outbox = outbox.path().to_str().expect("utf8");
    let station = |subjects: &str| {
        let args = ["station", "--study", file, "--connect", &endpoint, "--subjects", subjects, "--outbox-dir", outbox];
        blendlab(&[&args[..], &["--json"]].concat(), true)
    };
    let (a, b) = (station("p00,p02"), station("p01"));
    let mut sessions: Vec<SessionResult> = serde_json::from_str(&finish(a, Duration::from_secs(300))).expect("a");
    sessions.extend(serde_json::from_str::<Vec<SessionResult>>(&finish(b, Duration::from_secs(300))).expect("b"));
    let report: serde_json::Value =
        serde_json::from_str(&finish(learner, Duration::from_secs(60))).expect("learner --json");

    let subjects = one["subjects"].as_array().expect("subjects");
    assert_eq!(subjects.len(), 3);
    for subject in subjects {
        let id = subject["subject"].as_str().expect("id");
        let remote = sessions.iter().find(|s| s.subject == id).expect("a session per subject");
        let local_stages: Vec<f64> = serde_json::from_value(subject["stage_means"].clone()).expect("stages");
        let local_training: Vec<f64> = serde_json::from_value(subject["training_rewards"].clone()).expect("training");
        assert_eq!(local_stages, remote.stage_means, "{id}: evaluation differs");
        assert_eq!(local_training, remote.training_rewards, "{id}: training differs");
        assert_eq!(remote.lockstep_timeouts, 0);
    }
    assert_eq!(report["counts"]["accepted"], 60, "{report}");
    assert_eq!(one["learner"]["accepted"], 60);
}

/// Learner seeds are whole runs of their own: the numbers are the seeds' alone, whether the
/// seeds run one at a time or side by side, and each seed is the single-seed run of that seed.
#[test]
fn several_learner_seeds_give_the_same_numbers_whatever_the_thread_count() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = |name: &str, seeds: &str, threads: usize| {
        let text = study_text("seeds", "lockstep", 2, None, 6).replace("[learner]\n", &format!("[learner]\n{seeds}\n"));
        common::study_run(dir.path(), name, &text, threads, Duration::from_secs(300))
    };
    let one_thread = run("one", "seeds = [3, 4, 5]", 1);
    let two_threads = run("two", "seeds = [3, 4, 5]", 2);
    assert_eq!(one_thread["subjects"], two_threads["subjects"]);
    let only_4 = run("only4", "seed = 4", 1);
    for (merged, single) in one_thread["subjects"]
        .as_array()
        .expect("subjects")
        .iter()
        .zip(only_4["subjects"].as_array().expect("subjects"))
    {
        assert_eq!(merged["learner_seeds"], serde_json::json!([3, 4, 5]));
        assert_eq!(merged["normalised_scores_by_seed"][1], single["normalised_scores_by_seed"][0], "{merged} {single}");
        let n = merged["normalised_scores_by_seed"].as_array().expect("by seed");
        if n.iter().all(serde_json::Value::is_number) {
            assert!(merged["normalised_score_ci95"].is_number(), "{merged}");
        }
    }
}

#[test]
fn thirty_two_async_stations_deliver_every_transition_exactly_once() {
    let study = Study::parse(&study_text("crowd", "async", 32, Some(4), 12), "crowd.toml", None).expect("study");
    let (router, endpoint) = router();
    let learner = learner_thread(&endpoint, &study);
    // Four station machines of eight stations each, each machine its own Zenoh session.
    let results: Vec<SessionResult> = std::thread::scope(|scope| {
        let handles: Vec<_> = study
            .subjects
            .chunks(8)
            .map(|group| {
                let (endpoint, study) = (&endpoint, &study);
                scope.spawn(move || {
                    let session = client(endpoint);
                    let results = run_stations(&session, study, group, &|_| {}).expect("stations");
                    let _ = session.close().wait();
                    results
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().expect("stations")).collect()
    });
    let report = learner.join().expect("learner");
    let _ = router.close().wait();

    assert_eq!(results.len(), 32);
    let sent: u64 = results.iter().map(|r| r.decisions).sum();
    assert_eq!(sent, 32 * 2 * 12);
    // Exactly once: every transition accepted one time. A station resends what is not
    // acknowledged in time, so under load some arrive twice; those must be the duplicates.
    assert_eq!(report.counts.accepted, sent, "{:?}", report.counts);
    assert_eq!(report.counts.received, report.counts.accepted + report.counts.duplicates, "{:?}", report.counts);
    assert!(report.counts.rejected.is_empty(), "{:?}", report.counts.rejected);
    let ingested: u64 = report.agents.iter().map(|a| a.transitions_ingested).sum();
    assert_eq!(ingested, sent, "every accepted transition reached its agent's replay");
    assert!(report.agents.iter().all(|a| a.offline_done_trials == 2));
}

#[test]
fn bad_input_on_every_key_is_refused_with_its_reason_and_stops_nothing() {
    let study = Study::parse(&study_text("hostile", "lockstep", 2, None, 8), "hostile.toml", None).expect("study");
    let keys = StudyKeys::new(study.id()).expect("keys");
    let (router, endpoint) = router();
    let learner = learner_thread(&endpoint, &study);
    let attacker = client(&endpoint);

    // Wait for the learner's register queryable, so that its subscribers are in place.
    let register = keys.register("p00").expect("key");
    let deadline = Instant::now() + Duration::from_secs(20);
    while !attacker
        .get(&register)
        .timeout(Duration::from_millis(500))
        .wait()
        .expect("get")
        .recv()
        .is_ok_and(|r| r.result().is_ok())
    {
        assert!(Instant::now() < deadline, "the learner never answered");
    }

    let good = |station: &str, subject: &str, agent: &str, seq: u64| {
        serde_json::json!({
            "protocol_version": protocol::PROTOCOL_VERSION, "study": "hostile", "session": "x", "subject": subject,
            "station": station, "seq": seq, "t_unix_s": 0.0, "agent": agent, "decision_index": 0,
            "obs": vec![0.1; 7], "action": [0.5], "reward": 1.0, "next_obs": vec![0.1; 7],
            "terminated": false, "truncated": false
        })
    };
    let own = keys.transition("st-p00").expect("key");
    let mut wrong_version = good("st-p00", "p00", "p00", 900);
    wrong_version["protocol_version"] = 99.into();
    let mut other_study = good("st-p00", "p00", "p00", 901);
    other_study["study"] = "elsewhere".into();
    let mut bad_schema = good("st-p00", "p00", "p00", 902);
    bad_schema["reward"] = "lots".into();
    let mut short_obs = good("st-p00", "p00", "p00", 903);
    short_obs["obs"] = serde_json::json!([0.1, 0.2]);
    let mut huge_action = good("st-p00", "p00", "p00", 904);
    huge_action["action"] = serde_json::json!([7.0]);
    let attacks: Vec<(String, Vec<u8>, &str)> = vec![
        (own.clone(), b"\x00\xffnot json at all".to_vec(), "not_json"),
        (own.clone(), vec![b' '; protocol::limits::TRANSITION + 10], "oversized"),
        (own.clone(), serde_json::to_vec(&wrong_version).expect("json"), "wrong_version"),
        (own.clone(), serde_json::to_vec(&other_study).expect("json"), "unknown_study"),
        (own.clone(), serde_json::to_vec(&bad_schema).expect("json"), "schema"),
        (own.clone(), serde_json::to_vec(&good("st-p00", "p00", "nobody", 905)).expect("json"), "unknown_agent"),
        (own.clone(), serde_json::to_vec(&good("st-p00", "p99", "p00", 908)).expect("json"), "not_a_contributor"),
        (own.clone(), serde_json::to_vec(&good("st-p01", "p01", "p01", 906)).expect("json"), "key_mismatch"),
        // One station's credentials writing for another station's subject.
        (
            keys.transition("st-p01").expect("key"),
            serde_json::to_vec(&good("st-p01", "p00", "p00", 907)).expect("json"),
            "foreign_station",
        ),
        (own.clone(), serde_json::to_vec(&good("st-p00", "p00", "p00", 909)).expect("json"), "unregistered_session"),
        (own.clone(), serde_json::to_vec(&short_obs).expect("json"), "bad_transition"),
        (own.clone(), serde_json::to_vec(&huge_action).expect("json"), "bad_transition"),
        (keys.control("learner").expect("key"), b"{\"command\": \"explode\"}".to_vec(), "schema"),
        (keys.control("learner").expect("key"), vec![b'{'; protocol::limits::COMMAND + 1], "oversized"),
        (keys.station_status("st-p00").expect("key"), b"[1, 2, 3]".to_vec(), "wrong_version"),
    ];
    for (key, payload, _) in &attacks {
        attacker.put(key, payload.clone()).wait().expect("put");
    }

    // Garbage on the stations' policy keys while they run.
    let running = Arc::new(AtomicBool::new(true));
    let flood = {
        let (running, attacker, keys) = (running.clone(), attacker.clone(), keys.clone());
        std::thread::spawn(move || {
            let mut sent = 0;
            while running.load(Ordering::Relaxed) {
                for agent in ["p00", "p01"] {
                    let key = keys.policy(agent).expect("key");
                    attacker.put(&key, b"BLPS garbage".to_vec()).wait().expect("put");
                    attacker.put(&key, vec![0u8; protocol::limits::POLICY + 1]).wait().expect("put");
                    sent += 2;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            sent
        })
    };
    let session = client(&endpoint);
    let results = run_stations(&session, &study, &study.subjects, &|_| {}).expect("the stations finish");
    running.store(false, Ordering::Relaxed);
    let flooded = flood.join().expect("flood");
    let report = learner.join().expect("the learner finishes");
    let _ = session.close().wait();
    let _ = attacker.close().wait();
    let _ = router.close().wait();

    for (_, _, reason) in &attacks {
        assert!(report.counts.rejected.contains_key(*reason), "{reason} not counted: {:?}", report.counts.rejected);
    }
    let rejected: u64 = report.counts.rejected.values().sum();
    assert_eq!(rejected, attacks.len() as u64, "{:?}", report.counts.rejected);
    assert_eq!(report.counts.accepted, 2 * 2 * 8, "the real transitions all went in");
    assert_eq!(results.len(), 2);
    assert!(results.iter().all(|r| r.stage_means.len() == 2));
    assert!(flooded > 0 && results.iter().all(|r| r.rejected_messages > 0), "{results:?}");
}

#[test]
fn a_face_that_stays_away_hands_the_lander_to_the_autopilot_and_is_flagged() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        dir.path().join("faces.json"),
        r#"{"format_version": 1, "profiles": [{"name": "turned-away", "face": {"no_face_fraction": 0.95}}]}"#,
    )
    .expect("profiles");
    let mut text = study_text("stale", "lockstep", 1, None, 10);
    // A top-level key: before the first table.
    text = format!("profiles_file = \"faces.json\"\n\n{text}");
    text.push_str("\n[[subjects]]\nid = \"away\"\nprofile = \"turned-away\"\n");
    let study = Study::parse(&text, "stale.toml", Some(dir.path())).expect("study");
    let (results, _) =
        blendlab_orchestrator::jobs::run::run_in_process(&study, &Default::default(), &|_| {}).expect("the study runs");
    let by = |id: &str| results.subjects.iter().find(|s| s.subject == id).expect("subject").stale_steps;
    assert_eq!(by("p00"), 0, "an expressive face in view is never stale");
    assert!(by("away") > 100, "a face missing 95% of samples goes stale: {}", by("away"));
}

#[test]
fn a_perception_process_feeds_the_stations_newest_sample_slot() {
    let faces = concat!(env!("CARGO_MANIFEST_DIR"), "/../.fixtures/faces");
    let (router, endpoint) = router();
    let station = client(&endpoint);
    let key = StudyKeys::new("cam").expect("keys").emotion("st-a").expect("key");
    let slot =
        blendlab_orchestrator::station::emotion_slot::EmotionSlot::subscribe(&station, "cam", &key).expect("slot");
    let source = format!("images:{faces}");
    let perceive = blendlab(
        &[
            "perceive",
            "--source",
            &source,
            "--publish",
            "--study",
            "cam",
            "--station",
            "st-a",
            "--subject",
            "p01",
            "--connect",
            &endpoint,
            "--json",
        ],
        true,
    );
    let out = finish(perceive, Duration::from_secs(120));
    let faces_seen = out.lines().filter(|l| l.contains("\"probs\":{")).count();
    assert!(faces_seen >= 2, "the fixtures have faces: {out}");
    let newest = slot.wait_for(0, Duration::from_secs(5)).expect("a sample reached the slot");
    assert!((newest.probs.iter().sum::<f32>() - 1.0).abs() < 1e-3, "{:?}", newest.probs);
    assert_eq!(slot.rejected(), 0);
    let _ = station.close().wait();
    let _ = router.close().wait();
}
