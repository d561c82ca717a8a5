//! How many hand-over cases could any pilot save? For every case of the fixed hand-over set that
//! the committed autopilot loses within `HORIZON` steps, search open-loop rescues: hold one key
//! (or one key, then another) for a few steps, then let the autopilot fly. A case is saved when
//! some rescue keeps the lander airborne for the horizon. A lower bound on what is recoverable.
//! `cargo run --release -p blendlab-agents --example handover_rescue`

use blendlab_agents::autopilot::handover::{PrefixPilot, fly_prefix, handover_set};
use blendlab_agents::autopilot::{builtin_policy, discrete_actions};
use blendlab_env::{Action, LanderConfig};

const HORIZON: u32 = 1000;

fn survives(
    config: &LanderConfig,
    case: &blendlab_agents::autopilot::handover::HandoverCase,
    plan: &[(i64, u32)],
    policy: &blendlab_agents::a2c::A2cPolicy,
) -> bool {
    let Some((mut lander, mut obs)) = fly_prefix(config, case.pilot, case.seed, case.step).expect("fly") else {
        return false;
    };
    let mut planned = plan.iter().flat_map(|&(key, n)| std::iter::repeat_n(key, n as usize));
    for _ in 0..HORIZON {
        let key = planned.next().unwrap_or_else(|| discrete_actions(policy, &obs).expect("act")[0]);
        let step = lander.step(Action::Discrete(key)).expect("step");
        if step.terminated {
            return false;
        }
        obs = step.obs;
    }
    true
}

fn main() {
    tch::set_num_threads(1);
    let config = LanderConfig { max_episode_steps: u32::MAX, ..Default::default() };
    let policy = builtin_policy(tch::Device::Cpu).expect("autopilot");
    let set = handover_set(&config).expect("set");
    let durations = [5_u32, 10, 20, 40];
    let (mut lost, mut rescued_one, mut rescued_two) = (0, 0, 0);
    for case in set.iter().filter(|c| c.pilot == PrefixPilot::Random) {
        if survives(&config, case, &[], &policy) {
            continue;
        }
        lost += 1;
        let one: Vec<Vec<(i64, u32)>> = (0..4).flat_map(|k| durations.iter().map(move |&n| vec![(k, n)])).collect();
        if one.iter().any(|plan| survives(&config, case, plan, &policy)) {
            rescued_one += 1;
            continue;
        }
        let two = one.iter().flat_map(|a| one.iter().map(move |b| [a[0], b[0]]));
        if two.into_iter().any(|plan| survives(&config, case, &plan, &policy)) {
            rescued_two += 1;
        }
    }
    let random = set.iter().filter(|c| c.pilot == PrefixPilot::Random).count();
    println!(
        "random hand-overs: {random}; autopilot loses {lost} within {HORIZON} steps; one-key rescues save {rescued_one}, two-key rescues {rescued_two} more; {} lost to every rescue tried",
        lost - rescued_one - rescued_two
    );
}
