//! Env steps per second in whatever profile this example is built with:
//! `cargo run --release -p blendlab-env --example lander_speed -- SECONDS`.

use std::time::Duration;

use blendlab_env::LanderConfig;
use blendlab_env::bench::step_throughput;

fn main() {
    let seconds: f64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(3.0);
    let r = step_throughput(&LanderConfig::default(), 0, Duration::from_secs_f64(seconds)).expect("lander");
    println!("{:.0} steps/s ({} steps, {} episodes)", r.steps_per_s, r.steps, r.episodes);
}
