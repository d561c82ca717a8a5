//! Helpers shared by the workspace-level integration tests.

use std::path::PathBuf;

/// The repository root (this crate lives in `tests/`).
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A fixture fetched by `scripts/setup.sh` into `.fixtures/`; panics with the remedy if absent.
pub fn fixture(relative: &str) -> PathBuf {
    let path = repo_root().join(".fixtures").join(relative);
    assert!(path.is_file(), "missing fixture {}: run scripts/setup.sh", path.display());
    path
}

pub mod modgraph;
