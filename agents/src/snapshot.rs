//! Policy snapshots: the actor alone, versioned, as bytes for shipping to stations.
//!
//! Layout, readable without blendlab (numpy: `frombuffer(data, '<f4', offset=8+n)`):
//! `b"BLPS"`, a little-endian u32 `n`, `n` bytes of JSON header ([`SnapshotHeader`]), then every
//! tensor as little-endian f32 in the header's order.

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn};

use blendlab_env::rng::Rng;

use crate::nets::normal;
use crate::sac::{ActionSpace, Actor, Sac};

pub const SNAPSHOT_MAGIC: &[u8; 4] = b"BLPS";
pub const SNAPSHOT_FORMAT_VERSION: u32 = 1;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SnapshotError {
    #[error("policy snapshot: {0}")]
    Malformed(String),
    #[error("policy snapshot of a {got_obs}->{got_act} network, a {want_obs}->{want_act} one was expected")]
    Dimensions { got_obs: usize, got_act: usize, want_obs: usize, want_act: usize },
    #[error("observation has {got} values, the policy takes {want}")]
    Observation { got: usize, want: usize },
    #[error(transparent)]
    Numerics(#[from] crate::numerics::NumericsError),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TensorEntry {
    pub name: String,
    pub shape: Vec<i64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SnapshotHeader {
    pub format_version: u32,
    pub kind: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: Vec<i64>,
    /// The learner's policy version (its gradient steps when the snapshot was taken).
    pub policy_version: u64,
    /// `discrete` or `continuous` where the kind has both (A2C policies).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_space: Option<String>,
    pub tensors: Vec<TensorEntry>,
}

/// Widest hidden layer and deepest network a snapshot may describe: a header from the network is
/// checked before any tensor is allocated for it.
pub const MAX_HIDDEN_UNITS: i64 = 4096;
pub const MAX_HIDDEN_LAYERS: usize = 8;

/// Refuses a snapshot whose network is not `obs_dim -> act_dim`, or whose hidden layers could
/// not be built (libtorch panics on a zero-width layer; a huge one would exhaust memory).
pub fn check_dimensions(header: &SnapshotHeader, obs_dim: usize, act_dim: usize) -> Result<(), SnapshotError> {
    if header.hidden.len() > MAX_HIDDEN_LAYERS || header.hidden.iter().any(|h| !(1..=MAX_HIDDEN_UNITS).contains(h)) {
        return Err(SnapshotError::Malformed(format!(
            "hidden layers {:?}: at most {MAX_HIDDEN_LAYERS} layers of 1-{MAX_HIDDEN_UNITS} units",
            header.hidden
        )));
    }
    if (header.obs_dim, header.act_dim) != (obs_dim, act_dim) {
        return Err(SnapshotError::Dimensions {
            got_obs: header.obs_dim,
            got_act: header.act_dim,
            want_obs: obs_dim,
            want_act: act_dim,
        });
    }
    Ok(())
}

impl SnapshotHeader {
    /// A header for `kind` over `tensors` (names and shapes filled in from them).
    pub fn new(kind: &str, obs_dim: usize, act_dim: usize, hidden: &[i64], policy_version: u64) -> Self {
        Self {
            format_version: SNAPSHOT_FORMAT_VERSION,
            kind: kind.into(),
            obs_dim,
            act_dim,
            hidden: hidden.to_vec(),
            policy_version,
            action_space: None,
            tensors: Vec::new(),
        }
    }
}

/// The tensors of `vs` whose names `keep` accepts, sorted by name (the snapshot order).
pub fn named_variables(vs: &nn::VarStore, keep: impl Fn(&str) -> bool) -> Vec<(String, Tensor)> {
    let mut out: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(name, _)| keep(name)).collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// Serialises `tensors` under `header` (whose tensor list is replaced by theirs).
pub fn encode_snapshot(mut header: SnapshotHeader, tensors: &[(String, Tensor)]) -> Vec<u8> {
    header.tensors = tensors.iter().map(|(name, t)| TensorEntry { name: name.clone(), shape: t.size() }).collect();
    let json = serde_json::to_vec(&header).unwrap_or_default();
    let count: usize = tensors.iter().map(|(_, t)| t.numel()).sum();
    let mut out = Vec::with_capacity(8 + json.len() + 4 * count);
    out.extend_from_slice(SNAPSHOT_MAGIC);
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    for (_, tensor) in tensors {
        let values = Vec::<f32>::try_from(tensor.detach().to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1))
            .unwrap_or_default();
        for v in values {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Parses a snapshot of `kind`; returns its header and its tensors (on the CPU).
pub fn decode_snapshot(bytes: &[u8], kind: &str) -> Result<(SnapshotHeader, Vec<(String, Tensor)>), SnapshotError> {
    crate::numerics::ensure()?;
    let bad = |m: String| SnapshotError::Malformed(m);
    if bytes.len() < 8 || &bytes[..4] != SNAPSHOT_MAGIC {
        return Err(bad("does not start with BLPS".into()));
    }
    let n = u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]) as usize;
    let json = bytes.get(8..8 + n).ok_or_else(|| bad(format!("header of {n} bytes runs past the end")))?;
    let header: SnapshotHeader = serde_json::from_slice(json).map_err(|e| bad(format!("header: {e}")))?;
    if header.format_version != SNAPSHOT_FORMAT_VERSION || header.kind != kind {
        return Err(bad(format!(
            "a `{}` snapshot of format {}, not {kind} {SNAPSHOT_FORMAT_VERSION}",
            header.kind, header.format_version
        )));
    }
    let mut data = &bytes[8 + n..];
    let mut tensors = Vec::with_capacity(header.tensors.len());
    for entry in &header.tensors {
        let count =
            entry.shape.iter().try_fold(1_usize, |acc, &d| usize::try_from(d).ok().and_then(|d| acc.checked_mul(d)));
        let count = count.ok_or_else(|| bad(format!("`{}` has an impossible shape {:?}", entry.name, entry.shape)))?;
        let raw = data.get(..4 * count).ok_or_else(|| bad(format!("data ends inside `{}`", entry.name)))?;
        let values: Vec<f32> = raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        if values.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("`{}` holds values that are not finite", entry.name)));
        }
        tensors.push((entry.name.clone(), Tensor::from_slice(&values).view(entry.shape.as_slice())));
        data = &data[4 * count..];
    }
    if !data.is_empty() {
        return Err(bad(format!("{} bytes after the last tensor", data.len())));
    }
    Ok((header, tensors))
}

/// Copies decoded `tensors` into `targets` (name -> variable): the two sets of names must be
/// the same and every shape must match.
pub fn load_into(targets: &[(String, Tensor)], tensors: &[(String, Tensor)]) -> Result<(), SnapshotError> {
    let bad = |m: String| SnapshotError::Malformed(m);
    if targets.len() != tensors.len() {
        return Err(bad(format!("{} tensors, the network has {}", tensors.len(), targets.len())));
    }
    tch::no_grad(|| {
        for (name, value) in tensors {
            let (_, var) =
                targets.iter().find(|(n, _)| n == name).ok_or_else(|| bad(format!("unknown tensor `{name}`")))?;
            if var.size() != value.size() {
                return Err(bad(format!("`{name}` has shape {:?}, {:?} expected", value.size(), var.size())));
            }
            let mut var = var.shallow_clone();
            var.copy_(&value.to_device(var.device()));
        }
        Ok(())
    })
}

impl Sac {
    /// The actor as a snapshot, tagged with the number of gradient steps behind it.
    pub fn policy_snapshot(&self) -> Vec<u8> {
        let c = self.config();
        let mut header = SnapshotHeader::new("sac-actor", c.obs_dim, c.act_dim, &c.hidden, self.gradient_steps());
        if c.action_space == ActionSpace::Binary {
            header.action_space = Some(BINARY.into());
        }
        encode_snapshot(header, &named_variables(self.parts().actor_vs, |_| true))
    }
}

/// A SAC actor's `action_space` in its snapshot header when it chooses between -1 and +1 (a
/// continuous actor's header names none).
const BINARY: &str = "binary";

/// A deployed policy: the deterministic actor of a snapshot.
#[derive(Debug)]
pub struct Policy {
    header: SnapshotHeader,
    _vs: nn::VarStore,
    actor: Actor,
    action_space: ActionSpace,
    device: Device,
}

impl Policy {
    /// Reads a snapshot; it must be of an `obs_dim -> act_dim` actor.
    pub fn from_snapshot(bytes: &[u8], obs_dim: usize, act_dim: usize, device: Device) -> Result<Self, SnapshotError> {
        let (header, tensors) = decode_snapshot(bytes, "sac-actor")?;
        check_dimensions(&header, obs_dim, act_dim)?;
        let action_space = match header.action_space.as_deref() {
            None => ActionSpace::Continuous,
            Some(BINARY) if act_dim == 1 => ActionSpace::Binary,
            Some(other) => {
                return Err(SnapshotError::Malformed(format!(
                    "action space `{other}` of a {act_dim}-action SAC actor (none, or `{BINARY}` with one action)"
                )));
            }
        };
        let vs = nn::VarStore::new(device);
        let actor = Actor::new(&vs.root(), obs_dim as i64, &header.hidden, act_dim as i64);
        load_into(&named_variables(&vs, |_| true), &tensors)?;
        Ok(Self { header, _vs: vs, actor, action_space, device })
    }

    pub fn header(&self) -> &SnapshotHeader {
        &self.header
    }

    pub fn act(&self, obs: &[f32]) -> Result<Vec<f32>, SnapshotError> {
        if obs.len() != self.header.obs_dim {
            return Err(SnapshotError::Observation { got: obs.len(), want: self.header.obs_dim });
        }
        let obs = Tensor::from_slice(obs).view([1, obs.len() as i64]).to_device(self.device);
        let action = self.actor.decide(&obs, self.action_space);
        Ok(Vec::<f32>::try_from(action.flatten(0, -1).to_device(Device::Cpu)).unwrap_or_default())
    }

    /// A training action (a squashed-Gaussian sample, or a binary draw) with its randomness
    /// from `rng`, so that a station explores reproducibly wherever its policy copy came from.
    pub fn sample(&self, obs: &[f32], rng: &mut Rng) -> Result<Vec<f32>, SnapshotError> {
        if obs.len() != self.header.obs_dim {
            return Err(SnapshotError::Observation { got: obs.len(), want: self.header.obs_dim });
        }
        let obs = Tensor::from_slice(obs).view([1, obs.len() as i64]).to_device(self.device);
        if self.action_space == ActionSpace::Binary {
            return Ok(self.actor.binary_sample(&obs, rng));
        }
        let noise = normal(rng, 1, self.header.act_dim as i64).to_device(self.device);
        let action = tch::no_grad(|| self.actor.sample(&obs, &noise).0);
        Ok(Vec::<f32>::try_from(action.flatten(0, -1).to_device(Device::Cpu)).unwrap_or_default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sac::{ActionSpace, SacConfig};

    #[test]
    fn a_snapshot_acts_as_the_learner_does() {
        let agent =
            Sac::new(SacConfig { hidden: vec![256, 256], seed: 4, ..Default::default() }, Device::Cpu).expect("agent");
        let bytes = agent.policy_snapshot();
        assert!(bytes.len() > 4 * agent.actor_parameters() as usize, "{} bytes", bytes.len());
        let policy = Policy::from_snapshot(&bytes, 7, 1, Device::Cpu).expect("snapshot");
        assert_eq!(policy.header().policy_version, 0);
        for k in 0..5 {
            let obs: Vec<f32> = (0..7).map(|i| ((i * 7 + k) as f32 * 0.37).sin()).collect();
            assert_eq!(policy.act(&obs).expect("act"), agent.act_deterministic(&obs).expect("act"));
        }
    }

    #[test]
    fn a_snapshot_samples_reproducibly_from_the_callers_generator() {
        let agent =
            Sac::new(SacConfig { hidden: vec![16], seed: 2, ..Default::default() }, Device::Cpu).expect("agent");
        let policy = Policy::from_snapshot(&agent.policy_snapshot(), 7, 1, Device::Cpu).expect("snapshot");
        let obs = [0.1_f32, 0.0, 0.2, 0.3, 0.1, 0.1, 0.2];
        let draw = |seed| {
            let mut rng = Rng::new(seed);
            (0..20).map(|_| policy.sample(&obs, &mut rng).expect("sample")[0]).collect::<Vec<f32>>()
        };
        let (a, b, c) = (draw(5), draw(5), draw(6));
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert!(a.iter().all(|v| v.abs() <= 1.0));
        let mean = policy.act(&obs).expect("act")[0];
        assert!(a.iter().any(|v| (v - mean).abs() > 1e-3), "a sample is not the mean");
    }

    #[test]
    fn a_binary_snapshot_decides_and_samples_as_the_learner_does() {
        let config = SacConfig { hidden: vec![16], seed: 3, action_space: ActionSpace::Binary, ..Default::default() };
        let agent = Sac::new(config, Device::Cpu).expect("agent");
        let bytes = agent.policy_snapshot();
        let policy = Policy::from_snapshot(&bytes, 7, 1, Device::Cpu).expect("snapshot");
        assert_eq!(policy.header().action_space.as_deref(), Some("binary"));
        let mut rng = Rng::new(8);
        for k in 0..20 {
            let obs: Vec<f32> = (0..7).map(|i| ((i * 5 + k) as f32 * 0.61).cos()).collect();
            let decided = policy.act(&obs).expect("act");
            assert_eq!(decided, agent.act_deterministic(&obs).expect("act"));
            assert!(decided == [1.0] || decided == [-1.0], "{decided:?}");
            let drawn = policy.sample(&obs, &mut rng).expect("sample");
            assert!(drawn == [1.0] || drawn == [-1.0], "{drawn:?}");
        }
        // A two-action actor cannot be binary, and an unknown space is named.
        let text = String::from_utf8_lossy(&bytes).into_owned();
        assert!(text.contains("\"action_space\":\"binary\""));
        let renamed = bytes
            .windows(8)
            .position(|w| w == b"\"binary\"")
            .map(|at| [&bytes[..at + 1], b"ternar", &bytes[at + 7..]].concat())
            .expect("the header names the space");
        let err = Policy::from_snapshot(&renamed, 7, 1, Device::Cpu).expect_err("unknown space");
        assert!(err.to_string().contains("action space `ternar`"), "{err}");
    }

    #[test]
    fn bad_snapshots_are_refused_with_the_reason() {
        let agent = Sac::new(SacConfig { hidden: vec![8], ..Default::default() }, Device::Cpu).expect("agent");
        let bytes = agent.policy_snapshot();
        let err = Policy::from_snapshot(&bytes, 3, 1, Device::Cpu).expect_err("dims");
        assert!(err.to_string().contains("7->1 network, a 3->1"), "{err}");
        let err = Policy::from_snapshot(&bytes[..bytes.len() - 3], 7, 1, Device::Cpu).expect_err("truncated");
        assert!(err.to_string().contains("data ends inside"), "{err}");
        // Found by the wire fuzzer: a zero-width layer used to panic inside libtorch.
        let mut zero_width = bytes.clone();
        let at = zero_width.windows(12).position(|w| w == b"\"hidden\":[8]").expect("the header names its layers");
        zero_width[at + 10] = b'0';
        let err = Policy::from_snapshot(&zero_width, 7, 1, Device::Cpu).expect_err("zero width");
        assert!(err.to_string().contains("hidden layers [0]"), "{err}");
        let err = Policy::from_snapshot(b"JUNKJUNK", 7, 1, Device::Cpu).expect_err("magic");
        assert!(err.to_string().contains("BLPS"), "{err}");
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(Policy::from_snapshot(&longer, 7, 1, Device::Cpu).is_err());
    }
}
