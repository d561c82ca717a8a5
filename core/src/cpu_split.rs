//! Where a study run's CPU time goes, as a share of the process's: by the kind of thread that
//! spent it (the learner's, the stations', the baselines' jobs) and by what it was computing
//! (gradient steps, the autopilot's network, the game's physics, the synthetic pilot and face),
//! so that a speed-up is aimed at what costs the most and its effect is measured in the same
//! units (issue 40: the demo's time split by part, before and after).
//!
//! Why thread CPU time and not wall time: a demo runs more threads than cores (each seed's
//! learner threads and stations, two seeds at a time on two cores), so a section's wall time
//! counts the time it waited for a core; its thread's CPU clock counts only what it ran.
//!
//! The counters are process-wide: a [`Meter`] reports what every thread of the process charged
//! between its start and its reading, so two studies run at once in one process (tests) share one
//! split. Reading the thread clock is a system call (about 0.1-0.3 us): parts are charged per
//! gradient update, session or job, and the game step's sections on one step in
//! [`STEP_SAMPLE_EVERY`], weighted (an estimate, unbiased over a study's millions of steps).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};

/// What a thread's CPU time is charged to. A thread kind ([`Layer::Threads`]) and a computation
/// ([`Layer::Work`]) are two views of the same time: a gradient step on a learner thread counts
/// in both.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    /// The network learner's training threads (everything they do: ingest, steps, publishing).
    LearnerThreads,
    /// The stations' sessions (over memory, the agents' lockstep training runs in them too).
    Stations,
    /// Each subject's baselines on the evaluation trials (oracle, hindsight, face ceiling, ...).
    Baselines,
    /// SAC gradient steps, online and offline, wherever they run.
    GradientSteps,
    /// The autopilot's A2C network choosing a move.
    Autopilot,
    /// The lander's physics and the fog.
    Game,
    /// The synthetic pilot's keys.
    SyntheticPilot,
    /// The synthetic face's samples.
    SyntheticFace,
}

/// Which view of the time a part belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layer {
    Threads,
    Work,
}

impl Part {
    pub const ALL: [Part; 8] = [
        Part::LearnerThreads,
        Part::Stations,
        Part::Baselines,
        Part::GradientSteps,
        Part::Autopilot,
        Part::Game,
        Part::SyntheticPilot,
        Part::SyntheticFace,
    ];

    /// The part's key in `cpu_split` (a contract: scripts read these).
    pub fn key(self) -> &'static str {
        match self {
            Part::LearnerThreads => "learner_threads",
            Part::Stations => "stations",
            Part::Baselines => "baselines",
            Part::GradientSteps => "gradient_steps",
            Part::Autopilot => "autopilot",
            Part::Game => "game",
            Part::SyntheticPilot => "synthetic_pilot",
            Part::SyntheticFace => "synthetic_face",
        }
    }

    pub fn layer(self) -> Layer {
        match self {
            Part::LearnerThreads | Part::Stations | Part::Baselines => Layer::Threads,
            Part::GradientSteps | Part::Autopilot | Part::Game | Part::SyntheticPilot | Part::SyntheticFace => {
                Layer::Work
            }
        }
    }
}

/// One game step in this many has its sections timed (see [`Laps::sampled`]).
pub const STEP_SAMPLE_EVERY: u64 = 8;

static SPENT_NS: [AtomicU64; Part::ALL.len()] = [const { AtomicU64::new(0) }; Part::ALL.len()];

fn clock_ns(clock: rustix::time::ClockId) -> u64 {
    let t = rustix::time::clock_gettime(clock);
    (t.tv_sec as u64).saturating_mul(1_000_000_000).saturating_add(t.tv_nsec as u64)
}

/// This thread's CPU time so far.
pub fn thread_cpu_ns() -> u64 {
    clock_ns(rustix::time::ClockId::ThreadCPUTime)
}

/// Every thread's of this process so far (threads that ended included).
pub fn process_cpu_ns() -> u64 {
    clock_ns(rustix::time::ClockId::ProcessCPUTime)
}

/// Adds `ns` of this thread's CPU time to `part`.
pub fn charge_ns(part: Part, ns: u64) {
    SPENT_NS[part as usize].fetch_add(ns, Ordering::Relaxed);
}

/// Runs `f`, charging the CPU time this thread spends in it to `part`.
pub fn charged<R>(part: Part, f: impl FnOnce() -> R) -> R {
    let start = thread_cpu_ns();
    let result = f();
    charge_ns(part, thread_cpu_ns().saturating_sub(start));
    result
}

/// Charges consecutive sections of one thread's work without reading the clock twice at each
/// boundary: each [`lap`](Self::lap) charges the time since the previous one, times `weight`
/// when only one in `weight` of the occasions is timed (a game step is a few microseconds, and
/// timing each one's four sections cost 3-4% of a study in system calls).
#[derive(Debug)]
pub struct Laps {
    last_ns: u64,
    weight: u64,
}

impl Laps {
    pub fn start() -> Self {
        Self::sampled(1)
    }

    /// Laps of one occasion standing for `weight` alike.
    pub fn sampled(weight: u64) -> Self {
        Self { last_ns: thread_cpu_ns(), weight }
    }

    pub fn lap(&mut self, part: Part) {
        let now = thread_cpu_ns();
        charge_ns(part, now.saturating_sub(self.last_ns).saturating_mul(self.weight));
        self.last_ns = now;
    }
}

/// The counters at one moment; [`Meter::split`] is what was charged since.
#[derive(Debug, Clone)]
pub struct Meter {
    started: Instant,
    process_ns: u64,
    spent_ns: [u64; Part::ALL.len()],
}

impl Meter {
    pub fn start() -> Self {
        Self { started: Instant::now(), process_ns: process_cpu_ns(), spent_ns: spent_now() }
    }

    pub fn split(&self) -> CpuSplit {
        let process_cpu_s = seconds(process_cpu_ns().saturating_sub(self.process_ns));
        let spent = spent_now();
        let mut split = CpuSplit {
            wall_s: self.started.elapsed().as_secs_f64(),
            process_cpu_s,
            threads: BTreeMap::new(),
            work: BTreeMap::new(),
        };
        for part in Part::ALL {
            let cpu_s = seconds(spent[part as usize].saturating_sub(self.spent_ns[part as usize]));
            let layer = match part.layer() {
                Layer::Threads => &mut split.threads,
                Layer::Work => &mut split.work,
            };
            layer.insert(part.key().to_owned(), PartCpu::of(cpu_s, process_cpu_s));
        }
        for layer in [&mut split.threads, &mut split.work] {
            let named: f64 = layer.values().map(|p| p.cpu_s).sum();
            layer.insert(OTHER.to_owned(), PartCpu::of((process_cpu_s - named).max(0.0), process_cpu_s));
        }
        split
    }
}

/// The key of what no part was charged with (Zenoh's threads, the main thread, allocation
/// between sections, ...).
pub const OTHER: &str = "other";

fn spent_now() -> [u64; Part::ALL.len()] {
    std::array::from_fn(|k| SPENT_NS[k].load(Ordering::Relaxed))
}

fn seconds(ns: u64) -> f64 {
    ns as f64 / 1e9
}

/// A run's CPU time by part: `results.json` key `cpu_split`. Timing, not a result: it differs
/// between machines and runs, unlike every figure beside it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CpuSplit {
    pub wall_s: f64,
    /// Every thread's CPU seconds over the run.
    pub process_cpu_s: f64,
    /// By the kind of thread that spent it, with `other` the rest of the process.
    pub threads: BTreeMap<String, PartCpu>,
    /// By what was computed, with `other` the rest of the process.
    pub work: BTreeMap<String, PartCpu>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PartCpu {
    pub cpu_s: f64,
    /// Of the process's CPU seconds.
    pub share: f64,
}

impl PartCpu {
    fn of(cpu_s: f64, process_cpu_s: f64) -> Self {
        Self { cpu_s, share: if process_cpu_s > 0.0 { cpu_s / process_cpu_s } else { 0.0 } }
    }
}

impl CpuSplit {
    /// One line per layer, largest part first: `work: gradient_steps 61% (190 s), ...`.
    pub fn describe(&self) -> String {
        let line = |name: &str, layer: &BTreeMap<String, PartCpu>| {
            let mut parts: Vec<_> = layer.iter().collect();
            parts.sort_by(|a, b| b.1.cpu_s.total_cmp(&a.1.cpu_s));
            let parts: Vec<String> =
                parts.iter().map(|(key, p)| format!("{key} {:.0}% ({:.0} s)", 100.0 * p.share, p.cpu_s)).collect();
            format!("{name}: {}", parts.join(", "))
        };
        format!(
            "CPU {:.0} s over {:.0} s of wall time\n  {}\n  {}",
            self.process_cpu_s,
            self.wall_s,
            line("threads", &self.threads),
            line("work", &self.work)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spin_ms(ms: u64) -> u64 {
        let start = thread_cpu_ns();
        let mut x = 0_u64;
        while thread_cpu_ns().saturating_sub(start) < ms * 1_000_000 {
            x = std::hint::black_box(x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1));
        }
        x
    }

    #[test]
    fn charged_work_shows_in_its_part_and_the_shares_of_each_layer_add_up_to_one() {
        let meter = Meter::start();
        charged(Part::Baselines, || {
            let mut laps = Laps::start();
            spin_ms(30);
            laps.lap(Part::Game);
            spin_ms(10);
            laps.lap(Part::SyntheticFace);
        });
        let split = meter.split();
        // Other tests of this binary may charge parts at the same time: at least, never at most.
        assert!(split.threads["baselines"].cpu_s >= 0.039, "{split:?}");
        assert!(split.work["game"].cpu_s >= 0.029, "{split:?}");
        assert!(split.work["synthetic_face"].cpu_s >= 0.009, "{split:?}");
        assert!(split.process_cpu_s >= split.threads["baselines"].cpu_s, "{split:?}");
        for layer in [&split.threads, &split.work] {
            let total: f64 = layer.values().map(|p| p.share).sum();
            assert!(total >= 0.999, "the shares of a layer with `other` cover the process: {split:?}");
            assert_eq!(layer.len(), layer.keys().collect::<std::collections::BTreeSet<_>>().len());
        }
        assert!(split.describe().contains("baselines"), "{}", split.describe());
    }
}
