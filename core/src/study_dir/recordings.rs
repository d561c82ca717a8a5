//! Reading what a study directory's recorder wrote: JSON Lines, one message per line.

use std::path::Path;

/// Every line of a recorded stream, parsed; unparsable lines are counted, not fatal.
pub fn read_lines<T: serde::de::DeserializeOwned>(path: &Path) -> (Vec<T>, usize) {
    let Ok(text) = std::fs::read_to_string(path) else { return (Vec::new(), 0) };
    let mut bad = 0;
    let rows = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .filter_map(|l| {
            let parsed = serde_json::from_str(l).ok();
            bad += usize::from(parsed.is_none());
            parsed
        })
        .collect();
    (rows, bad)
}
