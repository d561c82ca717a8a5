//! The wire protocol: every Zenoh key expression and message type blendlab puts on the network.
//!
//! This module is the only place a key is spelled. Everything is rooted at [`ROOT`]; messages
//! are versioned JSON (serde_json). A Python user of Zenoh reads our streams from the table in
//! `ARCHITECTURE.md`, which this module must match.

use serde::{Deserialize, Serialize};

/// Root of every key blendlab publishes under.
pub const ROOT: &str = "blendlab";

/// Version of the message schemas below; bumped on any incompatible change.
pub const PROTOCOL_VERSION: u32 = 1;

/// Keys of the connectivity self-check (`blendlab smoke`, `doctor`), one namespace per run so
/// that two checks on one router never see each other's traffic.
pub mod selfcheck {
    pub fn message_key(run_id: &str) -> String {
        format!("{}/_selfcheck/{run_id}/message", super::ROOT)
    }
    pub fn echo_key(run_id: &str) -> String {
        format!("{}/_selfcheck/{run_id}/echo", super::ROOT)
    }
}

/// Sent by a client, on [`selfcheck::message_key`] and as the payload of a get on
/// [`selfcheck::echo_key`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelfcheckPing {
    pub protocol_version: u32,
    pub run_id: String,
    pub seq: u64,
    pub text: String,
}

/// The queryable's reply on [`selfcheck::echo_key`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelfcheckEcho {
    pub protocol_version: u32,
    pub ping: SelfcheckPing,
    /// Zenoh id of the session that answered.
    pub served_by: String,
}
