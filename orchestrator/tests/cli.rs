//! The `blendlab` binary as a researcher runs it.

use std::process::{Command, Output};

use blendlab_orchestrator::net;

fn blendlab(args: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_blendlab"));
    cmd.args(args);
    cmd
}

fn run(cmd: &mut Command) -> (Output, String) {
    let out = cmd.output().expect("blendlab runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out, text)
}

fn doctor_json(extra: &[&str]) -> (i32, serde_json::Value) {
    let mut args = vec!["doctor", "--json"];
    args.extend_from_slice(extra);
    let (out, text) = run(&mut blendlab(&args));
    let report = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("doctor --json is JSON ({e}): {text}"));
    (out.status.code().unwrap_or(-1), report)
}

fn finding<'a>(report: &'a serde_json::Value, part: &str) -> &'a serde_json::Value {
    report["findings"]
        .as_array()
        .and_then(|f| f.iter().find(|x| x["part"] == part))
        .unwrap_or_else(|| panic!("no {part} in {report}"))
}

#[test]
fn help_lists_the_commands() {
    let (out, text) = run(&mut blendlab(&["--help"]));
    assert!(out.status.success(), "{text}");
    for command in ["doctor", "smoke"] {
        assert!(text.contains(command), "{command} missing from:\n{text}");
    }
}

/// Free disk is the one finding that belongs to the moment, not the machine: CI's shared disk
/// once had 1.8 GiB free, below the 2 GiB bar, and failed two tests about other parts. Those
/// tests lower the bar to zero, which still reads the free space and reports it;
/// `doctor_requires_the_disk_a_study_needs` checks the bar itself.
const ANY_FREE_DISK: [&str; 2] = ["--min-free-disk-gib", "0"];

#[test]
fn doctor_passes_on_this_machine_and_reports_the_optional_parts() {
    let (code, report) = doctor_json(&ANY_FREE_DISK);
    assert_eq!(code, 0, "{report:#}");
    assert_eq!(report["passed"], true);
    for part in ["libtorch", "opencv", "haar cascade", "disk"] {
        let f = finding(&report, part);
        assert_eq!((f["ok"].as_bool(), f["required"].as_bool()), (Some(true), Some(true)), "{f}");
    }
    let disk = finding(&report, "disk")["summary"].as_str().unwrap_or_default().to_string();
    assert!(disk.contains("GiB free at"), "the free space is measured and named: {disk}");
    let libtorch = finding(&report, "libtorch")["summary"].as_str().unwrap_or_default().to_string();
    assert!(libtorch.starts_with("2.13.0"), "{libtorch}");
    for part in ["cuda", "camera", "zenoh router", "rerun viewer"] {
        assert_eq!(finding(&report, part)["required"], false, "{part} is optional without a flag");
    }
}

#[test]
fn doctor_fails_with_one_clear_line_when_libtorch_is_elsewhere() {
    let (out, text) = run(blendlab(&["doctor"]).env("LIBTORCH", "/nonexistent/libtorch"));
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(
        text.lines().any(|l| l.contains("libtorch: LIBTORCH=/nonexistent/libtorch has no lib/libtorch_cpu.so")),
        "no reason line in:\n{text}"
    );
}

#[test]
fn doctor_station_requires_a_camera() {
    let cameras = blendlab_perception::camera::video_devices();
    let (out, text) = run(&mut blendlab(&["doctor", "--station"]));
    if cameras.is_empty() {
        assert_eq!(out.status.code(), Some(1), "{text}");
        assert!(text.lines().any(|l| l.contains("- camera: no camera: no /dev/video* device")), "{text}");
    } else {
        // A machine with a camera: the finding names the device either way.
        assert!(text.contains(&cameras[0].display().to_string()), "{text}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn doctor_router_is_required_when_named() {
    let endpoint = net::tcp_endpoint(net::free_local_port().expect("port"));
    let args = [&ANY_FREE_DISK[..], &["--router", &endpoint]].concat();
    let (code, report) = doctor_json(&args);
    assert_eq!(code, 1, "nobody listens at {endpoint}: {report:#}");
    let f = finding(&report, "zenoh router");
    assert_eq!((f["ok"].as_bool(), f["required"].as_bool()), (Some(false), Some(true)));
    assert!(f["summary"].as_str().unwrap_or_default().contains(&endpoint), "{f}");

    let router =
        zenoh::open(net::router_config(std::slice::from_ref(&endpoint)).expect("config")).await.expect("router");
    let (code, report) = doctor_json(&args);
    assert_eq!(code, 0, "{report:#}");
    assert!(
        finding(&report, "zenoh router")["summary"].as_str().unwrap_or_default().contains(&router.zid().to_string())
    );
    router.close().await.expect("close");
}

#[test]
fn doctor_requires_the_disk_a_study_needs() {
    let (code, report) = doctor_json(&["--min-free-disk-gib", "1000000000"]);
    assert_eq!(code, 1);
    assert!(finding(&report, "disk")["summary"].as_str().unwrap_or_default().contains("below"), "{report:#}");
}

#[test]
fn smoke_runs_every_dependency_for_real() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out_dir = dir.path().to_string_lossy().to_string();
    let (out, text) = run(&mut blendlab(&["smoke", "--json", "--out", &out_dir]));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {text}"));
    assert!(out.status.success(), "{report:#}");
    let checks: Vec<&str> =
        report["checks"].as_array().expect("checks").iter().filter_map(|c| c["check"].as_str()).collect();
    assert_eq!(checks, ["physics", "libtorch", "opencv", "zenoh", "rerun", "prometheus"]);
    assert!(dir.path().join("smoke.rrd").is_file());
    assert!(dir.path().join("selfcheck.safetensors").is_file());
}

#[test]
fn smoke_fails_naming_a_missing_face_image() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out_dir = dir.path().to_string_lossy().to_string();
    let (out, text) = run(&mut blendlab(&["smoke", "--out", &out_dir, "--face-image", "/nonexistent/face.jpg"]));
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(text.lines().any(|l| l.contains("FAIL") && l.contains("/nonexistent/face.jpg")), "{text}");
}

#[test]
fn lander_eval_json_has_the_reference_columns() {
    let (out, text) =
        run(&mut blendlab(&["lander", "eval", "--policy", "noop", "--episodes", "20", "--seed", "0", "--json"]));
    assert!(out.status.success(), "{text}");
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {text}"));
    for key in
        ["return_mean", "return_std", "return_median", "return_min", "return_max", "frac_return_gt_200", "length_mean"]
    {
        assert!(s[key].is_number(), "{key} missing: {s}");
    }
    let outcomes = &s["outcomes"];
    let total: f64 = ["landed", "crash", "out_of_bounds", "time_limit"]
        .iter()
        .map(|k| outcomes[k].as_f64().unwrap_or_else(|| panic!("outcomes.{k} missing: {s}")))
        .sum();
    assert!((total - 1.0).abs() < 1e-9, "outcome fractions sum to {total}");
    assert!(outcomes["crash"].as_f64().unwrap_or(0.0) >= 0.95, "no-op landers crash: {s}");
}

#[test]
fn lander_eval_rejects_an_unknown_policy_by_name() {
    let (out, text) = run(&mut blendlab(&["lander", "eval", "--policy", "pilot", "--episodes", "1"]));
    assert_eq!(out.status.code(), Some(2), "{text}");
    assert!(text.contains("unknown policy `pilot`"), "{text}");
}

#[test]
fn lander_bench_reports_steps_and_rendering() {
    let (out, text) = run(&mut blendlab(&["lander", "bench", "--duration-s", "0.3", "--render-frames", "3", "--json"]));
    assert!(out.status.success(), "{text}");
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {text}"));
    assert!(r["blendlab"]["steps_per_s"].as_f64().unwrap_or(0.0) > 0.0, "{r}");
    assert!(r["render"]["clear_ms_per_frame"].as_f64().unwrap_or(0.0) > 0.0, "{r}");
    assert!(r["gymnasium_steps_per_s"].is_null(), "no Gymnasium unless asked: {r}");
}

#[test]
fn lander_render_writes_a_png_and_names_a_bad_disturbance() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("frame.png");
    let out_path = path.to_string_lossy().to_string();
    let (out, text) = run(&mut blendlab(&["lander", "render", "--seed", "1", "--steps", "30", "--out", &out_path]));
    assert!(out.status.success(), "{text}");
    let bytes = std::fs::read(&path).expect("png written");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "a PNG file");
    assert!(bytes.len() > 1000, "a 600x400 frame, {} bytes", bytes.len());
    let (out, text) = run(&mut blendlab(&["lander", "render", "--disturbance", "smoke", "--out", &out_path]));
    assert_eq!(out.status.code(), Some(2), "{text}");
    assert!(text.contains("unknown disturbance `smoke`"), "{text}");
}

fn json_of(args: &[&str]) -> serde_json::Value {
    let (out, text) = run(&mut blendlab(args));
    assert!(out.status.success(), "{args:?}: {text}");
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{args:?} --json is JSON ({e}): {text}"))
}

#[test]
fn autopilot_eval_json_has_the_contract_keys_and_the_committed_policy_hovers() {
    let report = json_of(&["autopilot", "eval", "--episodes", "6", "--steps-per-run", "800", "--seed", "3", "--json"]);
    for scope in [&report, &report["from_reset"], &report["from_handover"]] {
        for key in ["airborne_fraction", "landed_fraction", "reward_per_1000_steps"] {
            assert!(scope[key].is_number(), "{key} missing in {scope}");
        }
    }
    assert_eq!(report["from_reset"]["runs"], 6);
    assert_eq!(report["from_handover"]["runs"], 6);
    assert_eq!(report["from_reset"]["airborne_fraction"], 1.0, "{report}");
    assert_eq!(report["landed_fraction"], 0.0, "{report}");
    // Hovering costs fuel; a committed policy that crashes would lose far more.
    let per_1000 = report["from_reset"]["reward_per_1000_steps"].as_f64().unwrap_or(f64::NAN);
    assert!(per_1000 > -250.0, "{per_1000}");
}

#[test]
fn autopilot_baselines_show_what_the_evaluation_tells_apart() {
    let noop =
        json_of(&["autopilot", "eval", "--baseline", "noop", "--episodes", "4", "--steps-per-run", "400", "--json"]);
    assert_eq!(noop["from_reset"]["crash_fraction"], 1.0, "{noop}");
    let landing = json_of(&[
        "autopilot",
        "eval",
        "--baseline",
        "heuristic",
        "--episodes",
        "6",
        "--steps-per-run",
        "1000",
        "--json",
    ]);
    assert!(landing["from_reset"]["landed_fraction"].as_f64().unwrap_or(0.0) >= 0.5, "{landing}");
    let (out, text) = run(&mut blendlab(&["autopilot", "eval", "--policy", "/nonexistent/hover.blps"]));
    assert!(!out.status.success() && text.contains("/nonexistent/hover.blps"), "{text}");
}

#[test]
fn autopilot_train_writes_a_policy_that_eval_reads() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().to_string_lossy().to_string();
    let trained = json_of(&[
        "autopilot",
        "train",
        "--steps",
        "4000",
        "--envs",
        "4",
        "--eval-episodes",
        "2",
        "--out",
        &out,
        "--json",
    ]);
    assert_eq!(trained["env_steps"], 4000, "{trained}");
    assert!(trained["command"].as_str().is_some_and(|c| c.contains("autopilot train")), "{trained}");
    assert_eq!(trained["evaluation"]["from_reset"]["runs"], 2, "{trained}");
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("hover-a2c.json")).expect("sidecar"))
            .expect("json");
    assert_eq!(sidecar["config"]["total_env_steps"], 4000);
    let policy = dir.path().join("hover-a2c.blps").to_string_lossy().to_string();
    let report =
        json_of(&["autopilot", "eval", "--policy", &policy, "--episodes", "2", "--steps-per-run", "50", "--json"]);
    assert_eq!(report["runs"], 4, "{report}");
}

fn fixture(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../.fixtures").join(name)
}

#[test]
fn perceive_prints_one_json_line_per_image_with_path_face_and_probs() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::copy(fixture("faces/astronaut.png"), dir.path().join("1-astronaut.png")).expect("copy");
    std::fs::copy(fixture("faces/grace_hopper_512x512.jpg"), dir.path().join("2-grace.jpg")).expect("copy");
    let source = format!("images:{}", dir.path().display());
    let (out, text) = run(&mut blendlab(&["perceive", "--source", &source, "--json"]));
    assert!(out.status.success(), "{text}");
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    assert_eq!(lines.len(), 2, "{text}");
    assert!(lines[0]["path"].as_str().is_some_and(|p| p.ends_with("1-astronaut.png")));
    assert!(lines[0]["face"]["width"].as_i64().unwrap_or(0) > 50, "{}", lines[0]);
    assert!(lines[0]["probs"]["happy"].as_f64().unwrap_or(0.0) > 0.9, "{}", lines[0]);
    assert!(lines[1]["probs"]["neutral"].as_f64().unwrap_or(0.0) > 0.9, "{}", lines[1]);
    assert_eq!(lines[1]["probs"].as_object().map(|o| o.len()), Some(7));
    let (out, text) = run(&mut blendlab(&["perceive", "--source", &source, "--detector", "ssd", "--json"]));
    assert!(out.status.success(), "{text}");
    assert_eq!(String::from_utf8_lossy(&out.stdout).lines().count(), 2, "{text}");
}

#[test]
fn perceive_names_what_is_missing() {
    let (out, text) = run(&mut blendlab(&["perceive", "--source", "images:/nonexistent/faces"]));
    assert!(!out.status.success() && text.contains("/nonexistent/faces"), "{text}");
    let (out, text) = run(&mut blendlab(&["perceive", "--source", "video:/nonexistent/clip.mp4"]));
    assert!(!out.status.success() && text.contains("/nonexistent/clip.mp4"), "{text}");
    let (out, text) = run(&mut blendlab(&["perceive", "--source", "camera:/dev/video-none"]));
    assert!(!out.status.success() && text.contains("camera:/dev/video-none"), "{text}");
    let (out, text) = run(&mut blendlab(&["perceive", "--source", "webcam:0"]));
    assert!(!out.status.success() && text.contains("unknown source kind `webcam`"), "{text}");
    let (out, text) =
        run(&mut blendlab(&["perceive", "--source", "images:/tmp", "--model-file", "/nonexistent/model.hdf5"]));
    assert!(!out.status.success() && text.contains("/nonexistent/model.hdf5"), "{text}");
}

#[test]
fn perceive_bench_reports_rate_and_latency_against_the_per_frame_baseline() {
    let report = json_of(&["perceive", "bench", "--frames", "40", "--json"]);
    for scope in ["pipeline", "baseline_per_frame_detection"] {
        for key in ["frames_per_s", "p50_ms", "p99_ms", "face_found_fraction"] {
            assert!(report[scope][key].is_number(), "{scope}.{key} in {report}");
        }
    }
    assert_eq!(report["pipeline"]["frames"], 40);
    assert!(report["speedup_vs_baseline"].is_number());
}

#[test]
fn subjects_baselines_json_has_the_contract_keys() {
    let report = json_of(&["subjects", "baselines", "--trials", "2", "--tuning-trials", "2", "--seed", "1", "--json"]);
    let profiles = report["profiles"].as_array().expect("profiles list");
    assert_eq!(profiles.len(), 6, "{report}");
    for p in profiles {
        assert!(p["name"].is_string() && p["separability_auc"].is_number(), "{p}");
        for s in ["oracle", "always_human", "always_autopilot", "random", "hindsight", "face_ceiling"] {
            assert!(p[s]["mean"].is_number() && p[s]["ci95"].is_number(), "{s} in {p}");
            let outcomes = &p["outcomes"][s];
            for key in
                ["landed_per_trial", "crashed_per_trial", "crashed_disturbed_per_trial", "disturbances_per_trial"]
            {
                assert!(outcomes[key].as_f64().is_some_and(|v| v >= 0.0), "outcomes.{s}.{key} in {p}");
            }
        }
        // Rollout over exact copies never loses to the oracle it improves on.
        assert!(p["hindsight"]["mean"].as_f64() >= p["oracle"]["mean"].as_f64(), "{p}");
    }
    let (out, text) = run(&mut blendlab(&["subjects", "list", "--profiles", "/nonexistent/subjects.json"]));
    assert!(!out.status.success() && text.contains("/nonexistent/subjects.json"), "{text}");
}

#[test]
fn agents_bench_measures_both_learners() {
    let report =
        json_of(&["agents", "bench", "--duration-s", "0.2", "--sac-steps", "40", "--sac-hidden", "32,32", "--json"]);
    assert!(report["sac"][0]["blendlab"]["gradient_steps_per_s"].as_f64().unwrap_or(0.0) > 0.0, "{report}");
    assert_eq!(report["sac"][0]["blendlab"]["gradient_steps"], 40, "the steps asked for are timed: {report}");
    assert!(report["a2c"][0]["blendlab"]["env_steps_per_s"].as_f64().unwrap_or(0.0) > 0.0, "{report}");
    assert!(report["sac"][0]["sb3"].is_null(), "no SB3 unless asked");
    let fraction = report["sac"][0]["blendlab"]["fraction_of_matmul_peak"].as_f64().unwrap_or(0.0);
    assert!(fraction > 0.0 && fraction.is_finite(), "the step against plain matmuls: {report}");
}

/// `cmd` without any kernel or numerics setting of this test's environment.
fn without_kernel_env(cmd: &mut Command) {
    for name in ["ATEN_CPU_CAPABILITY", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS", "BLENDLAB_NUMERICS"] {
        cmd.env_remove(name);
    }
}

/// The side-by-side bench's fast rows run on the kernels a fast process of its own picks on
/// this CPU, not on the portable settings its portable parent put in the environment (which
/// on an AVX-512 Xeon timed AVX2 kernels under the fast name).
#[test]
fn numerics_side_by_side_times_the_fast_path_on_this_cpus_own_kernels() {
    let sac = ["--sac-only", "--sac-steps", "20", "--sac-hidden", "16", "--json"];
    let mut alone = blendlab(&[&["--numerics", "fast", "agents", "bench"][..], &sac[..]].concat());
    without_kernel_env(&mut alone);
    let (out, text) = run(&mut alone);
    assert!(out.status.success(), "{text}");
    let alone: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {text}"));
    let mut both = blendlab(&[
        "--numerics",
        "portable",
        "agents",
        "bench",
        "--numerics-side-by-side",
        "--duration-s",
        "0.2",
        "--sac-steps",
        "20",
        "--sac-hidden",
        "16",
        "--json",
    ]);
    without_kernel_env(&mut both);
    let (out, text) = run(&mut both);
    assert!(out.status.success(), "{text}");
    let both: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {text}"));
    assert_eq!(both["numerics"]["mode"], "portable", "{both}");
    let fast = &both["sac_other_numerics"]["numerics"];
    assert_eq!(fast["mode"], "fast", "{both}");
    for key in ["aten_cpu_capability", "mkl_branch"] {
        assert!(alone["numerics"][key].is_string(), "{key}: {alone}");
        assert_eq!(fast[key], alone["numerics"][key], "{key}: side by side {both}, alone {alone}");
    }
    assert!(both["sac_other_numerics"]["sac"][0]["blendlab"]["gradient_steps_per_s"].as_f64() > Some(0.0), "{both}");
}

/// The study's learners at the study's own settings: the recommended binary ensemble and the
/// two beside it, each with its FLOPs, ceiling and the gradient steps the protocol asks of it.
#[test]
fn agents_bench_of_a_study_measures_each_of_its_learners_at_its_shapes() {
    let paper = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../studies/paper.toml");
    let report = json_of(&["agents", "bench", "--study", paper.to_str().expect("utf8"), "--sac-steps", "20", "--json"]);
    let learners = report["learners"].as_array().unwrap_or_else(|| panic!("no learners: {report}"));
    let names: Vec<&str> = learners.iter().filter_map(|l| l["learner"].as_str()).collect();
    assert_eq!(names, ["learner", "calibrated", "paper"], "the primary, then results.json's order: {report}");
    let recommended = &learners[0];
    assert_eq!(recommended["action_space"], "binary", "{report}");
    assert_eq!((recommended["critics"].as_u64(), recommended["target_critics"].as_u64()), (Some(10), Some(2)));
    assert_eq!(recommended["rate"]["hidden"], serde_json::json!([64, 64]));
    assert_eq!(recommended["rate"]["batch_size"], 128);
    assert!(recommended["rate"]["sb3_gflop_per_step"].is_null(), "SB3 has no binary SAC: {report}");
    let gflop = recommended["rate"]["gflop_per_step"].as_f64().expect("gflop_per_step");
    assert!((gflop - 0.0694).abs() < 0.0005, "4 actor and 5.4 ensemble passes: {gflop}");
    // Each learner's ceiling is timed through the products its step runs on: both fused steps'
    // are `dense`'s.
    for l in learners {
        assert_eq!(l["rate"]["ceiling_products"], "dense", "{report}");
    }
    // 6 subjects x 10 seeds (a session each) x (341 transitions x 2 + 3 x 500 offline); the
    // paper and calibrated learners at five gradient steps per transition.
    assert_eq!(recommended["gradient_steps_in_study"], 6 * 10 * (341 * 2 + 1500), "{report}");
    assert_eq!(learners[1]["gradient_steps_in_study"], 6 * 3 * (341 * 5 + 1500), "three seeds: {report}");
    assert_eq!(learners[2]["gradient_steps_in_study"], 6 * 5 * (341 * 5 + 1500), "five seeds: {report}");
    for l in learners {
        assert_eq!(l["rate"]["gradient_steps"], 20, "{report}");
        assert_eq!(l["rate"]["threads"], 1, "the study's torch_threads: {report}");
        for key in [
            "gradient_steps_per_s",
            "fraction_of_matmul_peak",
            "matmul_gflop_per_s",
            "libtorch_matmul_gflop_per_s",
            "fraction_of_best_matmul_peak",
        ] {
            let v = l["rate"][key].as_f64().unwrap_or(f64::NAN);
            assert!(v > 0.0 && v.is_finite(), "{key}: {report}");
        }
        // The figure against the better of the two ceilings can only be the lower one.
        let (own, best) = (&l["rate"]["fraction_of_matmul_peak"], &l["rate"]["fraction_of_best_matmul_peak"]);
        assert!(best.as_f64() <= own.as_f64(), "{report}");
        let seconds = l["learner_s_in_study"].as_f64().unwrap_or(f64::NAN);
        assert!(seconds > 0.0 && seconds.is_finite(), "{report}");
    }
    let (out, text) = run(&mut blendlab(&["agents", "bench", "--study", "/nonexistent/study.toml"]));
    assert!(!out.status.success() && text.contains("/nonexistent/study.toml"), "{text}");
}

/// Real stations against a real learner over a real router: every transition sent arrives
/// once, and every figure the scale bench promises is a number.
#[test]
fn study_bench_with_stations_loses_nothing_and_reports_every_figure() {
    let rows = json_of(&["study", "bench", "--stations", "2,4", "--decisions", "4", "--json"]);
    let rows = rows.as_array().unwrap_or_else(|| panic!("several counts give a list: {rows}"));
    assert_eq!(rows.len(), 2);
    for (row, stations) in rows.iter().zip([2, 4]) {
        assert_eq!(row["stations"], stations, "{row}");
        assert_eq!(row["sent"], stations * 4, "one transition per decision: {row}");
        assert_eq!(row["ingested"], row["sent"], "{row}");
        assert_eq!(row["lost"], 0, "{row}");
        for key in ["ingest_p99_ms", "adoption_p99_ms", "learner_cpu_cores", "process_cpu_cores"] {
            let v = row[key].as_f64().unwrap_or_else(|| panic!("{key} is a number: {row}"));
            assert!(v.is_finite() && v > 0.0, "{key}: {row}");
        }
        assert_eq!(row["game_state_hz_per_station"], 50.0, "{row}");
        assert_eq!(row["start_phases"], "independent", "{row}");
    }
    let one = json_of(&["study", "bench", "--stations", "1", "--decisions", "2", "--aligned-starts", "--json"]);
    assert_eq!(one["stations"], 1, "one count gives one object: {one}");
    assert_eq!(one["start_phases"], "aligned", "{one}");
    let (out, text) = run(&mut blendlab(&["study", "bench", "--stations", "0"]));
    assert_eq!(out.status.code(), Some(2), "{text}");
    assert!(text.contains("--stations"), "{text}");
}

#[test]
fn bench_table_renders_a_saved_report_and_says_what_was_not_measured() {
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("bench.json");
    let report = serde_json::json!({
        "build_profile": "release", "cores": 2, "cpu": "test cpu", "load_average_before": [0.1, 0.2, 0.3],
        "load_average_after": [1.0, 0.5, 0.4],
        "ratios": { "lander_vs_gymnasium": 6.5, "sac_256x256_1_thread_vs_sb3": null, "study_lost": 0, "study_stations": 64,
                    "study_ingest_p99_ms": 7.04, "study_aligned_ingest_p99_ms": 31.0,
                    "demo_threads_2_wall_s": 249.4, "demo_gradient_steps_share": 0.784 },
    });
    std::fs::write(&file, report.to_string()).expect("write");
    let (out, text) = run(&mut blendlab(&["bench", "--table", file.to_str().expect("utf8")]));
    assert!(out.status.success(), "{text}");
    assert!(text.contains("| 6.50x | >= 10x |"), "{text}");
    assert!(text.contains("not measured"), "{text}");
    assert!(text.contains("phases of their own | 7.0 | < 20 |"), "{text}");
    assert!(text.contains("(worst case) | 31.0 | reported |"), "{text}");
    assert!(text.contains("release build, 2 cores, test cpu"), "{text}");
    assert!(text.contains("--threads 2 | 249 | <= 180 |"), "{text}");
    assert!(text.contains("gradient steps | 0.78 | reported |"), "{text}");
    assert!(text.contains("autopilot's network | not measured | reported |"), "{text}");
    std::fs::write(&file, "{}").expect("write");
    let (out, text) = run(&mut blendlab(&["bench", "--table", file.to_str().expect("utf8")]));
    assert_eq!(out.status.code(), Some(2), "{text}");
    assert!(text.contains("ratios"), "names what is missing: {text}");
}
