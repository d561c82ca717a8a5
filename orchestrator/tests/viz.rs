//! `blendlab demo --viz`: the whole demo, its JSON contract, and its recording read back by the
//! Rerun CLI of the same version (`scripts/setup.sh` installs it), listing every entity.

use std::process::Command;

use blendlab_orchestrator::defaults::RERUN_CLI;

fn rerun(args: &[&str]) -> String {
    assert!(std::path::Path::new(RERUN_CLI).exists(), "{RERUN_CLI} is missing: run scripts/setup.sh");
    let out = Command::new(RERUN_CLI).args(args).output().expect("rerun");
    assert!(out.status.success(), "rerun {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn the_demo_records_every_signal_and_rerun_reads_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = Command::new(env!("CARGO_BIN_EXE_blendlab"))
        .args(["demo", "--viz", "--json", "--out"])
        .arg(dir.path())
        .output()
        .expect("blendlab demo");
    assert!(out.status.success(), "demo: {}", String::from_utf8_lossy(&out.stderr));
    let results: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    let subjects = results["subjects"].as_array().expect("subjects");
    assert_eq!(subjects.len(), 6);
    for s in subjects {
        for key in ["name", "separability_auc", "stage_means", "oracle", "always_human", "always_autopilot"] {
            assert!(s.get(key).is_some(), "{key} missing in {s}");
        }
        assert_eq!(s["stage_means"].as_array().map(Vec::len), Some(3));
        for reference in ["oracle", "always_human", "always_autopilot", "random", "hindsight", "face_ceiling"] {
            assert!(s[reference]["mean"].is_number() && s[reference]["ci95"].is_number(), "{reference} in {s}");
        }
        assert!(s["hindsight"]["mean"].as_f64() >= s["oracle"]["mean"].as_f64(), "hindsight below the oracle: {s}");
        assert!(s.get("normalised_score").is_some());
    }
    // The demo's own figures (studies/paper.toml): every subject has headroom, so a score with
    // an interval over its learner seeds; the references sit where the calibration put them.
    assert!(results["median_normalised_score"].is_number(), "{results}");
    assert!(results["median_normalised_score_separable"].is_number(), "{results}");
    for s in subjects {
        assert!(s["normalised_score"].is_number() && s["normalised_score_ci95"].is_number(), "{s}");
        assert!(s["learner_seeds"].as_array().is_some_and(|seeds| seeds.len() >= 5), "{s}");
    }
    let median_of = |key: &str| {
        let mut v: Vec<f64> = subjects.iter().map(|s| s[key]["mean"].as_f64().expect("mean")).collect();
        v.sort_by(f64::total_cmp);
        (v[v.len() / 2 - 1] + v[v.len() / 2]) / 2.0
    };
    assert!(median_of("oracle") >= 150.0, "median oracle {}", median_of("oracle"));
    assert!((-300.0..=300.0).contains(&median_of("random")), "median random {}", median_of("random"));

    let rrd = dir.path().join("paper-fog.rrd");
    let rrd = rrd.to_str().expect("utf8");
    rerun(&["rrd", "verify", rrd]);
    let stats = rerun(&["rrd", "stats", rrd]);
    let has = |entity: &str| stats.lines().any(|l| l.trim_start().starts_with(&format!("{entity}:")));
    for s in subjects {
        let root =
            format!("/paper-fog/{}/st-{}", s["subject"].as_str().expect("id"), s["subject"].as_str().expect("id"));
        for leaf in [
            "emotion",
            "emotion/bars",
            "action",
            "human_in_control",
            "disturbed",
            "lander",
            "lander/trajectory",
            "lander/terrain",
            "lander/pad",
            "lander/flags",
            "lander/body",
            "lander/flames",
            "lander/fog",
            "window_reward",
            "trial_reward",
            "events",
        ] {
            assert!(has(&format!("{root}/{leaf}")), "{root}/{leaf} not in the recording");
        }
        let learner = format!("/paper-fog/learner/{}", s["agent"].as_str().expect("agent"));
        for leaf in ["critic_loss", "actor_loss", "alpha", "replay_size", "policy_version", "updates_per_s"] {
            assert!(has(&format!("{learner}/{leaf}")), "{learner}/{leaf}");
        }
    }
    assert!(has("/paper-fog/progress"));
    assert!(stats.lines().any(|l| l.trim_start().starts_with("/view/")), "the blueprint is in the recording");
}
