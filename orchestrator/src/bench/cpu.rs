//! CPU time of this process and of its threads, from `/proc` (Linux): what a bench reports as
//! cores used (CPU seconds per wall-clock second).

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// CPU seconds this process has used so far (0 where `/proc` cannot be read).
pub fn process_cpu_s() -> f64 {
    std::fs::read_to_string("/proc/self/stat").ok().and_then(|s| ticks_of(&s)).map_or(0.0, ticks_to_s)
}

/// utime + stime of a `/proc/.../stat` line, in clock ticks.
fn ticks_of(stat: &str) -> Option<u64> {
    // The name is in parentheses and may hold spaces: the fields start after the last `)`.
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    Some(fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?)
}

fn ticks_to_s(ticks: u64) -> f64 {
    // The kernel's USER_HZ, 100 on every Linux this runs on.
    ticks as f64 / 100.0
}

/// Polls the CPU time of this process's threads whose names start with a prefix: a thread's
/// figures vanish with it, so the newest reading of each is kept.
#[derive(Debug)]
pub struct CpuSampler {
    stop: Arc<AtomicBool>,
    handle: std::thread::JoinHandle<HashMap<u32, u64>>,
}

impl CpuSampler {
    pub fn start(prefix: &'static str) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let handle = std::thread::spawn(move || {
            let mut newest = HashMap::new();
            loop {
                read_threads(prefix, &mut newest);
                if flag.load(Ordering::Relaxed) {
                    break newest;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        });
        Self { stop, handle }
    }

    /// CPU seconds of the matching threads since `start`.
    pub fn stop(self) -> f64 {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.join().map_or(0.0, |newest| ticks_to_s(newest.values().sum()))
    }
}

fn read_threads(prefix: &str, newest: &mut HashMap<u32, u64>) {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else { return };
    for task in tasks.flatten() {
        let Some(tid) = task.file_name().to_str().and_then(|t| t.parse::<u32>().ok()) else { continue };
        let Ok(stat) = std::fs::read_to_string(task.path().join("stat")) else { continue };
        let name = stat.split_once('(').and_then(|(_, rest)| rest.rsplit_once(')')).map(|(n, _)| n);
        if name.is_some_and(|n| n.starts_with(prefix))
            && let Some(ticks) = ticks_of(&stat)
        {
            newest.insert(tid, ticks);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stat_lines_with_spaces_in_the_name_are_read_past_the_name() {
        let line = "42 (learner a) b) S 1 2 3 4 5 6 7 8 9 10 250 50 0 0";
        assert_eq!(ticks_of(line), Some(300));
        assert_eq!(ticks_of("garbage"), None);
    }
}
