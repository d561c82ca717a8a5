//! Throughput measurements behind `blendlab lander bench`: env steps per second on one core
//! (random pre-drawn actions, no rendering, resets included, as Gymnasium's figure was taken)
//! and the cost of a rendered frame, clear and disturbed.

use std::time::{Duration, Instant};

use serde::Serialize;

use crate::disturbance::{DisturbanceConfig, DisturbanceKind, DisturbanceSchedule, ScheduleConfig};
use crate::frame::Frame;
use crate::lander::{Action, EnvError, LanderConfig, LunarLander};
use crate::render::render_into;
use blendlab_rng::Rng;

#[derive(Debug, Clone, Serialize)]
pub struct StepThroughput {
    pub steps: u64,
    pub episodes: u64,
    pub elapsed_s: f64,
    pub steps_per_s: f64,
}

/// Steps for at least `duration`, in batches of 1000 pre-drawn actions.
pub fn step_throughput(config: &LanderConfig, seed: u64, duration: Duration) -> Result<StepThroughput, EnvError> {
    let mut env = LunarLander::new(config.clone())?;
    let mut rng = Rng::new(seed);
    let actions: Vec<Action> = (0..1000)
        .map(|_| {
            if config.continuous {
                Action::Continuous([rng.uniform(-1.0, 1.0) as f32, rng.uniform(-1.0, 1.0) as f32])
            } else {
                Action::Discrete(rng.integers(0, 4))
            }
        })
        .collect();
    env.reset(Some(seed));
    let (mut steps, mut episodes) = (0_u64, 0_u64);
    let started = Instant::now();
    while started.elapsed() < duration {
        for &action in &actions {
            let step = env.step(action)?;
            steps += 1;
            if step.terminated || step.truncated {
                env.reset(None);
                episodes += 1;
            }
        }
    }
    let elapsed_s = started.elapsed().as_secs_f64();
    Ok(StepThroughput { steps, episodes, elapsed_s, steps_per_s: steps as f64 / elapsed_s })
}

#[derive(Debug, Clone, Serialize)]
pub struct RenderCost {
    pub frames: u32,
    pub clear_ms_per_frame: f64,
    pub fog_ms_per_frame: f64,
    pub blur_ms_per_frame: f64,
}

pub fn render_cost(seed: u64, frames: u32) -> Result<RenderCost, EnvError> {
    let per_frame = |kind: Option<DisturbanceKind>| -> Result<f64, EnvError> {
        let mut env = match kind {
            None => LunarLander::new(LanderConfig::default())?,
            Some(kind) => {
                let config = DisturbanceConfig {
                    kind,
                    schedule: ScheduleConfig::Intervals { intervals_steps: vec![[0, u64::MAX]] },
                    ..Default::default()
                };
                let schedule = DisturbanceSchedule::new(config).expect("one open interval is a valid schedule");
                LunarLander::with_disturbances(LanderConfig::default(), schedule)?
            }
        };
        env.reset(Some(seed));
        env.step(Action::Discrete(0))?;
        let mut frame = Frame::new(1, 1);
        let started = Instant::now();
        for _ in 0..frames {
            render_into(&env, &mut frame);
        }
        Ok(started.elapsed().as_secs_f64() * 1e3 / f64::from(frames.max(1)))
    };
    Ok(RenderCost {
        frames,
        clear_ms_per_frame: per_frame(None)?,
        fog_ms_per_frame: per_frame(Some(DisturbanceKind::Fog))?,
        blur_ms_per_frame: per_frame(Some(DisturbanceKind::Blur))?,
    })
}
