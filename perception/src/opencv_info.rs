//! What the linked OpenCV is: its version and the modules it was built with.

use serde::Serialize;

use crate::error::{OpencvContext, PerceptionError};

#[derive(Debug, Clone, Serialize)]
pub struct OpencvInfo {
    pub version: String,
    pub modules: Vec<String>,
}

pub fn opencv_info() -> Result<OpencvInfo, PerceptionError> {
    let version = opencv::core::get_version_string().context(|| "reading the version".into())?;
    let build = opencv::core::get_build_information().context(|| "reading the build information".into())?;
    Ok(OpencvInfo { version, modules: built_modules(&build) })
}

/// The `To be built:` line of `cv::getBuildInformation()`.
fn built_modules(build_information: &str) -> Vec<String> {
    build_information
        .lines()
        .find_map(|line| line.trim().strip_prefix("To be built:"))
        .map(|list| list.split_whitespace().map(str::to_string).collect())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_module_line() {
        let text = "General configuration for OpenCV 4.6.0\n  OpenCV modules:\n    To be built:   core imgproc objdetect\n    Disabled:   world\n";
        assert_eq!(built_modules(text), ["core", "imgproc", "objdetect"]);
        assert!(built_modules("nothing here").is_empty());
    }

    #[test]
    fn linked_opencv_is_4_6_with_objdetect() {
        let info = opencv_info().expect("opencv_info");
        assert!(info.version.starts_with("4.6"), "{info:?}");
        assert!(info.modules.iter().any(|m| m == "objdetect"), "{info:?}");
    }
}
