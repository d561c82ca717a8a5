//! The human station under Xvfb: synthetic key events (xdotool) drive the window, a video file
//! of a real face is the camera. `blendlab play` shows the keys move the lander and the fog
//! reaches the window; `blendlab station --human` flies a short session whose transitions reach
//! a learner, with the face record of Fig. 4.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use blendlab_orchestrator::net;

mod common;
use common::{Reaped, blendlab, finish};

fn have(tool: &str) -> bool {
    Command::new("sh")
        .args(["-c", &format!("command -v {tool}")])
        .stdout(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// An X server of our own on a free display, stopped with SIGTERM when the test ends (so that
/// it removes its socket and lock file; a killed one leaves them, and they are cleared here
/// when their server is gone).
struct Xvfb {
    display: String,
    server: Reaped,
}

impl Drop for Xvfb {
    fn drop(&mut self) {
        let pid = self.server.0.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        let started = Instant::now();
        while started.elapsed() < Duration::from_secs(5) {
            if self.server.0.try_wait().ok().flatten().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// A display whose lock names a process that is no longer running.
fn stale(n: u32) -> bool {
    let lock = format!("/tmp/.X{n}-lock");
    let Ok(text) = std::fs::read_to_string(&lock) else { return false };
    let Ok(pid) = text.trim().parse::<u32>() else { return false };
    if Path::new(&format!("/proc/{pid}")).exists() {
        return false;
    }
    let _ = std::fs::remove_file(&lock);
    let _ = std::fs::remove_file(format!("/tmp/.X11-unix/X{n}"));
    true
}

impl Xvfb {
    fn start() -> Self {
        for n in 90..140 {
            let taken =
                Path::new(&format!("/tmp/.X11-unix/X{n}")).exists() || Path::new(&format!("/tmp/.X{n}-lock")).exists();
            if taken && !stale(n) {
                continue;
            }
            let display = format!(":{n}");
            let server = Reaped(
                Command::new("Xvfb")
                    .args([display.as_str(), "-screen", "0", "800x600x24", "-nolisten", "tcp"])
                    .stdout(Stdio::null())
                    .stderr(Stdio::null())
                    .spawn()
                    .expect("spawn Xvfb"),
            );
            let started = Instant::now();
            // The socket appears before the server accepts clients (a game started in between
            // failed XOpenDisplay once under CI load): ready is when a client gets an answer.
            while started.elapsed() < Duration::from_secs(10) {
                let answers = || {
                    Command::new("xdotool")
                        .arg("getdisplaygeometry")
                        .env("DISPLAY", &display)
                        .stdout(Stdio::null())
                        .stderr(Stdio::null())
                        .status()
                        .is_ok_and(|s| s.success())
                };
                if Path::new(&format!("/tmp/.X11-unix/X{n}")).exists() && answers() {
                    return Self { display, server };
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }
        panic!("no Xvfb display could be started");
    }

    /// Runs xdotool on this display; a failed send (seen once in a while with Xvfb's focus
    /// reporting "window 1") is tried again.
    fn xdotool(&self, args: &[&str]) -> String {
        let mut last = String::new();
        for _ in 0..5 {
            let out = Command::new("xdotool").args(args).env("DISPLAY", &self.display).output().expect("xdotool");
            if out.status.success() {
                return String::from_utf8_lossy(&out.stdout).trim().to_string();
            }
            last = String::from_utf8_lossy(&out.stderr).into_owned();
            std::thread::sleep(Duration::from_millis(100));
        }
        panic!("xdotool {args:?}: {last}");
    }

    /// The window whose title is `name`, once it is mapped.
    fn window(&self, name: &str) -> String {
        let started = Instant::now();
        loop {
            let out = Command::new("xdotool")
                .args(["search", "--name", name])
                .env("DISPLAY", &self.display)
                .output()
                .expect("xdotool");
            let id = String::from_utf8_lossy(&out.stdout).lines().next().unwrap_or("").trim().to_string();
            if !id.is_empty() {
                return id;
            }
            assert!(started.elapsed() < Duration::from_secs(60), "no window `{name}` on {}", self.display);
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

/// `blendlab ARGS` on `display`, stdout captured.
fn on_display(display: &str, args: &[&str]) -> Reaped {
    Reaped(
        Command::new(env!("CARGO_BIN_EXE_blendlab"))
            .args(args)
            .env("DISPLAY", display)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn blendlab"),
    )
}

/// A video of the fixture face moving about, as the camera.
fn face_video(dir: &Path) -> PathBuf {
    use blendlab_perception::bench::{moving_face_video, write_video};
    let photo = blendlab_perception::haar::read_image(Path::new(blendlab_orchestrator::defaults::BENCH_FACE_IMAGE))
        .expect("the fixture face (scripts/setup.sh fetches it)");
    let mut haar = blendlab_perception::haar::HaarDetector::open(Path::new(blendlab_perception::DEFAULT_HAAR_CASCADE))
        .expect("cascade");
    let frames = moving_face_video(&photo, &mut haar, 90).expect("video frames");
    let path = dir.join("face.avi");
    write_video(&frames, &path, 30.0).expect("write the video");
    path
}

#[test]
#[allow(clippy::too_many_lines)] // one scenario, read top to bottom
fn under_xvfb_keys_fly_the_lander_fog_reaches_the_window_and_transitions_reach_the_learner() {
    if !(have("Xvfb") && have("xdotool")) {
        assert!(std::env::var_os("CI").is_none(), "CI must have Xvfb and xdotool (scripts/setup.sh installs them)");
        eprintln!("SKIPPED: the human station test needs Xvfb and xdotool (scripts/setup.sh installs them)");
        return;
    }
    let dir = tempfile::tempdir().expect("dir");
    let video = face_video(dir.path());
    let video_source = format!("video:{}", video.display());
    let x = Xvfb::start();

    // Practice: Space on the start screen, then the main engine held for 1.5 s; fog from 2 s.
    let shots = dir.path().join("shots");
    let play = on_display(
        &x.display,
        &[
            "play",
            "--source",
            &video_source,
            "--duration-s",
            "6",
            "--fog-s",
            "2.5-4.5",
            "--countdown-s",
            "0",
            "--show-camera",
            "--screenshot-dir",
            shots.to_str().expect("utf8"),
            "--json",
        ],
    );
    let window = x.window("blendlab - practice");
    std::thread::sleep(Duration::from_millis(500));
    x.xdotool(&["key", "--window", &window, "space"]);
    std::thread::sleep(Duration::from_millis(700));
    x.xdotool(&["keydown", "--window", &window, "Up"]);
    std::thread::sleep(Duration::from_millis(1500));
    x.xdotool(&["keyup", "--window", &window, "Up"]);
    let report: serde_json::Value =
        serde_json::from_str(finish(play, Duration::from_secs(90)).trim()).expect("play --json");
    eprintln!("play: {report}");
    let steps = &report["human_steps_by_action"];
    assert!(steps[2].as_u64().unwrap_or(0) >= 25, "Up held 1.5 s: main-engine steps {steps}");
    assert!(steps[0].as_u64().unwrap_or(0) >= 25, "no key for seconds: idle steps {steps}");
    let (main, idle) = (
        report["vy_change_main_engine"].as_f64().expect("main"),
        report["vy_change_no_engine"].as_f64().expect("idle"),
    );
    assert!(main > 0.0 && idle < 0.0, "the main engine lifts the lander, gravity pulls it: {main} vs {idle}");
    let w = &report["window"];
    assert!(w["frames_presented"].as_u64().unwrap_or(0) >= 250, "6 s at 50 frames/s: {w}");
    assert!(w["fog_frames_presented"].as_u64().unwrap_or(0) >= 80, "2 s of fog reached the window: {w}");
    assert!(report["camera_faces"].as_u64().unwrap_or(0) > 0, "the video's face was found: {report}");
    for shot in ["window-fog.png", "window-clear.png"] {
        let bytes = std::fs::read(shots.join(shot)).unwrap_or_default();
        assert!(bytes.starts_with(b"\x89PNG"), "{shot} saved");
    }

    // A session with a learner: the camera's samples drive the decisions, the transitions
    // arrive, the face record keeps each decision's crop on this machine.
    let study = dir.path().join("human.toml");
    std::fs::write(
        &study,
        "[study]\nid = \"human\"\ntiming = \"async\"\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = 4\n\
         offline_gradient_steps = 5\nevaluation_trials = 1\nevaluation_trial_steps = 100\nsteps_per_s = 50.0\n\
         [station]\npace = \"real_time\"\n[learner]\nhidden = [8]\nbatch_size = 4\nlearning_starts_transitions = 2\n\
         [[subjects]]\nid = \"p\"\nprofile = \"expressive\"\n",
    )
    .expect("study");
    let study = study.to_str().expect("utf8");
    let endpoint = net::tcp_endpoint(net::free_local_port().expect("port"));
    let _router = blendlab(&["router", "--listen", &endpoint], false);
    let learner = blendlab(&["learner", "--study", study, "--connect", &endpoint, "--until-done", "--json"], true);
    let faces = dir.path().join("faces");
    let outbox = dir.path().join("outbox");
    let station = on_display(
        &x.display,
        &[
            "station",
            "--human",
            "--study",
            study,
            "--subjects",
            "p",
            "--connect",
            &endpoint,
            "--source",
            &video_source,
            "--auto-start",
            "--countdown-s",
            "0",
            "--record-faces",
            faces.to_str().expect("utf8"),
            "--outbox-dir",
            outbox.to_str().expect("utf8"),
            "--json",
        ],
    );
    let out: serde_json::Value =
        serde_json::from_str(finish(station, Duration::from_secs(120)).trim()).expect("station --human --json");
    let learner: serde_json::Value =
        serde_json::from_str(finish(learner, Duration::from_secs(60)).trim()).expect("learner --json");
    eprintln!("station --human: {out}\nlearner: {}", learner["counts"]);
    let session = &out["sessions"][0];
    assert_eq!(session["decisions"], 4);
    assert_eq!(learner["counts"]["accepted"], 4, "every transition reached the learner");
    assert!(out["human"]["emotion_samples_published"].as_u64().unwrap_or(0) > 0);
    assert!(
        session["stale_steps"].as_u64().unwrap_or(u64::MAX) < 300,
        "the camera's samples kept the emotion fresh: {session}"
    );
    let record = faces.join("p").join("p-1");
    let lines = std::fs::read_to_string(record.join("decisions.jsonl")).expect("face record");
    assert_eq!(lines.lines().count(), 4, "one line per decision");
    let grid = blendlab(&["faces", "grid", "--dir", record.to_str().expect("utf8")], true);
    finish(grid, Duration::from_secs(30));
    assert!(std::fs::read(record.join("grid.png")).unwrap_or_default().starts_with(b"\x89PNG"));

    // The experimenter aborts mid-trial (Escape): the station ends with an error, and only
    // once the learner has acknowledged every transition it made (its outbox is empty).
    let long = dir.path().join("abort.toml");
    std::fs::write(
        &long,
        "[study]\nid = \"abort\"\ntiming = \"async\"\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = 30\n\
         steps_per_s = 50.0\n[station]\npace = \"real_time\"\n[learner]\nhidden = [8]\nbatch_size = 4\n\
         learning_starts_transitions = 2\n[[subjects]]\nid = \"q\"\nprofile = \"stoic\"\n",
    )
    .expect("study");
    let long = long.to_str().expect("utf8");
    let _learner = blendlab(&["learner", "--study", long, "--connect", &endpoint], false);
    let outbox = dir.path().join("abort-outbox");
    let mut station = on_display(
        &x.display,
        &[
            "station",
            "--human",
            "--study",
            long,
            "--subjects",
            "q",
            "--connect",
            &endpoint,
            "--source",
            &video_source,
            "--countdown-s",
            "0",
            "--outbox-dir",
            outbox.to_str().expect("utf8"),
        ],
    );
    let window = x.window("blendlab - q");
    std::thread::sleep(Duration::from_secs(2));
    x.xdotool(&["key", "--window", &window, "space"]);
    std::thread::sleep(Duration::from_millis(4500));
    // Only the press: the station aborts on it and its window is gone before a release could
    // be sent (xdotool would fail with BadWindow). Whether it worked shows in the exit below.
    let _ = Command::new("xdotool")
        .args(["keydown", "--window", &window, "Escape"])
        .env("DISPLAY", &x.display)
        .stderr(Stdio::null())
        .status();
    let started = Instant::now();
    let status = loop {
        if let Some(status) = station.0.try_wait().expect("wait") {
            break status;
        }
        assert!(started.elapsed() < Duration::from_secs(60), "the aborted station did not exit");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(!status.success(), "an aborted session is not a finished one");
    let held: usize = std::fs::read_dir(outbox.join("st-q"))
        .map(|d| d.filter_map(Result::ok).filter(|e| e.path().extension().is_some_and(|x| x == "jsonl")).count())
        .unwrap_or(0);
    assert_eq!(held, 0, "every transition made before the abort was acknowledged before the station exited");

    // A person at an orchestrator's worker: the session it is assigned opens the window, and
    // when the subject withdraws their face records on that station go too.
    let orchestrated = dir.path().join("orchestrated.toml");
    std::fs::write(
        &orchestrated,
        "[study]\nid = \"people\"\ntiming = \"async\"\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = 3\n\
         offline_gradient_steps = 5\nevaluation_trials = 1\nevaluation_trial_steps = 50\nsteps_per_s = 50.0\n\
         [station]\npace = \"real_time\"\n[learner]\nhidden = [8]\nbatch_size = 4\nlearning_starts_transitions = 2\n\
         [orchestrator]\npoll_period_s = 0.2\nstation_lost_after_s = 2.0\nshutdown_learner_at_end = false\n\
         [[subjects]]\nid = \"r\"\nprofile = \"subtle\"\nworker = \"h1\"\n",
    )
    .expect("study");
    let orchestrated = orchestrated.to_str().expect("utf8");
    let _learner = blendlab(&["learner", "--study", orchestrated, "--connect", &endpoint], false);
    let worker_faces = dir.path().join("worker-faces");
    let _worker = on_display(
        &x.display,
        &[
            "station",
            "--human",
            "--worker",
            "h1",
            "--study",
            orchestrated,
            "--connect",
            &endpoint,
            "--source",
            &video_source,
            "--auto-start",
            "--countdown-s",
            "0",
            "--record-faces",
            worker_faces.to_str().expect("utf8"),
            "--outbox-dir",
            dir.path().join("worker-outbox").to_str().expect("utf8"),
        ],
    );
    let study_dir = dir.path().join("people");
    let study_dir = study_dir.to_str().expect("utf8");
    let orchestrator = blendlab(
        &["orchestrator", "--study", orchestrated, "--connect", &endpoint, "--dir", study_dir, "--json"],
        true,
    );
    let state: serde_json::Value =
        serde_json::from_str(finish(orchestrator, Duration::from_secs(120)).trim()).expect("orchestrator --json");
    assert_eq!(state["complete"], true, "{state}");
    assert_eq!(state["sessions"][0]["attempts"][0]["station"], "h1");
    let records = worker_faces.join("r");
    assert!(records.join("r-a1/decisions.jsonl").exists(), "the worker kept the session's face record");
    let forget = blendlab(&["study", "forget", "--study", study_dir, "r", "--connect", &endpoint, "--json"], true);
    let forgot: serde_json::Value = serde_json::from_str(finish(forget, Duration::from_secs(60)).trim()).expect("json");
    let station = forgot["machines"].as_array().expect("machines").iter().find(|m| m["machine"] == "worker/h1");
    assert!(station.is_some_and(|m| m["files_removed"].as_u64().unwrap_or(0) >= 2), "{forgot}");
    assert!(!records.exists(), "the subject's face records are gone from the station");
}
