//! A study network with TLS, user/password authentication and access control: a client without
//! credentials cannot join; a viewer cannot publish transitions or commands nor read emotion
//! streams, while stations and the learner exchange what they must. Certificates are made here
//! with openssl; everything listens on 127.0.0.1.

use std::path::Path;
use std::process::Command;
use std::sync::mpsc::{Receiver, channel};
use std::time::Duration;

use blendlab_core::study::deployment::DeploymentSection;
use blendlab_core::wire::protocol::StudyKeys;
use blendlab_orchestrator::net;
use blendlab_orchestrator::net_security::{Credentials, secure_client, secure_router};
use zenoh::Wait as _;

mod common;

fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl").args(args).current_dir(dir).output().expect("openssl");
    assert!(out.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

fn certificates(dir: &Path) {
    openssl(
        dir,
        &[
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            "ca.key",
            "-out",
            "ca.pem",
            "-days",
            "2",
            "-subj",
            "/CN=blendlab test CA",
        ],
    );
    openssl(
        dir,
        &[
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            "router.key",
            "-out",
            "router.csr",
            "-subj",
            "/CN=localhost",
        ],
    );
    std::fs::write(dir.join("san.ext"), "subjectAltName=DNS:localhost,IP:127.0.0.1\n").expect("ext");
    openssl(
        dir,
        &[
            "x509",
            "-req",
            "-in",
            "router.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-out",
            "router.pem",
            "-days",
            "2",
            "-extfile",
            "san.ext",
        ],
    );
}

fn listen(session: &zenoh::Session, key: &str) -> (zenoh::pubsub::Subscriber<()>, Receiver<Vec<u8>>) {
    let (tx, rx) = channel();
    let sub = session
        .declare_subscriber(key)
        .callback(move |s| {
            let _ = tx.send(s.payload().to_bytes().into_owned());
        })
        .wait()
        .expect("subscribe");
    (sub, rx)
}

#[test]
fn only_credentialed_roles_get_in_and_each_only_where_it_belongs() {
    let dir = tempfile::tempdir().expect("tempdir");
    certificates(dir.path());
    std::fs::write(
        dir.path().join("users.txt"),
        "station:st-s3cret\nlearner:le-s3cret\nviewer:vi-s3cret\norchestrator:or-s3cret\n",
    )
    .expect("users");
    let deployment = DeploymentSection {
        tls_root_ca_file: Some(dir.path().join("ca.pem")),
        tls_router_certificate_file: Some(dir.path().join("router.pem")),
        tls_router_private_key_file: Some(dir.path().join("router.key")),
        credentials_file: Some(dir.path().join("users.txt")),
        station_users: vec!["station".to_string()].into(),
        learner_users: vec!["learner".into()],
        viewer_users: vec!["viewer".into()],
        orchestrator_users: vec!["orchestrator".into()],
    };
    let endpoint = format!("tls/127.0.0.1:{}", net::free_local_port().expect("port"));
    let mut config = net::router_config(std::slice::from_ref(&endpoint)).expect("config");
    secure_router(&deployment, &mut config, "sec", &Default::default()).expect("secure router");
    let router = zenoh::open(config).wait().expect("a TLS router with authentication and access control");

    let join = |credentials: Option<Credentials>| {
        let mut config = net::client_config(std::slice::from_ref(&endpoint), Duration::from_secs(3)).expect("config");
        secure_client(&deployment, &mut config, credentials.as_ref()).expect("secure client");
        zenoh::open(config).wait()
    };
    assert!(join(None).is_err(), "a client without credentials joined");
    assert!(join(Some(Credentials::new("viewer", "guess"))).is_err(), "a wrong password joined");
    let station = join(Some(Credentials::new("station", "st-s3cret"))).expect("the station joins");
    let learner = join(Some(Credentials::new("learner", "le-s3cret"))).expect("the learner joins");
    let viewer = join(Some(Credentials::new("viewer", "vi-s3cret"))).expect("the viewer joins");

    let keys = StudyKeys::new("sec").expect("keys");
    let (transition, control, emotion, status) = (
        keys.transition("st-a").expect("key"),
        keys.control("learner").expect("key"),
        keys.emotion("st-a").expect("key"),
        keys.station_status("st-a").expect("key"),
    );
    let (_t, transitions) = listen(&learner, &transition);
    let (_c, commands) = listen(&learner, &control);
    let (_ls, learner_statuses) = listen(&learner, &status);
    let (_e, viewer_emotions) = listen(&viewer, &emotion);
    let (_s, viewer_statuses) = listen(&viewer, &status);
    // Every subscription is live at the router before anything is judged: a put ahead of its
    // subscriber's declaration is lost, not late, and a fixed 500 ms wait was not always enough
    // beside other tests on two cores. Each session declares in order, so the status subscribers
    // (each session's last) hearing the station means the ones before them are in place too.
    let probe = Duration::from_secs(20);
    let started = std::time::Instant::now();
    let mut heard = [false; 2];
    while !heard.iter().all(|&h| h) {
        assert!(started.elapsed() < probe, "the subscriptions did not reach the router within {probe:?}");
        station.put(&status, b"probe".to_vec()).wait().expect("put");
        for (h, rx) in heard.iter_mut().zip([&learner_statuses, &viewer_statuses]) {
            *h |= rx.recv_timeout(Duration::from_millis(100)).is_ok();
        }
    }
    for rx in [&learner_statuses, &viewer_statuses] {
        while rx.recv_timeout(Duration::from_millis(300)).is_ok() {}
    }

    viewer.put(&transition, b"forged".to_vec()).wait().expect("the put itself is local");
    viewer.put(&control, b"{\"command\":\"shutdown\"}".to_vec()).wait().expect("put");
    station.put(&emotion, b"face".to_vec()).wait().expect("put");
    station.put(&status, b"state".to_vec()).wait().expect("put");
    station.put(&transition, b"real".to_vec()).wait().expect("put");

    let wait = Duration::from_secs(2);
    assert_eq!(transitions.recv_timeout(wait).expect("the station's transition reaches the learner"), b"real");
    assert!(
        transitions.recv_timeout(Duration::from_millis(300)).is_err(),
        "the viewer's forged transition got through"
    );
    assert!(commands.recv_timeout(Duration::from_millis(300)).is_err(), "the viewer's command got through");
    assert_eq!(viewer_statuses.recv_timeout(wait).expect("the viewer watches statuses"), b"state");
    assert!(viewer_emotions.recv_timeout(Duration::from_millis(300)).is_err(), "the viewer read an emotion stream");
    // A viewer watches statuses but cannot forge one (its own subscriber hears its put locally).
    viewer.put(&status, b"forged state".to_vec()).wait().expect("put");
    assert_eq!(learner_statuses.recv_timeout(wait).expect("the station's status reaches the learner"), b"state");
    assert!(
        learner_statuses.recv_timeout(Duration::from_millis(500)).is_err(),
        "a viewer forged a station's status (it may watch, not publish)"
    );

    // Forgetting a subject: the learner and the station answer the orchestrator, nobody else.
    let orchestrator = join(Some(Credentials::new("orchestrator", "or-s3cret"))).expect("the orchestrator joins");
    let answer = |who: &'static str| {
        move |query: zenoh::query::Query| {
            let _ = query.reply(query.key_expr().clone(), who.as_bytes().to_vec()).wait();
        }
    };
    let _lq = learner.declare_queryable(keys.forget()).callback(answer("learner")).wait().expect("queryable");
    let _sq = station.declare_queryable(keys.forget()).callback(answer("station")).wait().expect("queryable");
    std::thread::sleep(Duration::from_millis(500));
    let ask = |who: &zenoh::Session| -> Vec<String> {
        let replies = who
            .get(keys.forget())
            .target(zenoh::query::QueryTarget::All)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(Duration::from_secs(2))
            .wait()
            .expect("get");
        let mut out: Vec<String> = std::iter::from_fn(|| replies.recv().ok())
            .filter_map(|r| r.result().ok().map(|s| String::from_utf8_lossy(&s.payload().to_bytes()).into_owned()))
            .collect();
        out.sort();
        out
    };
    assert_eq!(ask(&orchestrator), ["learner", "station"], "the orchestrator reaches every machine");
    assert!(ask(&viewer).is_empty(), "a viewer asked for a subject to be forgotten");
    assert!(ask(&station).iter().all(|w| w == "station"), "a station reached the learner's forget queryable");
    for s in [orchestrator, viewer, learner, station, router] {
        let _ = s.close().wait();
    }
}

#[test]
fn nothing_a_station_publishes_carries_an_image() {
    use blendlab_core::study::Study;
    use blendlab_orchestrator::learner::service::{LearnerOptions, run_learner};
    use std::sync::atomic::AtomicBool;
    use std::sync::{Arc, Mutex};

    let text = "[study]\nid = \"private\"\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = 6\n\
                offline_gradient_steps = 2\nevaluation_trials = 1\nevaluation_trial_steps = 100\n\
                [station]\ngame_state_period_steps = 1\n[learner]\nhidden = [8]\nbatch_size = 4\n\
                learning_starts_transitions = 2\n[[subjects]]\nid = \"p\"\nprofile = \"expressive\"\n";
    let study = Study::parse(text, "private.toml", None).expect("study");
    let (router, endpoint) = common::router();
    let client = || common::client(&endpoint);
    let (observer, learner_session, station_session) = (client(), client(), client());
    type Published = Arc<Mutex<Vec<(String, Vec<u8>)>>>;
    let seen: Published = Arc::default();
    let sink = seen.clone();
    let _all = observer
        .declare_subscriber(StudyKeys::new("private").expect("keys").everything())
        .callback(move |s| {
            if let Ok(mut seen) = sink.lock() {
                seen.push((s.key_expr().to_string(), s.payload().to_bytes().into_owned()));
            }
        })
        .wait()
        .expect("subscribe");
    std::thread::sleep(Duration::from_millis(300));
    let learner = {
        let study = study.clone();
        std::thread::spawn(move || {
            let options = LearnerOptions { checkpoint_dir: None, until_done: true, metrics: None };
            run_learner(&learner_session, &study, &options, Arc::new(AtomicBool::new(false))).expect("learner")
        })
    };
    blendlab_orchestrator::jobs::run::run_stations(&station_session, &study, &study.subjects, &|_| {})
        .expect("stations");
    learner.join().expect("learner");
    std::thread::sleep(Duration::from_millis(300));
    let seen = seen.lock().expect("seen").clone();
    let from_station: Vec<_> = seen.iter().filter(|(k, _)| k.contains("/station/")).collect();
    assert!(from_station.len() > 100, "the observer saw the station's streams: {}", from_station.len());
    for (key, payload) in from_station {
        assert!(payload.len() <= 8 * 1024, "{key}: {} bytes", payload.len());
        let value: serde_json::Value = serde_json::from_slice(payload).unwrap_or_else(|_| panic!("{key}: not JSON"));
        let object = value.as_object().unwrap_or_else(|| panic!("{key}: not an object"));
        for field in object.keys() {
            let f = field.to_lowercase();
            assert!(
                !["frame", "image", "crop", "pixels", "jpeg", "png"].iter().any(|w| f.contains(w)),
                "{key}: field `{field}`"
            );
        }
    }
    for s in [observer, station_session, router] {
        let _ = s.close().wait();
    }
}

#[test]
fn a_deployment_that_names_only_some_roles_still_starts_its_router() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(dir.path().join("users.txt"), "station:st-s3cret\nlearner:le-s3cret\n").expect("users");
    let deployment = DeploymentSection {
        credentials_file: Some(dir.path().join("users.txt")),
        station_users: vec!["station".to_string()].into(),
        learner_users: vec!["learner".into()],
        ..DeploymentSection::default()
    };
    let endpoint = net::tcp_endpoint(net::free_local_port().expect("port"));
    let mut config = net::router_config(std::slice::from_ref(&endpoint)).expect("config");
    secure_router(&deployment, &mut config, "sec", &Default::default())
        .expect("no viewers and no orchestrator: their roles are left out");
    let router = zenoh::open(config).wait().expect("the router starts");
    let _ = router.close().wait();
}

#[test]
fn a_station_user_bound_to_its_station_cannot_write_for_another_or_read_its_policy() {
    use blendlab_core::study::Study;
    use blendlab_core::study::deployment::StationUsers;
    use blendlab_orchestrator::learner::service::{LearnerOptions, run_learner};

    let dir = tempfile::tempdir().expect("tempdir");
    certificates(dir.path());
    std::fs::write(
        dir.path().join("users.txt"),
        "lab-a:a-s3cret\nlab-b:b-s3cret\nlearner:le-s3cret\norchestrator:or-s3cret\n",
    )
    .expect("users");
    let text = "[study]\nid = \"two-labs\"\ntiming = \"async\"\n[learner]\nhidden = [8]\n\
                [[subjects]]\nid = \"a\"\nprofile = \"expressive\"\n[[subjects]]\nid = \"b\"\nprofile = \"stoic\"\n";
    let study = Study::parse(text, "two-labs.toml", None).expect("study");
    let deployment = DeploymentSection {
        tls_root_ca_file: Some(dir.path().join("ca.pem")),
        tls_router_certificate_file: Some(dir.path().join("router.pem")),
        tls_router_private_key_file: Some(dir.path().join("router.key")),
        credentials_file: Some(dir.path().join("users.txt")),
        station_users: StationUsers::Bound(
            [("lab-a".to_string(), vec!["st-a".to_string()]), ("lab-b".to_string(), vec!["st-b".to_string()])].into(),
        ),
        learner_users: vec!["learner".into()],
        orchestrator_users: vec!["orchestrator".into()],
        ..DeploymentSection::default()
    };
    let endpoint = format!("tls/127.0.0.1:{}", net::free_local_port().expect("port"));
    let mut config = net::router_config(std::slice::from_ref(&endpoint)).expect("config");
    let scopes = blendlab_core::study::access::station_scopes(&study);
    secure_router(&deployment, &mut config, study.id(), &scopes).expect("secure router");
    let router = zenoh::open(config).wait().expect("router");
    let join = |user: &str, password: &str| {
        let mut config = net::client_config(std::slice::from_ref(&endpoint), Duration::from_secs(3)).expect("config");
        secure_client(&deployment, &mut config, Some(&Credentials::new(user, password))).expect("secure client");
        zenoh::open(config).wait().expect("joins")
    };
    let (lab_a, lab_b, learner, orchestrator) = (
        join("lab-a", "a-s3cret"),
        join("lab-b", "b-s3cret"),
        join("learner", "le-s3cret"),
        join("orchestrator", "or-s3cret"),
    );
    let keys = StudyKeys::new(study.id()).expect("keys");
    let key = |f: fn(&StudyKeys, &str) -> Result<String, blendlab_core::wire::keyspace::KeyError>, id: &str| {
        f(&keys, id).expect("key")
    };
    // The orchestrator reads every stream: what reaches it on b's emotion key reached the router.
    let (_e, b_emotions) = listen(&orchestrator, &key(StudyKeys::emotion, "st-b"));
    let (_pb, b_policies_at_a) = listen(&lab_a, &key(StudyKeys::policy, "b"));
    std::thread::sleep(Duration::from_millis(500));
    // A policy through the register queryable, which answers a plain get with the agent's newest
    // frame: whether `who` got one within `limit`.
    let policy_answered = |who: &zenoh::Session, agent: &str, limit: Duration| {
        let deadline = std::time::Instant::now() + limit;
        while std::time::Instant::now() < deadline {
            let replies = who.get(key(StudyKeys::register, agent)).timeout(Duration::from_secs(1)).wait().expect("get");
            if std::iter::from_fn(|| replies.recv().ok()).any(|r| r.result().is_ok()) {
                return true;
            }
        }
        false
    };

    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let options = LearnerOptions { checkpoint_dir: None, until_done: false, metrics: None };
    let (report, own_policy, others_policy) = std::thread::scope(|scope| {
        let learner = scope.spawn(|| run_learner(&learner, &study, &options, stop.clone()));
        let own_policy = policy_answered(&lab_a, "a", Duration::from_secs(30));
        let others_policy = policy_answered(&lab_a, "b", Duration::from_secs(3));
        for seq in 0..3 {
            let forged = format!("forged {seq}").into_bytes();
            lab_a.put(key(StudyKeys::transition, "st-b"), forged.clone()).wait().expect("the put itself is local");
            lab_a.put(key(StudyKeys::emotion, "st-b"), forged).wait().expect("put");
        }
        lab_a.put(key(StudyKeys::transition, "st-a"), b"lab-a's own, not json".to_vec()).wait().expect("put");
        lab_b.put(key(StudyKeys::emotion, "st-b"), b"b's face".to_vec()).wait().expect("put");
        std::thread::sleep(Duration::from_secs(1));
        // Stopped before anything is asserted, so that a failure cannot leave the learner running.
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        (learner.join().expect("learner thread").expect("learner"), own_policy, others_policy)
    });
    assert!(own_policy, "lab-a gets its own subject's policy");
    assert!(!others_policy, "lab-a got the policy of lab-b's subject");
    assert_eq!(b_emotions.recv_timeout(Duration::from_secs(2)).expect("lab-b's own emotion sample"), b"b's face");
    assert!(b_emotions.try_recv().is_err(), "lab-a's put on lab-b's emotion key got through");
    assert!(b_policies_at_a.try_recv().is_err(), "lab-a read the policy of lab-b's subject");
    // Only lab-a's put on its own key reached the learner, which refused it for what it is.
    assert_eq!(report.counts.received, 1, "{:?}", report.counts);
    assert_eq!(report.counts.rejected.get("not_json"), Some(&1), "{:?}", report.counts.rejected);
    assert_eq!(report.counts.rejected.values().sum::<u64>(), 1, "{:?}", report.counts.rejected);
    for s in [orchestrator, learner, lab_b, lab_a, router] {
        let _ = s.close().wait();
    }
}
