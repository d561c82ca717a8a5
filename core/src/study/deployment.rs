//! The study file's `[deployment]` section: how a study's network is secured (TLS, user/password
//! authentication, roles for access control). Only the settings live here; the orchestrator's
//! `net_security` turns them into Zenoh configuration.

use std::collections::BTreeMap;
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
    /// User names per role (see `access`); with any of them set, the router enforces access
    /// control. Station users are a list (each may act as any station of the study) or a table
    /// binding each user to the stations it may act as.
    pub station_users: StationUsers,
    pub learner_users: Vec<String>,
    pub viewer_users: Vec<String>,
    pub orchestrator_users: Vec<String>,
}

impl DeploymentSection {
    pub fn uses_tls(&self) -> bool {
        self.tls_root_ca_file.is_some()
    }
}

/// Who may act as a station. `station_users = ["station"]`: one credential for every station
/// (a single-site study). `station_users = { lab-a = ["st-p01"], lab-b = ["st-p02"] }`: each user
/// may publish only its own stations' streams and read only its own subjects' policies.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum StationUsers {
    AnyStation(Vec<String>),
    Bound(BTreeMap<String, Vec<String>>),
}

impl Default for StationUsers {
    fn default() -> Self {
        Self::AnyStation(Vec::new())
    }
}

impl From<Vec<String>> for StationUsers {
    fn from(users: Vec<String>) -> Self {
        Self::AnyStation(users)
    }
}

impl StationUsers {
    /// Every station user's name.
    pub fn names(&self) -> Vec<String> {
        match self {
            Self::AnyStation(users) => users.clone(),
            Self::Bound(bound) => bound.keys().cloned().collect(),
        }
    }

    pub fn is_empty(&self) -> bool {
        match self {
            Self::AnyStation(users) => users.is_empty(),
            Self::Bound(bound) => bound.is_empty(),
        }
    }

    /// The users that may act as any station.
    pub fn unbound(&self) -> &[String] {
        match self {
            Self::AnyStation(users) => users,
            Self::Bound(_) => &[],
        }
    }

    /// Each bound user and its stations.
    pub fn bound(&self) -> impl Iterator<Item = (&String, &Vec<String>)> {
        let bound = match self {
            Self::AnyStation(_) => None,
            Self::Bound(bound) => Some(bound),
        };
        bound.into_iter().flatten()
    }
}
