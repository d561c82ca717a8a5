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
use blendlab_core::keyspace::{Stream, StudyKeys};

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
    let keys = StudyKeys::new(study).map_err(|e| NetError::Config { key: "study".into(), message: e.to_string() })?;
    let rules = access_rules(&keys).iter().map(AccessRule::json5).collect::<Vec<_>>().join(",\n    ");
    let acl = format!(
        r#"{{
  enabled: true,
  default_permission: "deny",
  rules: [
    {rules},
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

/// One access-control rule: which messages, in which direction, on which keys.
struct AccessRule {
    id: &'static str,
    flows: &'static [&'static str],
    messages: &'static [&'static str],
    keys: Vec<String>,
}

impl AccessRule {
    fn json5(&self) -> String {
        let list = |items: &[&str]| serde_json::to_string(items).unwrap_or_default();
        let keys: Vec<&str> = self.keys.iter().map(String::as_str).collect();
        format!(
            "{{ id: \"{}\", permission: \"allow\", flows: {}, messages: {}, key_exprs: {} }}",
            self.id,
            list(self.flows),
            list(self.messages),
            list(&keys)
        )
    }
}

/// The rules every role is built from, their keys taken from the key space (`Stream`), so that
/// a new stream is either in a rule or denied, never spelt twice.
fn access_rules(keys: &StudyKeys) -> Vec<AccessRule> {
    let all = |streams: &[Stream]| streams.iter().map(|s| keys.all(*s)).collect::<Vec<_>>();
    let station_streams: Vec<Stream> = Stream::station_streams().collect();
    let learner_streams = [Stream::Policy, Stream::LearnerStatus, Stream::Register];
    let alive = [Stream::StationAlive, Stream::LearnerAlive, Stream::WorkerAlive];
    let control_learner = keys.control("learner").unwrap_or_default();
    // Viewers see the game, the decisions and the learner, never a face (emotion) or the
    // training data (transitions).
    let mut watched = all(&[Stream::GameState, Stream::Decision, Stream::StationStatus, Stream::StationClock]);
    watched.extend(all(&[Stream::LearnerStatus]));
    watched.extend(all(&alive));
    watched.push(keys.clock());
    let mut station = all(&station_streams);
    station.extend(all(&[Stream::Policy, Stream::Register]));
    station.push(keys.clock());
    station.extend(all(&[Stream::StationAlive]));
    let mut learner = all(&[Stream::Transition, Stream::StationStatus, Stream::Ack]);
    learner.extend(all(&learner_streams));
    learner.extend([control_learner.clone(), keys.clock()]);
    learner.extend(all(&[Stream::LearnerAlive]));
    let mut everything = all(&station_streams);
    everything.extend(all(&learner_streams));
    everything.extend(all(&alive));
    let commands = vec![keys.all(Stream::WorkerCommand), keys.forget()];
    let mut orchestrator_command = commands.clone();
    orchestrator_command.extend([control_learner, keys.clock()]);
    let mut worker = commands.clone();
    worker.extend(all(&[Stream::WorkerAlive]));
    let both: &'static [&'static str] = &["ingress", "egress"];
    let receive: &'static [&'static str] = &["put", "delete", "reply", "liveliness_token"];
    let read: &'static [&'static str] = &["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"];
    vec![
        AccessRule {
            id: "watch",
            flows: both,
            messages: &["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
            keys: watched.clone(),
        },
        AccessRule { id: "watch_receive", flows: &["egress"], messages: receive, keys: watched },
        AccessRule {
            id: "station",
            flows: both,
            messages: &["put", "declare_subscriber", "query", "reply", "liveliness_token"],
            keys: station,
        },
        AccessRule {
            id: "station_worker",
            flows: both,
            messages: &["declare_queryable", "reply", "liveliness_token"],
            keys: worker,
        },
        AccessRule { id: "answer_commands", flows: &["egress"], messages: &["query"], keys: commands },
        AccessRule {
            id: "learner_forget",
            flows: both,
            messages: &["declare_queryable", "reply"],
            keys: vec![keys.forget()],
        },
        AccessRule {
            id: "station_watch",
            flows: both,
            messages: &["declare_liveliness_subscriber"],
            keys: all(&[Stream::LearnerAlive]),
        },
        AccessRule {
            id: "learner",
            flows: both,
            messages: &["put", "declare_subscriber", "declare_queryable", "query", "reply", "liveliness_token"],
            keys: learner,
        },
        AccessRule { id: "orchestrator_read", flows: both, messages: read, keys: everything.clone() },
        AccessRule { id: "orchestrator_receive", flows: &["egress"], messages: receive, keys: everything },
        AccessRule {
            id: "orchestrator_command",
            flows: both,
            messages: &["put", "query", "reply"],
            keys: orchestrator_command,
        },
    ]
}
