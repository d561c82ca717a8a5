//! The study file's `[deployment]` section: how a study's network is secured (TLS, user/password
//! authentication, roles for access control). Only the settings live here; the orchestrator's
//! `net_security` turns them into Zenoh configuration.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeploymentSection {
    /// PEM files; with them every endpoint is `tls/HOST:PORT`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_root_ca_file: Option<PathBuf>,
    /// The router's certificate and key (only the router needs them).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_router_certificate_file: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_router_private_key_file: Option<PathBuf>,
    /// The router's `user:password` lines (Zenoh's dictionary file); never published.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub credentials_file: Option<PathBuf>,
    /// User names per role (see the module docs); with any of them set, the router enforces
    /// access control.
    pub station_users: Vec<String>,
    pub learner_users: Vec<String>,
    pub viewer_users: Vec<String>,
    pub orchestrator_users: Vec<String>,
}

impl DeploymentSection {
    pub fn uses_tls(&self) -> bool {
        self.tls_root_ca_file.is_some()
    }
}
