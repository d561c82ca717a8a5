//! `blendlab demo --viz`: the whole demo, its JSON contract and the learner's headline bars on
//! the demo's own figures, its report, and its recording read back by the Rerun CLI of the same
//! version (`scripts/setup.sh` installs it), listing every entity.

use std::process::Command;

use blendlab_orchestrator::defaults::RERUN_CLI;

fn rerun(args: &[&str]) -> String {
    assert!(std::path::Path::new(RERUN_CLI).exists(), "{RERUN_CLI} is missing: run scripts/setup.sh");
    let out = Command::new(RERUN_CLI).args(args).output().expect("rerun");
    assert!(out.status.success(), "rerun {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A figure that must be a number.
fn number(v: &serde_json::Value, what: &str) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("{what} is missing or null: {v}"))
}

/// The demo's learner bars (issues 29 and 39), each asserted at the level its spread supports:
/// the demo flies ten sessions of each subject (`training_sessions = "per_learner_seed"`, one per
/// learner seed) with ten evaluation trials, and a point estimate within that spread of its bar
/// is not a verdict (on one shared session the median stage rise was -0.08 on the portable path,
/// +5.0 on one CPU's and -0.02 on another's). So each bar is on an interval: the platform's learner above the better fixed
/// policy on the separable set beyond the bootstrap interval of its median, the face ceiling's
/// 0.75 within that interval, most separable subjects above zero beyond their own intervals,
/// no face harmed beyond its interval, no stage rise below zero beyond its interval. The
/// figures themselves are compared exactly (`check_demo_figures`): the portable numeric path
/// makes them the same on every x86-64 CPU with AVX2.
fn check_learner_bars(results: &serde_json::Value) {
    let subjects = results["subjects"].as_array().expect("subjects");
    let by_name = |name: &str| subjects.iter().find(|s| s["name"] == name).unwrap_or_else(|| panic!("{name}"));
    let ceiling = number(&results["median_face_ceiling_score_separable"], "median_face_ceiling_score_separable");
    let parsed: blendlab_core::run::results::StudyResults =
        serde_json::from_value(results.clone()).expect("results.json reads as StudyResults");
    let median =
        blendlab_core::design::sweep::separable_median(&parsed, 2026).expect("a separable median with its interval");
    assert!(
        median.low > 0.0,
        "separable median {} [{}, {}] is not above the better floor",
        median.median,
        median.low,
        median.high
    );
    assert!(
        median.high >= 0.75 * ceiling,
        "separable median {} [{}, {}] excludes 0.75 x the face ceiling's {ceiling}",
        median.median,
        median.low,
        median.high
    );
    let separable = ["expressive", "smiler", "noisy-detections", "confused-fearful"];
    let above = separable
        .iter()
        .filter(|n| {
            let s = by_name(n);
            number(&s["normalised_score"], n) - number(&s["normalised_score_ci95"], n) > 0.0
        })
        .count();
    assert!(above >= 3, "{above} of the separable four have their interval above zero");
    // For a person who plays again: each session's separable median over the face ceiling's,
    // over ten sessions, its interval above the better fixed policy.
    let ratio = &results["per_session_ratio"];
    assert_eq!(ratio["sessions"], 10, "{ratio}");
    assert!(number(&ratio["low"], "per_session_ratio.low") > 0.0, "per-session ratio {ratio}");
    for name in ["subtle", "stoic"] {
        let s = by_name(name);
        let (score, ci) = (number(&s["normalised_score"], name), number(&s["normalised_score_ci95"], name));
        assert!(score >= -ci, "{name}: {score} ± {ci} is below the better fixed policy");
    }
    for n in separable {
        let rise = &by_name(n)["stage_rise"];
        let (mean, ci) = (number(&rise["mean"], n), number(&rise["ci95"], n));
        assert!(mean >= -ci, "{n}: stage rise {mean} ± {ci}");
    }
    assert_eq!(results["learning_signal"]["learning_signal"], "autopilot_relative");
    // The gate: a verdict for each of every subject's ten sessions, the faces that read open in
    // all of them, and a shut session flies the autopilot, so its score is the autopilot's.
    for s in subjects {
        let name = s["name"].as_str().unwrap_or("?");
        let gates = s["gates_by_seed"].as_array().unwrap_or_else(|| panic!("{name}: no gates_by_seed"));
        assert_eq!(gates.len(), 10, "{name}: {gates:?}");
        let shut = gates.iter().filter(|g| g["gated"] == true).count();
        assert_eq!(s["gated_sessions"].as_u64(), Some(shut as u64), "{name}");
        if ["expressive", "smiler"].contains(&name) {
            assert_eq!(shut, 0, "{name}: a face that reads was shut");
        }
    }
    let stoic = by_name("stoic");
    assert!(stoic["gated_sessions"].as_u64().is_some_and(|n| n >= 5), "stoic, whose face says nothing: {stoic}");
    for (learner, signal) in [("paper", "window_reward"), ("calibrated", "disturbance_label")] {
        let r = &results["learners"][learner];
        assert_eq!(r["learning_signal"]["learning_signal"], signal, "learners.{learner}");
        assert_eq!(r["subjects"].as_array().map(Vec::len), Some(subjects.len()), "learners.{learner}");
        for s in r["subjects"].as_array().into_iter().flatten() {
            number(&s["normalised_score"], &format!("learners.{learner} {}", s["name"]));
            assert_eq!(s["stage_means"].as_array().map(Vec::len), Some(3));
        }
        number(&r["median_normalised_score_separable"], learner);
    }
    for (learner, r) in [
        ("primary", results),
        ("paper", &results["learners"]["paper"]),
        ("calibrated", &results["learners"]["calibrated"]),
    ] {
        check_per_session_ratio(learner, r);
    }
}

/// Every learner's per-session ratio (issue 39): present, its interval around its mean, one
/// value per learner seed, each the seed's separable median over the face ceiling's.
fn check_per_session_ratio(learner: &str, r: &serde_json::Value) {
    let ratio = &r["per_session_ratio"];
    let what = |k: &str| format!("{learner}: per_session_ratio.{k}");
    let (mean, low, high) = (
        number(&ratio["mean"], &what("mean")),
        number(&ratio["low"], &what("low")),
        number(&ratio["high"], &what("high")),
    );
    assert!(low <= mean && mean <= high, "{learner}: {ratio}");
    let seeds = r["subjects"][0]["learner_seeds"].as_array().map(Vec::len);
    let by_session: Vec<f64> =
        ratio["by_session"].as_array().into_iter().flatten().map(|v| number(v, &what("by_session"))).collect();
    assert_eq!(Some(by_session.len()), seeds, "{learner}: {ratio}");
    let ceiling = number(&r["median_face_ceiling_score_separable"], &what("ceiling"));
    let separable: Vec<&serde_json::Value> = r["subjects"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|s| s["separable"] == true && s["normalised_score"].is_number())
        .collect();
    for (k, got) in by_session.iter().enumerate() {
        let mut scores: Vec<f64> =
            separable.iter().map(|s| number(&s["normalised_scores_by_seed"][k], &what("seed score"))).collect();
        scores.sort_by(f64::total_cmp);
        let n = scores.len();
        let median = if n % 2 == 1 { scores[n / 2] } else { (scores[n / 2 - 1] + scores[n / 2]) / 2.0 };
        assert!((got - median / ceiling).abs() < 1e-9, "{learner}: seed {k}: {got} against {median} / {ceiling}");
    }
    let mean_of = by_session.iter().sum::<f64>() / by_session.len() as f64;
    assert!((mean - mean_of).abs() < 1e-9, "{learner}: {ratio}");
}

/// The demo's figures, exactly: on the portable numeric path (the default, recorded in the
/// provenance) they are the same on every x86-64 CPU with AVX2, so any change to them is a
/// change to the study's numbers, made on purpose or not.
fn check_demo_figures(results: &serde_json::Value) {
    let numerics = &results["provenance"]["numerics"];
    assert_eq!(numerics["mode"], "portable", "{}", results["provenance"]);
    assert_eq!(numerics["mkl_branch"], "COMPATIBLE", "{}", results["provenance"]);
    let scores = |r: &serde_json::Value| -> Vec<Option<f64>> {
        r["subjects"].as_array().into_iter().flatten().map(|s| s["normalised_score"].as_f64()).collect()
    };
    assert_eq!(results["median_normalised_score_separable"].as_f64(), Some(0.6811283029342206));
    let platform = [
        1.0119917203170279,
        0.8997287439219648,
        0.46252786194647627,
        0.3849343920881757,
        0.09585584493161221,
        -0.2031082272943753,
    ];
    assert_eq!(scores(results), platform.map(Some).to_vec(), "normalised scores, in the study's subject order");
    let paper = &results["learners"]["paper"];
    assert_eq!(paper["median_normalised_score_separable"].as_f64(), Some(0.33830369534791394), "{paper}");
    assert_eq!(
        paper["median_stage_means"],
        serde_json::json!([5.706056645117442, -13.767364900093595, -9.426710155335423]),
        "learners.paper median stage means"
    );
    let before =
        [0.6171742135896323, 0.5864106980288666, 0.045258827187832404, 0.09019669266696126, 0.031342932665028675, 0.0];
    assert_eq!(
        scores(paper),
        before.map(Some).to_vec(),
        "learners.paper normalised scores, in the study's subject order"
    );
}

/// Issue 39's power question asked of the demo's own sessions (`study power --pool`): the demo
/// flies every shipped profile with the file's protocol and primary learner, so its sessions are
/// a draw of the pool `study power studies/paper.toml` would fly. The analysis must read them as
/// the demo reported them (each profile's mean advantage is its subject's
/// `advantage_over_floor`), rise with the subjects, and reach 80% within the sizes asked.
fn check_power_of_the_demo(demo_dir: &std::path::Path, results: &serde_json::Value) {
    let out = tempfile::tempdir().expect("tempdir");
    let study = concat!(env!("CARGO_MANIFEST_DIR"), "/../studies/paper.toml");
    let run = Command::new(env!("CARGO_BIN_EXE_blendlab"))
        .args(["study", "power", study, "--subjects", "4,8,12,16", "--json", "--pool"])
        .arg(demo_dir)
        .arg("--out")
        .arg(out.path())
        .output()
        .expect("blendlab study power");
    assert!(run.status.success(), "study power --pool: {}", String::from_utf8_lossy(&run.stderr));
    let report: serde_json::Value = serde_json::from_slice(&run.stdout).expect("power --json");
    assert_eq!(report["pool_from"].as_str(), demo_dir.to_str(), "{report}");
    for s in results["subjects"].as_array().expect("subjects") {
        let name = s["name"].as_str().expect("name");
        let pooled = report["pool"].as_array().into_iter().flatten().find(|p| p["profile"] == name);
        let pooled = pooled.unwrap_or_else(|| panic!("{name} not in the pool: {report}"));
        let (got, demo) = (number(&pooled["mean_advantage"], name), number(&s["advantage_over_floor"]["mean"], name));
        assert!((got - demo).abs() < 1e-9, "{name}: the pool's {got} against the demo's {demo}");
    }
    let powers: Vec<f64> =
        report["curve"].as_array().into_iter().flatten().map(|p| number(&p["power"], "curve power")).collect();
    assert_eq!(powers.len(), 4, "{report}");
    assert!(powers.windows(2).all(|w| w[1] >= w[0]), "{powers:?}");
    let smallest = report["smallest_subjects_for_80_percent"].as_u64();
    assert!(smallest.is_some_and(|n| n <= 16), "80% power within 16 subjects: {report}");
}

/// Where the demo's CPU time went (issue 40): every part of both views present as a number,
/// each view covering the process (its `other` the rest), and the parts that must have run
/// charged: the learner's threads and their gradient steps, the stations, the baselines, the
/// autopilot, the game and the synthetic subject.
fn check_cpu_split(results: &serde_json::Value) {
    let split = &results["cpu_split"];
    let process_cpu_s = number(&split["process_cpu_s"], "cpu_split.process_cpu_s");
    assert!(process_cpu_s > 0.0, "{split}");
    let views = [
        ("threads", &["learner_threads", "stations", "baselines", "other"][..]),
        ("work", &["gradient_steps", "autopilot", "game", "synthetic_pilot", "synthetic_face", "other"][..]),
    ];
    for (view, parts) in views {
        let mut shares = 0.0;
        for part in parts {
            let cpu_s = number(&split[view][part]["cpu_s"], &format!("cpu_split.{view}.{part}.cpu_s"));
            let share = number(&split[view][part]["share"], &format!("cpu_split.{view}.{part}.share"));
            assert!((0.0..=1.01).contains(&share) && cpu_s >= 0.0, "{view}.{part}: {split}");
            assert!(*part == "other" || cpu_s > 0.0, "nothing charged to {view}.{part}: {split}");
            shares += share;
        }
        assert!((0.999..1.05).contains(&shares), "{view}'s shares add up to {shares}: {split}");
    }
    // The study is the learner's: its gradient steps are most of the demo, wherever it runs.
    assert!(number(&split["work"]["gradient_steps"]["share"], "gradient_steps") > 0.3, "{split}");
}

/// The demo as the README runs it, once: its JSON contract, every headline bar, its report, and
/// its recording read back by the Rerun CLI.
#[test]
fn the_demo_meets_its_bars_and_records_every_signal() {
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
        assert!(s["normalised_score"].is_number() && s["normalised_score_ci95"].is_number(), "{s}");
        assert!(s["learner_seeds"].as_array().is_some_and(|seeds| seeds.len() >= 5), "{s}");
        assert_eq!(s["normalised_score_interval"]["over"]["learner_seeds"], 10, "{s}");
        assert_eq!(s["normalised_score_interval"]["over"]["evaluation_trials"], 10, "{s}");
    }
    assert!(results["median_normalised_score"].is_number(), "{results}");
    let study = std::fs::read_to_string(dir.path().join("study.toml")).expect("the demo writes study.toml");
    assert!(study.contains("training_sessions = \"per_learner_seed\""), "a session per learner seed:\n{study}");
    check_learner_bars(&results);
    check_demo_figures(&results);
    check_cpu_split(&results);
    check_power_of_the_demo(dir.path(), &results);
    let median_of = |key: &str| {
        let mut v: Vec<f64> = subjects.iter().map(|s| s[key]["mean"].as_f64().expect("mean")).collect();
        v.sort_by(f64::total_cmp);
        (v[v.len() / 2 - 1] + v[v.len() / 2]) / 2.0
    };
    assert!(median_of("oracle") >= 150.0, "median oracle {}", median_of("oracle"));
    assert!((-300.0..=300.0).contains(&median_of("random")), "median random {}", median_of("random"));
    let report = std::fs::read_to_string(dir.path().join("report.md")).expect("the demo writes report.md");
    for needed in ["The learners side by side", "Table 1: paper", "Table 1: calibrated", "plots/learning_curves.svg"] {
        assert!(report.contains(needed), "report.md lacks {needed}");
    }
    for plot in ["learning_curves", "score_vs_auc"] {
        for ext in ["svg", "png"] {
            assert!(dir.path().join("plots").join(format!("{plot}.{ext}")).exists(), "{plot}.{ext}");
        }
    }
    assert!(dir.path().join("report.html").exists());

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
