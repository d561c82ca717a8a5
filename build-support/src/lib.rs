//! Build-script helper for every package whose binaries or tests link libtorch.
//!
//! Two things tch's own build script cannot do for us, because a link argument only applies to
//! the targets of the package whose `build.rs` emits it:
//! - an rpath to `$LIBTORCH/lib`, so binaries and tests start without `LD_LIBRARY_PATH`
//!   (without it every one of them exits with status 127);
//! - with the package's `cuda` feature, `libtorch_cuda` linked with `--no-as-needed`: tch never
//!   references a symbol of it, so the linker drops it and CUDA is silently unavailable.

use std::env;
use std::path::PathBuf;

/// Call from `build.rs`. Reads `LIBTORCH` (set by `.cargo/config.toml` or the environment).
pub fn link_libtorch() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    let Some(libtorch) = env::var_os("LIBTORCH") else {
        println!("cargo:warning=LIBTORCH is not set; run scripts/setup.sh (binaries will need LD_LIBRARY_PATH)");
        return;
    };
    let lib = PathBuf::from(libtorch).join("lib");
    // Canonical, so that moving or re-linking `.venv/libtorch` cannot silently change which
    // libtorch a built binary loads; `blendlab doctor` compares against this path.
    let lib = lib.canonicalize().unwrap_or(lib);
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    println!("cargo:rustc-env=BLENDLAB_LIBTORCH_LIB={}", lib.display());
    if env::var_os("CARGO_FEATURE_CUDA").is_some() {
        // One argument, so that nothing can come between the flag and the library it governs.
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
        println!("cargo:rustc-cfg=blendlab_cuda_linked");
    }
    println!("cargo:rustc-check-cfg=cfg(blendlab_cuda_linked)");
}
