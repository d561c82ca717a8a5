//! Designing a study before recruiting anyone. `blendlab study sweep`: a variant's numbers are
//! `study run`'s on the same file, bit for bit; the report opens in a real browser with its table
//! and plot; a bad key names itself and its variant before anything runs. `blendlab study
//! power`: the recommended learner's power rises with the subjects, and a learner forced to
//! always fly the autopilot (the negative control) is found above the better fixed policy no
//! more often than alpha.

use std::path::Path;
use std::time::Duration;

mod common;
use common::{blendlab, finish};

const STUDY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/studies/two-subjects.toml");

fn json_file(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).expect("json")
}

#[test]
fn a_sweep_variant_equals_study_run_on_the_same_file_and_its_report_opens_in_a_browser() {
    let dir = tempfile::tempdir().expect("dir");
    let (sweep_dir, run_dir) = (dir.path().join("sweep"), dir.path().join("run"));
    let sweep_out = sweep_dir.to_str().expect("path");
    // The file's gamma is the default, 0.5: the first variant is the file itself.
    let args = ["study", "sweep", STUDY, "--set", "learner.gamma=0.5,0.9", "--json", "--out", sweep_out];
    let sweep: serde_json::Value =
        serde_json::from_str(&finish(blendlab(&args, true), Duration::from_secs(600))).expect("json");
    assert_eq!(sweep, json_file(&sweep_dir.join("sweep.json")), "stdout is sweep.json");
    let variants = sweep["variants"].as_array().expect("variants");
    assert_eq!(variants.len(), 2);
    assert_eq!(variants[1]["overrides"], serde_json::json!([["learner.gamma", "0.9"]]));
    let run = ["study", "run", STUDY, "--json", "--out", run_dir.to_str().expect("path")];
    let run: serde_json::Value =
        serde_json::from_str(&finish(blendlab(&run, true), Duration::from_secs(300))).expect("json");
    let first = json_file(&sweep_dir.join("variant-01/results.json"));
    for (swept, alone) in
        first["subjects"].as_array().expect("subjects").iter().zip(run["subjects"].as_array().expect("subjects"))
    {
        for key in ["stage_means", "evaluation_rewards_by_seed", "normalised_score", "normalised_score_interval"] {
            assert_eq!(swept[key], alone[key], "{key} of {}", alone["subject"]);
            assert!(!alone[key].is_null(), "{key} of {} is measured", alone["subject"]);
        }
    }
    for (v, s) in variants[0]["subjects"].as_array().expect("scores").iter().zip(run["subjects"].as_array().expect("s"))
    {
        assert_eq!(v["normalised_score"], s["normalised_score"], "the sweep's table is the run's");
    }
    let resolved =
        std::fs::read_to_string(sweep_dir.join("variant-02/study.toml")).expect("each variant resolved and saved");
    assert!(resolved.contains("gamma = 0.9"), "{resolved}");
    let second = json_file(&sweep_dir.join("variant-02/results.json"));
    assert_ne!(second["subjects"][0]["stage_means"], first["subjects"][0]["stage_means"], "gamma changed the run");
    for v in variants {
        let median = &v["separable_median"];
        let (m, lo, hi) = (median["median"].as_f64(), median["low"].as_f64(), median["high"].as_f64());
        assert!(
            matches!((m, lo, hi), (Some(m), Some(lo), Some(hi)) if lo <= m && m <= hi && lo < hi),
            "every variant's separable median has its interval: {median}"
        );
        assert_eq!(median["over"], serde_json::json!({"learner_seeds": 3, "evaluation_trials": 10}));
    }
    let dom = common::browser_dom(&sweep_dir.join("sweep.html"));
    assert!(dom.contains("<figure class=\"plot\" id=\"sweep\"><svg"), "the plot is drawn inline");
    assert_eq!(dom.matches("<table>").count(), 1, "the variants' table is a table in the page");
    assert!(dom.contains("learner.gamma=0.9"), "the table names each variant's overrides");
    let png = std::fs::read(sweep_dir.join("plots/sweep.png")).expect("a PNG beside the SVG");
    assert!(png.starts_with(b"\x89PNG"));
}

#[test]
fn a_bad_key_or_value_names_itself_and_its_variant_before_anything_runs() {
    let dir = tempfile::tempdir().expect("dir");
    let out = dir.path().join("sweep");
    for (set, says) in [
        ("learner.gama=0.5", "gama"),
        ("learner.gamma=fast", "learner.gamma=fast"),
        ("subjects.5.profile=stoic", "index 5 of 2"),
        ("learner", "not KEY=V1,V2"),
    ] {
        let output = std::process::Command::new(env!("CARGO_BIN_EXE_blendlab"))
            .args(["study", "sweep", STUDY, "--set", "learner.gamma=0.5", "--set", set, "--out"])
            .arg(&out)
            .output()
            .expect("blendlab runs");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{set}: refused");
        assert!(stderr.contains(says), "{set}: the error says {says}: {stderr}");
        if set.contains('=') {
            assert!(stderr.contains("variant 1 ("), "{set}: the error names its variant: {stderr}");
        }
        assert!(!out.exists(), "{set}: nothing ran");
    }
}

fn power(file: &Path, out: &Path, sizes: &str) -> serde_json::Value {
    let (file, out) = (file.to_str().expect("path"), out.to_str().expect("path"));
    let args = ["study", "power", file, "--subjects", sizes, "--alpha", "0.05", "--json", "--out", out];
    serde_json::from_str(&finish(blendlab(&args, true), Duration::from_secs(600))).expect("power --json")
}

fn curve(report: &serde_json::Value) -> Vec<(u64, f64, f64, f64)> {
    report["curve"]
        .as_array()
        .expect("curve")
        .iter()
        .map(|p| {
            let f = |k: &str| p[k].as_f64().unwrap_or_else(|| panic!("{k} of {p}"));
            (p["subjects"].as_u64().expect("subjects"), f("power"), f("low"), f("high"))
        })
        .collect()
}

#[test]
fn the_recommended_learners_power_rises_with_the_subjects_and_a_forced_autopilot_stays_under_alpha() {
    let dir = tempfile::tempdir().expect("dir");
    let report = power(Path::new(STUDY), &dir.path().join("power"), "2,4,8,16");
    assert_eq!(report, json_file(&dir.path().join("power/power.json")), "stdout is power.json");
    let points = curve(&report);
    assert_eq!(points.iter().map(|p| p.0).collect::<Vec<_>>(), [2, 4, 8, 16]);
    for &(n, power, low, high) in &points {
        assert!(low <= power && power <= high && low < high, "N = {n}: {power} in [{low}, {high}]");
    }
    assert!(points.windows(2).all(|w| w[1].1 >= w[0].1), "monotone: {points:?}");
    let (first, last) = (points[0], points[3]);
    assert!(last.2 > first.3, "the power at 16 subjects is above the power at 2, intervals apart: {points:?}");
    let smallest = report["smallest_subjects_for_80_percent"].as_u64();
    assert_eq!(smallest, points.iter().find(|p| p.1 >= 0.8).map(|p| p.0), "{report}");
    // Over the pool drawn again: an interval of its own at every size, and the size a lab can
    // plan on is the first whose lower end reaches 0.8.
    let pool_bounds: Vec<(f64, f64)> = report["curve"]
        .as_array()
        .expect("curve")
        .iter()
        .map(|p| (p["pool_low"].as_f64().expect("pool_low"), p["pool_high"].as_f64().expect("pool_high")))
        .collect();
    assert!(pool_bounds.iter().all(|&(low, high)| (0.0..=1.0).contains(&low) && low <= high), "{pool_bounds:?}");
    assert!(pool_bounds.iter().any(|&(low, high)| low < high), "the pool's sessions differ: {pool_bounds:?}");
    let planned = points.iter().zip(&pool_bounds).find(|(_, b)| b.0 >= 0.8).map(|(p, _)| p.0);
    assert_eq!(report["smallest_subjects_for_80_percent_pool_low"].as_u64(), planned, "{report}");
    assert_eq!(report["pool"].as_array().map(Vec::len), Some(6), "every shipped profile in the pool");
    let dom = common::browser_dom(&dir.path().join("power/power.html"));
    assert!(dom.contains("<figure class=\"plot\" id=\"power\"><svg"), "the curve is drawn inline");
    assert_eq!(dom.matches("<table>").count(), 2, "the curve's and the pool's tables");

    // The negative control: a deviation pessimism no advantage can pass leaves the autopilot
    // flying every window, so the learner is always-autopilot on every evaluation trial.
    let forced = dir.path().join("forced.toml");
    std::fs::write(
        &forced,
        "[study]\nid = \"forced\"\nseed = 99\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = 40\n\
         offline_gradient_steps = 100\nevaluation_trials = 6\nevaluation_trial_steps = 500\nsteps_per_s = 10.0\n\
         [learner]\nseeds = [1, 2, 3]\ndeviation_pessimism = 1e9\n[[subjects]]\nid = \"p1\"\nprofile = \"stoic\"\n",
    )
    .expect("study file");
    let report = power(&forced, &dir.path().join("forced"), "2,4,8,16");
    let pool = json_file(&dir.path().join("forced/pool/results.json"));
    for s in pool["subjects"].as_array().expect("subjects") {
        let autopilot = s["always_autopilot"]["mean"].as_f64().expect("autopilot");
        assert_eq!(s["stage_means"][0].as_f64(), Some(autopilot), "{} flew the autopilot throughout", s["name"]);
    }
    for (n, power, _, _) in curve(&report) {
        assert!(power <= 0.05, "N = {n}: a learner that is a fixed policy is found better {power} of the time");
    }
}

/// The variants' results a sweep wrote, by variant directory: every key a result is made of.
fn variant_numbers(dir: &Path) -> Vec<serde_json::Value> {
    ["variant-01", "variant-02"]
        .iter()
        .map(|v| {
            let results = json_file(&dir.join(v).join("results.json"));
            let keys = ["stage_means", "evaluation_rewards_by_seed", "normalised_score", "normalised_score_interval"];
            results["subjects"]
                .as_array()
                .expect("subjects")
                .iter()
                .map(|s| keys.iter().map(|k| s[*k].clone()).collect::<Vec<_>>())
                .collect()
        })
        .collect()
}

#[test]
fn a_sweep_on_the_workers_equals_the_sweep_in_one_process_even_with_a_worker_killed() {
    let dir = tempfile::tempdir().expect("dir");
    let sweep = |out: &Path, connect: Option<&str>| {
        let out = out.to_str().expect("path");
        let mut args = vec!["study", "sweep", STUDY, "--set", "learner.gamma=0.5,0.9", "--json", "--out", out];
        if let Some(endpoint) = connect {
            args.extend(["--connect", endpoint]);
        }
        blendlab(&args, true)
    };
    let alone = dir.path().join("alone");
    finish(sweep(&alone, None), Duration::from_secs(600));
    let endpoint =
        blendlab_orchestrator::net::tcp_endpoint(blendlab_orchestrator::net::free_local_port().expect("port"));
    let _router = blendlab(&["router", "--listen", &endpoint], false);
    std::thread::sleep(Duration::from_millis(500));
    let outbox = dir.path().join("outbox");
    let worker = |id: &str| {
        let args = ["station", "--worker", id, "--study", STUDY, "--connect", &endpoint, "--outbox-dir"];
        blendlab(&[&args[..], &[outbox.to_str().expect("path")]].concat(), false)
    };
    let (w1, _w2) = (worker("w1"), worker("w2"));
    std::thread::sleep(Duration::from_secs(2));
    let two = dir.path().join("two");
    let out: serde_json::Value =
        serde_json::from_str(&finish(sweep(&two, Some(&endpoint)), Duration::from_secs(600))).expect("json");
    assert_eq!(
        variant_numbers(&two),
        variant_numbers(&alone),
        "two workers give the numbers of one process, bit for bit"
    );
    let jobs = out["jobs"].as_array().expect("jobs");
    assert_eq!(jobs.len(), 6, "2 variants x 3 learner seeds");
    let by: std::collections::BTreeSet<&str> = jobs.iter().filter_map(|j| j["completed_by"].as_str()).collect();
    assert_eq!(by.len(), 2, "both workers ran jobs: {jobs:?}");

    // Again, and w1 SIGKILLed in the middle of a job: the job runs again on w2, counted once.
    let killed = dir.path().join("killed");
    let running = sweep(&killed, Some(&endpoint));
    wait_for_a_job_on(&endpoint, "w1");
    drop(w1);
    let out: serde_json::Value = serde_json::from_str(&finish(running, Duration::from_secs(600))).expect("json");
    assert_eq!(variant_numbers(&killed), variant_numbers(&alone), "a worker lost changes nothing");
    let jobs = out["jobs"].as_array().expect("jobs");
    assert_eq!(jobs.len(), 6);
    assert!(jobs.iter().all(|j| j["completed_by"].is_string()), "every job completed once: {jobs:?}");
    let rerun: Vec<&serde_json::Value> =
        jobs.iter().filter(|j| j["attempts"].as_array().is_some_and(|a| a.len() > 1)).collect();
    assert!(!rerun.is_empty(), "w1's job was given to another worker: {jobs:?}");
    for j in rerun {
        assert_eq!(j["attempts"][0], "w1", "{j}");
        assert_eq!(j["completed_by"], "w2", "{j}");
    }
}

/// Waits (at most two minutes) until `worker` says it is running one of a sweep's jobs.
fn wait_for_a_job_on(endpoint: &str, worker: &str) {
    use zenoh::Wait as _;
    let client = common::client(endpoint);
    let keys = blendlab_core::wire::protocol::StudyKeys::new("two-subjects").expect("keys");
    let key = keys.worker_command(worker).expect("key");
    let ask = serde_json::to_vec(&blendlab_core::wire::protocol::WorkerCommand::State).expect("json");
    let started = std::time::Instant::now();
    loop {
        let replies = client.get(&key).payload(ask.clone()).timeout(Duration::from_secs(2)).wait().expect("get");
        let state = replies.recv().ok().and_then(|r| r.result().ok().map(|s| s.payload().to_bytes().into_owned()));
        let state: Option<blendlab_core::wire::protocol::WorkerState> =
            state.and_then(|b| serde_json::from_slice(&b).ok());
        if state.is_some_and(|s| s.state == "running" && s.session.is_some_and(|j| j.starts_with('v'))) {
            break;
        }
        assert!(started.elapsed() < Duration::from_secs(120), "{worker} never ran a job");
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = client.close().wait();
}
