//! A station: the game with its operator, deciding every window who flies. `session.rs` is the
//! session logic without the network (the paper's Algorithm 1 from the station's side, the stale
//! check, lockstep waits, evaluation blocks); `link.rs` is its Zenoh side; `viewers.rs` the streams published
//! only while something watches them; `emotion_slot.rs` the
//! newest-sample slot for emotion vectors from a perception process; `worker.rs` a station the
//! orchestrator gives sessions to.

pub mod emotion_slot;
pub mod human;
pub mod link;
pub mod outbox;
pub mod viewers;
pub mod worker;
