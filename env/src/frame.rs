//! The image type the renderer draws into and the visual disturbances change: its own module
//! because both use it and neither should depend on the other.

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

    pub(crate) fn fill(&mut self, color: [u8; 3]) {
        for p in self.rgb.chunks_exact_mut(3) {
            p.copy_from_slice(&color);
        }
    }

    pub(crate) fn span(&mut self, y: usize, x0: usize, x1: usize, color: [u8; 3]) {
        let row = y * self.width * 3;
        for p in self.rgb[row + x0 * 3..row + (x1 + 1) * 3].chunks_exact_mut(3) {
            p.copy_from_slice(&color);
        }
    }

    pub(crate) fn put(&mut self, x: i64, y: i64, color: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&color);
        }
    }

    /// Scanline fill of a polygon (pixel coordinates), sampling pixel centres, even-odd rule.
    pub(crate) fn fill_polygon(&mut self, points: &[(f64, f64)], color: [u8; 3]) {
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

    pub(crate) fn line(&mut self, a: (f64, f64), b: (f64, f64), color: [u8; 3]) {
        let steps = (b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil().max(1.0) as usize;
        for i in 0..=steps {
            let t = i as f64 / steps as f64;
            self.put((a.0 + (b.0 - a.0) * t).floor() as i64, (a.1 + (b.1 - a.1) * t).floor() as i64, color);
        }
    }

    pub(crate) fn outline(&mut self, points: &[(f64, f64)], color: [u8; 3]) {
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
