//! The replay buffer: a ring of transitions with uniform sampling with replacement (a study
//! has a few hundred transitions and trains on batches of 256), kept apart as terminated and
//! truncated, and saved to disk so a learner resumes where it stopped.

use std::path::Path;

use blendlab_env::rng::Rng;
use tch::{Device, Kind, Tensor};

/// Version of the on-disk layout written by [`ReplayBuffer::save`]. Version 2 added the
/// `sources` row; version-1 files load with every source 0 (unknown).
pub const REPLAY_FORMAT_VERSION: i64 = 2;

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("transition {field} has {got} values, the buffer stores {want}")]
    Dimension { field: &'static str, got: usize, want: usize },
    #[error("transition {field} is not finite")]
    NotFinite { field: &'static str },
    #[error("cannot sample from an empty replay buffer")]
    Empty,
    #[error("replay buffer capacity must be at least 1")]
    ZeroCapacity,
    #[error("{path}: {reason}")]
    File { path: String, reason: String },
}

/// One transition, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct Transition<'a> {
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub reward: f32,
    pub next_obs: &'a [f32],
    /// The episode ended in a terminal state: do not bootstrap.
    pub terminated: bool,
    /// The episode was cut (time limit, hand-over): bootstrap from `next_obs`.
    pub truncated: bool,
}

/// A sampled batch: `[B, dim]` tensors, flags as 0/1 floats `[B, 1]`.
#[derive(Debug)]
pub struct Batch {
    pub obs: Tensor,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub next_obs: Tensor,
    pub terminated: Tensor,
    pub truncated: Tensor,
}

/// A sampled batch in host memory, row-major: `obs` is `rows x obs_dim`, and so on.
#[derive(Debug, Clone, PartialEq)]
pub struct HostBatch {
    pub rows: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub terminated: Vec<f32>,
    pub truncated: Vec<f32>,
}

impl HostBatch {
    pub fn to_device(&self, device: Device) -> Batch {
        let tensor =
            |data: &[f32], dim: usize| Tensor::from_slice(data).view([self.rows as i64, dim as i64]).to_device(device);
        Batch {
            obs: tensor(&self.obs, self.obs_dim),
            actions: tensor(&self.actions, self.act_dim),
            rewards: tensor(&self.rewards, 1),
            next_obs: tensor(&self.next_obs, self.obs_dim),
            terminated: tensor(&self.terminated, 1),
            truncated: tensor(&self.truncated, 1),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReplayBuffer {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<f32>,
    truncated: Vec<f32>,
    /// Who each transition came from, as the caller numbers them (0: unknown), so that one
    /// source's transitions can be removed (a subject withdrawn from a study).
    sources: Vec<u32>,
    /// Where the next transition goes once the ring is full.
    next: usize,
}

fn check(field: &'static str, values: &[f32], want: usize) -> Result<(), ReplayError> {
    if values.len() != want {
        return Err(ReplayError::Dimension { field, got: values.len(), want });
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(ReplayError::NotFinite { field });
    }
    Ok(())
}

impl ReplayBuffer {
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Result<Self, ReplayError> {
        if capacity == 0 {
            return Err(ReplayError::ZeroCapacity);
        }
        Ok(Self {
            obs_dim,
            act_dim,
            capacity,
            obs: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            next_obs: Vec::new(),
            terminated: Vec::new(),
            truncated: Vec::new(),
            sources: Vec::new(),
            next: 0,
        })
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Stores a transition, replacing the oldest once full. A malformed one is refused whole.
    pub fn push(&mut self, t: Transition<'_>) -> Result<(), ReplayError> {
        self.push_from(t, 0)
    }

    /// [`push`](Self::push), remembering that it came from `source`.
    pub fn push_from(&mut self, t: Transition<'_>, source: u32) -> Result<(), ReplayError> {
        check("obs", t.obs, self.obs_dim)?;
        check("action", t.action, self.act_dim)?;
        check("next_obs", t.next_obs, self.obs_dim)?;
        check("reward", &[t.reward], 1)?;
        let flags = (f32::from(u8::from(t.terminated)), f32::from(u8::from(t.truncated)));
        if self.len() < self.capacity {
            self.obs.extend_from_slice(t.obs);
            self.actions.extend_from_slice(t.action);
            self.rewards.push(t.reward);
            self.next_obs.extend_from_slice(t.next_obs);
            self.terminated.push(flags.0);
            self.truncated.push(flags.1);
            self.sources.push(source);
        } else {
            let i = self.next;
            self.obs[i * self.obs_dim..(i + 1) * self.obs_dim].copy_from_slice(t.obs);
            self.actions[i * self.act_dim..(i + 1) * self.act_dim].copy_from_slice(t.action);
            self.rewards[i] = t.reward;
            self.next_obs[i * self.obs_dim..(i + 1) * self.obs_dim].copy_from_slice(t.next_obs);
            self.terminated[i] = flags.0;
            self.truncated[i] = flags.1;
            self.sources[i] = source;
        }
        self.next = (self.next + 1) % self.capacity;
        Ok(())
    }

    /// Every stored transition's observation, action and reward, oldest first (a full ring's
    /// oldest row is at `next`).
    pub fn rows_oldest_first(&self) -> impl Iterator<Item = (&[f32], &[f32], f32)> + '_ {
        let len = self.len();
        let start = if len == self.capacity { self.next } else { 0 };
        (0..len).map(move |k| {
            let i = (start + k) % len;
            (
                &self.obs[i * self.obs_dim..(i + 1) * self.obs_dim],
                &self.actions[i * self.act_dim..(i + 1) * self.act_dim],
                self.rewards[i],
            )
        })
    }

    /// How many stored transitions came from `source`.
    pub fn count_from(&self, source: u32) -> usize {
        self.sources.iter().filter(|s| **s == source).count()
    }

    /// Removes every transition of `source`, keeping the others in the order they came;
    /// returns how many went.
    pub fn remove_source(&mut self, source: u32) -> usize {
        let before = self.len();
        // Oldest first: a full ring's oldest row is at `next`.
        let start = if before == self.capacity { self.next } else { 0 };
        let order: Vec<usize> =
            (0..before).map(|k| (start + k) % before.max(1)).filter(|&i| self.sources[i] != source).collect();
        if order.len() == before {
            return 0;
        }
        let rows = |data: &[f32], dim: usize| -> Vec<f32> {
            order.iter().flat_map(|&i| data[i * dim..(i + 1) * dim].iter().copied()).collect()
        };
        self.obs = rows(&self.obs, self.obs_dim);
        self.actions = rows(&self.actions, self.act_dim);
        self.next_obs = rows(&self.next_obs, self.obs_dim);
        self.rewards = rows(&self.rewards, 1);
        self.terminated = rows(&self.terminated, 1);
        self.truncated = rows(&self.truncated, 1);
        self.sources = order.iter().map(|&i| self.sources[i]).collect();
        self.next = self.len() % self.capacity;
        before - self.len()
    }

    /// `batch` transitions drawn uniformly with replacement, as tensors on `device`.
    pub fn sample(&self, batch: usize, rng: &mut Rng, device: Device) -> Result<Batch, ReplayError> {
        Ok(self.sample_rows(batch, rng)?.to_device(device))
    }

    /// As `sample` (the same draws from `rng`), the rows left in host memory.
    pub fn sample_rows(&self, batch: usize, rng: &mut Rng) -> Result<HostBatch, ReplayError> {
        if self.is_empty() {
            return Err(ReplayError::Empty);
        }
        let picks: Vec<usize> = (0..batch).map(|_| rng.integers(0, self.len() as i64) as usize).collect();
        let gather = |data: &[f32], dim: usize| {
            let mut out = Vec::with_capacity(batch * dim);
            for &i in &picks {
                out.extend_from_slice(&data[i * dim..(i + 1) * dim]);
            }
            out
        };
        Ok(HostBatch {
            rows: batch,
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            obs: gather(&self.obs, self.obs_dim),
            actions: gather(&self.actions, self.act_dim),
            rewards: gather(&self.rewards, 1),
            next_obs: gather(&self.next_obs, self.obs_dim),
            terminated: gather(&self.terminated, 1),
            truncated: gather(&self.truncated, 1),
        })
    }

    /// Writes the buffer as safetensors: the stored rows and a `meta` row
    /// `[format_version, capacity, len, next, obs_dim, act_dim]`.
    pub fn save(&self, path: &Path) -> Result<(), ReplayError> {
        let n = self.len() as i64;
        let rows = |data: &[f32], dim: usize| Tensor::from_slice(data).view([n, dim as i64]);
        let meta = Tensor::from_slice(&[
            REPLAY_FORMAT_VERSION,
            self.capacity as i64,
            n,
            self.next as i64,
            self.obs_dim as i64,
            self.act_dim as i64,
        ]);
        let tensors = [
            ("meta", meta),
            ("obs", rows(&self.obs, self.obs_dim)),
            ("actions", rows(&self.actions, self.act_dim)),
            ("rewards", rows(&self.rewards, 1)),
            ("next_obs", rows(&self.next_obs, self.obs_dim)),
            ("terminated", rows(&self.terminated, 1)),
            ("truncated", rows(&self.truncated, 1)),
            ("sources", Tensor::from_slice(&self.sources.iter().map(|s| i64::from(*s)).collect::<Vec<_>>())),
        ];
        Tensor::write_safetensors(&tensors, path)
            .map_err(|e| ReplayError::File { path: path.display().to_string(), reason: e.to_string() })
    }

    /// Reads a buffer written by [`save`](Self::save); it must have these dimensions.
    pub fn load(path: &Path, obs_dim: usize, act_dim: usize) -> Result<Self, ReplayError> {
        let bad = |reason: String| ReplayError::File { path: path.display().to_string(), reason };
        let tensors = Tensor::read_safetensors(path).map_err(|e| bad(e.to_string()))?;
        let get = |name: &str| {
            tensors.iter().find(|(n, _)| n == name).map(|(_, t)| t).ok_or_else(|| bad(format!("no `{name}` tensor")))
        };
        let meta = get("meta")?;
        if meta.kind() != Kind::Int64 || meta.size() != [6] {
            return Err(bad("`meta` is not the 6 integers of a replay buffer".into()));
        }
        let m: Vec<i64> = (0..6).map(|i| meta.int64_value(&[i])).collect();
        if !(1..=REPLAY_FORMAT_VERSION).contains(&m[0]) {
            return Err(bad(format!("format version {} (this build reads 1 to {REPLAY_FORMAT_VERSION})", m[0])));
        }
        let (capacity, n, next) = (m[1], m[2], m[3]);
        if m[4] != obs_dim as i64 || m[5] != act_dim as i64 {
            return Err(bad(format!(
                "stores {}-D observations and {}-D actions, {obs_dim} and {act_dim} were expected",
                m[4], m[5]
            )));
        }
        if capacity < 1 || n < 0 || n > capacity || next < 0 || next >= capacity.max(1) {
            return Err(bad(format!("inconsistent capacity {capacity}, length {n}, next {next}")));
        }
        let rows = |name: &str, dim: usize| -> Result<Vec<f32>, ReplayError> {
            let t = get(name)?;
            if t.kind() != Kind::Float || t.size() != [n, dim as i64] {
                return Err(bad(format!("`{name}` has shape {:?}, [{n}, {dim}] expected", t.size())));
            }
            let values = Vec::<f32>::try_from(t.flatten(0, -1)).map_err(|e| bad(e.to_string()))?;
            if values.iter().any(|v| !v.is_finite()) {
                return Err(bad(format!("`{name}` holds values that are not finite")));
            }
            Ok(values)
        };
        let sources = if m[0] >= 2 {
            let t = get("sources")?;
            if t.kind() != Kind::Int64 || t.size() != [n] {
                return Err(bad(format!("`sources` has shape {:?}, [{n}] of int64 expected", t.size())));
            }
            let values = Vec::<i64>::try_from(t).map_err(|e| bad(e.to_string()))?;
            values
                .into_iter()
                .map(|v| u32::try_from(v).map_err(|_| bad(format!("`sources` holds {v}, not a source number"))))
                .collect::<Result<Vec<u32>, _>>()?
        } else {
            vec![0; n as usize]
        };
        Ok(Self {
            obs_dim,
            act_dim,
            capacity: capacity as usize,
            sources,
            obs: rows("obs", obs_dim)?,
            actions: rows("actions", act_dim)?,
            rewards: rows("rewards", 1)?,
            next_obs: rows("next_obs", obs_dim)?,
            terminated: rows("terminated", 1)?,
            truncated: rows("truncated", 1)?,
            next: next as usize,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fill(buffer: &mut ReplayBuffer, from: usize, to: usize) {
        for i in from..to {
            let v = i as f32;
            buffer
                .push(Transition {
                    obs: &[v, -v],
                    action: &[v / 10.0],
                    reward: v,
                    next_obs: &[v + 1.0, -v - 1.0],
                    terminated: i.is_multiple_of(3),
                    truncated: i.is_multiple_of(5),
                })
                .expect("valid");
        }
    }

    #[test]
    fn a_full_ring_replaces_the_oldest() {
        let mut b = ReplayBuffer::new(2, 1, 4).expect("buffer");
        fill(&mut b, 0, 6);
        assert_eq!(b.len(), 4);
        let mut rewards = b.rewards.clone();
        rewards.sort_by(f32::total_cmp);
        assert_eq!(rewards, [2.0, 3.0, 4.0, 5.0]);
        let oldest_first: Vec<(Vec<f32>, f32, f32)> =
            b.rows_oldest_first().map(|(o, a, r)| (o.to_vec(), a[0], r)).collect();
        assert_eq!(
            oldest_first,
            (2..6).map(|i| (vec![i as f32, -(i as f32)], i as f32 / 10.0, i as f32)).collect::<Vec<_>>()
        );
    }

    #[test]
    fn samples_are_rows_of_the_buffer_and_a_function_of_the_seed() {
        let mut b = ReplayBuffer::new(2, 1, 100).expect("buffer");
        fill(&mut b, 0, 10);
        let s = b.sample(256, &mut Rng::new(4), Device::Cpu).expect("sample");
        assert_eq!(s.obs.size(), [256, 2]);
        let rewards = Vec::<f32>::try_from(s.rewards.flatten(0, -1)).expect("vec");
        let obs0 = Vec::<f32>::try_from(s.obs.select(1, 0)).expect("vec");
        let terminated = Vec::<f32>::try_from(s.terminated.flatten(0, -1)).expect("vec");
        for ((r, o), t) in rewards.iter().zip(&obs0).zip(&terminated) {
            assert_eq!(r, o, "reward and observation come from the same row");
            assert_eq!(*t, if (*r as usize).is_multiple_of(3) { 1.0 } else { 0.0 });
        }
        let distinct: std::collections::BTreeSet<u32> = rewards.iter().map(|r| r.to_bits()).collect();
        assert_eq!(distinct.len(), 10, "with replacement, 256 draws cover all 10 rows");
        let again = b.sample(256, &mut Rng::new(4), Device::Cpu).expect("sample");
        assert!(again.rewards.equal(&s.rewards));
    }

    #[test]
    fn bad_transitions_are_refused_whole() {
        let mut b = ReplayBuffer::new(2, 1, 10).expect("buffer");
        let t = Transition {
            obs: &[0.0, 1.0],
            action: &[0.5],
            reward: 1.0,
            next_obs: &[1.0, 1.0],
            terminated: false,
            truncated: false,
        };
        assert!(matches!(b.push(Transition { obs: &[0.0], ..t }), Err(ReplayError::Dimension { field: "obs", .. })));
        assert!(matches!(
            b.push(Transition { action: &[f32::NAN], ..t }),
            Err(ReplayError::NotFinite { field: "action" })
        ));
        assert!(matches!(
            b.push(Transition { reward: f32::INFINITY, ..t }),
            Err(ReplayError::NotFinite { field: "reward" })
        ));
        assert!(b.is_empty());
        assert!(matches!(b.sample(1, &mut Rng::new(0), Device::Cpu), Err(ReplayError::Empty)));
    }

    #[test]
    fn removing_a_source_keeps_the_others_in_the_order_they_came() {
        let mut b = ReplayBuffer::new(2, 1, 5).expect("buffer");
        for i in 0..8u32 {
            let v = i as f32;
            let t = Transition {
                obs: &[v, -v],
                action: &[v / 10.0],
                reward: v,
                next_obs: &[v + 1.0, -v - 1.0],
                terminated: false,
                truncated: i == 6,
            };
            b.push_from(t, 1 + i % 2).expect("valid");
        }
        // The ring holds 3..8, wrapped; source 2 gave the odd ones.
        assert_eq!((b.count_from(1), b.count_from(2)), (2, 3));
        assert_eq!(b.remove_source(2), 3);
        assert_eq!(b.rewards, [4.0, 6.0], "oldest first");
        assert_eq!(b.obs, [4.0, -4.0, 6.0, -6.0]);
        assert_eq!(b.truncated, [0.0, 1.0]);
        assert_eq!(b.remove_source(2), 0);
        fill(&mut b, 20, 24);
        // Full again: the oldest survivor (4) was the one replaced.
        assert_eq!(b.rewards, [23.0, 6.0, 20.0, 21.0, 22.0], "the ring goes on from the survivors");
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("replay.safetensors");
        b.save(&path).expect("save");
        let loaded = ReplayBuffer::load(&path, 2, 1).expect("load");
        assert_eq!(loaded.count_from(1), 1, "sources are saved");
        assert_eq!(loaded, b);
    }

    #[test]
    fn save_and_load_resume_the_same_buffer() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("replay.safetensors");
        let mut b = ReplayBuffer::new(2, 1, 8).expect("buffer");
        fill(&mut b, 0, 11);
        b.save(&path).expect("save");
        let mut loaded = ReplayBuffer::load(&path, 2, 1).expect("load");
        assert_eq!(loaded, b);
        fill(&mut b, 11, 14);
        fill(&mut loaded, 11, 14);
        assert_eq!(loaded, b, "the ring continues where it stopped");
        let err = ReplayBuffer::load(&path, 7, 1).expect_err("other dimensions");
        assert!(err.to_string().contains("7 and 1 were expected"), "{err}");
        std::fs::write(&path, b"not safetensors").expect("write");
        let err = ReplayBuffer::load(&path, 2, 1).expect_err("corrupt");
        assert!(err.to_string().contains("replay.safetensors"), "{err}");
    }
}
