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

#[test]
fn doctor_passes_on_this_machine_and_reports_the_optional_parts() {
    let (code, report) = doctor_json(&[]);
    assert_eq!(code, 0, "{report:#}");
    assert_eq!(report["passed"], true);
    for part in ["libtorch", "opencv", "haar cascade", "disk"] {
        let f = finding(&report, part);
        assert_eq!((f["ok"].as_bool(), f["required"].as_bool()), (Some(true), Some(true)), "{f}");
    }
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
    let (code, report) = doctor_json(&["--router", &endpoint]);
    assert_eq!(code, 1, "nobody listens at {endpoint}: {report:#}");
    let f = finding(&report, "zenoh router");
    assert_eq!((f["ok"].as_bool(), f["required"].as_bool()), (Some(false), Some(true)));
    assert!(f["summary"].as_str().unwrap_or_default().contains(&endpoint), "{f}");

    let router =
        zenoh::open(net::router_config(std::slice::from_ref(&endpoint)).expect("config")).await.expect("router");
    let (code, report) = doctor_json(&["--router", &endpoint]);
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
