//! `blendlab doctor`: is this machine ready to be a station, a learner or a viewer?
//!
//! Required parts (libtorch, OpenCV, the Haar cascade, free disk) decide the verdict. The others
//! (camera, CUDA, a router, the Rerun viewer) are reported, and required only when the caller
//! says what the machine is for (`--station`, `--learner-gpu`, `--router`, `--viz`).

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Serialize;

use blendlab_agents::torch_runtime::{TCH_EXPECTS_TORCH, torch_runtime};

#[derive(Debug, Clone)]
pub struct DoctorOptions {
    /// A camera is required (and the first one, or `camera`, must deliver a frame).
    pub station: bool,
    pub camera: Option<String>,
    /// CUDA through libtorch is required.
    pub learner_gpu: bool,
    /// A router must answer here; without it the default endpoint is only reported.
    pub router: Option<String>,
    /// The Rerun viewer must be on PATH.
    pub viz: bool,
    pub cascade: PathBuf,
    /// The built-in emotion model (required on a station).
    pub emotion_model: PathBuf,
    pub data_dir: PathBuf,
    pub min_free_disk_gib: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Finding {
    pub part: &'static str,
    pub ok: bool,
    pub required: bool,
    /// What was found, or why it is missing.
    pub summary: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct DoctorReport {
    pub passed: bool,
    pub findings: Vec<Finding>,
}

impl DoctorReport {
    pub fn missing_required(&self) -> impl Iterator<Item = &Finding> {
        self.findings.iter().filter(|f| f.required && !f.ok)
    }
}

fn finding(part: &'static str, required: bool, result: Result<String, String>) -> Finding {
    match result {
        Ok(summary) => Finding { part, ok: true, required, summary },
        Err(summary) => Finding { part, ok: false, required, summary },
    }
}

pub async fn examine(options: &DoctorOptions) -> DoctorReport {
    let findings = vec![
        finding("libtorch", true, libtorch()),
        finding("numerics", true, numerics()),
        finding("cuda", options.learner_gpu, cuda()),
        finding("opencv", true, opencv()),
        finding("haar cascade", true, cascade(&options.cascade)),
        finding("camera", options.station, camera(options.camera.as_deref())),
        finding("emotion model", options.station, emotion_model(&options.emotion_model)),
        finding("zenoh router", options.router.is_some(), router(options.router.as_deref()).await),
        finding("rerun viewer", options.viz, rerun_viewer()),
        finding("disk", true, disk(&options.data_dir, options.min_free_disk_gib)),
    ];
    DoctorReport { passed: findings.iter().all(|f| f.ok || !f.required), findings }
}

/// The numeric path this process fixed (the binary fixes it before anything else): whether a
/// lockstep study's numbers here are the ones every other x86-64 machine with AVX2 gets.
fn numerics() -> Result<String, String> {
    let path = blendlab_agents::numerics::ensure().map_err(|e| e.to_string())?;
    let cuda = if tch::Cuda::is_available() {
        "; a CUDA learner is not pinned (cuBLAS chooses its kernels by GPU): its numbers are that GPU's"
    } else {
        ""
    };
    Ok(format!("{}{cuda}", path.describe()))
}

fn canonical(path: &Path) -> PathBuf {
    path.canonicalize().unwrap_or_else(|_| path.to_path_buf())
}

fn libtorch() -> Result<String, String> {
    let runtime = torch_runtime();
    let loaded =
        runtime.loaded_lib_dir.as_deref().map(canonical).ok_or("libtorch_cpu.so is not mapped into this process")?;
    // A LIBTORCH in the environment says where the user believes libtorch is; if this binary runs
    // on another one, it was built against a different tree (or LD_LIBRARY_PATH overrides it).
    if let Some(configured) = std::env::var_os("LIBTORCH") {
        let configured = PathBuf::from(configured);
        let lib = configured.join("lib");
        if !lib.join("libtorch_cpu.so").is_file() {
            return Err(format!(
                "LIBTORCH={} has no lib/libtorch_cpu.so (run scripts/setup.sh, or fix LIBTORCH)",
                configured.display()
            ));
        }
        if canonical(&lib) != loaded {
            return Err(format!(
                "LIBTORCH={} is not the libtorch this binary runs on ({}); rebuild, or fix LIBTORCH",
                configured.display(),
                loaded.display()
            ));
        }
    }
    let version = runtime.version.clone().unwrap_or_else(|| "unknown version".into());
    if runtime.release() != Some(TCH_EXPECTS_TORCH) {
        return Err(format!(
            "libtorch {version} at {}, but tch 0.26 needs {TCH_EXPECTS_TORCH} (run scripts/setup.sh)",
            loaded.display()
        ));
    }
    let sum = tch::Tensor::from_slice(&[1.0_f32, 2.0, 3.0]).sum(tch::Kind::Float).double_value(&[]);
    if sum != 6.0 {
        return Err(format!("libtorch at {} computed 1+2+3 = {sum}", loaded.display()));
    }
    let built = option_env!("BLENDLAB_LIBTORCH_LIB").map(|b| canonical(Path::new(b)));
    let note = match built {
        Some(b) if b != loaded => format!(" (built against {}, overridden at run time)", b.display()),
        _ => String::new(),
    };
    Ok(format!("{version} from {}{note}", loaded.display()))
}

fn cuda() -> Result<String, String> {
    let runtime = torch_runtime();
    let linked = cfg!(blendlab_cuda_linked);
    if runtime.cuda_available {
        return Ok(format!(
            "{} device(s), cuDNN {}",
            runtime.cuda_device_count,
            if runtime.cudnn_available { "yes" } else { "no" }
        ));
    }
    if !linked {
        return Err(
            "not available: built without the `cuda` feature (cargo build --features cuda, with the full torch wheel)"
                .into(),
        );
    }
    Err("not available: libtorch_cuda is linked, but no CUDA device or driver answers".into())
}

fn opencv() -> Result<String, String> {
    let info = blendlab_perception::opencv_info().map_err(|e| e.to_string())?;
    let needed = ["core", "imgproc", "imgcodecs", "objdetect", "videoio", "dnn"];
    let missing: Vec<&str> = needed.iter().copied().filter(|m| !info.modules.iter().any(|have| have == m)).collect();
    if !missing.is_empty() {
        return Err(format!("OpenCV {} lacks module(s) {}", info.version, missing.join(", ")));
    }
    Ok(format!("{}, {} modules", info.version, info.modules.len()))
}

fn cascade(path: &Path) -> Result<String, String> {
    blendlab_perception::HaarDetector::open(path)
        .map(|d| d.cascade_path().display().to_string())
        .map_err(|e| e.to_string())
}

fn emotion_model(path: &Path) -> Result<String, String> {
    blendlab_perception::emotion::mini_xception::MiniXception::load(path, tch::Device::Cpu)
        .map(|m| {
            use blendlab_perception::emotion::EmotionModel as _;
            format!("{} ({})", m.id(), path.display())
        })
        .map_err(|e| e.to_string())
}

fn camera(device: Option<&str>) -> Result<String, String> {
    let devices = blendlab_perception::camera::video_devices();
    let chosen = match device {
        Some(d) => d.to_string(),
        None => devices
            .first()
            .map(|d| d.display().to_string())
            .ok_or("no camera: no /dev/video* device on this machine")?,
    };
    let probe = blendlab_perception::camera::probe_camera(&chosen).map_err(|e| format!("camera {chosen}: {e}"))?;
    Ok(format!("{} delivers {}x{} frames ({} device(s) found)", probe.device, probe.width, probe.height, devices.len()))
}

async fn router(endpoint: Option<&str>) -> Result<String, String> {
    let endpoint = endpoint.unwrap_or(crate::defaults::ROUTER_ENDPOINT);
    let timeout = Duration::from_millis(crate::defaults::ROUTER_TIMEOUT_MS);
    match crate::selfcheck::zenoh::router_reachable(endpoint, timeout).await {
        Ok(zid) => Ok(format!("zenoh {}: router {zid} answers at {endpoint}", zenoh::GIT_VERSION)),
        Err(e) => Err(format!("zenoh {}: {e}", zenoh::GIT_VERSION)),
    }
}

/// The first `rerun` on PATH and what it says its version is.
fn rerun_viewer() -> Result<String, String> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    let viewer = std::env::split_paths(&path)
        .map(|dir| dir.join("rerun"))
        .find(|candidate| candidate.is_file())
        .ok_or("no `rerun` on PATH (the viewer comes with `pip install rerun-sdk==0.36.3`)")?;
    let version = std::process::Command::new(&viewer)
        .arg("--version")
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .filter(|v| !v.is_empty())
        .unwrap_or_else(|| "version unknown".into());
    Ok(format!("{} ({version})", viewer.display()))
}

fn disk(dir: &Path, min_free_gib: f64) -> Result<String, String> {
    let probe = if dir.exists() {
        dir.to_path_buf()
    } else {
        dir.ancestors().find(|a| a.exists()).unwrap_or(Path::new(".")).to_path_buf()
    };
    let free = fs4::available_space(&probe).map_err(|e| format!("{}: cannot read free space: {e}", probe.display()))?;
    let free_gib = free as f64 / (1u64 << 30) as f64;
    let summary = format!("{free_gib:.1} GiB free at {}", canonical(&probe).display());
    if free_gib < min_free_gib {
        return Err(format!("{summary}, below the {min_free_gib} GiB a study needs"));
    }
    Ok(summary)
}
