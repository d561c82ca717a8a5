//! What the orchestrator's integration tests share: the binary as a child process that is
//! always reaped, and Zenoh routers and clients on 127.0.0.1. Each test crate uses a part.
#![allow(dead_code)]

use std::io::Read as _;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use blendlab_core::study::Study;
use blendlab_orchestrator::learner::service::{LearnerOptions, LearnerReport, run_learner};
use blendlab_orchestrator::net;
use zenoh::Wait as _;

/// Kills the child when the test ends, however it ends.
pub struct Reaped(pub Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `blendlab ARGS`, its stdout captured when `stdout`; stderr goes to the test's.
pub fn blendlab(args: &[&str], stdout: bool) -> Reaped {
    Reaped(
        Command::new(env!("CARGO_BIN_EXE_blendlab"))
            .args(args)
            .stdout(if stdout { Stdio::piped() } else { Stdio::null() })
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn blendlab"),
    )
}

/// Waits for the child to exit successfully (at most `limit`) and returns its stdout.
pub fn finish(mut child: Reaped, limit: Duration) -> String {
    let started = Instant::now();
    loop {
        if let Some(status) = child.0.try_wait().expect("wait") {
            let mut out = String::new();
            if let Some(mut stdout) = child.0.stdout.take() {
                stdout.read_to_string(&mut out).expect("stdout");
            }
            assert!(status.success(), "blendlab exited with {status}");
            return out;
        }
        assert!(started.elapsed() < limit, "blendlab still running after {limit:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The page `html` as a real headless browser (Debian's chromium) builds it: its DOM.
pub fn browser_dom(html: &std::path::Path) -> String {
    let chromium = "/usr/bin/chromium";
    assert!(
        std::path::Path::new(chromium).exists(),
        "{chromium} is missing: scripts/setup.sh installs Debian's chromium"
    );
    let profile = tempfile::tempdir().expect("browser profile");
    let out = Command::new(chromium)
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files"])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg("--dump-dom")
        .arg(format!("file://{}", html.display()))
        .output()
        .expect("chromium runs");
    assert!(out.status.success(), "chromium: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Writes `text` as `<dir>/<name>.toml` and returns what `blendlab study run` of it prints with
/// `--json`, `threads` learner seeds at a time, its output in `<dir>/<name>/`.
pub fn study_run(dir: &std::path::Path, name: &str, text: &str, threads: usize, limit: Duration) -> serde_json::Value {
    let file = dir.join(format!("{name}.toml"));
    std::fs::write(&file, text).expect("write the study file");
    let (file, out) = (file.display().to_string(), dir.join(name).display().to_string());
    let threads = threads.to_string();
    let args = ["study", "run", &file, "--json", "--threads", &threads, "--out", &out];
    serde_json::from_str(&finish(blendlab(&args, true), limit)).expect("study run --json")
}

/// A router on a free port of 127.0.0.1 and its endpoint.
pub fn router() -> (zenoh::Session, String) {
    for _ in 0..5 {
        let endpoint = net::tcp_endpoint(net::free_local_port().expect("port"));
        let config = net::router_config(std::slice::from_ref(&endpoint)).expect("config");
        if let Ok(session) = zenoh::open(config).wait() {
            return (session, endpoint);
        }
    }
    panic!("no router could bind 127.0.0.1");
}

pub fn client(endpoint: &str) -> zenoh::Session {
    zenoh::open(net::client_config(&[endpoint.to_string()], Duration::from_secs(5)).expect("config"))
        .wait()
        .expect("client")
}

/// A learner for `study` on its own client session, until the study is done.
pub fn learner_thread(endpoint: &str, study: &Study) -> std::thread::JoinHandle<LearnerReport> {
    let session = client(endpoint);
    let study = study.clone();
    std::thread::spawn(move || {
        let options = LearnerOptions { checkpoint_dir: None, until_done: true, metrics: None };
        let report = run_learner(&session, &study, &options, Arc::new(AtomicBool::new(false))).expect("learner");
        let _ = session.close().wait();
        report
    })
}
