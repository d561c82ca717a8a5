//! How an episode ends: shared by the env's step and the hover channel's reward.

use serde::{Deserialize, Serialize};

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// The lander came to rest (Box2D island sleep): +100.
    Landed,
    /// The hull touched the ground: -100.
    Crash,
    /// The body origin left 0 < x < 20 m: -100.
    OutOfBounds,
    /// The time limit: `truncated`, not `terminated`.
    TimeLimit,
}
