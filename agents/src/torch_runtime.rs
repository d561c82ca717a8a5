//! Which libtorch this process runs on: where it was loaded from, its version, its devices.
//!
//! A wrong libtorch is the most common set-up fault (a moved virtualenv, a wheel of another
//! version, a CPU build on a GPU box), and the loader only reports it when it is missing
//! altogether, so `blendlab doctor` asks here.

use std::path::{Path, PathBuf};

use serde::Serialize;

/// The PyTorch version that tch 0.26 was written against (its build script pins it).
pub const TCH_EXPECTS_TORCH: &str = "2.13.0";

#[derive(Debug, Clone, Serialize)]
pub struct TorchRuntime {
    /// Directory of the `libtorch_cpu.so` mapped into this process.
    pub loaded_lib_dir: Option<PathBuf>,
    /// Version read from the libtorch tree (`version.py` of a wheel, `build-version` of a zip).
    pub version: Option<String>,
    pub cuda_available: bool,
    pub cuda_device_count: i64,
    pub cudnn_available: bool,
}

impl TorchRuntime {
    /// The version without its local part (`2.13.0+cu130` -> `2.13.0`).
    pub fn release(&self) -> Option<&str> {
        self.version.as_deref().map(|v| v.split('+').next().unwrap_or(v))
    }
}

pub fn torch_runtime() -> TorchRuntime {
    let loaded_lib_dir = mapped_library_dir("libtorch_cpu.so");
    let version = loaded_lib_dir.as_deref().and_then(version_of_libtorch_tree);
    TorchRuntime {
        loaded_lib_dir,
        version,
        cuda_available: tch::Cuda::is_available(),
        cuda_device_count: tch::Cuda::device_count(),
        cudnn_available: tch::Cuda::cudnn_is_available(),
    }
}

/// Finds `name` among the files mapped into this process (`/proc/self/maps`).
fn mapped_library_dir(name: &str) -> Option<PathBuf> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines()
        .filter_map(|line| line.split_whitespace().nth(5))
        .map(Path::new)
        .find(|path| path.file_name().is_some_and(|f| f == name))
        .and_then(|path| path.parent().map(Path::to_path_buf))
}

/// `lib_dir` is `<torch>/lib`; a wheel has `<torch>/version.py`, a libtorch zip `build-version`.
pub fn version_of_libtorch_tree(lib_dir: &Path) -> Option<String> {
    let root = lib_dir.parent()?;
    if let Ok(text) = std::fs::read_to_string(root.join("version.py")) {
        return text.lines().find_map(|line| {
            let rest = line.strip_prefix("__version__")?.trim_start().strip_prefix('=')?;
            Some(rest.trim().trim_matches(|c| c == '\'' || c == '"').to_string())
        });
    }
    std::fs::read_to_string(root.join("build-version")).ok().map(|v| v.trim().to_string())
}

/// Keeps glibc from returning tensor-sized blocks to the kernel after every free. A SAC step
/// allocates dozens of 256x256 f32 tensors (256-512 KB, above glibc's mmap threshold): each was
/// an mmap, 64-128 page faults and an munmap, about a quarter of a CPU gradient step (measured:
/// 66 -> 84 gradient steps/s on one thread). Process-wide, so binaries call it once at start.
// The workspace denies unsafe code; this is one of its two exceptions (the other is the fused
// Adam step in `optim.rs`), a libc call with no pointers.
#[allow(unsafe_code)]
pub fn keep_tensor_memory_mapped() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator thresholds; it is called before worker threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 256 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_libtorch_this_test_runs_on() {
        let rt = torch_runtime();
        let dir = rt.loaded_lib_dir.clone().expect("libtorch_cpu.so is mapped");
        assert!(dir.join("libtorch_cpu.so").exists());
        assert_eq!(rt.release(), Some(TCH_EXPECTS_TORCH), "{rt:?}");
    }

    #[test]
    fn reads_both_version_file_layouts() {
        let tmp = tempfile::tempdir().expect("tempdir");
        std::fs::create_dir(tmp.path().join("lib")).expect("mkdir");
        assert_eq!(version_of_libtorch_tree(&tmp.path().join("lib")), None);
        std::fs::write(tmp.path().join("build-version"), "2.13.0+cpu\n").expect("write");
        assert_eq!(version_of_libtorch_tree(&tmp.path().join("lib")).as_deref(), Some("2.13.0+cpu"));
        std::fs::write(tmp.path().join("version.py"), "x = 1\n__version__ = '2.13.0+cu130'\n").expect("write");
        assert_eq!(version_of_libtorch_tree(&tmp.path().join("lib")).as_deref(), Some("2.13.0+cu130"));
    }
}
