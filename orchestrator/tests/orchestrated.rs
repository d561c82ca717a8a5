//! The orchestrator across processes: a router, a learner and three station workers, each its
//! own `blendlab` process on 127.0.0.1, run `studies/six-subjects.toml` as the README does and
//! report a result for every subject with headroom, over its three learner seeds; on a shorter
//! copy of it (`tests/studies/six-subjects-quick.toml`) the orchestrator survives its own
//! SIGKILL, and a station SIGKILLed mid-session has its session re-run elsewhere, with nothing
//! counted twice.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use blendlab_core::study::Study;
use blendlab_core::study_dir::state::{AttemptOutcome, SessionStatus, StudyState};
use blendlab_orchestrator::net;
use zenoh::Wait as _;

mod common;
use common::{Reaped, blendlab, finish};

/// Each test starts six processes; on two cores they take turns.
static SERIAL: Mutex<()> = Mutex::new(());

const STUDY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../studies/six-subjects.toml");
const QUICK: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/studies/six-subjects-quick.toml");

struct Cluster {
    endpoint: String,
    _router: Reaped,
    learner: Option<Reaped>,
    stations: Vec<(String, Option<Reaped>)>,
    dir: tempfile::TempDir,
    study: PathBuf,
}

impl Cluster {
    fn start(study: &Path) -> Self {
        let endpoint = net::tcp_endpoint(net::free_local_port().expect("port"));
        let router = blendlab(&["router", "--listen", &endpoint], false);
        std::thread::sleep(Duration::from_millis(500));
        let dir = tempfile::tempdir().expect("dir");
        let mut cluster =
            Self { endpoint, _router: router, learner: None, stations: Vec::new(), dir, study: study.into() };
        cluster.learner = Some(cluster.start_learner());
        for w in ["w1", "w2", "w3"] {
            let station = cluster.start_station(w);
            cluster.stations.push((w.to_string(), Some(station)));
        }
        cluster
    }

    /// A learner on the cluster's checkpoint directory (a restart resumes from it).
    fn start_learner(&self) -> Reaped {
        let checkpoints = self.dir.path().join("checkpoints");
        let study = self.study.to_str().expect("path");
        let args = ["learner", "--study", study, "--connect", &self.endpoint, "--checkpoint-dir"];
        blendlab(&[&args[..], &[checkpoints.to_str().expect("path"), "--json"]].concat(), true)
    }

    /// A station worker with its outbox in the cluster's directory (a restart resends from it).
    fn start_station(&self, worker: &str) -> Reaped {
        let outbox = self.outbox_root();
        let study = self.study.to_str().expect("path");
        let args = ["station", "--worker", worker, "--study", study, "--connect", &self.endpoint, "--outbox-dir"];
        blendlab(&[&args[..], &[outbox.to_str().expect("path")]].concat(), false)
    }

    fn outbox_root(&self) -> PathBuf {
        self.dir.path().join("outbox")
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

/// Opens `report.html` in a real headless browser (Debian's chromium) and finds every plot,
/// inline, and every table of `report.md` in the page it built.
fn check_report_in_a_browser(dir: &Path, markdown: &str, plots: &[&str]) {
    let html = dir.join("report.html");
    assert!(html.is_file(), "report.html beside report.md");
    let dom = common::browser_dom(&html);
    for plot in plots {
        let figure = format!("<figure class=\"plot\" id=\"{plot}\"><svg");
        assert!(dom.contains(&figure), "{plot} is drawn inline in the page");
    }
    let tables = markdown.lines().filter(|l| l.starts_with("|---")).count();
    assert!(tables >= 3, "report.md has its tables");
    assert_eq!(dom.matches("<table>").count(), tables, "every table of report.md is a table in the page");
    assert!(dom.contains("<h2>Table 1"), "the page has report.md's sections");
}

fn study(path: &str) -> Study {
    Study::load(Path::new(path)).expect("the six-subject study")
}

/// What every completed run must show: each subject's stages exactly once, Table 1 and the
/// leave-one-subject-out matrix in the report, every transition the learner took accounted for.
fn check_complete(cluster: &mut Cluster, study: &Study) -> (StudyState, serde_json::Value) {
    let state = cluster.state().expect("state");
    assert!(state.complete, "{state:?}");
    let trials = study.file.protocol.training_trials;
    let seeds = study.learner_seeds();
    assert_eq!(state.sessions.len(), 6 * seeds.len(), "a session per subject and learner seed");
    for s in &state.sessions {
        assert_eq!(s.status, SessionStatus::Done, "{s:?}");
        assert_eq!(s.stages.keys().copied().collect::<Vec<_>>(), (0..trials).collect::<Vec<_>>(), "{}", s.subject);
        assert_eq!(s.attempts.iter().filter(|a| a.outcome == AttemptOutcome::Done).count(), 1, "{}", s.subject);
        // Every transition of a finished attempt is recorded once, whether or not an orchestrator
        // was up to hear it (a killed one's gap is filled in from the worker).
        let done = s.attempts.iter().find(|a| a.outcome == AttemptOutcome::Done).expect("the done attempt");
        let path = cluster.study_dir().join(format!("recordings/sessions/{}/transition.jsonl", done.session));
        let text = std::fs::read_to_string(&path).unwrap_or_default();
        let seqs: Vec<u64> = text
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).expect("a recorded line")["seq"].as_u64().expect("seq")
            })
            .collect();
        // A re-run flies the trials the learner did not finish training on (only evaluates the rest).
        let flown = s.result.as_ref().expect("the done attempt's result").decisions;
        let most = u64::from(study.file.protocol.decisions_per_trial) * u64::from(trials - done.first_stage);
        assert!(flown <= most && (done.first_stage > 0 || flown == most), "{} flew {flown}", done.session);
        let listing = || {
            let sessions = cluster.study_dir().join("recordings/sessions");
            let mut dirs: Vec<String> = std::fs::read_dir(&sessions)
                .into_iter()
                .flatten()
                .flatten()
                .map(|e| {
                    let lines = std::fs::read_to_string(e.path().join("transition.jsonl")).unwrap_or_default();
                    format!("{}: {} transitions", e.file_name().to_string_lossy(), lines.lines().count())
                })
                .collect();
            dirs.sort();
            dirs.join(", ")
        };
        assert_eq!(
            seqs.iter().copied().collect::<BTreeSet<u64>>(),
            (0..flown).collect(),
            "{} (recorded: {})",
            path.display(),
            listing()
        );
        assert_eq!(seqs.len() as u64, flown, "each once: {}", path.display());
    }
    let results: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cluster.study_dir().join("results.json")).expect("results"))
            .expect("json");
    let subjects = results["subjects"].as_array().expect("subjects");
    assert_eq!(subjects.len(), 6);
    for s in subjects {
        assert_eq!(s["stage_means"].as_array().expect("stages").len(), trials as usize, "{s}");
        assert_eq!(s["learner_seeds"], serde_json::json!(seeds), "every seed's session in the result: {s}");
    }
    let report = std::fs::read_to_string(cluster.study_dir().join("report.md")).expect("report");
    assert!(report.contains("## Table 1") && report.contains("| s06 | stoic |"), "{report}");
    assert!(report.contains("Cross-subject job 1: LeaveOneOut"), "{report}");
    let loso = &results["cross_subject"][0];
    assert_eq!(loso["cells"].as_array().expect("cells").len(), 6, "one held-out cell per subject");
    for cell in loso["cells"].as_array().into_iter().flatten() {
        assert_eq!(cell["learner_seeds"], serde_json::json!(seeds), "a fold agent per learner seed: {cell}");
        assert!(cell["ci95"].as_f64().is_some_and(f64::is_finite), "every cell has its interval: {cell}");
    }
    let jobs = (1..=study.file.cross_subject.len()).map(|i| format!("cross_subject_{i}"));
    let plots: Vec<String> =
        ["learning_curves".to_string(), "score_vs_auc".to_string()].into_iter().chain(jobs).collect();
    let plots: Vec<&str> = plots.iter().map(String::as_str).collect();
    for &plot in &plots {
        let dir = cluster.study_dir().join("plots");
        let svg = std::fs::read_to_string(dir.join(format!("{plot}.svg"))).expect("plot");
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"), "{plot}");
        let png = std::fs::read(dir.join(format!("{plot}.png"))).expect("a PNG beside the SVG");
        assert!(png.starts_with(b"\x89PNG"), "{plot}.png");
    }
    let curves = std::fs::read_to_string(cluster.study_dir().join("plots/learning_curves.svg")).expect("curves");
    assert_eq!(curves.matches("<polygon").count(), 6, "an interval band per subject");
    check_report_in_a_browser(&cluster.study_dir(), &report, &plots);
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

/// The README's orchestrated flow on the shipped study: what a lab runs first must report a
/// result. Every subject with measurable headroom has a normalised score with its interval over
/// the three learner seeds and the evaluation trials, and no band is drawn over fewer than three
/// seeds.
#[test]
fn a_six_subject_study_runs_across_three_station_processes_and_reports() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let study = study(STUDY);
    let seeds = study.learner_seeds();
    assert!(seeds.len() >= 3, "the shipped study reports over at least three learner seeds: {seeds:?}");
    let mut cluster = Cluster::start(Path::new(STUDY));
    let orchestrator = cluster.orchestrator(Path::new(STUDY));
    // 601 s beside the demo's test on a 2-core AVX-512 Xeon (portable numerics): twice that,
    // under the 1800 s at which nextest kills the test and leaves its children running.
    finish(orchestrator, Duration::from_secs(1500));
    let (state, learner) = check_complete(&mut cluster, &study);
    let stations: std::collections::BTreeSet<&str> =
        state.sessions.iter().flat_map(|s| s.attempts.iter().map(|a| a.station.as_str())).collect();
    assert_eq!(stations.len(), 3, "all three stations flew sessions: {stations:?}");
    // Exactly once (checked per agent above) whatever the load: a transition whose acknowledgement
    // (after the agent's next checkpoint) came later than `resend_after_s` is sent again and
    // dropped by the learner, so every duplicate is a resend the stations counted.
    let resent: u64 = state.sessions.iter().filter_map(|s| s.result.as_ref()).map(|r| r.resent_transitions).sum();
    let duplicates = learner["counts"]["duplicates"].as_u64().expect("duplicates");
    assert!(duplicates <= resent, "{duplicates} duplicates, {resent} resent");
    let agents: Vec<&str> =
        learner["agents"].as_array().expect("agents").iter().filter_map(|a| a["agent"].as_str()).collect();
    assert_eq!(agents.len(), 6 * seeds.len(), "an agent per subject and seed: {agents:?}");
    assert!(agents.contains(&format!("s01-seed{}", seeds[0]).as_str()), "{agents:?}");

    let results: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cluster.study_dir().join("results.json")).expect("results"))
            .expect("json");
    let report = std::fs::read_to_string(cluster.study_dir().join("report.md")).expect("report");
    let mut scored = Vec::new();
    for s in results["subjects"].as_array().expect("subjects") {
        let name = s["name"].as_str().expect("profile");
        let headroom = &s["oracle_headroom"];
        let has_headroom = headroom["mean"].as_f64().expect("headroom") - headroom["ci95"].as_f64().expect("ci") > 0.0;
        let separable = s["separable"].as_bool().expect("separable");
        if !(separable || has_headroom) {
            continue;
        }
        let score = s["normalised_score"].as_f64();
        assert!(score.is_some_and(f64::is_finite), "{name} has headroom or is separable, and no score: {s}");
        let interval = &s["normalised_score_interval"];
        assert!(interval["ci95"].as_f64().is_some_and(f64::is_finite), "{name}'s score has its interval: {s}");
        assert_eq!(interval["over"]["learner_seeds"].as_u64(), Some(seeds.len() as u64), "{name}: {interval}");
        assert_eq!(
            interval["over"]["evaluation_trials"].as_u64(),
            Some(u64::from(study.file.protocol.evaluation_trials)),
            "{name}: {interval}"
        );
        let row = report
            .lines()
            .find(|l| l.starts_with(&format!("| {} | {name} |", s["subject"].as_str().unwrap_or(""))))
            .expect("row");
        assert!(!row.ends_with("n/a |"), "{name}'s row in report.md has its score: {row}");
        scored.push(name.to_string());
    }
    for profile in ["expressive", "smiler", "noisy-detections", "confused-fearful"] {
        assert!(scored.iter().any(|p| p == profile), "{profile} is scored: {scored:?}");
    }
    // Issue 39's bar for the README's flow: the separable median at three quarters of what the
    // face alone allows (0.680 of a 0.733 ceiling at the shipped seed 2027; the learner the
    // crate defaults to reached 0.335).
    let separable_median = results["median_normalised_score_separable"].as_f64();
    let ceiling = results["median_face_ceiling_score_separable"].as_f64();
    let (Some(median), Some(ceiling)) = (separable_median, ceiling) else {
        panic!("the separable median and its face ceiling are reported: {separable_median:?} {ceiling:?}");
    };
    assert!(ceiling > 0.0 && median >= 0.75 * ceiling, "separable median {median} against a face ceiling {ceiling}");
    // The one legend under the panels says what the learner's bands (one per subject, above)
    // are over, and a band exists over three seeds or more only.
    let curves = std::fs::read_to_string(cluster.study_dir().join("plots/learning_curves.svg")).expect("curves");
    let bands: Vec<usize> = curves
        .match_indices("band over ")
        .map(|(i, m)| curves[i + m.len()..].split(' ').next().and_then(|n| n.parse().ok()).expect("band over N seeds"))
        .collect();
    assert_eq!(bands.len(), 1, "the legend labels the learner's band once: {bands:?}");
    assert!(bands.iter().all(|&n| n >= 3), "every band is over at least three seeds: {bands:?}");

    // Every stream of every session is on disk, one message per line.
    let first = format!("s01-seed{}-a1", seeds[0]);
    let transitions =
        std::fs::read_to_string(cluster.study_dir().join(format!("recordings/sessions/{first}/transition.jsonl")))
            .expect("recorded transitions");
    assert_eq!(transitions.lines().count() as u64, study.total_decisions());
    let status = blendlab(&["study", "status", "--study", cluster.study_dir().to_str().expect("path"), "--json"], true);
    let status: StudyState = serde_json::from_str(finish(status, Duration::from_secs(30)).trim()).expect("status json");
    assert!(status.complete && status.remaining() == 0);

    // A counterfactual: s02's final policy on s01's recorded session, and s01's re-flown under it.
    let dir = cluster.study_dir();
    let policy = cluster.dir.path().join(format!("checkpoints/s02-seed{}", seeds[0]));
    let replay = blendlab(
        &[
            "replay",
            "counterfactual",
            "--study",
            dir.to_str().expect("path"),
            "--session",
            &first,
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
    let p = &study.file.protocol;
    assert_eq!(replay["rerun"]["training_trial_rewards"].as_array().map(Vec::len), Some(p.training_trials as usize));
    assert_eq!(replay["rerun"]["evaluation_rewards"].as_array().map(Vec::len), Some(p.evaluation_trials as usize));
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
    let kfold: serde_json::Value = serde_json::from_str(finish(kfold, Duration::from_secs(300)).trim()).expect("json");
    let cells = kfold[0]["cells"].as_array().expect("cells");
    assert_eq!(cells.len(), 6, "each subject tested once: {kfold}");
    assert!(cells.iter().all(|c| c["train"].as_array().map(Vec::len) == Some(4)), "two held out per fold");
}

#[test]
fn an_orchestrator_killed_mid_study_resumes_and_counts_every_session_once() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let study = study(QUICK);
    let mut cluster = Cluster::start(Path::new(QUICK));
    let first = cluster.orchestrator(Path::new(QUICK));
    let killed = cluster.wait_for(Duration::from_secs(180), "a session done, others not", |s| {
        s.sessions.iter().any(|x| x.status == SessionStatus::Done) && s.remaining() >= 2
    });
    drop(first); // SIGKILL
    let done_before = killed.sessions.iter().filter(|s| s.status == SessionStatus::Done).count();
    eprintln!("orchestrator SIGKILLed with {done_before} of {} sessions done", killed.sessions.len());
    std::thread::sleep(Duration::from_secs(2));
    let second = cluster.orchestrator(Path::new(QUICK));
    finish(second, Duration::from_secs(300));
    let (state, learner) = check_complete(&mut cluster, &study);
    assert_eq!(state.orchestrator_starts, 2);
    assert_eq!(learner["counts"]["duplicates"].as_u64(), Some(0), "no station was lost: nothing sent twice");
    for agent in learner["agents"].as_array().expect("agents") {
        assert_eq!(agent["partial_trials"].as_array().map(Vec::len), Some(0), "{agent}");
    }
    // Lockstep, every learner seed a session of its own on the learner: the orchestrated study's
    // numbers are the same study's in one process over memory, bit for bit, a kill between.
    let results: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cluster.study_dir().join("results.json")).expect("results"))
            .expect("json");
    let memory = blendlab_core::run::memory::run_study_in_memory(&study, 2).expect("the study over memory");
    for (orchestrated, alone) in results["subjects"].as_array().expect("subjects").iter().zip(&memory.subjects) {
        let means: Vec<f64> = orchestrated["stage_means"]
            .as_array()
            .expect("means")
            .iter()
            .filter_map(serde_json::Value::as_f64)
            .collect();
        assert_eq!(means, alone.stage_means, "{}", alone.subject);
        assert_eq!(orchestrated["evaluation_rewards_by_seed"], serde_json::json!(alone.evaluation_rewards_by_seed));
    }
}

#[test]
fn a_station_killed_mid_session_has_the_session_rescheduled_on_another() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let study = study(QUICK);
    let mut cluster = Cluster::start(Path::new(QUICK));
    let orchestrator = cluster.orchestrator(Path::new(QUICK));
    // A session past its first stage, in its second training trial.
    let running = cluster.wait_for(Duration::from_secs(180), "a session past stage 1", |s| {
        s.sessions.iter().any(|x| x.status == SessionStatus::Running && x.stages.len() == 1)
    });
    let victim =
        running.sessions.iter().find(|x| x.status == SessionStatus::Running && x.stages.len() == 1).expect("one");
    let (subject, seed, agent) = (victim.subject.clone(), victim.learner_seed, victim.agent.clone());
    let station = victim.attempts.last().expect("attempt").station.clone();
    let slot = cluster.stations.iter_mut().find(|(w, _)| *w == station).expect("station");
    drop(slot.1.take()); // SIGKILL
    eprintln!("station {station} SIGKILLed in the middle of {subject}'s session");
    finish(orchestrator, Duration::from_secs(300));
    let (state, learner) = check_complete(&mut cluster, &study);
    let session = state.sessions.iter().find(|s| s.subject == subject && s.learner_seed == seed).expect("session");
    assert!(seed.is_some(), "the quick study's sessions each fly one of its learner seeds");
    assert_eq!(session.attempts.len(), 2, "{session:?}");
    assert_eq!(session.attempts[0].outcome, AttemptOutcome::Interrupted);
    assert_ne!(session.attempts[1].station, station, "re-run elsewhere");
    assert_eq!(session.attempts[1].first_stage, 1, "from the interrupted trial");
    let agent =
        learner["agents"].as_array().expect("agents").iter().find(|a| a["agent"] == agent.as_str()).expect("agent");
    eprintln!("{subject}'s agent after the re-run: {agent}");
}

/// Async stations in real time. The learner is SIGKILLed; while it is down, a station in the
/// middle of a session is SIGKILLed too, so the transitions it made meanwhile exist only in
/// its on-disk outbox. The learner restarts on its checkpoints, the station on its outbox:
/// the session is re-run elsewhere per the study's policy, and every transition the killed
/// session made reaches the learner exactly once. Then the subject withdraws (`study forget`).
#[test]
#[allow(clippy::too_many_lines)] // one scenario, read top to bottom
fn async_a_station_killed_while_the_learner_is_down_loses_nothing_and_its_subject_can_be_forgotten() {
    const DECISIONS: u64 = 8;
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let files = tempfile::tempdir().expect("dir");
    let file = files.path().join("async.toml");
    std::fs::write(
        &file,
        format!(
            "[study]\nid = \"async-kill\"\nseed = 11\ntiming = \"async\"\n\
             [protocol]\ntraining_trials = 2\ndecisions_per_trial = {DECISIONS}\noffline_gradient_steps = 20\n\
             evaluation_trials = 1\nevaluation_trial_steps = 100\nsteps_per_s = 50.0\n\
             [station]\npace = \"real_time\"\nresend_after_s = 1.0\nfinal_ack_timeout_s = 60.0\n\
             lockstep_timeout_s = 60.0\nregister_timeout_s = 60.0\n\
             [learner]\nhidden = [16]\nbatch_size = 8\nlearning_starts_transitions = 4\ncheckpoint_period_s = 0.5\n\
             [orchestrator]\non_station_loss = \"reschedule\"\nmax_attempts = 3\npoll_period_s = 0.2\n\
             station_lost_after_s = 1.0\nshutdown_learner_at_end = false\n\
             [[subjects]]\nid = \"p1\"\nprofile = \"expressive\"\n[[subjects]]\nid = \"p2\"\nprofile = \"stoic\"\n"
        ),
    )
    .expect("study file");
    let study = Study::load(&file).expect("study");
    let mut cluster = Cluster::start(&file);
    let orchestrator = cluster.orchestrator(&file);
    let running = cluster.wait_for(Duration::from_secs(120), "a session in its second training trial", |s| {
        s.sessions.iter().any(|x| x.status == SessionStatus::Running && x.stages.len() == 1)
    });
    let victim =
        running.sessions.iter().find(|x| x.status == SessionStatus::Running && x.stages.len() == 1).expect("one");
    let (subject, attempt) = (victim.subject.clone(), victim.attempts.last().expect("attempt").clone());
    std::thread::sleep(Duration::from_secs(1));
    drop(cluster.learner.take()); // SIGKILL
    let learner_killed = Instant::now();
    std::thread::sleep(Duration::from_millis(2500));
    let slot = cluster.stations.iter_mut().find(|(w, _)| *w == attempt.station).expect("station");
    drop(slot.1.take()); // SIGKILL, with the learner still down
    let outbox_file = cluster.outbox_root().join(&attempt.station).join(format!("{}.jsonl", attempt.session));
    let held = held_in_outbox(&outbox_file);
    let sent = held.last().map_or(0, |last| last + 1);
    eprintln!(
        "learner SIGKILLed, then {} in the middle of {}: {} transitions made, {} of them only in its outbox {held:?}",
        attempt.station,
        attempt.session,
        sent,
        held.len()
    );
    assert!(!held.is_empty(), "the learner was down: the killed station held transitions on disk");
    std::thread::sleep(Duration::from_secs(1));
    cluster.learner = Some(cluster.start_learner());
    let learner_down_s = learner_killed.elapsed().as_secs_f64();
    let restarted = cluster.start_station(&attempt.station);
    cluster.stations.iter_mut().find(|(w, _)| *w == attempt.station).expect("station").1 = Some(restarted);
    let state: StudyState =
        serde_json::from_str(finish(orchestrator, Duration::from_secs(300)).trim()).expect("orchestrator json");
    assert!(state.complete);
    let session = state.sessions.iter().find(|s| s.subject == subject).expect("session");
    assert_eq!(session.attempts[0].outcome, AttemptOutcome::Interrupted, "{session:?}");
    assert_eq!(session.attempts.last().map(|a| a.outcome), Some(AttemptOutcome::Done));
    assert_eq!(session.stages.len(), 2);
    let deadline = Instant::now() + Duration::from_secs(30);
    while outbox_file.exists() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(!outbox_file.exists(), "the restarted station's outbox emptied once the learner acknowledged");

    // Withdraw the subject whose session was interrupted.
    let forget = blendlab(
        &[
            "study",
            "forget",
            "--study",
            cluster.study_dir().to_str().expect("path"),
            &subject,
            "--connect",
            &cluster.endpoint,
            "--json",
        ],
        true,
    );
    let forgot: serde_json::Value =
        serde_json::from_str(finish(forget, Duration::from_secs(120)).trim()).expect("json");
    eprintln!("study forget {subject}: {forgot}");
    assert_eq!(forgot["learner_answered"], true, "{forgot}");
    assert_eq!(forgot["agents_marked"], serde_json::json!([subject]), "{forgot}");
    assert!(forgot["recording_files_removed"].as_u64().unwrap_or(0) > 0, "{forgot}");
    assert_eq!(forgot["report_rewritten"], true);
    let machines: Vec<String> = forgot["machines"]
        .as_array()
        .expect("machines")
        .iter()
        .map(|m| m["machine"].as_str().unwrap_or("").into())
        .collect();
    assert_eq!(machines, ["learner", "worker/w1", "worker/w2", "worker/w3"], "every machine answered");
    for s in &session.attempts {
        assert!(!cluster.study_dir().join("recordings/sessions").join(&s.session).exists(), "{} deleted", s.session);
    }
    let results: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cluster.study_dir().join("results.json")).expect("results"))
            .expect("json");
    let table: Vec<&str> =
        results["subjects"].as_array().expect("subjects").iter().filter_map(|s| s["subject"].as_str()).collect();
    assert!(!table.contains(&subject.as_str()), "the rewritten results leave {subject} out: {table:?}");
    assert_eq!(table.len(), 1, "{table:?}");
    let summary = results["sessions"].as_array().expect("sessions").iter().find(|s| s["subject"] == subject.as_str());
    assert_eq!(summary.map(|s| s["withdrawn"].clone()), Some(serde_json::json!(true)));

    // The learner's own account, at its shutdown.
    let client = zenoh::open(net::client_config(&[cluster.endpoint.clone()], Duration::from_secs(5)).expect("cfg"))
        .wait()
        .expect("client");
    let keys = blendlab_core::wire::protocol::StudyKeys::new(study.id()).expect("keys");
    let shutdown = serde_json::to_vec(&blendlab_core::wire::protocol::ControlBody::Shutdown).expect("json");
    client.put(keys.control("learner").expect("key"), shutdown).wait().expect("shutdown");
    let learner = cluster.learner_report();
    let _ = client.close().wait();
    let agent =
        learner["agents"].as_array().expect("agents").iter().find(|a| a["agent"] == subject.as_str()).expect("agent");
    let partial: u64 = agent["partial_trials"]
        .as_array()
        .expect("partial")
        .iter()
        .filter(|p| p["session"] == attempt.session.as_str())
        .map(|p| p["transitions"].as_u64().unwrap_or(0))
        .sum();
    eprintln!(
        "learner down {learner_down_s:.1} s; {}: {sent} transitions made, {} received from it (the first trial's \
         {DECISIONS} + {partial} of the interrupted one), lost {}; the restarted learner dropped {} duplicates; \
         agent after forget: {agent}",
        attempt.session,
        DECISIONS + partial,
        sent.saturating_sub(DECISIONS + partial),
        learner["counts"]["duplicates"]
    );
    assert_eq!(DECISIONS + partial, sent, "every transition of the killed session, exactly once");
    assert_eq!(agent["transitions_ingested"].as_u64(), Some(study.total_decisions() + partial), "{agent}");
    assert_eq!(agent["replay_size"].as_u64(), Some(0), "forgotten: nothing of the subject left in the replay");
    assert_eq!(agent["trained_on_forgotten"], serde_json::json!([subject]));
}

/// The sequence numbers an outbox file still holds (not acknowledged).
fn held_in_outbox(path: &Path) -> Vec<u64> {
    let Ok(text) = std::fs::read_to_string(path) else { return Vec::new() };
    let mut held = std::collections::BTreeSet::new();
    for line in text.lines() {
        let Ok(record) = serde_json::from_str::<serde_json::Value>(line) else { continue };
        if let Some(seq) = record["held"]["seq"].as_u64() {
            held.insert(seq);
        } else if let Some(through) = record["acked"].as_u64() {
            held.retain(|s| *s > through);
        }
    }
    held.into_iter().collect()
}
