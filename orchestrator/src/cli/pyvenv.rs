//! Virtualenvs for the Python baselines the benches run side by side (Gymnasium,
//! Stable-Baselines3), created from PyPI on first use and left in place for the next run.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context as _, bail};

use super::spinner;

/// The venv's python, after making sure `requirements` are installed in it. A marker file
/// records what was installed, so a second run with the same requirements costs nothing and a
/// changed list installs again.
pub fn ensure(venv: &Path, requirements: &[&str], show: bool) -> anyhow::Result<PathBuf> {
    let python = venv.join("bin/python");
    let marker = venv.join(".blendlab-requirements");
    let wanted = requirements.join("\n");
    if python.is_file() && std::fs::read_to_string(&marker).is_ok_and(|have| have == wanted) {
        return Ok(python);
    }
    let spin = spinner(show, &format!("creating a virtualenv in {}", venv.display()));
    if !python.is_file() {
        let status =
            Command::new("python3").arg("-m").arg("venv").arg(venv).status().context("running python3 -m venv")?;
        if !status.success() {
            bail!("python3 -m venv {} failed", venv.display());
        }
    }
    spin.set_message(format!("pip install {}", requirements.join(" ")));
    let out = Command::new(&python)
        .args(["-m", "pip", "install", "--disable-pip-version-check", "-q"])
        .args(requirements)
        .output()
        .context("running pip")?;
    spin.finish_and_clear();
    if !out.status.success() {
        bail!(
            "pip install {} into {} failed (is PyPI reachable?): {}",
            requirements.join(" "),
            venv.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    std::fs::write(&marker, wanted).with_context(|| format!("writing {}", marker.display()))?;
    Ok(python)
}

/// Runs `script` with `args` in the venv and parses the JSON it prints.
pub fn run_json(python: &Path, script: &str, args: &[String], what: &str) -> anyhow::Result<serde_json::Value> {
    let out =
        Command::new(python).arg("-c").arg(script).args(args).output().with_context(|| format!("running {what}"))?;
    if !out.status.success() {
        bail!("{what} failed: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    serde_json::from_slice(&out.stdout).with_context(|| format!("reading the output of {what}"))
}
