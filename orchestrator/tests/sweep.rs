//! `blendlab study sweep`: a variant's numbers are `study run`'s on the same file, bit for bit;
//! the report opens in a real browser with its table and plot; a bad key names itself and its
//! variant before anything runs.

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
