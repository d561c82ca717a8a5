//! TLS, user/password authentication and access control for a study's Zenoh network, from the
//! study file's `[deployment]` settings (`studies/secure-example.toml` is a shipped example).
//!
//! Who may do what (the access-control rules) is `blendlab_core::study::access`; this module puts it,
//! TLS and authentication into Zenoh's configuration.

use std::path::Path;

use crate::net::NetError;

use blendlab_core::study::access::{StationScopes, router_acl};
use blendlab_core::study::deployment::DeploymentSection;

/// A client's credentials, read from a file of one `user:password` line.
#[derive(Clone, PartialEq, Eq)]
pub struct Credentials {
    pub user: String,
    password: String,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Credentials").field("user", &self.user).finish_non_exhaustive()
    }
}

impl Credentials {
    pub fn new(user: &str, password: &str) -> Self {
        Self { user: user.into(), password: password.into() }
    }

    pub fn from_file(path: &Path) -> Result<Self, NetError> {
        let bad = |message: String| NetError::Config { key: path.display().to_string(), message };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let line = text.lines().find(|l| !l.trim().is_empty()).ok_or_else(|| bad("empty".into()))?;
        let (user, password) =
            line.trim().split_once(':').ok_or_else(|| bad("expected one `user:password` line".into()))?;
        Ok(Self::new(user, password))
    }
}

/// rustls needs one process-wide crypto provider before any TLS; the dependency tree has two.
#[cfg(feature = "tls")]
fn install_crypto_provider() {
    let _ = rustls::crypto::aws_lc_rs::default_provider().install_default();
}

fn set(config: &mut zenoh::Config, key: &str, json5: &str) -> Result<(), NetError> {
    config.insert_json5(key, json5).map_err(|e| NetError::Config { key: key.to_string(), message: e.to_string() })
}

fn path_json(path: &Path) -> String {
    serde_json::to_string(&path.display().to_string()).unwrap_or_default()
}

#[cfg(not(feature = "tls"))]
fn tls(deployment: &DeploymentSection, _: &mut zenoh::Config, _: bool) -> Result<(), NetError> {
    match &deployment.tls_root_ca_file {
        None => Ok(()),
        Some(_) => Err(NetError::Config {
            key: "deployment.tls_root_ca_file".into(),
            message: "this blendlab was built without TLS (the orchestrator's `tls` feature, which \
                      `scripts/demo.sh` leaves out): build it with default features"
                .into(),
        }),
    }
}

#[cfg(feature = "tls")]
fn tls(deployment: &DeploymentSection, config: &mut zenoh::Config, router: bool) -> Result<(), NetError> {
    let Some(ca) = &deployment.tls_root_ca_file else { return Ok(()) };
    install_crypto_provider();
    set(config, "transport/link/tls/root_ca_certificate", &path_json(ca))?;
    if router {
        let (Some(cert), Some(key)) =
            (&deployment.tls_router_certificate_file, &deployment.tls_router_private_key_file)
        else {
            return Err(NetError::Config {
                key: "deployment".into(),
                message: "a TLS router needs tls_router_certificate_file and tls_router_private_key_file".into(),
            });
        };
        set(config, "transport/link/tls/listen_certificate", &path_json(cert))?;
        set(config, "transport/link/tls/listen_private_key", &path_json(key))?;
    }
    Ok(())
}

/// Secures a router configuration (from `net::router_config`) for `study`, whose stations may
/// read what `scopes` says (`access::station_scopes`).
pub fn secure_router(
    deployment: &DeploymentSection,
    config: &mut zenoh::Config,
    study: &str,
    scopes: &StationScopes,
) -> Result<(), NetError> {
    tls(deployment, config, true)?;
    if let Some(dictionary) = &deployment.credentials_file {
        set(config, "transport/auth/usrpwd/dictionary_file", &path_json(dictionary))?;
    }
    let acl = router_acl(deployment, study, scopes)
        .map_err(|e| NetError::Config { key: "deployment".into(), message: e.to_string() })?;
    match acl {
        Some(acl) => set(config, "access_control", &acl),
        None => Ok(()),
    }
}

/// Secures a client configuration (from `net::client_config`) with `credentials`.
pub fn secure_client(
    deployment: &DeploymentSection,
    config: &mut zenoh::Config,
    credentials: Option<&Credentials>,
) -> Result<(), NetError> {
    tls(deployment, config, false)?;
    if let Some(c) = credentials {
        set(config, "transport/auth/usrpwd/user", &serde_json::to_string(&c.user).unwrap_or_default())?;
        set(config, "transport/auth/usrpwd/password", &serde_json::to_string(&c.password).unwrap_or_default())?;
    }
    Ok(())
}
