//! TLS, user/password authentication and access control for a study's Zenoh network, from the
//! study file's `[deployment]` settings (`studies/secure-example.toml` is a shipped example).
//!
//! Roles are by user name: `stations` may publish a station's streams and read their policies
//! (and, as workers, answer the orchestrator's commands); `learners` may read transitions and
//! publish policies; `orchestrators` may read every stream (they record the study), command
//! workers and the learner, and ask for a subject to be forgotten; `viewers` may watch
//! everything except emotion streams (faces are personal data) and may publish nothing. Every other user is
//! refused by the router's authentication; a client without credentials cannot even connect.

use std::path::Path;

use crate::net::NetError;

use blendlab_core::deployment::DeploymentSection;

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
pub fn install_crypto_provider() {
    let _ = rustls::crypto::aws_lc_rs::default_provider().install_default();
}

fn set(config: &mut zenoh::Config, key: &str, json5: &str) -> Result<(), NetError> {
    config.insert_json5(key, json5).map_err(|e| NetError::Config { key: key.to_string(), message: e.to_string() })
}

fn path_json(path: &Path) -> String {
    serde_json::to_string(&path.display().to_string()).unwrap_or_default()
}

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

/// Secures a router configuration (from `net::router_config`) for `study`.
pub fn secure_router(deployment: &DeploymentSection, config: &mut zenoh::Config, study: &str) -> Result<(), NetError> {
    let d = deployment;
    tls(d, config, true)?;
    if let Some(dictionary) = &d.credentials_file {
        set(config, "transport/auth/usrpwd/dictionary_file", &path_json(dictionary))?;
    }
    if d.station_users.is_empty()
        && d.learner_users.is_empty()
        && d.viewer_users.is_empty()
        && d.orchestrator_users.is_empty()
    {
        return Ok(());
    }
    let root = format!("{}/{study}", blendlab_core::protocol::ROOT);
    let all: Vec<String> = d
        .station_users
        .iter()
        .chain(&d.learner_users)
        .chain(&d.viewer_users)
        .chain(&d.orchestrator_users)
        .cloned()
        .collect();
    // A role nobody has is left out: Zenoh refuses a subject with no user names.
    let rule_names = |names: &[&str]| names.iter().map(|n| (*n).to_string()).collect::<Vec<_>>();
    let roles: Vec<(&str, &[String], Vec<String>)> = [
        (
            "stations",
            &d.station_users[..],
            rule_names(&["station", "station_worker", "station_watch", "answer_commands"]),
        ),
        ("learners", &d.learner_users[..], rule_names(&["learner", "learner_forget", "answer_commands"])),
        (
            "orchestrators",
            &d.orchestrator_users[..],
            rule_names(&["orchestrator_read", "orchestrator_receive", "orchestrator_command"]),
        ),
        ("everyone", &all[..], rule_names(&["watch", "watch_receive"])),
    ]
    .into_iter()
    .filter(|(_, users, _)| !users.is_empty())
    .collect();
    // Default deny; each role gets what its process does and nothing else; receiving
    // (egress) is granted apart from publishing (ingress).
    let users = |u: &[String]| serde_json::to_string(u).unwrap_or_default();
    let acl = format!(
        r#"{{
  enabled: true,
  default_permission: "deny",
  rules: [
    {{ id: "watch", permission: "allow", flows: ["ingress", "egress"],
       messages: ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
       key_exprs: ["{root}/station/*/state", "{root}/station/*/decision", "{root}/station/*/status", "{root}/station/*/clock",
                   "{root}/learner/*/status", "{root}/alive/**", "{root}/clock"] }},
    {{ id: "watch_receive", permission: "allow", flows: ["egress"],
       messages: ["put", "delete", "reply", "liveliness_token"],
       key_exprs: ["{root}/station/*/state", "{root}/station/*/decision", "{root}/station/*/status", "{root}/station/*/clock",
                   "{root}/learner/*/status", "{root}/alive/**", "{root}/clock"] }},
    {{ id: "station", permission: "allow", flows: ["ingress", "egress"],
       messages: ["put", "declare_subscriber", "query", "reply", "liveliness_token"],
       key_exprs: ["{root}/station/**", "{root}/learner/*/policy", "{root}/learner/*/register", "{root}/clock", "{root}/alive/station/*"] }},
    {{ id: "station_worker", permission: "allow", flows: ["ingress", "egress"],
       messages: ["declare_queryable", "reply", "liveliness_token"],
       key_exprs: ["{root}/worker/*/command", "{root}/forget", "{root}/alive/worker/*"] }},
    {{ id: "answer_commands", permission: "allow", flows: ["egress"], messages: ["query"],
       key_exprs: ["{root}/worker/*/command", "{root}/forget"] }},
    {{ id: "learner_forget", permission: "allow", flows: ["ingress", "egress"],
       messages: ["declare_queryable", "reply"], key_exprs: ["{root}/forget"] }},
    {{ id: "station_watch", permission: "allow", flows: ["ingress", "egress"],
       messages: ["declare_liveliness_subscriber"], key_exprs: ["{root}/alive/learner/*"] }},
    {{ id: "learner", permission: "allow", flows: ["ingress", "egress"],
       messages: ["put", "declare_subscriber", "declare_queryable", "query", "reply", "liveliness_token"],
       key_exprs: ["{root}/station/*/transition", "{root}/station/*/status", "{root}/station/*/ack", "{root}/learner/**",
                   "{root}/control/learner", "{root}/clock", "{root}/alive/learner/*"] }},
    {{ id: "orchestrator_read", permission: "allow", flows: ["ingress", "egress"],
       messages: ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
       key_exprs: ["{root}/station/**", "{root}/learner/**", "{root}/alive/**"] }},
    {{ id: "orchestrator_receive", permission: "allow", flows: ["egress"],
       messages: ["put", "delete", "reply", "liveliness_token"],
       key_exprs: ["{root}/station/**", "{root}/learner/**", "{root}/alive/**"] }},
    {{ id: "orchestrator_command", permission: "allow", flows: ["ingress", "egress"],
       messages: ["put", "query", "reply"],
       key_exprs: ["{root}/worker/*/command", "{root}/forget", "{root}/control/learner", "{root}/clock"] }},
  ],
  subjects: [{subjects}],
  policies: [{policies}],
}}"#,
        subjects = roles
            .iter()
            .map(|(id, u, _)| format!("{{ id: \"{id}\", usernames: {} }}", users(u)))
            .collect::<Vec<_>>()
            .join(", "),
        policies = roles
            .iter()
            .map(|(id, _, rules)| format!("{{ rules: {}, subjects: [\"{id}\"] }}", users(rules)))
            .collect::<Vec<_>>()
            .join(", "),
    );
    set(config, "access_control", &acl)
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
