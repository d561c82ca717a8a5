//! LunarLander in the style of Gymnasium's own tests (reference §3), plus the reference
//! distributions of §2 that the issue holds the port to.

use blendlab_env::continuous::ContinuousPlay;
use blendlab_env::eval::{Policy, evaluate, run_episode};
use blendlab_env::heuristic::heuristic;
use blendlab_env::lander::constants::{OBS_HIGH, OBS_LOW};
use blendlab_env::render::render;
use blendlab_env::vector::VecLander;
use blendlab_env::*;

fn lander(continuous: bool) -> LunarLander {
    LunarLander::new(LanderConfig { continuous, ..Default::default() }).expect("valid config")
}

fn trajectory(env: &mut LunarLander, seed: u64, steps: usize) -> Vec<(Vec<u32>, u64, bool)> {
    let (mut obs, _) = env.reset(Some(seed));
    let mut out = Vec::new();
    for _ in 0..steps {
        let step = env.step(heuristic(&obs, env.config().continuous)).expect("step");
        out.push((step.obs.map(f32::to_bits).to_vec(), step.reward.to_bits(), step.terminated));
        obs = step.obs;
        if step.terminated || step.truncated {
            break;
        }
    }
    out
}

#[test]
fn same_seed_gives_bit_identical_trajectories() {
    for continuous in [false, true] {
        let a = trajectory(&mut lander(continuous), 5, 400);
        let b = trajectory(&mut lander(continuous), 5, 400);
        assert_eq!(a, b);
        // Re-seeding the same env reproduces it too (v3 builds a fresh world each reset).
        let mut env = lander(continuous);
        let _ = trajectory(&mut env, 99, 50);
        assert_eq!(trajectory(&mut env, 5, 400), a);
        assert_ne!(trajectory(&mut lander(continuous), 6, 400), a);
    }
}

#[test]
fn reset_observation_matches_the_reference_distribution() {
    let mut env = lander(false);
    let (mut ys, mut vxs) = (Vec::new(), Vec::new());
    for seed in 0..1000 {
        let (obs, _) = env.reset(Some(seed));
        ys.push(f64::from(obs[1]));
        vxs.push(f64::from(obs[2]));
        assert_eq!((obs[6], obs[7]), (0.0, 0.0), "seed {seed}: legs touch at reset");
    }
    let (lo, hi) = ys.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &y| (l.min(y), h.max(y)));
    assert!(lo >= 1.39 && hi <= 1.43, "y range [{lo}, {hi}]");
    let mean = vxs.iter().sum::<f64>() / 1000.0;
    let std = (vxs.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 1000.0).sqrt();
    assert!((std - 0.468).abs() <= 0.2 * 0.468, "vx std {std}");
}

#[test]
fn observations_stay_inside_the_declared_bounds_during_heuristic_play() {
    for continuous in [false, true] {
        let mut env = lander(continuous);
        for seed in 0..20 {
            let (mut obs, _) = env.reset(Some(seed));
            loop {
                for (i, v) in obs.iter().enumerate() {
                    assert!((OBS_LOW[i]..=OBS_HIGH[i]).contains(v), "seed {seed}: obs[{i}] = {v}");
                }
                let step = env.step(heuristic(&obs, continuous)).expect("step");
                obs = step.obs;
                assert!(step.reward.is_finite());
                if step.terminated || step.truncated {
                    break;
                }
            }
        }
    }
}

#[test]
fn bad_actions_are_errors_and_change_nothing() {
    let mut env = lander(false);
    env.reset(Some(3));
    assert_eq!(env.step(Action::Discrete(4)), Err(EnvError::ActionOutOfRange(4)));
    assert_eq!(env.step(Action::Discrete(-1)), Err(EnvError::ActionOutOfRange(-1)));
    assert!(matches!(env.step(Action::Continuous([0.0, 0.0])), Err(EnvError::WrongActionKind { .. })));
    let after_errors = env.step(Action::Discrete(2)).expect("valid");
    let mut fresh = lander(false);
    fresh.reset(Some(3));
    assert_eq!(fresh.step(Action::Discrete(2)).expect("valid"), after_errors, "errors left no trace");

    let mut env = lander(true);
    env.reset(Some(3));
    assert!(matches!(env.step(Action::Continuous([f32::NAN, 0.0])), Err(EnvError::NanAction(..))));
    assert!(matches!(env.step(Action::Continuous([0.0, f32::NAN])), Err(EnvError::NanAction(..))));
    assert!(matches!(env.step(Action::Discrete(0)), Err(EnvError::WrongActionKind { .. })));
    assert_eq!(lander(false).step(Action::Discrete(0)), Err(EnvError::NotReset));
}

#[test]
fn continuous_actions_beyond_the_bounds_act_like_the_bounds() {
    for (beyond, bound) in [([101.0, 0.0], [1.0, 0.0]), ([-101.0, -101.0], [-1.0, -1.0]), ([0.0, 100.7], [0.0, 1.0])] {
        let mut a = lander(true);
        let mut b = lander(true);
        a.reset(Some(42));
        b.reset(Some(42));
        let sa = a.step(Action::Continuous(beyond)).expect("clipped");
        let sb = b.step(Action::Continuous(bound)).expect("bound");
        assert_eq!(sa.obs, sb.obs, "{beyond:?}");
    }
}

/// One step's effect of an engine, as the difference from a no-op step, averaged over seeds:
/// the reference's figures (seed 5) include that seed's engine dispersion, our generator draws
/// other dispersions, so the comparison is with the mean.
fn mean_engine_effect(action: Action) -> (f32, f32, f32) {
    let seeds = 0..40_u64;
    let n = seeds.clone().count() as f32;
    let mut sum = (0.0, 0.0, 0.0);
    for seed in seeds {
        let mut noop = lander(false);
        let mut fired = lander(false);
        noop.reset(Some(seed));
        fired.reset(Some(seed));
        let a = noop.step(Action::Discrete(0)).expect("step").obs;
        let b = fired.step(action).expect("step").obs;
        // obs units to SI: vx * 5, vy * 7.5, omega * 2.5
        sum.0 += (b[2] - a[2]) * 5.0;
        sum.1 += (b[3] - a[3]) * 7.5;
        sum.2 += (b[5] - a[5]) * 2.5;
    }
    (sum.0 / n, sum.1 / n, sum.2 / n)
}

#[test]
fn engines_push_the_way_the_reference_says() {
    let (dvx, _, dw) = mean_engine_effect(Action::Discrete(1));
    // Ours average +0.105 and -0.094 rad/s (Box2D's seed 5: +0.099 and -0.0985).
    assert!((dvx + 0.0495).abs() < 0.006 && (dw - 0.099).abs() < 0.015, "action 1: dvx {dvx}, dw {dw}");
    let (dvx, _, dw) = mean_engine_effect(Action::Discrete(3));
    assert!((dvx - 0.049).abs() < 0.006 && (dw + 0.0985).abs() < 0.015, "action 3: dvx {dvx}, dw {dw}");
    let (_, dvy, _) = mean_engine_effect(Action::Discrete(2));
    assert!((dvy - 0.312).abs() < 0.03, "action 2: dvy {dvy}");
}

#[test]
fn the_heuristic_lands_seed_1_and_comes_to_rest_like_box2d() {
    let mut env = lander(false);
    let (mut obs, _) = env.reset(Some(1));
    let mut total = 0.0;
    let step = loop {
        let step = env.step(heuristic(&obs, false)).expect("step");
        total += step.reward;
        obs = step.obs;
        if step.terminated || step.truncated {
            break step;
        }
    };
    assert_eq!(step.info.outcome, Some(Outcome::Landed), "return {total}");
    assert!(total > 100.0, "Gymnasium's own bar; it gives 260.9: {total}");
    assert!(step.obs[1].abs() < 0.01, "rest height y_obs {}", step.obs[1]);
    let [a, b] = env.joint_angles().expect("world");
    assert!((a - 0.396).abs() < 0.03 && (b + 0.396).abs() < 0.03, "joint angles {a} {b}");
}

#[test]
fn the_time_limit_truncates_and_does_not_terminate() {
    let mut env = LunarLander::new(LanderConfig { max_episode_steps: 10, ..Default::default() }).expect("config");
    env.reset(Some(0));
    let mut last = None;
    for _ in 0..10 {
        last = Some(env.step(Action::Discrete(2)).expect("step"));
    }
    let last = last.expect("ten steps");
    assert!(last.truncated && !last.terminated);
    assert_eq!(last.info.outcome, Some(Outcome::TimeLimit));
    assert_eq!(env.step(Action::Discrete(0)), Err(EnvError::EpisodeOver));
}

fn summary(policy: Policy, continuous: bool) -> blendlab_env::eval::EvalSummary {
    let config = LanderConfig { continuous, ..Default::default() };
    evaluate(policy, &config, 200, 0, |_| {}).expect("eval").0
}

#[test]
fn heuristic_discrete_matches_the_reference_returns() {
    let s = summary(Policy::Heuristic, false);
    assert!((s.return_mean - 244.8).abs() <= 25.0 && s.frac_return_gt_200 >= 0.85, "{s:#?}");
    // Landers come to rest as fast as Box2D's (248.9 steps on average, 0.5% at the time limit):
    // in continuous play the landing rate is what a pilot earns in clear weather.
    assert!((s.length_mean - 248.9).abs() <= 0.1 * 248.9, "mean length {}", s.length_mean);
    assert!(s.outcomes["time_limit"] <= 0.015, "time limits {}", s.outcomes["time_limit"]);
}

#[test]
fn heuristic_continuous_matches_the_reference_returns() {
    let s = summary(Policy::Heuristic, true);
    assert!((s.return_mean - 284.6).abs() <= 25.0 && s.frac_return_gt_200 >= 0.95, "{s:#?}");
}

#[test]
fn random_and_noop_match_the_reference() {
    let random = summary(Policy::Random, false);
    assert!((random.return_mean - -193.2).abs() <= 40.0, "{random:#?}");
    let noop = summary(Policy::Noop, false);
    assert!(noop.outcomes["crash"] >= 0.95, "{noop:#?}");
}

#[test]
fn an_episode_is_a_function_of_its_seed() {
    let config = LanderConfig::default();
    let a = run_episode(Policy::Random, &config, 17).expect("episode");
    let b = run_episode(Policy::Random, &config, 17).expect("episode");
    assert_eq!(a, b);
}

fn fogged(seed: u64, intervals: Vec<[u64; 2]>, kind: DisturbanceKind) -> LunarLander {
    let schedule = DisturbanceSchedule::new(DisturbanceConfig {
        kind,
        seed,
        schedule: ScheduleConfig::Intervals { intervals_steps: intervals },
        ..Default::default()
    })
    .expect("schedule");
    LunarLander::with_disturbances(LanderConfig::default(), schedule).expect("config")
}

#[test]
fn fog_hides_the_lander_and_is_reported_on_exactly_its_steps() {
    // Two landers in different poses (different env seeds), the same fog seed.
    let mut a = fogged(7, vec![[5, 15]], DisturbanceKind::Fog);
    let mut b = fogged(7, vec![[5, 15]], DisturbanceKind::Fog);
    a.reset(Some(1));
    b.reset(Some(2));
    let mut fog_steps = Vec::new();
    for t in 0..25_u64 {
        let sa = a.step(Action::Discrete(2)).expect("step");
        let sb = b.step(Action::Discrete(0)).expect("step");
        assert_eq!(sa.info.disturbance, sb.info.disturbance);
        assert_eq!(sa.info.disturbance.clock_step, t);
        if sa.info.disturbance.active {
            fog_steps.push(t);
        }
        let (fa, fb) = (render(&a), render(&b));
        if sa.info.disturbance.is_fog() {
            assert_eq!(fa, fb, "step {t}: fogged frames must not show the lander");
        } else {
            assert_ne!(fa, fb, "step {t}: clear frames show two different landers");
        }
    }
    assert_eq!(fog_steps, (5..15).collect::<Vec<_>>());
}

#[test]
fn visual_disturbances_never_touch_physics_and_wind_does_only_while_on() {
    let plain = trajectory(&mut lander(false), 4, 300);
    for kind in [DisturbanceKind::Fog, DisturbanceKind::Blur] {
        assert_eq!(trajectory(&mut fogged(3, vec![[0, 1000]], kind), 4, 300), plain, "{kind:?}");
    }
    let windy = trajectory(&mut fogged(3, vec![[20, 200]], DisturbanceKind::Wind), 4, 300);
    assert_eq!(windy[..20], plain[..20], "no wind before its interval");
    assert_ne!(windy[20..40], plain[20..40], "wind while on");
}

#[test]
fn blur_leaves_the_lander_visible_but_changes_the_frame() {
    let mut clear = lander(false);
    let mut blurred = fogged(1, vec![[0, 100]], DisturbanceKind::Blur);
    clear.reset(Some(8));
    blurred.reset(Some(8));
    clear.step(Action::Discrete(0)).expect("step");
    blurred.step(Action::Discrete(0)).expect("step");
    let (c, b) = (render(&clear), render(&blurred));
    assert_ne!(c, b);
    // Lander-coloured pixels are smeared, not gone: the blurred frame still has bluish pixels
    // near the top centre where the lander starts.
    let bluish = |f: &Frame| {
        (0..80)
            .flat_map(|y| (250..350).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                let [r, g, bl] = f.pixel(x, y);
                bl > 100 && bl > r && bl > g
            })
            .count()
    };
    assert!(bluish(&c) > 100 && bluish(&b) > 20, "clear {} blurred {}", bluish(&c), bluish(&b));
}

#[test]
fn rendering_draws_sky_ground_lander_and_flags() {
    let mut env = lander(false);
    env.reset(Some(0));
    let f = render(&env);
    assert_eq!((f.width, f.height, f.rgb.len()), (600, 400, 600 * 400 * 3));
    assert_eq!(f.pixel(0, 0), [0, 0, 0], "sky top-left");
    assert_eq!(f.pixel(0, 399), [255, 255, 255], "ground bottom-left");
    // The flag triangle spans 140..150 px above the bottom, from the pole at 240 px to 265 px.
    assert_eq!(f.pixel(245, 400 - 145), [204, 204, 0], "the left flag");
    assert_eq!(f.pixel(240, 400 - 120), [255, 255, 255], "the left pole");
    assert!(f.rgb.chunks_exact(3).any(|p| p == [128, 102, 230]), "the lander");
}

#[test]
fn continuous_play_starts_a_new_lander_at_once() {
    let (mut play, _) = ContinuousPlay::new(LunarLander::new(LanderConfig::default()).expect("config"), 11);
    let mut ends = 0;
    for _ in 0..2_000 {
        let s = play.step(Action::Discrete(0)).expect("never needs a reset");
        if s.step.terminated || s.step.truncated {
            ends += 1;
            assert_eq!(play.episode(), s.episode + 1);
            assert!((1.39..1.43).contains(&s.next_obs[1]), "fresh lander at the top: {}", s.next_obs[1]);
        } else {
            assert_eq!(s.next_obs, s.step.obs);
        }
    }
    assert!(ends >= 10, "no-op landers crash in about 70 steps; {ends} episodes ended");
    assert_eq!(play.steps(), 2_000);
}

#[test]
fn vectorised_stepping_is_deterministic_per_env_whatever_the_threads() {
    let config = LanderConfig::default();
    // Enough landers that two and three threads each get their grain's worth.
    let seeds: Vec<u64> = (1..=3 * blendlab_env::parallel::LANDER_STEP_GRAIN as u64).collect();
    let run = |threads| {
        let mut v = VecLander::new(&config, &seeds, threads).expect("config");
        let mut log = Vec::new();
        for _ in 0..300 {
            let actions: Vec<Action> = v.observations().iter().map(|o| heuristic(o, false)).collect();
            log.push(v.step(&actions).expect("step").iter().map(|s| s.next_obs.map(f32::to_bits)).collect::<Vec<_>>());
        }
        log
    };
    let single = run(1);
    assert_eq!(single, run(2));
    assert_eq!(single, run(3));
    let mut v = VecLander::new(&config, &seeds, 2).expect("config");
    let before = v.observations();
    let mut actions = vec![Action::Discrete(0); seeds.len()];
    actions[70] = Action::Discrete(7);
    assert_eq!(v.step(&actions).map(|_| ()), Err(EnvError::ActionOutOfRange(7)));
    assert_eq!(v.observations(), before, "one bad action moves no env");
}

#[test]
fn wind_offsets_are_drawn_from_the_seed() {
    let config = LanderConfig { enable_wind: true, ..Default::default() };
    let draw = |seed| LunarLander::new(config.clone()).expect("config").reset(Some(seed)).1;
    for seed in [0, 10, 20, 30, 40] {
        let first = draw(seed);
        assert!(first.wind_idx.is_some() && first.torque_idx.is_some());
        assert_eq!((first.wind_idx, first.torque_idx), (draw(seed).wind_idx, draw(seed).torque_idx));
        let differs = (seed + 1..=seed + 10).any(|other| draw(other).wind_idx != first.wind_idx);
        assert!(differs, "seed {seed}: every neighbour drew the same wind");
    }
    assert_eq!(lander(false).reset(Some(0)).1.wind_idx, None, "no wind, no draw");
}

#[test]
fn unseeded_resets_continue_the_seeded_stream() {
    let mut a = lander(false);
    let mut b = lander(false);
    assert_eq!(a.reset(Some(123)).0, b.reset(Some(123)).0);
    assert_eq!(a.reset(None).0, b.reset(None).0, "reset() after equal seeded resets is equal");
    let mut c = lander(false);
    c.reset(Some(456));
    assert_ne!(c.reset(None).0, a.reset(None).0);
}

#[test]
fn wind_pushes_an_airborne_lander() {
    let calm = trajectory(&mut lander(false), 2, 60);
    let mut windy_env = LunarLander::new(LanderConfig { enable_wind: true, ..Default::default() }).expect("config");
    let windy = trajectory(&mut windy_env, 2, 60);
    assert_ne!(calm, windy);
    let (obs, _) = windy_env.reset(Some(2));
    let step = windy_env.step(heuristic(&obs, false)).expect("step");
    assert!(step.info.wind_applied, "airborne landers feel the wind");
}

#[test]
fn the_disturbance_clock_runs_across_lander_resets() {
    // No-op landers crash in about 70 steps; fog from step 150 to 250 spans an episode boundary.
    let (mut play, _) = ContinuousPlay::new(fogged(5, vec![[150, 250]], DisturbanceKind::Fog), 9);
    let mut fog = Vec::new();
    for t in 0..400_u64 {
        let s = play.step(Action::Discrete(0)).expect("step");
        assert_eq!(s.step.info.disturbance.clock_step, t, "the clock counts play, not episode steps");
        if s.step.info.disturbance.is_fog() {
            fog.push((t, s.episode));
        }
    }
    assert_eq!(fog.iter().map(|&(t, _)| t).collect::<Vec<_>>(), (150..250).collect::<Vec<_>>());
    assert!(fog.first().map(|f| f.1) != fog.last().map(|f| f.1), "the fog outlived an episode");
}
