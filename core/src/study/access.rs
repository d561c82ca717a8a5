//! The router's access control for a study, as Zenoh's `access_control` configuration (JSON5):
//! roles by user name from `[deployment]`, each rule's keys taken from the key space
//! (`keyspace::Stream`), so that a new stream is either in a rule or denied, never spelt twice.
//! `orchestrator::net_security` puts the result into a router's configuration.
//!
//! Roles: `stations` may publish a station's streams and read their policies (and, as workers,
//! answer the orchestrator's commands); a station user bound to stations (`StationUsers::Bound`)
//! only its own stations' streams and its own subjects' policies and registrations; `learners`
//! may read transitions and publish policies; `orchestrators` may read every stream (they record
//! the study), command workers and the learner, and ask for a subject to be forgotten; `viewers`
//! may watch everything except emotion streams (faces are personal data) and training data, and
//! may publish nothing. Every user may watch what viewers watch.

use std::collections::BTreeMap;

use crate::study::Study;
use crate::study::deployment::DeploymentSection;
use crate::wire::keyspace::{KeyError, Stream, StudyKeys};

/// What each station may read: station id to the agents (by their names on the learner, each
/// learner seed's copy) its subjects feed.
pub type StationScopes = BTreeMap<String, Vec<String>>;

#[derive(Debug, thiserror::Error)]
pub enum AccessError {
    #[error("[deployment] station_users: user `{user}` is bound to station `{station}`, which is not in this study")]
    UnknownStation { user: String, station: String },
    #[error("[deployment] station_users: user `{user}` is bound to no station")]
    NoStations { user: String },
    #[error("[deployment] a user name `{0}` that is not 1-64 of A-Z a-z 0-9 _ -")]
    BadUser(String),
    #[error(transparent)]
    Key(#[from] KeyError),
}

/// The scopes of `study`'s stations: each subject's own station, and the worker a subject is
/// pinned to (an orchestrated study flies a subject's sessions under the worker's id).
pub fn station_scopes(study: &Study) -> StationScopes {
    let agents = study.orchestrated_agents();
    let mut scopes = StationScopes::new();
    for s in &study.subjects {
        let names = agents.iter().filter(|a| a.agent == s.agent).map(|a| a.name.clone());
        for station in std::iter::once(&s.station).chain(&s.worker) {
            scopes.entry(station.clone()).or_default().extend(names.clone());
        }
    }
    scopes
}

/// One access-control rule: which messages, in which direction, on which keys.
#[derive(Debug)]
struct AccessRule {
    id: String,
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

const BOTH: &[&str] = &["ingress", "egress"];
const STATION_MESSAGES: &[&str] = &["put", "declare_subscriber", "query", "reply", "liveliness_token"];

/// The rules every role is built from.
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
    let receive: &'static [&'static str] = &["put", "delete", "reply", "liveliness_token"];
    let read: &'static [&'static str] = &["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"];
    let rule = |id: &str, flows, messages, keys| AccessRule { id: id.into(), flows, messages, keys };
    vec![
        rule(
            "watch",
            BOTH,
            &["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
            watched.clone(),
        ),
        rule("watch_receive", &["egress"], receive, watched),
        rule("station", BOTH, STATION_MESSAGES, station),
        rule("station_worker", BOTH, &["declare_queryable", "reply", "liveliness_token"], worker),
        rule("answer_commands", &["egress"], &["query"], commands),
        rule("learner_forget", BOTH, &["declare_queryable", "reply"], vec![keys.forget()]),
        rule("station_watch", BOTH, &["declare_liveliness_subscriber"], all(&[Stream::LearnerAlive])),
        rule(
            "learner",
            BOTH,
            &["put", "declare_subscriber", "declare_queryable", "query", "reply", "liveliness_token"],
            learner,
        ),
        rule("orchestrator_read", BOTH, read, everything.clone()),
        rule("orchestrator_receive", &["egress"], receive, everything),
        rule("orchestrator_command", BOTH, &["put", "query", "reply"], orchestrator_command),
    ]
}

/// A bound station user's own rule: its stations' streams, its subjects' policies and
/// registrations, the clock and its stations' liveliness, nothing of any other station.
fn bound_station_rule(
    keys: &StudyKeys,
    user: &str,
    stations: &[String],
    scopes: &StationScopes,
) -> Result<AccessRule, AccessError> {
    if stations.is_empty() {
        return Err(AccessError::NoStations { user: user.into() });
    }
    let mut own = Vec::new();
    for station in stations {
        let Some(agents) = scopes.get(station) else {
            return Err(AccessError::UnknownStation { user: user.into(), station: station.clone() });
        };
        for stream in Stream::station_streams() {
            own.push(keys.key(stream, station)?);
        }
        own.push(keys.alive("station", station)?);
        for agent in agents {
            own.extend([keys.policy(agent)?, keys.register(agent)?]);
        }
    }
    own.push(keys.clock());
    own.sort();
    own.dedup();
    Ok(AccessRule { id: format!("station_{user}"), flows: BOTH, messages: STATION_MESSAGES, keys: own })
}

/// The router's `access_control` for `study`, or `None` when `[deployment]` names no roles
/// (the router then lets every authenticated client do everything).
pub fn router_acl(
    deployment: &DeploymentSection,
    study: &str,
    scopes: &StationScopes,
) -> Result<Option<String>, AccessError> {
    let d = deployment;
    let station_users = d.station_users.names();
    let all: Vec<String> = station_users
        .iter()
        .chain(&d.learner_users)
        .chain(&d.viewer_users)
        .chain(&d.orchestrator_users)
        .cloned()
        .collect();
    if all.is_empty() {
        return Ok(None);
    }
    if let Some(bad) = all.iter().find(|u| !crate::wire::keyspace::valid_id(u)) {
        return Err(AccessError::BadUser(bad.clone()));
    }
    let keys = StudyKeys::new(study)?;
    let mut rules = access_rules(&keys);
    let names = |names: &[&str]| names.iter().map(|n| (*n).to_string()).collect::<Vec<_>>();
    let worker_rules = ["station_worker", "station_watch", "answer_commands"];
    // A role nobody has is left out: Zenoh refuses a subject with no user names.
    let mut roles: Vec<(String, Vec<String>, Vec<String>)> = vec![
        (
            "stations".into(),
            d.station_users.unbound().to_vec(),
            names(&["station"]).into_iter().chain(names(&worker_rules)).collect(),
        ),
        ("learners".into(), d.learner_users.clone(), names(&["learner", "learner_forget", "answer_commands"])),
        (
            "orchestrators".into(),
            d.orchestrator_users.clone(),
            names(&["orchestrator_read", "orchestrator_receive", "orchestrator_command"]),
        ),
        ("everyone".into(), all.clone(), names(&["watch", "watch_receive"])),
    ];
    for (user, stations) in d.station_users.bound() {
        let rule = bound_station_rule(&keys, user, stations, scopes)?;
        let mut granted = vec![rule.id.clone()];
        granted.extend(names(&worker_rules));
        roles.push((format!("station_user_{user}"), vec![user.clone()], granted));
        rules.push(rule);
    }
    roles.retain(|(_, users, _)| !users.is_empty());
    // Default deny; each role gets what its process does and nothing else; receiving
    // (egress) is granted apart from publishing (ingress).
    let json = |v: &[String]| serde_json::to_string(v).unwrap_or_default();
    let rules = rules.iter().map(AccessRule::json5).collect::<Vec<_>>().join(",\n    ");
    let subjects = roles
        .iter()
        .map(|(id, users, _)| format!("{{ id: \"{id}\", usernames: {} }}", json(users)))
        .collect::<Vec<_>>()
        .join(", ");
    let policies = roles
        .iter()
        .map(|(id, _, rules)| format!("{{ rules: {}, subjects: [\"{id}\"] }}", json(rules)))
        .collect::<Vec<_>>()
        .join(", ");
    Ok(Some(format!(
        "{{\n  enabled: true,\n  default_permission: \"deny\",\n  rules: [\n    {rules},\n  ],\n  subjects: [{subjects}],\n  policies: [{policies}],\n}}"
    )))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::study::deployment::StationUsers;

    fn scopes() -> StationScopes {
        [("st-a".to_string(), vec!["a".to_string()]), ("st-b".to_string(), vec!["b".to_string()])].into()
    }

    #[test]
    fn a_bound_station_user_gets_its_own_stations_keys_and_no_other() {
        let deployment = DeploymentSection {
            station_users: StationUsers::Bound([("lab-a".to_string(), vec!["st-a".to_string()])].into()),
            learner_users: vec!["learner".into()],
            ..DeploymentSection::default()
        };
        let acl = router_acl(&deployment, "s", &scopes()).expect("acl").expect("roles");
        let rule = acl.lines().find(|l| l.contains("id: \"station_lab-a\"")).expect("the user's own rule");
        assert!(rule.contains("blendlab/s/station/st-a/transition"), "{rule}");
        assert!(rule.contains("learner/a/policy") && rule.contains("learner/a/register"), "{rule}");
        assert!(!rule.contains("st-b") && !rule.contains("learner/b/"), "another station's keys: {rule}");
        assert!(!rule.contains('*'), "a bound user's keys are its own, not a wildcard: {rule}");
        assert!(acl.contains("usernames: [\"lab-a\"]"), "{acl}");
        assert!(!acl.contains("{ id: \"stations\""), "no unbound station user, no `stations` role: {acl}");
    }

    #[test]
    fn a_binding_to_a_station_the_study_lacks_is_refused_by_name() {
        let deployment = DeploymentSection {
            station_users: StationUsers::Bound([("lab-a".to_string(), vec!["st-zz".to_string()])].into()),
            ..DeploymentSection::default()
        };
        let e = router_acl(&deployment, "s", &scopes()).expect_err("refused").to_string();
        assert!(e.contains("lab-a") && e.contains("st-zz"), "{e}");
    }

    #[test]
    fn the_list_form_still_lets_one_user_act_as_every_station() {
        let deployment =
            DeploymentSection { station_users: vec!["station".to_string()].into(), ..DeploymentSection::default() };
        let acl = router_acl(&deployment, "s", &scopes()).expect("acl").expect("roles");
        assert!(acl.contains("{ id: \"stations\", usernames: [\"station\"] }"), "{acl}");
        assert!(router_acl(&DeploymentSection::default(), "s", &scopes()).expect("acl").is_none());
    }
}
