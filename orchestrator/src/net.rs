//! Zenoh session configuration. Every session blendlab opens is built here, so that scouting,
//! timestamping and timeouts are the same everywhere.

use std::net::{Ipv4Addr, TcpListener};
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("zenoh configuration `{key}`: {message}")]
    Config { key: String, message: String },
    #[error("{context}: {message}")]
    Zenoh { context: String, message: String },
    #[error("timed out after {waited:?} waiting for {what}")]
    Timeout { what: String, waited: Duration },
    #[error("message on `{key}` is not valid: {message}")]
    BadMessage { key: String, message: String },
    #[error("no free TCP port on 127.0.0.1: {0}")]
    NoFreePort(std::io::Error),
}

pub(crate) fn zenoh_err(context: impl Into<String>) -> impl FnOnce(zenoh::Error) -> NetError {
    let context = context.into();
    // Zenoh appends the source location of the error (" at /path/file.rs:388."), which tells a
    // researcher nothing; keep the sentence.
    move |e| {
        let text = e.to_string();
        let message = text.split(" at /").next().unwrap_or(&text).trim_end_matches('.').to_string();
        NetError::Zenoh { context, message }
    }
}

fn set(config: &mut zenoh::Config, key: &str, json5: &str) -> Result<(), NetError> {
    config.insert_json5(key, json5).map_err(|e| NetError::Config { key: key.to_string(), message: e.to_string() })
}

fn endpoints_json(endpoints: &[String]) -> String {
    serde_json::to_string(endpoints).unwrap_or_else(|_| "[]".into())
}

/// Common to every mode: no multicast scouting (studies name their routers; multicast would let
/// two studies on one LAN find each other), timestamped samples (streams are ordered by them) and
/// no shared memory.
fn base(mode: &str) -> Result<zenoh::Config, NetError> {
    let mut config = zenoh::Config::default();
    set(&mut config, "mode", &format!("\"{mode}\""))?;
    set(&mut config, "scouting/multicast/enabled", "false")?;
    set(&mut config, "timestamping/enabled", "true")?;
    // Zenoh's shared memory carries messages over 3 KB between sessions of one machine through a
    // pool; policy frames took that path and their delivery p99 was 30-45 ms against 5-10 over
    // plain TCP (`study bench --stations 64`). Stations and learners of a study are on machines of
    // their own, where it never applies.
    set(&mut config, "transport/shared_memory/enabled", "false")?;
    Ok(config)
}

/// A router listening on `listen` (for example `tcp/127.0.0.1:7447`).
pub fn router_config(listen: &[String]) -> Result<zenoh::Config, NetError> {
    let mut config = base("router")?;
    set(&mut config, "listen/endpoints", &endpoints_json(listen))?;
    Ok(config)
}

/// A client of the routers at `connect`; opening fails after `timeout` if none answers.
pub fn client_config(connect: &[String], timeout: Duration) -> Result<zenoh::Config, NetError> {
    let mut config = base("client")?;
    set(&mut config, "connect/endpoints", &endpoints_json(connect))?;
    set(&mut config, "connect/timeout_ms", &timeout.as_millis().to_string())?;
    set(&mut config, "connect/exit_on_failure", "true")?;
    Ok(config)
}

/// A peer that neither listens nor connects: the one session of a study run in one process
/// (stations, learner and recorders meet inside it, and nothing outside can reach it).
pub fn local_config() -> Result<zenoh::Config, NetError> {
    let mut config = base("peer")?;
    set(&mut config, "listen/endpoints", "[]")?;
    set(&mut config, "connect/endpoints", "[]")?;
    set(&mut config, "scouting/gossip/enabled", "false")?;
    Ok(config)
}

/// A TCP port on 127.0.0.1 that was free a moment ago. Another process may take it before we
/// bind it again; callers that can retry should.
/// The Zenoh priority of a stream's puts, from its lane in the key table.
pub fn priority(stream: blendlab_core::wire::keyspace::Stream) -> zenoh::qos::Priority {
    use blendlab_core::wire::keyspace::Lane;
    match stream.spec().lane {
        Lane::Loop => zenoh::qos::Priority::DataHigh,
        Lane::Control => zenoh::qos::Priority::Data,
        Lane::View => zenoh::qos::Priority::DataLow,
    }
}

pub fn free_local_port() -> Result<u16, NetError> {
    let listener = TcpListener::bind((Ipv4Addr::LOCALHOST, 0)).map_err(NetError::NoFreePort)?;
    Ok(listener.local_addr().map_err(NetError::NoFreePort)?.port())
}

pub fn tcp_endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}
