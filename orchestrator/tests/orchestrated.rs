//! The orchestrator across processes: a router, a learner and three station workers, each its
//! own `blendlab` process on 127.0.0.1, run `studies/six-subjects.toml`; the orchestrator
//! survives its own SIGKILL, and a station SIGKILLed mid-session has its session re-run
//! elsewhere, with nothing counted twice.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use blendlab_orchestrator::net;
use blendlab_orchestrator::scheduler::state::{AttemptOutcome, SessionStatus, StudyState};
use blendlab_orchestrator::study::Study;

mod common;
use common::{Reaped, blendlab, finish};

/// Each test starts six processes; on two cores they take turns.
static SERIAL: Mutex<()> = Mutex::new(());

const STUDY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../studies/six-subjects.toml");

struct Cluster {
    endpoint: String,
    _router: Reaped,
    learner: Option<Reaped>,
    stations: Vec<(String, Option<Reaped>)>,
    dir: tempfile::TempDir,
}

impl Cluster {
    fn start(study: &Path) -> Self {
        let endpoint = net::tcp_endpoint(net::free_local_port().expect("port"));
        let router = blendlab(&["router", "--listen", &endpoint], false);
        std::thread::sleep(Duration::from_millis(500));
        let dir = tempfile::tempdir().expect("dir");
        let study = study.to_str().expect("path");
        let checkpoints = dir.path().join("checkpoints");
        let learner = blendlab(
            &[
                "learner",
                "--study",
                study,
                "--connect",
                &endpoint,
                "--checkpoint-dir",
                checkpoints.to_str().expect("path"),
                "--json",
            ],
            true,
        );
        let stations = ["w1", "w2", "w3"]
            .iter()
            .map(|w| {
                (
                    w.to_string(),
                    Some(blendlab(&["station", "--worker", w, "--study", study, "--connect", &endpoint], false)),
                )
            })
            .collect();
        Self { endpoint, _router: router, learner: Some(learner), stations, dir }
    }

    fn study_dir(&self) -> PathBuf {
        self.dir.path().join("study")
    }

    fn orchestrator(&self, study: &Path) -> Reaped {
        let dir = self.study_dir();
        blendlab(
            &[
                "orchestrator",
                "--study",
                study.to_str().expect("path"),
                "--connect",
                &self.endpoint,
                "--dir",
                dir.to_str().expect("path"),
                "--json",
            ],
            true,
        )
    }

    fn state(&self) -> Option<StudyState> {
        StudyState::load(&self.study_dir().join("state.json")).ok().flatten()
    }

    /// Waits up to `limit` for the state to satisfy `want`.
    fn wait_for(&self, limit: Duration, what: &str, want: impl Fn(&StudyState) -> bool) -> StudyState {
        let started = Instant::now();
        loop {
            if let Some(state) = self.state()
                && want(&state)
            {
                return state;
            }
            assert!(started.elapsed() < limit, "{what}: not within {limit:?}; state {:?}", self.state());
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The learner's JSON report, once the orchestrator's shutdown has reached it.
    fn learner_report(&mut self) -> serde_json::Value {
        let out = finish(self.learner.take().expect("learner"), Duration::from_secs(60));
        serde_json::from_str(out.trim()).expect("learner report")
    }
}

fn study() -> Study {
    Study::load(Path::new(STUDY)).expect("the shipped six-subject study")
}

/// What every completed run must show: each subject's stages exactly once, Table 1 and the
/// leave-one-subject-out matrix in the report, every transition the learner took accounted for.
fn check_complete(cluster: &mut Cluster, study: &Study) -> (StudyState, serde_json::Value) {
    let state = cluster.state().expect("state");
    assert!(state.complete, "{state:?}");
    let trials = study.file.protocol.training_trials;
    for s in &state.sessions {
        assert_eq!(s.status, SessionStatus::Done, "{s:?}");
        assert_eq!(s.stages.keys().copied().collect::<Vec<_>>(), (0..trials).collect::<Vec<_>>(), "{}", s.subject);
        assert_eq!(s.attempts.iter().filter(|a| a.outcome == AttemptOutcome::Done).count(), 1, "{}", s.subject);
    }
    let results: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cluster.study_dir().join("results.json")).expect("results"))
            .expect("json");
    let subjects = results["subjects"].as_array().expect("subjects");
    assert_eq!(subjects.len(), 6);
    for s in subjects {
        assert_eq!(s["stage_means"].as_array().expect("stages").len(), trials as usize, "{s}");
    }
    let report = std::fs::read_to_string(cluster.study_dir().join("report.md")).expect("report");
    assert!(report.contains("## Table 1") && report.contains("| s06 | stoic |"), "{report}");
    assert!(report.contains("Cross-subject job 1: LeaveOneOut"), "{report}");
    let loso = &results["cross_subject"][0];
    assert_eq!(loso["cells"].as_array().expect("cells").len(), 6, "one held-out cell per subject");
    for plot in ["learning_curves.svg", "cross_subject_1.svg", "cross_subject_2.svg"] {
        let svg = std::fs::read_to_string(cluster.study_dir().join("plots").join(plot)).expect("plot");
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"), "{plot}");
    }
    let learner = cluster.learner_report();
    let per_subject = study.total_decisions();
    for agent in learner["agents"].as_array().expect("agents") {
        let partial: u64 = agent["partial_trials"]
            .as_array()
            .expect("partial")
            .iter()
            .map(|p| p["transitions"].as_u64().unwrap_or(0))
            .sum();
        assert_eq!(
            agent["transitions_ingested"].as_u64(),
            Some(per_subject + partial),
            "every whole trial once, plus the tagged partial ones: {agent}"
        );
        assert_eq!(agent["offline_done_trials"].as_u64(), Some(u64::from(trials)), "{agent}");
    }
    (state, learner)
}

#[test]
fn a_six_subject_study_runs_across_three_station_processes_and_reports() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let study = study();
    let mut cluster = Cluster::start(Path::new(STUDY));
    let orchestrator = cluster.orchestrator(Path::new(STUDY));
    finish(orchestrator, Duration::from_secs(300));
    let (state, learner) = check_complete(&mut cluster, &study);
    let stations: std::collections::BTreeSet<&str> =
        state.sessions.iter().flat_map(|s| s.attempts.iter().map(|a| a.station.as_str())).collect();
    assert_eq!(stations.len(), 3, "all three stations flew sessions: {stations:?}");
    assert_eq!(learner["counts"]["duplicates"].as_u64(), Some(0));
    // Every stream of every session is on disk, one message per line.
    let transitions = std::fs::read_to_string(cluster.study_dir().join("recordings/sessions/s01-a1/transition.jsonl"))
        .expect("recorded transitions");
    assert_eq!(transitions.lines().count() as u64, study.total_decisions());
    let status = blendlab(&["study", "status", "--study", cluster.study_dir().to_str().expect("path"), "--json"], true);
    let status: StudyState = serde_json::from_str(finish(status, Duration::from_secs(30)).trim()).expect("status json");
    assert!(status.complete && status.remaining() == 0);

    // A counterfactual: s02's final policy on s01's recorded session, and s01's re-flown under it.
    let dir = cluster.study_dir();
    let policy = cluster.dir.path().join("checkpoints/s02");
    let replay = blendlab(
        &[
            "replay",
            "counterfactual",
            "--study",
            dir.to_str().expect("path"),
            "--session",
            "s01-a1",
            "--policy",
            policy.to_str().expect("path"),
            "--rerun",
            "--json",
        ],
        true,
    );
    let replay: serde_json::Value =
        serde_json::from_str(finish(replay, Duration::from_secs(120)).trim()).expect("json");
    assert_eq!(replay["decisions"].as_u64(), Some(study.total_decisions()), "{replay}");
    let (agree, decisions) = (replay["agreements"].as_u64().expect("n"), study.total_decisions());
    assert_eq!(replay["disagreements"].as_array().expect("list").len() as u64, decisions - agree);
    assert_eq!(replay["rerun"]["training_trial_rewards"].as_array().map(Vec::len), Some(2));
    assert_eq!(replay["rerun"]["evaluation_rewards"].as_array().map(Vec::len), Some(3));
    // k-fold by subject from the command line, on the same recordings.
    let kfold = blendlab(
        &[
            "eval",
            "cross-subject",
            "--study",
            STUDY,
            "--dir",
            dir.to_str().expect("path"),
            "--kind",
            "k-fold",
            "--k",
            "3",
            "--gradient-steps",
            "50",
            "--json",
        ],
        true,
    );
    let kfold: serde_json::Value = serde_json::from_str(finish(kfold, Duration::from_secs(120)).trim()).expect("json");
    let cells = kfold[0]["cells"].as_array().expect("cells");
    assert_eq!(cells.len(), 6, "each subject tested once: {kfold}");
    assert!(cells.iter().all(|c| c["train"].as_array().map(Vec::len) == Some(4)), "two held out per fold");
}

#[test]
fn an_orchestrator_killed_mid_study_resumes_and_counts_every_session_once() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let study = study();
    let mut cluster = Cluster::start(Path::new(STUDY));
    let first = cluster.orchestrator(Path::new(STUDY));
    let killed = cluster.wait_for(Duration::from_secs(180), "a session done, others not", |s| {
        s.sessions.iter().any(|x| x.status == SessionStatus::Done) && s.remaining() >= 2
    });
    drop(first); // SIGKILL
    let done_before = killed.sessions.iter().filter(|s| s.status == SessionStatus::Done).count();
    eprintln!("orchestrator SIGKILLed with {done_before} of 6 sessions done");
    std::thread::sleep(Duration::from_secs(2));
    let second = cluster.orchestrator(Path::new(STUDY));
    finish(second, Duration::from_secs(300));
    let (state, learner) = check_complete(&mut cluster, &study);
    assert_eq!(state.orchestrator_starts, 2);
    assert_eq!(learner["counts"]["duplicates"].as_u64(), Some(0), "no station was lost: nothing sent twice");
    for agent in learner["agents"].as_array().expect("agents") {
        assert_eq!(agent["partial_trials"].as_array().map(Vec::len), Some(0), "{agent}");
    }
}

#[test]
fn a_station_killed_mid_session_has_the_session_rescheduled_on_another() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let study = study();
    let mut cluster = Cluster::start(Path::new(STUDY));
    let orchestrator = cluster.orchestrator(Path::new(STUDY));
    // A session past its first stage, in its second training trial.
    let running = cluster.wait_for(Duration::from_secs(180), "a session past stage 1", |s| {
        s.sessions.iter().any(|x| x.status == SessionStatus::Running && x.stages.len() == 1)
    });
    let victim =
        running.sessions.iter().find(|x| x.status == SessionStatus::Running && x.stages.len() == 1).expect("one");
    let (subject, station) = (victim.subject.clone(), victim.attempts.last().expect("attempt").station.clone());
    let slot = cluster.stations.iter_mut().find(|(w, _)| *w == station).expect("station");
    drop(slot.1.take()); // SIGKILL
    eprintln!("station {station} SIGKILLed in the middle of {subject}'s session");
    finish(orchestrator, Duration::from_secs(300));
    let (state, learner) = check_complete(&mut cluster, &study);
    let session = state.sessions.iter().find(|s| s.subject == subject).expect("session");
    assert_eq!(session.attempts.len(), 2, "{session:?}");
    assert_eq!(session.attempts[0].outcome, AttemptOutcome::Interrupted);
    assert_ne!(session.attempts[1].station, station, "re-run elsewhere");
    assert_eq!(session.attempts[1].first_stage, 1, "from the interrupted trial");
    let agent =
        learner["agents"].as_array().expect("agents").iter().find(|a| a["agent"] == subject.as_str()).expect("agent");
    eprintln!("{subject}'s agent after the re-run: {agent}");
}
