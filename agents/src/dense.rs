//! Matrix products on host memory whose every output is one fixed sequence of f32 operations,
//! whatever CPU runs them: the same bits on every x86-64 (and every other) machine.
//!
//! Why: at the study's shapes (batch 128, hidden 64, ten critics) the learner spent about 70% of
//! its time in MKL's COMPATIBLE branch, the one MKL path pinned to give the same results on
//! Intel and AMD, which is SSE2 code. Here each output `c[m][n]` is `a(m, 0) * b[0][n]` plus
//! `a(m, 1) * b[1][n]`, ..., added in order from zero, with a separate multiply and add (Rust
//! never contracts them into a fused multiply-add). Blocking and vector width only decide which
//! outputs are computed side by side, never the order within one, so the wide kernels (AVX2,
//! AVX-512, chosen at run time) give the portable kernel's bits exactly:
//! `every_kernel_gives_the_portable_bits` checks it.

// Pointer reads and writes behind one bounds check per product, in the kernel that runs on the
// study's machines.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx512;
mod strided;

pub use strided::Strided;
use strided::check_operands;

/// Rows of `c` computed together at the edge where fewer than a block's columns are left: one
/// running sum per row, so that a product with one column (a Q head) is not one serial chain.
const EDGE_ROWS: usize = 16;

/// `c[m][n] = sum over p of a(m, p) * b[p][n]` for `c` `[rows][cols]`, `b` row-major
/// `[depth][cols]`; `c` is overwritten.
// The unsafe act here: calling a kernel compiled for a feature the CPU was just seen to have.
#[allow(unsafe_code)]
pub fn product(a: Strided<'_>, b: &[f32], depth: usize, rows: usize, cols: usize, c: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, the only feature the function enables. The kernel
            // checks the operands itself (it reads by pointer), so they are not checked here too.
            return unsafe { product_avx512(a, b, depth, rows, cols, c) };
        }
    }
    check_operands(a, b, depth, rows, cols, c);
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, the only feature the function enables.
            return unsafe { product_avx2(a, b, depth, rows, cols, c) };
        }
    }
    product_portable(a, b, depth, rows, cols, c);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn product_avx512(a: Strided<'_>, b: &[f32], depth: usize, rows: usize, cols: usize, c: &mut [f32]) {
    avx512::product(a, b, depth, rows, cols, c);
}

// Each generic kernel's block of `c` is as many running sums as its registers hold (16 of 256
// bits, 16 of 128), less room for a row of `b`.

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn product_avx2(a: Strided<'_>, b: &[f32], depth: usize, rows: usize, cols: usize, c: &mut [f32]) {
    product_blocks::<6, 16>(a, b, depth, rows, cols, c);
}

fn product_portable(a: Strided<'_>, b: &[f32], depth: usize, rows: usize, cols: usize, c: &mut [f32]) {
    product_blocks::<4, 8>(a, b, depth, rows, cols, c);
}

/// `c`'s block of `R` rows from `m` and `C` columns from `n`.
#[inline(always)]
fn block<const R: usize, const C: usize>(
    a: Strided<'_>,
    b: &[f32],
    depth: usize,
    cols: usize,
    (m, n): (usize, usize),
    c: &mut [f32],
) {
    let mut acc = [[0.0_f32; C]; R];
    for p in 0..depth {
        // By value: the row stays in registers across the block's rows.
        let b_row: [f32; C] = b[p * cols + n..][..C].try_into().expect("a block of b");
        for (r, acc_row) in acc.iter_mut().enumerate() {
            let x = a.at(m + r, p);
            for (sum, &y) in acc_row.iter_mut().zip(&b_row) {
                *sum += x * y;
            }
        }
    }
    for (r, acc_row) in acc.iter().enumerate() {
        c[(m + r) * cols + n..][..C].copy_from_slice(acc_row);
    }
}

/// Column `n` of `c` for the `R` rows from `m`: `block::<R, 1>`'s sums, with `a`'s rows (or,
/// transposed, its steps) read as slices, not value by value through the strides.
#[inline(always)]
fn column<const R: usize>(a: Strided<'_>, b: &[f32], depth: usize, cols: usize, (m, n): (usize, usize), c: &mut [f32]) {
    let mut acc = [0.0_f32; R];
    if a.depth_stride == 1 {
        let a_rows: [&[f32]; R] = std::array::from_fn(|r| &a.values[(m + r) * a.row_stride..][..depth]);
        for p in 0..depth {
            let y = b[p * cols + n];
            for (sum, row) in acc.iter_mut().zip(&a_rows) {
                *sum += row[p] * y;
            }
        }
    } else if a.row_stride == 1 {
        for p in 0..depth {
            let y = b[p * cols + n];
            let x: [f32; R] = a.values[p * a.depth_stride + m..][..R].try_into().expect("a column of a");
            for (sum, x) in acc.iter_mut().zip(x) {
                *sum += x * y;
            }
        }
    } else {
        return block::<R, 1>(a, b, depth, cols, (m, n), c);
    }
    for (r, sum) in acc.iter().enumerate() {
        c[(m + r) * cols + n] = *sum;
    }
}

#[inline(always)]
fn product_blocks<const R: usize, const C: usize>(
    a: Strided<'_>,
    b: &[f32],
    depth: usize,
    rows: usize,
    cols: usize,
    c: &mut [f32],
) {
    let (full_rows, full_cols) = (rows - rows % R, cols - cols % C);
    for m in (0..full_rows).step_by(R) {
        for n in (0..full_cols).step_by(C) {
            block::<R, C>(a, b, depth, cols, (m, n), c);
        }
    }
    for m in full_rows..rows {
        for n in (0..full_cols).step_by(C) {
            block::<1, C>(a, b, depth, cols, (m, n), c);
        }
    }
    let edge_rows = rows - rows % EDGE_ROWS;
    for n in full_cols..cols {
        for m in (0..edge_rows).step_by(EDGE_ROWS) {
            column::<EDGE_ROWS>(a, b, depth, cols, (m, n), c);
        }
        for m in edge_rows..rows {
            block::<1, 1>(a, b, depth, cols, (m, n), c);
        }
    }
}

/// `[rows][cols]` to `[cols][rows]`.
pub fn transpose(values: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0.0_f32; values.len()];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = values[r * cols + c];
        }
    }
    out
}

/// Column sums of a row-major `[rows][cols]` matrix, each added in row order.
pub fn column_sums(values: &[f32], cols: usize) -> Vec<f32> {
    let mut out = vec![0.0_f32; cols];
    for row in values.chunks_exact(cols) {
        for (sum, &v) in out.iter_mut().zip(row) {
            *sum += v;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn filled(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) % 2001) as f32 / 1000.0 - 1.0)
            .collect()
    }

    fn reference(a: Strided<'_>, b: &[f32], depth: usize, rows: usize, cols: usize) -> Vec<f32> {
        let mut c = vec![0.0_f32; rows * cols];
        for m in 0..rows {
            for n in 0..cols {
                let mut sum = 0.0_f32;
                for p in 0..depth {
                    sum += a.at(m, p) * b[p * cols + n];
                }
                c[m * cols + n] = sum;
            }
        }
        c
    }

    #[test]
    fn every_kernel_gives_the_portable_bits() {
        for &(rows, depth, cols) in &[
            (128, 9, 64),
            (128, 64, 64),
            (7, 5, 33),
            (64, 128, 1),
            (1, 128, 64),
            (130, 3, 17),
            (9, 128, 64),
            (128, 64, 1),
            (37, 11, 70),
            // The one-column kernel's vectors of 64 and 16 rows, and the rows after them.
            (200, 64, 1),
            (17, 3, 1),
            (5, 0, 3),
            (64, 128, 7),
            (128, 64, 8),
            (33, 2, 48),
        ] {
            let (a, b) = (filled(rows * depth, 3), filled(depth * cols, 9));
            for a in [Strided::rows(&a, depth), Strided::transposed(&a, rows)] {
                let want = reference(a, &b, depth, rows, cols);
                let mut portable = vec![f32::NAN; rows * cols];
                product_portable(a, &b, depth, rows, cols, &mut portable);
                let mut chosen = vec![f32::NAN; rows * cols];
                product(a, &b, depth, rows, cols, &mut chosen);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&portable), bits(&want), "portable kernel at {rows}x{depth}x{cols}");
                assert_eq!(bits(&chosen), bits(&want), "run-time kernel at {rows}x{depth}x{cols}");
                // Every wide kernel this CPU can run, not only the one it picks.
                #[cfg(target_arch = "x86_64")]
                #[allow(unsafe_code)]
                {
                    let mut wide = vec![f32::NAN; rows * cols];
                    if std::is_x86_feature_detected!("avx2") {
                        // SAFETY: the CPU has AVX2, checked just above.
                        unsafe { product_avx2(a, &b, depth, rows, cols, &mut wide) };
                        assert_eq!(bits(&wide), bits(&want), "AVX2 kernel at {rows}x{depth}x{cols}");
                    }
                    if std::is_x86_feature_detected!("avx512f") {
                        wide.fill(f32::NAN);
                        // SAFETY: the CPU has AVX-512F, checked just above.
                        unsafe { product_avx512(a, &b, depth, rows, cols, &mut wide) };
                        assert_eq!(bits(&wide), bits(&want), "AVX-512 kernel at {rows}x{depth}x{cols}");
                    }
                }
            }
        }
    }

    #[test]
    #[should_panic(expected = "a holds 63 values, fewer than 8 rows of depth 8")]
    fn a_short_operand_is_refused_by_name() {
        let (a, b) = (filled(63, 1), filled(64, 2));
        product(Strided::rows(&a, 8), &b, 8, 8, 8, &mut [0.0; 64]);
    }

    #[test]
    fn transpose_and_column_sums() {
        let v: Vec<f32> = (0..6).map(|i| i as f32).collect();
        assert_eq!(transpose(&v, 2, 3), vec![0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);
        assert_eq!(column_sums(&v, 3), vec![3.0, 5.0, 7.0]);
    }
}
