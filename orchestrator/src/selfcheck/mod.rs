//! `blendlab smoke`: one short real run of every dependency the platform stands on, each judged
//! by what it produced, not by whether it returned.

pub mod metrics;
#[cfg(feature = "viz")]
pub mod rerun;
pub mod zenoh;

use std::path::PathBuf;
use std::time::Instant;

use serde::Serialize;
use serde_json::{Value, json};

#[derive(Debug, Clone)]
pub struct SmokeOptions {
    /// A photograph with exactly one frontal face (set-up fetches one into `.fixtures/faces`).
    pub face_image: PathBuf,
    /// Where the Rerun recording and the libtorch checkpoint are written.
    pub out_dir: PathBuf,
    pub seed: i64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SmokeCheck {
    Physics,
    Libtorch,
    Opencv,
    Zenoh,
    Rerun,
    Prometheus,
}

impl SmokeCheck {
    pub const ALL: [SmokeCheck; 6] =
        [Self::Physics, Self::Libtorch, Self::Opencv, Self::Zenoh, Self::Rerun, Self::Prometheus];

    pub fn title(self) -> &'static str {
        match self {
            Self::Physics => "rapier2d: free fall against the closed form, twice",
            Self::Libtorch => "libtorch: fit a network, save and reload its VarStore",
            Self::Opencv => "opencv: Haar cascade on a real face",
            Self::Zenoh => "zenoh: router and client, put and get on 127.0.0.1",
            Self::Rerun => "rerun: record to .rrd and decode it back",
            Self::Prometheus => "prometheus: text exposition and parse back",
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct CheckOutcome {
    pub check: SmokeCheck,
    pub ok: bool,
    pub duration_s: f64,
    /// One line for a terminal.
    pub summary: String,
    /// Everything the check measured.
    pub detail: Value,
}

/// What a check found: a verdict, its one-line summary, and the measurements behind it.
struct Verdict(bool, String, Value);

fn detail<T: Serialize>(value: &T) -> Value {
    serde_json::to_value(value).unwrap_or(Value::Null)
}

pub async fn run_check(check: SmokeCheck, options: &SmokeOptions) -> CheckOutcome {
    let started = Instant::now();
    let Verdict(ok, summary, detail) = match check {
        SmokeCheck::Physics => physics(),
        SmokeCheck::Libtorch => libtorch(options),
        SmokeCheck::Opencv => opencv(options),
        SmokeCheck::Zenoh => zenoh_exchange(options).await,
        SmokeCheck::Rerun => recording(options),
        SmokeCheck::Prometheus => prometheus(),
    };
    CheckOutcome { check, ok, duration_s: started.elapsed().as_secs_f64(), summary, detail }
}

fn failed(error: impl std::fmt::Display) -> Verdict {
    Verdict(false, error.to_string(), json!({ "error": error.to_string() }))
}

fn physics() -> Verdict {
    let first = blendlab_env::selfcheck::free_fall(5.0, 10.0, 1.0 / 50.0, 1.0);
    let second = blendlab_env::selfcheck::free_fall(5.0, 10.0, 1.0 / 50.0, 1.0);
    let deterministic = first.trajectory_bits == second.trajectory_bits;
    let error = first.fall_time_error();
    let ok = deterministic && error < 0.05 && first.rest_height_m.abs() < 0.02;
    let summary = format!(
        "fell 5 m in {:.3} s (closed form {:.3} s, error {:.1}%), runs {}",
        first.measured_fall_s,
        first.expected_fall_s,
        error * 100.0,
        if deterministic { "bit-identical" } else { "DIFFER" }
    );
    Verdict(
        ok,
        summary,
        json!({ "fall_time_error": error, "rest_height_m": first.rest_height_m, "deterministic": deterministic, "steps": first.trajectory_bits.len() }),
    )
}

fn libtorch(options: &SmokeOptions) -> Verdict {
    let runtime = blendlab_agents::torch_runtime();
    let mut devices = vec![tch::Device::Cpu];
    if runtime.cuda_available {
        devices.push(tch::Device::Cuda(0));
    }
    let mut runs = Vec::new();
    for device in devices {
        match blendlab_agents::selfcheck::train_and_reload(device, 200, options.seed, &options.out_dir) {
            Ok(run) => runs.push(run),
            Err(e) => return failed(format!("{device:?}: {e}")),
        }
    }
    let ok = runs.iter().all(|r| r.loss_last < r.loss_first / 20.0);
    let summary = runs
        .iter()
        .map(|r| {
            format!("{}: loss {:.3} -> {:.5} in {} steps, reload exact", r.device, r.loss_first, r.loss_last, r.steps)
        })
        .collect::<Vec<_>>()
        .join("; ");
    Verdict(
        ok,
        format!("torch {} | {summary}", runtime.version.as_deref().unwrap_or("?")),
        json!({ "runtime": detail(&runtime), "runs": detail(&runs) }),
    )
}

fn opencv(options: &SmokeOptions) -> Verdict {
    let path = std::path::Path::new(blendlab_perception::DEFAULT_HAAR_CASCADE);
    let mut detector = match blendlab_perception::HaarDetector::open(path) {
        Ok(d) => d,
        Err(e) => return failed(e),
    };
    if !options.face_image.is_file() {
        return failed(format!("{}: no face image (scripts/setup.sh fetches it)", options.face_image.display()));
    }
    match detector.detect_in_file(&options.face_image) {
        Ok(faces) => Verdict(
            faces.len() == 1,
            format!("{} face(s) in {}, expected 1", faces.len(), options.face_image.display()),
            json!({ "faces": detail(&faces), "cascade": path }),
        ),
        Err(e) => failed(e),
    }
}

async fn zenoh_exchange(options: &SmokeOptions) -> Verdict {
    let run_id = format!("smoke-{}-{}", std::process::id(), options.seed);
    match zenoh::router_client_exchange(&run_id).await {
        Ok(x) => {
            let ok = x.received.run_id == run_id
                && x.echo.ping.seq == 2
                && x.echo.served_by == x.router_zid
                && x.received_timestamped;
            let summary = format!(
                "{} on {}: put delivered in {:.1} ms, get answered in {:.1} ms{}",
                x.zenoh_version,
                x.endpoint,
                x.put_to_delivery_ms,
                x.get_round_trip_ms,
                if x.received_timestamped { "" } else { ", sample NOT timestamped" }
            );
            Verdict(ok, summary, detail(&x))
        }
        Err(e) => failed(e),
    }
}

#[cfg(not(feature = "viz"))]
fn recording(_options: &SmokeOptions) -> Verdict {
    failed(crate::telemetry::NOT_BUILT)
}

#[cfg(feature = "viz")]
fn recording(options: &SmokeOptions) -> Verdict {
    let path = options.out_dir.join("smoke.rrd");
    let scalars = 50;
    match rerun::save_and_read_back(&path, scalars) {
        Ok(r) => {
            let rows = |entity: &str| r.rows_by_entity.get(&format!("/{entity}")).copied().unwrap_or(0);
            let ok = rows(rerun::SCALAR_ENTITY) == scalars
                && rows(rerun::IMAGE_ENTITY) == 1
                && rows(rerun::POINTS_ENTITY) == 1
                && rows(rerun::TEXT_ENTITY) == 1;
            let summary = format!(
                "{} ({} bytes): {} scalar rows, {} image, read back",
                r.path,
                r.bytes,
                rows(rerun::SCALAR_ENTITY),
                rows(rerun::IMAGE_ENTITY)
            );
            Verdict(ok, summary, detail(&r))
        }
        Err(e) => failed(e),
    }
}

fn prometheus() -> Verdict {
    match metrics::encode_and_parse() {
        Ok(x) => {
            let get = |k: &str| x.samples.get(k).copied();
            let ok = get("blendlab_selfcheck_steps_total") == Some(1000.0)
                && get("blendlab_selfcheck_stations") == Some(3.0)
                && get("blendlab_selfcheck_latency_seconds_count") == Some(4.0)
                && get("blendlab_selfcheck_latency_seconds_bucket{le=\"0.01\"}") == Some(2.0);
            Verdict(
                ok,
                format!("{} samples in {} bytes of {}", x.samples.len(), x.text_bytes, x.content_type),
                detail(&x),
            )
        }
        Err(e) => failed(e),
    }
}
