//! Rendering to a 600x400 RGB buffer with no window and no GPU, drawn as Gymnasium's pygame
//! renderer draws it (reference §1.16): black sky over white ground, the lander and legs in
//! their colours, the two yellow flags, and engine flames in place of particles.

use crate::frame::Frame;
use crate::lander::constants::{HELIPAD_X1_M, HELIPAD_X2_M, HELIPAD_Y_M, SCALE, VIEWPORT_H_PX, VIEWPORT_W_PX};
use crate::lander::{LunarLander, Scene};

pub const WIDTH_PX: usize = VIEWPORT_W_PX;
pub const HEIGHT_PX: usize = VIEWPORT_H_PX;

const WHITE: [u8; 3] = [255, 255, 255];
const BLACK: [u8; 3] = [0, 0, 0];
const LANDER_FILL: [u8; 3] = [128, 102, 230];
const LANDER_OUTLINE: [u8; 3] = [77, 77, 128];
const FLAG_YELLOW: [u8; 3] = [204, 204, 0];
const FLAME_CORE: [u8; 3] = [255, 230, 120];
const FLAME_EDGE: [u8; 3] = [255, 110, 40];

/// Metres (y up) to pixels (y down).
fn px(p: (f64, f64)) -> (f64, f64) {
    (p.0 * SCALE, HEIGHT_PX as f64 - p.1 * SCALE)
}

/// Draws the lander's current state, then applies the visual disturbance of its last step.
pub fn render(env: &LunarLander) -> Frame {
    let mut frame = Frame::new(WIDTH_PX, HEIGHT_PX);
    render_into(env, &mut frame);
    frame
}

/// As [`render`], reusing `frame`'s buffer (a station renders every step).
pub fn render_into(env: &LunarLander, frame: &mut Frame) {
    if frame.width != WIDTH_PX || frame.height != HEIGHT_PX {
        *frame = Frame::new(WIDTH_PX, HEIGHT_PX);
    }
    frame.fill(WHITE);
    if let Some(scene) = env.scene() {
        draw_scene(&scene, frame);
    }
    env.disturbance().apply_to(frame);
}

fn draw_scene(scene: &Scene, frame: &mut Frame) {
    let t = &scene.terrain;
    for i in 0..t.chunk_x_m.len() - 1 {
        let (x1, y1, x2, y2) = (t.chunk_x_m[i], t.smooth_y_m[i], t.chunk_x_m[i + 1], t.smooth_y_m[i + 1]);
        let sky = [px((x1, y1)), px((x2, y2)), (x2 * SCALE, 0.0), (x1 * SCALE, 0.0)];
        frame.fill_polygon(&sky, BLACK);
    }
    draw_flames(scene, frame);
    for polygon in &scene.polygons {
        let points: Vec<(f64, f64)> = polygon.iter().copied().map(px).collect();
        frame.fill_polygon(&points, LANDER_FILL);
        frame.outline(&points, LANDER_OUTLINE);
    }
    for x in [HELIPAD_X1_M, HELIPAD_X2_M] {
        let pole_x = x * SCALE;
        let flag_y = HEIGHT_PX as f64 - HELIPAD_Y_M * SCALE;
        frame.line((pole_x, flag_y), (pole_x, flag_y - 50.0), WHITE);
        let flag = [(pole_x, flag_y - 50.0), (pole_x, flag_y - 40.0), (pole_x + 25.0, flag_y - 45.0)];
        frame.fill_polygon(&flag, FLAG_YELLOW);
        frame.outline(&flag, FLAG_YELLOW);
    }
}

/// Flames as triangles pointing away from the nozzles, their length set by the throttle.
fn draw_flames(scene: &Scene, frame: &mut Frame) {
    let (ox, oy) = scene.hull_origin;
    let (s, c) = scene.angle_rad.sin_cos();
    let body = |x: f64, y: f64| (ox + x * c - y * s, oy + x * s + y * c);
    if scene.main_power > 0.0 {
        let len = 0.5 + 0.6 * scene.main_power;
        let flame = [body(-0.25, -0.33), body(0.25, -0.33), body(0.0, -0.33 - len)];
        let core = [body(-0.12, -0.33), body(0.12, -0.33), body(0.0, -0.33 - 0.6 * len)];
        frame.fill_polygon(&flame.map(px), FLAME_EDGE);
        frame.fill_polygon(&core.map(px), FLAME_CORE);
    }
    if scene.side_power > 0.0 {
        // The jet leaves opposite to the push: action 1 (direction -1) pushes towards -x, so its
        // flame is on the +x side.
        let d = -f64::from(scene.side_direction);
        let len = 0.3 + 0.4 * scene.side_power;
        let flame = [body(d * 0.55, 0.38), body(d * 0.55, 0.55), body(d * (0.55 + len), 0.46)];
        frame.fill_polygon(&flame.map(px), FLAME_EDGE);
    }
}

/// 8-bit RGB pixels to a window's 32-bit `0x00RRGGBB` words (minifb's, X11's TrueColor), one
/// per pixel; here rather than in the window's crate so that it runs optimised in every build.
pub fn rgb_to_0rgb(rgb: &[u8], out: &mut [u32]) {
    for (px, word) in rgb.chunks_exact(3).zip(out.iter_mut()) {
        *word = (u32::from(px[0]) << 16) | (u32::from(px[1]) << 8) | u32::from(px[2]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_words_carry_red_green_blue_in_that_order() {
        let mut words = [0u32; 2];
        rgb_to_0rgb(&[0x12, 0x34, 0x56, 0xFF, 0x00, 0x80], &mut words);
        assert_eq!(words, [0x0012_3456, 0x00FF_0080]);
    }

    #[test]
    fn polygon_fill_covers_a_square_exactly() {
        let mut f = Frame::new(10, 10);
        f.fill_polygon(&[(2.0, 2.0), (6.0, 2.0), (6.0, 6.0), (2.0, 6.0)], WHITE);
        let lit = f.rgb.chunks_exact(3).filter(|p| p[0] == 255).count();
        assert_eq!(lit, 16);
        assert_eq!(f.pixel(2, 2), WHITE);
        assert_eq!(f.pixel(6, 6), BLACK);
    }

    #[test]
    fn blur_keeps_a_flat_image_flat_and_spreads_a_dot() {
        let mut f = Frame::new(20, 20);
        f.fill([100, 100, 100]);
        f.box_blur(3);
        assert!(f.rgb.iter().all(|&v| v == 100));
        let mut dot = Frame::new(21, 21);
        dot.put(10, 10, WHITE);
        dot.box_blur(2);
        assert!(dot.pixel(10, 10)[0] < 255 && dot.pixel(12, 10)[0] > 0);
    }
}
