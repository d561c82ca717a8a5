//! The person's keys, as the window last saw them, and the pilot that flies from them.
//!
//! The lander's discrete actions are one engine per step (Gymnasium's LunarLander-v3: 0 noop,
//! 1 left orientation engine, 2 main engine, 3 right orientation engine). The arrows name where
//! the person wants to go: Up fires the main engine, Left the right engine (which pushes the
//! lander left), Right the left one. Held together, Up and a side arrow take turns step by step,
//! so that both act, each at half rate (Gymnasium's keyboard play maps one key set to one
//! action; a person expects holding two keys to do both).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};

use blendlab_env::Action;

use crate::subjects::trial::HumanInput;

/// What the keyboard says now; written by the window's thread, read by the game's.
#[derive(Debug, Default)]
pub struct Keys {
    pub up: AtomicBool,
    pub left: AtomicBool,
    pub right: AtomicBool,
    /// Space since the last [`take_start`](Self::take_start).
    start: AtomicBool,
    /// The experimenter's pause (P toggles it).
    pub paused: AtomicBool,
    /// The experimenter's abort (Escape), or the window closed.
    pub abort: AtomicBool,
    /// The action the keys gave at the last step.
    last_action: AtomicI64,
}

impl Keys {
    pub fn press_start(&self) {
        self.start.store(true, Ordering::Relaxed);
    }

    pub fn last_action(&self) -> i64 {
        self.last_action.load(Ordering::Relaxed)
    }

    pub fn take_start(&self) -> bool {
        self.start.swap(false, Ordering::Relaxed)
    }

    /// The action the held keys ask for at game step `step`.
    pub fn action(&self, step: u64) -> i64 {
        let (up, left, right) =
            (self.up.load(Ordering::Relaxed), self.left.load(Ordering::Relaxed), self.right.load(Ordering::Relaxed));
        let side = match (left, right) {
            (true, false) => Some(3),
            (false, true) => Some(1),
            _ => None,
        };
        match (up, side) {
            (true, Some(side)) => {
                if step.is_multiple_of(2) {
                    2
                } else {
                    side
                }
            }
            (true, None) => 2,
            (false, Some(side)) => side,
            (false, None) => 0,
        }
    }
}

/// The person at the keyboard, as a trial's operator.
#[derive(Debug, Clone)]
pub struct KeyboardPilot {
    pub keys: Arc<Keys>,
}

impl HumanInput for KeyboardPilot {
    fn action(&mut self, step: u64) -> Action {
        let action = self.keys.action(step);
        self.keys.last_action.store(action, Ordering::Relaxed);
        Action::Discrete(action)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrows_name_the_direction_and_two_held_keys_take_turns() {
        let keys = Keys::default();
        assert_eq!(keys.action(0), 0);
        keys.up.store(true, Ordering::Relaxed);
        assert_eq!(keys.action(7), 2);
        keys.left.store(true, Ordering::Relaxed);
        assert_eq!((keys.action(0), keys.action(1)), (2, 3), "main and the right engine, in turn");
        keys.up.store(false, Ordering::Relaxed);
        assert_eq!(keys.action(0), 3, "left: the right engine pushes the lander left");
        keys.right.store(true, Ordering::Relaxed);
        assert_eq!(keys.action(0), 0, "both sides cancel");
        keys.left.store(false, Ordering::Relaxed);
        assert_eq!(keys.action(5), 1);
    }
}
