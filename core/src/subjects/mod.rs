//! Synthetic subjects: a pilot (from `agents`) and a face (from `perception`) under one name.
//!
//! Profiles are data. A profile file is JSON:
//!
//! ```json
//! { "format_version": 1,
//!   "profiles": [ { "name": "expressive", "description": "...",
//!                   "face": { ...FaceProfile fields... }, "pilot": { ...PilotProfile fields... } } ] }
//! ```
//!
//! Every field of `face` and `pilot` is optional and defaults as documented on
//! `blendlab_faces::synthetic_face::FaceProfile` and `blendlab_agents::pilot::PilotProfile`;
//! unknown fields are errors. `provenance` maps a field (`pilot.reaction_delay_s`) to where its
//! value came from. The built-in six are `core/profiles/subjects.json`.

pub mod baselines;
pub mod error;
pub mod keyboard;
pub mod policy_eval;
pub mod trial;

use std::path::Path;

use blendlab_agents::pilot::PilotProfile;
use blendlab_faces::synthetic_face::FaceProfile;
use serde::{Deserialize, Serialize};

pub const PROFILES_FORMAT_VERSION: u32 = 1;
pub const BUILTIN_PROFILES: &str = include_str!("../../profiles/subjects.json");

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubjectProfile {
    pub name: String,
    #[serde(default)]
    pub description: String,
    #[serde(default)]
    pub face: FaceProfile,
    #[serde(default)]
    pub pilot: PilotProfile,
    /// Where each calibration figure came from: field name (`pilot.skill`, `face.onset_s`, or
    /// `pilot` / `face` for the defaults they take) to a sentence naming the source.
    #[serde(default)]
    pub provenance: std::collections::BTreeMap<String, String>,
    /// One of the separable set: the faces a study's separable median is taken over (named by
    /// the profile, whatever recalibration later does to its AUC).
    #[serde(default)]
    pub separable: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProfileFile {
    format_version: u32,
    profiles: Vec<SubjectProfile>,
}

#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    #[error("{source_name}: {reason}")]
    Invalid { source_name: String, reason: String },
}

/// Parses a profile file; `source_name` names it in errors.
pub fn parse_profiles(text: &str, source_name: &str) -> Result<Vec<SubjectProfile>, ProfileError> {
    let bad = |reason: String| ProfileError::Invalid { source_name: source_name.into(), reason };
    let file: ProfileFile = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
    if file.format_version != PROFILES_FORMAT_VERSION {
        return Err(bad(format!(
            "format_version {} (this build reads {PROFILES_FORMAT_VERSION})",
            file.format_version
        )));
    }
    if file.profiles.is_empty() {
        return Err(bad("no profiles".into()));
    }
    let mut profiles = file.profiles;
    for (i, p) in profiles.iter_mut().enumerate() {
        if p.name.trim().is_empty() {
            return Err(bad(format!("profile {i} has no name")));
        }
        p.face.name = p.name.clone();
        p.face.validate().map_err(|e| bad(e.to_string()))?;
        p.pilot.validate().map_err(|e| bad(format!("profile `{}`: {e}", p.name)))?;
    }
    let mut names: Vec<&str> = profiles.iter().map(|p| p.name.as_str()).collect();
    names.sort_unstable();
    if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
        return Err(bad(format!("profile `{}` appears twice", w[0])));
    }
    Ok(profiles)
}

pub fn builtin_profiles() -> Result<Vec<SubjectProfile>, ProfileError> {
    parse_profiles(BUILTIN_PROFILES, "built-in profiles")
}

pub fn load_profiles(path: &Path) -> Result<Vec<SubjectProfile>, ProfileError> {
    let text = std::fs::read_to_string(path).map_err(|e| ProfileError::Invalid {
        source_name: path.display().to_string(),
        reason: format!("cannot read: {e}"),
    })?;
    parse_profiles(&text, &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_builtin_six_load_and_bad_files_name_the_problem() {
        let profiles = builtin_profiles().expect("built-in");
        assert_eq!(profiles.len(), 6);
        let err =
            parse_profiles(r#"{"format_version": 1, "profiles": [{"name": "a", "face": {"noise": 1}}]}"#, "f.json")
                .expect_err("unknown field");
        assert!(err.to_string().contains("f.json") && err.to_string().contains("noise"), "{err}");
        let err = parse_profiles(r#"{"format_version": 1, "profiles": [{"name": "a"}, {"name": "a"}]}"#, "f.json")
            .expect_err("twice");
        assert!(err.to_string().contains("`a` appears twice"), "{err}");
        let err =
            parse_profiles(r#"{"format_version": 1, "profiles": [{"name": "b", "pilot": {"skill": 2}}]}"#, "f.json")
                .expect_err("skill");
        assert!(err.to_string().contains("skill"), "{err}");
    }
}

#[cfg(test)]
mod separability_tests {
    use blendlab_faces::separability::face_separability;

    #[test]
    fn the_builtin_faces_span_easy_to_hard() {
        let aucs: Vec<f64> = super::builtin_profiles()
            .expect("profiles")
            .iter()
            .map(|p| face_separability(&p.face, 3.0, 0.0, 20.0, 0).expect("auc").auc)
            .collect();
        assert!(aucs.iter().any(|a| *a > 0.95), "an easy face: {aucs:?}");
        assert!(aucs.iter().any(|a| *a < 0.75), "a hard face: {aucs:?}");
    }
}
