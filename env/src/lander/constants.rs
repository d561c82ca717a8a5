//! Gymnasium LunarLander-v3's constants (`docs/lunar-lander.md` §1.1), in its units:
//! pixel constants are divided by [`SCALE`] where they are used, as the original does.

pub const FPS: f64 = 50.0;
pub const DT_S: f64 = 1.0 / FPS;
pub const SCALE: f64 = 30.0;
pub const MAIN_ENGINE_POWER: f64 = 13.0;
pub const SIDE_ENGINE_POWER: f64 = 0.6;
pub const INITIAL_RANDOM_N: f64 = 1000.0;
pub const LANDER_POLY_PX: [(f64, f64); 6] =
    [(-14.0, 17.0), (-17.0, 0.0), (-17.0, -10.0), (17.0, -10.0), (17.0, 0.0), (14.0, 17.0)];
pub const LEG_AWAY_PX: f64 = 20.0;
pub const LEG_DOWN_PX: f64 = 18.0;
/// Half-extents of the leg box.
pub const LEG_W_PX: f64 = 2.0;
pub const LEG_H_PX: f64 = 8.0;
pub const LEG_SPRING_TORQUE_NM: f64 = 40.0;
/// The leg joints' motor speed (`motorSpeed = ±0.3`).
pub const LEG_MOTOR_SPEED_RAD_S: f64 = 0.3;
pub const SIDE_ENGINE_HEIGHT_PX: f64 = 14.0;
pub const SIDE_ENGINE_AWAY_PX: f64 = 12.0;
pub const MAIN_ENGINE_Y_LOCATION_PX: f64 = 4.0;
pub const VIEWPORT_W_PX: usize = 600;
pub const VIEWPORT_H_PX: usize = 400;
pub const W_M: f64 = VIEWPORT_W_PX as f64 / SCALE;
pub const H_M: f64 = VIEWPORT_H_PX as f64 / SCALE;
pub const CHUNKS: usize = 11;
pub const HELIPAD_Y_M: f64 = H_M / 4.0;
pub const HELIPAD_X1_M: f64 = 8.0;
pub const HELIPAD_X2_M: f64 = 12.0;

pub const HULL_DENSITY: f64 = 5.0;
pub const LEG_DENSITY: f64 = 1.0;
/// Box2D's polygon radius: a skin on polygons and edges that sets when contact begins and the
/// rest height (two skins under the lowest leg corner).
pub const SKIN_M: f64 = 0.01;

/// Box2D island sleep (§1.10): the landing test.
pub const SLEEP_LINEAR_TOLERANCE_M_S: f64 = 0.01;
pub const SLEEP_ANGULAR_TOLERANCE_RAD_S: f64 = 2.0 / 180.0 * std::f64::consts::PI;
pub const TIME_TO_SLEEP_S: f64 = 0.5;

/// v3 observation bounds (§1.12); observations are not clipped to them.
pub const OBS_LOW: [f32; 8] = [-2.5, -2.5, -10.0, -10.0, -2.0 * std::f32::consts::PI, -10.0, -0.0, -0.0];
pub const OBS_HIGH: [f32; 8] = [2.5, 2.5, 10.0, 10.0, 2.0 * std::f32::consts::PI, 10.0, 1.0, 1.0];

/// The time limit of `gym.make("LunarLander-v3")`.
pub const MAX_EPISODE_STEPS: u32 = 1000;
