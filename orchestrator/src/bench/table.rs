//! The README's performance table: every ratio a `blendlab bench` run tracks, each read from
//! where its bench put it, and the table rendered from a saved `bench --json` object. Plain
//! JSON in, text out: the shell runs the benches, this reads them.

use serde_json::{Value, json};

#[derive(Debug, thiserror::Error)]
pub enum BenchTableError {
    #[error("no `ratios` object: not the output of `blendlab bench --json`")]
    NoRatios,
}

/// Every figure the issue tracks, each where its bench put it (null where a bench did not run).
pub fn ratios(b: &serde_json::Map<String, Value>) -> Value {
    let sac = |hidden: &[i64], threads: u64| {
        b.get("agents").and_then(|a| a["sac"].as_array()).and_then(|rows| {
            rows.iter()
                .find(|r| r["blendlab"]["hidden"] == json!(hidden) && r["blendlab"]["threads"] == json!(threads))
                .cloned()
        })
    };
    let a2c = |threads: u64| {
        b.get("agents").and_then(|a| a["a2c"].as_array()).and_then(|rows| {
            rows.iter()
                .find(|r| r["blendlab"]["threads"] == json!(threads))
                .map(|r| r["blendlab"]["env_steps_per_s"].clone())
        })
    };
    let over = |a: Option<Value>, b: Option<Value>| match (a.and_then(|v| v.as_f64()), b.and_then(|v| v.as_f64())) {
        (Some(a), Some(b)) if b > 0.0 => json!(a / b),
        _ => Value::Null,
    };
    let last_row =
        |s: &Value| if let Value::Array(rows) = s { rows.last().cloned().unwrap_or(Value::Null) } else { s.clone() };
    let study = b.get("study").map(last_row);
    let aligned = b.get("study_aligned").map(last_row);
    let sac_256 = sac(&[256, 256], 1);
    json!({
        "lander_vs_gymnasium": b.get("lander").map_or(Value::Null, |l| l["ratio_vs_gymnasium"].clone()),
        "sac_256x256_1_thread_vs_sb3": sac_256.as_ref().map_or(Value::Null, |r| r["ratio_vs_sb3"].clone()),
        "sac_256x256_1_thread_fraction_of_matmul_peak": sac_256.as_ref().map_or(Value::Null, |r| r["blendlab"]["fraction_of_matmul_peak"].clone()),
        "a2c_2_threads_vs_1_thread": over(a2c(2), a2c(1)),
        "perception_vs_per_frame_detection": b.get("perception").map_or(Value::Null, |p| p["speedup_vs_baseline"].clone()),
        "study_stations": study.as_ref().map_or(Value::Null, |s| s["stations"].clone()),
        "study_lost": study.as_ref().map_or(Value::Null, |s| s["lost"].clone()),
        "study_ingest_p99_ms": study.as_ref().map_or(Value::Null, |s| s["ingest_p99_ms"].clone()),
        "study_aligned_lost": aligned.as_ref().map_or(Value::Null, |s| s["lost"].clone()),
        "study_aligned_ingest_p99_ms": aligned.as_ref().map_or(Value::Null, |s| s["ingest_p99_ms"].clone()),
        "demo_threads_2_vs_1": over(b.get("demo_threads_1").map(|d| d["wall_s"].clone()), b.get("demo_threads_2").map(|d| d["wall_s"].clone())),
        "demo_threads_2_wall_s": b.get("demo_threads_2").map_or(Value::Null, |d| d["wall_s"].clone()),
        // Where the demo's CPU went (its `cpu_split`): the learners' share, the autopilot's.
        "demo_gradient_steps_share": b.get("demo_threads_2").map_or(Value::Null, |d| d["cpu_split"]["work"]["gradient_steps"]["share"].clone()),
        "demo_autopilot_share": b.get("demo_threads_2").map_or(Value::Null, |d| d["cpu_split"]["work"]["autopilot"]["share"].clone()),
    })
}

/// The README's performance table from a `bench --json` object.
pub fn table(report: &Value) -> Result<String, BenchTableError> {
    let r = report.get("ratios").ok_or(BenchTableError::NoRatios)?;
    let figure =
        |key: &str, digits: usize| r[key].as_f64().map_or("not measured".to_string(), |v| format!("{v:.digits$}"));
    let rows = [
        ("lander env steps/s, one core, vs Gymnasium 1.4 + Box2D", figure("lander_vs_gymnasium", 2) + "x", ">= 10x"),
        (
            "SAC gradient steps/s, [256, 256], batch 256, 1 thread, vs SB3 2.9.2",
            figure("sac_256x256_1_thread_vs_sb3", 2) + "x",
            ">= 2x",
        ),
        (
            "same, fraction of a plain matmul's GFLOP/s on the same shapes",
            figure("sac_256x256_1_thread_fraction_of_matmul_peak", 2),
            "reported",
        ),
        ("A2C env steps/s while training, 2 threads vs 1", figure("a2c_2_threads_vs_1_thread", 2) + "x", ">= 1x"),
        (
            "perception pipeline fps vs per-frame detection (fer's way)",
            figure("perception_vs_per_frame_detection", 2) + "x",
            "keep",
        ),
        ("study loop: transitions lost", figure("study_lost", 0), "0"),
        ("study loop: ingest p99 (ms), stations at phases of their own", figure("study_ingest_p99_ms", 1), "< 20"),
        (
            "same, every station deciding in the same millisecond (worst case)",
            figure("study_aligned_ingest_p99_ms", 1),
            "reported",
        ),
        ("demo wall time, --threads 1 vs --threads 2", figure("demo_threads_2_vs_1", 2) + "x", ">= 1.6x"),
        ("demo wall time (s), --threads 2", figure("demo_threads_2_wall_s", 0), "<= 180"),
        ("demo CPU time in the learners' gradient steps", figure("demo_gradient_steps_share", 2), "reported"),
        ("demo CPU time in the autopilot's network", figure("demo_autopilot_share", 3), "reported"),
    ];
    let mut out = format!(
        "Measured by `blendlab bench --json` ({} build, {} cores, {}; load average {} before, {} after; study bench at {} stations).\n\n| figure | measured | goal |\n|---|---|---|\n",
        report["build_profile"].as_str().unwrap_or("?"),
        report["cores"],
        report["cpu"].as_str().unwrap_or("?"),
        report["load_average_before"],
        report["load_average_after"],
        r["study_stations"],
    );
    for (what, measured, goal) in rows {
        out.push_str(&format!("| {what} | {measured} | {goal} |\n"));
    }
    Ok(out)
}
