//! The Rerun bridge's place in a binary built without the `viz` feature (`scripts/demo.sh`'s
//! lean build): the same names as `viz.rs`, each refusing with what to build instead, before a
//! study starts, so that `--viz` on such a binary never runs a study that records nothing.

use std::path::Path;

use blendlab_core::study::Study;

use super::NOT_BUILT;

#[derive(Debug, thiserror::Error)]
pub enum VizError {
    #[error("{NOT_BUILT}")]
    NotBuilt,
}

#[derive(Debug)]
pub enum VizBridge {}

impl VizBridge {
    pub fn start(
        _session: &zenoh::Session,
        _study: &Study,
        _rrd: &Path,
        _viewer: Option<&str>,
    ) -> Result<Self, VizError> {
        Err(VizError::NotBuilt)
    }

    pub fn finish(self) {
        match self {}
    }
}

pub fn save_blueprint(_study: &Study, _path: &Path) -> Result<(), VizError> {
    Err(VizError::NotBuilt)
}
