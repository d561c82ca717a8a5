//! The numeric path libtorch computes on, fixed by the program before its first tensor operation.
//!
//! A learner amplifies a last-bit difference in one matrix product into another trajectory, and
//! libtorch picks its kernels by the CPU it finds: ATen its vectorised elementwise kernels
//! (DEFAULT, AVX2 or AVX-512, read once from `ATEN_CPU_CAPABILITY` or the CPU), MKL its GEMM
//! code branch (read from `MKL_CBWR` or the CPU; on a CPU that is not Intel's, MKL takes its
//! AUTO branch even when AVX2 is asked for). So, unpinned, a study's numbers belong to the CPU it
//! ran on, not to its study file.
//!
//! [`NumericsMode::Portable`] (the default) pins both: ATen to its AVX2 kernels (one instruction
//! stream on every x86-64 CPU with AVX2 and FMA, Intel or AMD, AVX-512 or not) and MKL to its
//! COMPATIBLE branch (SSE2 without the approximate reciprocals, the one branch MKL documents as
//! giving the same results on Intel and non-Intel processors). With the thread count fixed by
//! the study file, the same build gives the same numbers, bit for bit, on every such CPU.
//! [`NumericsMode::Fast`] leaves libtorch to the CPU and the environment: faster GEMM, numbers
//! of this CPU only. Either way [`NumericPath`] says what is in force, and results record it.
//!
//! What this does not cover, and says so in [`NumericPath::identical_on`]: an x86-64 CPU without
//! AVX2 (ATen's DEFAULT kernels: another class of its own), aarch64 (no MKL; ATen's NEON
//! kernels), and a CUDA learner (cuBLAS and cuDNN choose kernels by GPU; not pinned).

use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

/// Where a process that was not told otherwise reads its mode (`portable` or `fast`); the
/// `blendlab` binary sets it for the processes it starts, so that a study's parts agree.
pub const MODE_ENV: &str = "BLENDLAB_NUMERICS";

/// The environment variables through which a user (or a test) forces libtorch's kernel paths.
const KERNEL_ENV: [&str; 3] = ["ATEN_CPU_CAPABILITY", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS"];

// MKL's CNR constants (mkl_types.h).
const MKL_CBWR_BRANCH: i32 = 1;
const MKL_CBWR_COMPATIBLE: i32 = 3;
const MKL_CBWR_SUCCESS: i32 = 0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NumericsMode {
    /// Kernels pinned by the program: the same numbers on every x86-64 CPU with AVX2.
    Portable,
    /// The CPU's own fastest kernels (or those the environment forces): this CPU's numbers.
    Fast,
}

impl NumericsMode {
    pub fn name(self) -> &'static str {
        match self {
            Self::Portable => "portable",
            Self::Fast => "fast",
        }
    }

    /// The mode [`MODE_ENV`] names; portable where it is unset.
    pub fn from_env() -> Result<Self, NumericsError> {
        match std::env::var(MODE_ENV) {
            Ok(value) => value.parse(),
            Err(std::env::VarError::NotPresent) => Ok(Self::Portable),
            Err(std::env::VarError::NotUnicode(v)) => Err(NumericsError::Mode(v.to_string_lossy().into_owned())),
        }
    }
}

impl std::str::FromStr for NumericsMode {
    type Err = NumericsError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "portable" => Ok(Self::Portable),
            "fast" => Ok(Self::Fast),
            other => Err(NumericsError::Mode(other.to_string())),
        }
    }
}

impl std::fmt::Display for NumericsMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NumericsError {
    #[error("numerics mode {0:?}: expected `portable` (the same numbers on every x86-64 CPU with AVX2) or `fast`")]
    Mode(String),
    #[error(
        "this process's numeric path is already {fixed}; it cannot change to {asked} (it is fixed once, before libtorch computes)"
    )]
    AlreadyFixed { fixed: NumericsMode, asked: NumericsMode },
    #[error(
        "libtorch chose its CPU kernels ({found}) before blendlab could pin them to {wanted}: the numeric path \
         must be fixed before the process's first tensor operation"
    )]
    TooLate { found: String, wanted: String },
    #[error("MKL refused its COMPATIBLE code branch (mkl_cbwr_set returned {0})")]
    MklRefused(i32),
}

/// The numeric path in force in this process: what results record beside their numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NumericPath {
    pub mode: NumericsMode,
    /// ATen's vectorised kernels in force (`AVX2`, `AVX512`, `DEFAULT`, ...).
    pub aten_cpu_capability: String,
    /// MKL's GEMM code branch in force (`COMPATIBLE`, or `cpu-dispatched` where none is pinned).
    pub mkl_branch: String,
    /// The machines on which the same build gives these numbers bit for bit.
    pub identical_on: String,
    pub cpu_model: Option<String>,
    /// The environment's kernel settings the program set aside (`NAME=value`), if any.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub overridden_env: Vec<String>,
}

impl NumericPath {
    /// One line for people: `blendlab doctor`, a run's banner.
    pub fn describe(&self) -> String {
        let overridden = if self.overridden_env.is_empty() {
            String::new()
        } else {
            format!("; set aside from the environment: {}", self.overridden_env.join(", "))
        };
        format!(
            "{}: ATen {} kernels, MKL {} branch; identical on {}{overridden}",
            self.mode, self.aten_cpu_capability, self.mkl_branch, self.identical_on
        )
    }
}

static PATH: OnceLock<Result<NumericPath, NumericsError>> = OnceLock::new();

/// Fixes this process's numeric path to `mode` (once; later calls with the same mode return it).
/// Call it before anything computes with libtorch: the `blendlab` binary does so first thing,
/// and every learner of this crate calls [`ensure`] before it builds a tensor.
pub fn pin(mode: NumericsMode) -> Result<NumericPath, NumericsError> {
    let fixed = PATH.get_or_init(|| fix(mode)).clone()?;
    if fixed.mode != mode {
        return Err(NumericsError::AlreadyFixed { fixed: fixed.mode, asked: mode });
    }
    Ok(fixed)
}

/// The path in force, fixing it to [`MODE_ENV`]'s mode first if nothing has.
pub fn ensure() -> Result<NumericPath, NumericsError> {
    match PATH.get() {
        Some(fixed) => fixed.clone(),
        None => pin(NumericsMode::from_env()?),
    }
}

/// The path in force; `None` if the process has not fixed one.
pub fn current() -> Option<NumericPath> {
    PATH.get().and_then(|p| p.clone().ok())
}

/// Gives `child` the kernel variables this process's environment held before the portable path
/// replaced them, for a child that runs `--numerics fast`: it would otherwise inherit the pinned
/// AVX2 and COMPATIBLE settings and run the portable kernels under the fast name. A process on
/// the fast path (or none yet) changed nothing and leaves `child` as it is.
pub fn restore_given_kernel_env(child: &mut std::process::Command) {
    let Some(path) = current().filter(|p| p.mode == NumericsMode::Portable) else { return };
    for name in KERNEL_ENV {
        child.env_remove(name);
    }
    for (name, value) in path.overridden_env.iter().filter_map(|entry| entry.split_once('=')) {
        child.env(name, value);
    }
}

/// ATen's capability name for the pinned path on this CPU; `None` where there is no pinnable
/// path that other machines share (aarch64: its NEON kernels are the only ones).
fn pinned_capability() -> Option<&'static str> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            Some("avx2")
        } else {
            Some("default")
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        None
    }
}

fn identical_on(mode: NumericsMode, capability: Option<&str>) -> String {
    match (mode, capability) {
        (NumericsMode::Fast, _) => "this CPU model and its kernel settings only".into(),
        (NumericsMode::Portable, Some("avx2")) => "every x86-64 CPU with AVX2 and FMA (Intel or AMD)".into(),
        (NumericsMode::Portable, Some(_)) => {
            "x86-64 CPUs without AVX2 (ATen's DEFAULT kernels): not the numbers of AVX2 machines".into()
        }
        (NumericsMode::Portable, None) => {
            format!("{} CPUs like this one (no MKL branch to pin): not the numbers of x86-64", std::env::consts::ARCH)
        }
    }
}

fn fix(mode: NumericsMode) -> Result<NumericPath, NumericsError> {
    let mut overridden_env = Vec::new();
    let capability = pinned_capability();
    // The processes a study starts (learner, stations, workers) inherit the mode.
    set_env(MODE_ENV, mode.name());
    if mode == NumericsMode::Portable {
        for name in KERNEL_ENV {
            if let Ok(value) = std::env::var(name) {
                overridden_env.push(format!("{name}={value}"));
            }
        }
        if !overridden_env.is_empty() {
            eprintln!(
                "blendlab: numerics: setting aside {} from the environment: lockstep numbers run on the portable \
                 path, the same on every x86-64 CPU with AVX2 ({MODE_ENV}=fast keeps this CPU's kernels and the \
                 environment's)",
                overridden_env.join(", ")
            );
        }
        if let Some(capability) = capability {
            set_env("ATEN_CPU_CAPABILITY", capability);
        }
        // MKL reads these at its first call; the call below is what pins it in this process, the
        // variables keep its children's MKL where this one's is.
        set_env("MKL_CBWR", "COMPATIBLE");
        if std::env::var_os("MKL_ENABLE_INSTRUCTIONS").is_some() {
            remove_env("MKL_ENABLE_INSTRUCTIONS");
        }
        if let Some(status) = libtorch::mkl_cbwr_set(MKL_CBWR_COMPATIBLE)
            && status != MKL_CBWR_SUCCESS
        {
            return Err(NumericsError::MklRefused(status));
        }
    }
    let aten_cpu_capability = libtorch::cpu_capability().unwrap_or_else(|| "unknown".into());
    let mkl_branch = libtorch::mkl_cbwr_branch().map_or_else(|| "none (no MKL)".into(), branch_name);
    if mode == NumericsMode::Portable {
        let wanted = capability.map(str::to_uppercase);
        if let Some(wanted) = wanted.filter(|w| *w != aten_cpu_capability) {
            return Err(NumericsError::TooLate { found: format!("ATen {aten_cpu_capability}"), wanted });
        }
        if libtorch::mkl_cbwr_branch().is_some_and(|b| b != MKL_CBWR_COMPATIBLE) {
            return Err(NumericsError::TooLate { found: format!("MKL {mkl_branch}"), wanted: "COMPATIBLE".into() });
        }
    }
    Ok(NumericPath {
        mode,
        aten_cpu_capability,
        mkl_branch,
        identical_on: identical_on(mode, capability),
        cpu_model: cpu_model(),
        overridden_env,
    })
}

fn branch_name(branch: i32) -> String {
    match branch {
        0 | 1 => "cpu-dispatched".into(),
        2 => "AUTO".into(),
        3 => "COMPATIBLE".into(),
        4 => "SSE2".into(),
        6 => "SSSE3".into(),
        7 => "SSE4_1".into(),
        8 => "SSE4_2".into(),
        9 => "AVX".into(),
        10 => "AVX2".into(),
        12 => "AVX512".into(),
        14 => "AVX512_E1".into(),
        other => format!("branch {other}"),
    }
}

/// The CPU's model name (`/proc/cpuinfo`), for provenance.
pub fn cpu_model() -> Option<String> {
    let text = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    text.lines()
        .find(|l| l.starts_with("model name") || l.starts_with("Model") || l.starts_with("CPU part"))
        .and_then(|l| l.split_once(':'))
        .map(|(_, m)| m.trim().to_string())
}

// The workspace denies unsafe code; the environment writes are exceptions with one caller each,
// the first thing a process does with libtorch.
#[allow(unsafe_code)]
fn set_env(name: &str, value: &str) {
    // SAFETY: called once per process (under `PATH`'s initialisation) before libtorch computes;
    // the binaries call it before they start threads, and a test process calls it from its one
    // test thread, while nothing else reads the environment.
    unsafe { std::env::set_var(name, value) };
}

#[allow(unsafe_code)]
fn remove_env(name: &str) {
    // SAFETY: as for `set_env`.
    unsafe { std::env::remove_var(name) };
}

/// The two switches libtorch has no Rust binding for, looked up in the process's libraries at
/// run time (a libtorch built without MKL, or of another layout, answers `None`).
#[allow(unsafe_code)]
mod libtorch {
    use std::ffi::{CStr, c_void};

    fn symbol(name: &CStr) -> Option<*mut c_void> {
        // SAFETY: dlsym with RTLD_DEFAULT only searches the libraries already loaded.
        let ptr = unsafe { libc::dlsym(libc::RTLD_DEFAULT, name.as_ptr()) };
        (!ptr.is_null()).then_some(ptr)
    }

    /// `mkl_cbwr_set(branch)`'s status (MKL's exported name for it inside libtorch_cpu).
    pub fn mkl_cbwr_set(branch: i32) -> Option<i32> {
        let f = symbol(c"mkl_serv_cbwr_set")?;
        // SAFETY: MKL's `int mkl_cbwr_set(int settings)`.
        let f: unsafe extern "C" fn(i32) -> i32 = unsafe { std::mem::transmute(f) };
        Some(unsafe { f(branch) })
    }

    /// `mkl_cbwr_get(MKL_CBWR_BRANCH)`: the branch in force.
    pub fn mkl_cbwr_branch() -> Option<i32> {
        let f = symbol(c"mkl_serv_cbwr_get")?;
        // SAFETY: MKL's `int mkl_cbwr_get(int option)`.
        let f: unsafe extern "C" fn(i32) -> i32 = unsafe { std::mem::transmute(f) };
        Some(unsafe { f(super::MKL_CBWR_BRANCH) })
    }

    /// libstdc++'s `std::string` (the C++11 ABI the symbol's name says it returns): a pointer,
    /// a length, and a 16-byte buffer that holds strings of up to 15 bytes in place.
    #[repr(C)]
    struct CxxString {
        data: *const u8,
        len: usize,
        local: [u8; 16],
    }

    /// `at::get_cpu_capability()`: the ATen kernels in force ("AVX2", ...). Asking fixes them:
    /// ATen reads `ATEN_CPU_CAPABILITY` once, at its first question.
    pub fn cpu_capability() -> Option<String> {
        let f = symbol(c"_ZN2at18get_cpu_capabilityB5cxx11Ev")?;
        // SAFETY: `std::string at::get_cpu_capability()`; a class returned by value comes back
        // through a hidden result pointer, as a 32-byte repr(C) struct does in the C ABI.
        let f: unsafe extern "C" fn() -> CxxString = unsafe { std::mem::transmute(f) };
        let s = unsafe { f() };
        // Every capability name fits the local buffer; a longer one would be on the heap, read
        // through `data` (and left allocated: one small string per process).
        let bytes = if s.len < s.local.len() {
            s.local[..s.len].to_vec()
        } else {
            // SAFETY: a heap string of `len` bytes that nothing frees.
            unsafe { std::slice::from_raw_parts(s.data, s.len) }.to_vec()
        };
        Some(String::from_utf8_lossy(&bytes).into_owned())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_parse_and_refuse_what_they_do_not_know() {
        assert_eq!("portable".parse::<NumericsMode>(), Ok(NumericsMode::Portable));
        assert_eq!("fast".parse::<NumericsMode>(), Ok(NumericsMode::Fast));
        let err = "avx2".parse::<NumericsMode>().expect_err("not a mode");
        assert!(err.to_string().contains("\"avx2\""), "{err}");
    }

    #[test]
    fn the_portable_path_is_in_force_and_fixed_once() {
        let path = pin(NumericsMode::Portable).expect("pinned");
        assert_eq!(path.mkl_branch, "COMPATIBLE", "{path:?}");
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            assert_eq!(path.aten_cpu_capability, "AVX2", "{path:?}");
        }
        assert_eq!(ensure(), Ok(path.clone()));
        assert_eq!(
            pin(NumericsMode::Fast),
            Err(NumericsError::AlreadyFixed { fixed: NumericsMode::Portable, asked: NumericsMode::Fast })
        );
    }
}
