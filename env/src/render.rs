//! Rendering to a 600x400 RGB buffer with no window and no GPU, drawn as Gymnasium's pygame
//! renderer draws it (reference §1.16): black sky over white ground, the lander and legs in
//! their colours, the two yellow flags, and engine flames in place of particles.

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

/// An 8-bit RGB image, rows top to bottom (as `rgb_array` returns it: shape (400, 600, 3)).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

impl Frame {
    pub fn new(width: usize, height: usize) -> Self {
        Self { width, height, rgb: vec![0; width * height * 3] }
    }

    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    fn fill(&mut self, color: [u8; 3]) {
        for p in self.rgb.chunks_exact_mut(3) {
            p.copy_from_slice(&color);
        }
    }

    fn span(&mut self, y: usize, x0: usize, x1: usize, color: [u8; 3]) {
        let row = y * self.width * 3;
        for p in self.rgb[row + x0 * 3..row + (x1 + 1) * 3].chunks_exact_mut(3) {
            p.copy_from_slice(&color);
        }
    }

    fn put(&mut self, x: i64, y: i64, color: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&color);
        }
    }

    /// Scanline fill of a polygon (pixel coordinates), sampling pixel centres, even-odd rule.
    fn fill_polygon(&mut self, points: &[(f64, f64)], color: [u8; 3]) {
        if points.len() < 3 {
            return;
        }
        let (mut y_min, mut y_max) = (f64::INFINITY, f64::NEG_INFINITY);
        for &(_, y) in points {
            y_min = y_min.min(y);
            y_max = y_max.max(y);
        }
        let first = (y_min - 0.5).ceil().max(0.0) as usize;
        let last = ((y_max - 0.5).floor()).min(self.height as f64 - 1.0);
        if last < 0.0 {
            return;
        }
        let mut crossings: Vec<f64> = Vec::with_capacity(points.len());
        for y in first..=last as usize {
            let yc = y as f64 + 0.5;
            crossings.clear();
            for i in 0..points.len() {
                let (ax, ay) = points[i];
                let (bx, by) = points[(i + 1) % points.len()];
                if (ay <= yc && by > yc) || (by <= yc && ay > yc) {
                    crossings.push(ax + (yc - ay) / (by - ay) * (bx - ax));
                }
            }
            crossings.sort_by(f64::total_cmp);
            for pair in crossings.chunks_exact(2) {
                let x0 = (pair[0] - 0.5).ceil().max(0.0);
                let x1 = (pair[1] - 0.5).floor().min(self.width as f64 - 1.0);
                if x1 >= x0 {
                    self.span(y, x0 as usize, x1 as usize, color);
                }
            }
        }
    }

    fn line(&mut self, a: (f64, f64), b: (f64, f64), color: [u8; 3]) {
        let steps = (b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil().max(1.0) as usize;
        for i in 0..=steps {
            let t = i as f64 / steps as f64;
            self.put((a.0 + (b.0 - a.0) * t).floor() as i64, (a.1 + (b.1 - a.1) * t).floor() as i64, color);
        }
    }

    fn outline(&mut self, points: &[(f64, f64)], color: [u8; 3]) {
        for i in 0..points.len() {
            self.line(points[i], points[(i + 1) % points.len()], color);
        }
    }

    /// Two passes of a separable box blur of `radius` pixels.
    pub fn box_blur(&mut self, radius: usize) {
        if radius == 0 {
            return;
        }
        let mut scratch = vec![0_u8; self.rgb.len()];
        for _ in 0..2 {
            blur_pass(&self.rgb, &mut scratch, self.width, self.height, radius, true);
            blur_pass(&scratch, &mut self.rgb, self.width, self.height, radius, false);
        }
    }
}

/// A running-sum box blur along rows (`horizontal`) or columns, clamping at the borders. The
/// column pass keeps one running sum per pixel of a row and walks the rows in order, so both
/// passes read memory sequentially.
fn blur_pass(src: &[u8], dst: &mut [u8], width: usize, height: usize, radius: usize, horizontal: bool) {
    let window = (2 * radius + 1) as u32;
    // sum / window as a multiply and shift: with ceil(2^32 / d) this is exact for sums and
    // divisors below 2^16, and ours are at most 255 * window.
    let inverse = (1_u64 << 32).div_ceil(u64::from(window));
    let mean = |sum: u32| ((u64::from(sum) * inverse) >> 32) as u8;
    let r = radius as isize;
    if horizontal {
        let row_len = width * 3;
        for (src_row, dst_row) in src.chunks_exact(row_len).zip(dst.chunks_exact_mut(row_len)) {
            let at = |x: isize, c: usize| u32::from(src_row[x.clamp(0, width as isize - 1) as usize * 3 + c]);
            for c in 0..3 {
                let mut sum: u32 = (-r..=r).map(|x| at(x, c)).sum();
                for x in 0..width {
                    dst_row[x * 3 + c] = mean(sum);
                    sum += at(x as isize + r + 1, c);
                    sum -= at(x as isize - r, c);
                }
            }
        }
        return;
    }
    let row_len = width * 3;
    let row = |y: isize| {
        let y = y.clamp(0, height as isize - 1) as usize;
        &src[y * row_len..(y + 1) * row_len]
    };
    let mut sums = vec![0_u32; row_len];
    for y in -r..=r {
        for (sum, &v) in sums.iter_mut().zip(row(y)) {
            *sum += u32::from(v);
        }
    }
    for y in 0..height {
        for (out, sum) in dst[y * row_len..(y + 1) * row_len].iter_mut().zip(&sums) {
            *out = mean(*sum);
        }
        let (incoming, outgoing) = (row(y as isize + r + 1), row(y as isize - r));
        for ((sum, &add), &sub) in sums.iter_mut().zip(incoming).zip(outgoing) {
            *sum = *sum + u32::from(add) - u32::from(sub);
        }
    }
}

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
