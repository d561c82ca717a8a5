//! A recording of one lander as the viewer bridge draws it, ending in the fog: terrain, pad,
//! flags, hull and legs, the engines and the fog overlay, with a layout of that view alone.
//! For the README's scene screenshot (`scripts/dev/viewer_screenshot.sh OUT.rrd OUT.png`).
//!
//!     cargo run -p blendlab-orchestrator --example scene_recording -- OUT.rrd [SEED]

use blendlab_core::subjects::builtin_profiles;
use blendlab_core::subjects::trial::BlendingTrial;
use blendlab_orchestrator::telemetry::viz::log_scene;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = args.next().ok_or("usage: scene_recording OUT.rrd [SEED]")?;
    let seed: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(7);
    let profiles = builtin_profiles()?;
    let profile = profiles.iter().find(|p| p.name == "expressive").ok_or("no expressive profile")?;
    let autopilot = blendlab_agents::autopilot::builtin_policy(tch::Device::Cpu)?;
    let mut trial = BlendingTrial::new(profile, 10.0, 10.0, seed)?;
    let rec = rerun::RecordingStreamBuilder::new("blendlab").recording_name("scene").save(&out)?;
    let root = "scene/s01/st-s01";
    // A plot of the flight above the lander: the screenshot harness's pointer rests near the
    // window's top left, where a hover tooltip would otherwise cover the lander.
    let view = rerun::blueprint::Vertical::new([
        rerun::blueprint::TimeSeriesView::new("height and fog")
            .with_origin(root)
            .with_contents([format!("+ {root}/height"), format!("+ {root}/disturbed")])
            .into(),
        rerun::blueprint::Spatial2DView::new("lander").with_origin(format!("{root}/lander")).into(),
    ])
    .with_row_shares([0.36, 0.64]);
    let collapsed = rerun::blueprint::components::PanelState::Collapsed;
    rerun::blueprint::Blueprint::new(view)
        .with_selection_panel(rerun::blueprint::SelectionPanel::new().with_state(collapsed))
        .with_blueprint_panel(rerun::blueprint::BlueprintPanel::new().with_state(collapsed))
        .with_time_panel(rerun::blueprint::TimePanel::new().with_state(collapsed))
        .send(&rec, rerun::blueprint::BlueprintActivation { make_active: true, make_default: true })?;
    // The person flies in the clear, the autopilot once the fog is on: fly until it has been
    // on for a while with the lander still up, then log that moment (at game step 0, so that
    // the viewer shows it whatever its time cursor).
    let mut fogged_steps = 0;
    for _ in 0..5000 {
        let autopilot_flies = trial.disturbed();
        let step = trial.step(autopilot_flies, &autopilot)?;
        rec.set_time_sequence("game_step", trial.game_step() as i64);
        rec.log(format!("{root}/height"), &rerun::Scalars::single(f64::from(trial.lander_obs()[1])))?;
        rec.log(format!("{root}/disturbed"), &rerun::Scalars::single(f64::from(u8::from(trial.disturbed()))))?;
        fogged_steps = if trial.disturbed() && step.outcome.is_none() { fogged_steps + 1 } else { 0 };
        if fogged_steps >= 25 && trial.lander_obs()[1] > 0.3 {
            break;
        }
    }
    rec.set_time_sequence("game_step", 0);
    let scene = trial.scene(true).ok_or("no lander")?;
    log_scene(&rec, root, &scene, !trial.disturbed(), trial.disturbed(), true)?;
    eprintln!("game step {}, fog {}, episode {}", trial.game_step(), trial.disturbed(), trial.episode());
    rec.flush_blocking()?;
    println!("{out}");
    Ok(())
}
