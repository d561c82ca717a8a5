//! The operands of `dense`'s products: `a` through its strides, and the one check of every
//! operand against its shape that the kernels index behind.

/// `a` read as a matrix through strides, so that a transpose costs nothing.
#[derive(Debug, Clone, Copy)]
pub struct Strided<'a> {
    pub values: &'a [f32],
    pub row_stride: usize,
    pub depth_stride: usize,
}

impl<'a> Strided<'a> {
    /// A row-major `[rows][depth]` matrix.
    pub fn rows(values: &'a [f32], depth: usize) -> Self {
        Self { values, row_stride: depth, depth_stride: 1 }
    }

    /// The transpose of a row-major `[depth][rows]` matrix.
    pub fn transposed(values: &'a [f32], rows: usize) -> Self {
        Self { values, row_stride: 1, depth_stride: rows }
    }

    #[inline(always)]
    pub(super) fn at(&self, row: usize, step: usize) -> f32 {
        self.values[row * self.row_stride + step * self.depth_stride]
    }
}

/// Panics, naming the operand, unless `a` holds every `(row, step)` of `rows` and `depth`
/// through its strides, `b` `depth * cols` values and `c` `rows * cols` (in checked arithmetic:
/// this crate builds without overflow checks, and the AVX-512 kernel reads by pointer).
pub(super) fn check_operands(a: Strided<'_>, b: &[f32], depth: usize, rows: usize, cols: usize, c: &[f32]) {
    let last_of_a = rows
        .checked_sub(1)
        .and_then(|row| row.checked_mul(a.row_stride))
        .zip(depth.checked_sub(1).and_then(|step| step.checked_mul(a.depth_stride)))
        .and_then(|(row, step)| row.checked_add(step));
    assert!(
        rows == 0 || depth == 0 || last_of_a.is_some_and(|last| last < a.values.len()),
        "product: a holds {} values, fewer than {rows} rows of depth {depth} through strides ({}, {})",
        a.values.len(),
        a.row_stride,
        a.depth_stride
    );
    assert!(
        depth.checked_mul(cols).is_some_and(|n| b.len() >= n),
        "product: b holds fewer than {depth} x {cols} values"
    );
    assert!(rows.checked_mul(cols).is_some_and(|n| c.len() >= n), "product: c holds fewer than {rows} x {cols} values");
}
