//! The AVX-512 kernel in intrinsics: each block's running sums stay in registers from the first
//! step to the store (compiled from the generic block, LLVM spilled them to the stack on every
//! step and kept a bounds check per value of `a`), and a one-column product (a Q head) puts rows
//! side by side in a vector's lanes instead of one scalar chain per row. Every output is still
//! `a(m, 0) * b[0][n]`, then `+ a(m, 1) * b[1][n]`, ..., a multiply and an add, from zero in order
//! of `p`: the portable kernel's bits.

use std::arch::x86_64::{
    __m512, __mmask16, _mm512_add_ps, _mm512_i32gather_ps, _mm512_loadu_ps, _mm512_mask_storeu_ps,
    _mm512_maskz_loadu_ps, _mm512_mul_ps, _mm512_mullo_epi32, _mm512_set_epi32, _mm512_set1_epi32, _mm512_set1_ps,
    _mm512_setzero_ps, _mm512_storeu_ps,
};

use super::strided::{Strided, check_operands};

const LANES: usize = 16;
/// Rows per block: 8 rows of two vectors are 16 running sums, half the registers, which left
/// the most room for the loads (4, 12 and 14 rows were slower at the study's shapes).
const BLOCK_ROWS: usize = 8;

/// The lanes of a vector that hold columns `n..cols`, at most 16 of them.
fn lanes_from(n: usize, cols: usize) -> __mmask16 {
    let k = cols.saturating_sub(n).min(LANES);
    ((1_u32 << k) - 1) as __mmask16
}

/// `c = a x b` as `super::product` defines it.
#[target_feature(enable = "avx512f")]
pub(super) fn product(a: Strided<'_>, b: &[f32], depth: usize, rows: usize, cols: usize, c: &mut [f32]) {
    if rows == 0 || cols == 0 {
        return;
    }
    // Every read and write of the blocks below, checked once: they index by pointer.
    check_operands(a, b, depth, rows, cols, c);
    let mut first_block_row = 0;
    let gather_fits = a.row_stride.checked_mul(LANES).is_some_and(|span| i32::try_from(span).is_ok());
    if cols == 1 && (a.row_stride == 1 || gather_fits) {
        while first_block_row + 4 * LANES <= rows {
            // SAFETY: rows `first_block_row..+64` are within `rows`, checked above with `b`'s
            // `depth` values and `c`'s `rows`; the gather's offsets fit an i32.
            unsafe { column::<4>(a, b, depth, first_block_row, c) };
            first_block_row += 4 * LANES;
        }
        while first_block_row + LANES <= rows {
            // SAFETY: as above, for 16 rows.
            unsafe { column::<1>(a, b, depth, first_block_row, c) };
            first_block_row += LANES;
        }
    }
    for n in (0..cols).step_by(2 * LANES) {
        let mut m = first_block_row;
        while m + BLOCK_ROWS <= rows {
            // SAFETY: rows `m..m + 8` are within `rows` and columns from `n` are masked to `cols`.
            unsafe { block::<BLOCK_ROWS>(a, b, depth, cols, (m, n), c) };
            m += BLOCK_ROWS;
        }
        while m < rows {
            // SAFETY: as above, for one row.
            unsafe { block::<1>(a, b, depth, cols, (m, n), c) };
            m += 1;
        }
    }
}

/// `c`'s rows `m..m + R` at columns `n..n + 32`, fewer where `cols` ends (masked).
/// Safety: `a` holds `(row, p)` for those rows and every `p < depth`; `b` is `[depth][cols]`
/// and `c` `[rows][cols]` with `m + R <= rows`.
#[target_feature(enable = "avx512f")]
unsafe fn block<const R: usize>(
    a: Strided<'_>,
    b: &[f32],
    depth: usize,
    cols: usize,
    (m, n): (usize, usize),
    c: &mut [f32],
) {
    let (low_lanes, high_lanes) = (lanes_from(n, cols), lanes_from(n + LANES, cols));
    let row_offsets: [usize; R] = std::array::from_fn(|r| r * a.row_stride);
    let mut sums: [[__m512; 2]; R] = [[_mm512_setzero_ps(); 2]; R];
    let mut a_step = a.values.as_ptr().wrapping_add(m * a.row_stride);
    let mut b_row = b.as_ptr().wrapping_add(n);
    for _ in 0..depth {
        // SAFETY: the masks keep both loads inside row `p` of `b`; a masked-off lane reads nothing.
        let (low, high) = unsafe {
            (_mm512_maskz_loadu_ps(low_lanes, b_row), _mm512_maskz_loadu_ps(high_lanes, b_row.wrapping_add(LANES)))
        };
        for (row_sums, &offset) in sums.iter_mut().zip(&row_offsets) {
            // SAFETY: `(m + r, p)` of `a`, which the caller vouches for.
            let x = _mm512_set1_ps(unsafe { *a_step.wrapping_add(offset) });
            row_sums[0] = _mm512_add_ps(row_sums[0], _mm512_mul_ps(x, low));
            row_sums[1] = _mm512_add_ps(row_sums[1], _mm512_mul_ps(x, high));
        }
        a_step = a_step.wrapping_add(a.depth_stride);
        b_row = b_row.wrapping_add(cols);
    }
    let mut c_row = c.as_mut_ptr().wrapping_add(m * cols + n);
    for row_sums in &sums {
        // SAFETY: row `m + r` of `c` at the masked columns.
        unsafe {
            _mm512_mask_storeu_ps(c_row, low_lanes, row_sums[0]);
            _mm512_mask_storeu_ps(c_row.wrapping_add(LANES), high_lanes, row_sums[1]);
        }
        c_row = c_row.wrapping_add(cols);
    }
}

/// A one-column `c`'s rows `m..m + 16 V`, sixteen to a vector: `a`'s values read contiguously
/// where its rows are adjacent (a transposed operand), gathered otherwise.
/// Safety: `a` holds `(row, p)` for those rows and every `p < depth`, `b` `depth` values, `c`
/// those rows; `16 * a.row_stride` fits an i32.
#[target_feature(enable = "avx512f")]
unsafe fn column<const V: usize>(a: Strided<'_>, b: &[f32], depth: usize, m: usize, c: &mut [f32]) {
    let mut sums = [_mm512_setzero_ps(); V];
    let mut a_step = a.values.as_ptr().wrapping_add(m * a.row_stride);
    let vector_offsets: [usize; V] = std::array::from_fn(|v| v * LANES * a.row_stride);
    let lane_offsets = _mm512_mullo_epi32(
        _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
        _mm512_set1_epi32(a.row_stride as i32),
    );
    for &y in &b[..depth] {
        let y = _mm512_set1_ps(y);
        for (sum, &offset) in sums.iter_mut().zip(&vector_offsets) {
            let rows_base = a_step.wrapping_add(offset);
            // SAFETY: sixteen rows of `a` at step `p`, as the caller vouches.
            let x = unsafe {
                if a.row_stride == 1 {
                    _mm512_loadu_ps(rows_base)
                } else {
                    _mm512_i32gather_ps::<4>(lane_offsets, rows_base.cast())
                }
            };
            *sum = _mm512_add_ps(*sum, _mm512_mul_ps(x, y));
        }
        a_step = a_step.wrapping_add(a.depth_stride);
    }
    for (v, sum) in sums.iter().enumerate() {
        // SAFETY: rows `m + 16 v..+16` of the one-column `c`.
        unsafe { _mm512_storeu_ps(c.as_mut_ptr().wrapping_add(m + v * LANES), *sum) };
    }
}
