//! Out-of-place transposition of a strided 2-D block: the channels-first ↔
//! channels-last reshuffles inside the fused kernels (the cost volume stages
//! features channels-last for its gathers and its products channels-first for
//! its convolution).
//!
//! ```text
//! dst[j · dst_stride + i] = src[i · src_stride + j]        i < rows, j < cols
//! ```
//!
//! A copy changes no value, so every path gives the same bits. f32 on a CPU
//! with AVX2 moves 8 × 8 tiles through registers (eight row loads, 24
//! shuffles, eight column stores instead of 64 scalar strided moves); the
//! rest, and every other type, runs [`naive_transpose`], its twin.

use crate::element::Element;
use std::any::TypeId;

/// `dst[j · dst_stride + i] = src[i · src_stride + j]` for `i < rows`,
/// `j < cols` (see the module docs). Panics if a slice is too short for the
/// block, which is a bug in the caller, not bad input.
pub(crate) fn transpose<T: Element>(
    src: &[T],
    src_stride: usize,
    rows: usize,
    cols: usize,
    dst: &mut [T],
    dst_stride: usize,
) {
    if rows == 0 || cols == 0 {
        return;
    }
    assert!(
        src.len() >= (rows - 1) * src_stride + cols && dst.len() >= (cols - 1) * dst_stride + rows,
        "transpose: {rows}×{cols} block does not fit (src {} / stride {src_stride}, dst {} / stride {dst_stride})",
        src.len(),
        dst.len()
    );
    #[cfg(target_arch = "x86_64")]
    if TypeId::of::<T>() == TypeId::of::<f32>()
        && std::is_x86_feature_detected!("avx2")
        && rows >= 8
        && cols >= 8
    {
        // SAFETY: T is f32 (checked just above), so both slices are f32
        // slices of the same length; the bounds were asserted; the CPU has AVX2.
        unsafe {
            let src32 = std::slice::from_raw_parts(src.as_ptr().cast::<f32>(), src.len());
            let dst32 = std::slice::from_raw_parts_mut(dst.as_mut_ptr().cast::<f32>(), dst.len());
            avx2::transpose_f32(src32, src_stride, rows, cols, dst32, dst_stride);
        }
        return;
    }
    naive_transpose(src, src_stride, rows, cols, dst, dst_stride);
}

/// The element-by-element twin of [`transpose`].
pub(crate) fn naive_transpose<T: Copy>(
    src: &[T],
    src_stride: usize,
    rows: usize,
    cols: usize,
    dst: &mut [T],
    dst_stride: usize,
) {
    for i in 0..rows {
        for (j, &v) in src[i * src_stride..][..cols].iter().enumerate() {
            dst[j * dst_stride + i] = v;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::naive_transpose;
    use std::arch::x86_64::*;

    /// [`super::transpose`] for f32: whole 8 × 8 tiles in registers, the
    /// ragged right and bottom edges element by element.
    ///
    /// # Safety
    /// The CPU must have AVX2; the block must fit both slices (checked by the caller).
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn transpose_f32(
        src: &[f32],
        src_stride: usize,
        rows: usize,
        cols: usize,
        dst: &mut [f32],
        dst_stride: usize,
    ) {
        let (full_rows, full_cols) = (rows / 8 * 8, cols / 8 * 8);
        let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
        for i0 in (0..full_rows).step_by(8) {
            for j0 in (0..full_cols).step_by(8) {
                // SAFETY: rows i0..i0 + 8 and columns j0..j0 + 8 lie inside
                // the asserted block of both slices.
                tile(
                    s.add(i0 * src_stride + j0),
                    src_stride,
                    d.add(j0 * dst_stride + i0),
                    dst_stride,
                );
            }
        }
        // Right edge (columns past the last whole tile) of the tiled rows,
        // then the bottom rows, whole.
        if full_cols < cols {
            for i in 0..full_rows {
                for j in full_cols..cols {
                    dst[j * dst_stride + i] = src[i * src_stride + j];
                }
            }
        }
        if full_rows < rows {
            naive_transpose(
                &src[full_rows * src_stride..],
                src_stride,
                rows - full_rows,
                cols,
                &mut dst[full_rows..],
                dst_stride,
            );
        }
    }

    /// One 8 × 8 tile: eight row loads, the unpack / shuffle / lane-swap
    /// network, eight column stores.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn tile(s: *const f32, ss: usize, d: *mut f32, ds: usize) {
        let r: [__m256; 8] = std::array::from_fn(|i| _mm256_loadu_ps(s.add(i * ss)));
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        let t4 = _mm256_unpacklo_ps(r[4], r[5]);
        let t5 = _mm256_unpackhi_ps(r[4], r[5]);
        let t6 = _mm256_unpacklo_ps(r[6], r[7]);
        let t7 = _mm256_unpackhi_ps(r[6], r[7]);
        let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        let columns = [
            _mm256_permute2f128_ps::<0x20>(u0, u4),
            _mm256_permute2f128_ps::<0x20>(u1, u5),
            _mm256_permute2f128_ps::<0x20>(u2, u6),
            _mm256_permute2f128_ps::<0x20>(u3, u7),
            _mm256_permute2f128_ps::<0x31>(u0, u4),
            _mm256_permute2f128_ps::<0x31>(u1, u5),
            _mm256_permute2f128_ps::<0x31>(u2, u6),
            _mm256_permute2f128_ps::<0x31>(u3, u7),
        ];
        for (j, c) in columns.into_iter().enumerate() {
            _mm256_storeu_ps(d.add(j * ds), c);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every block shape around the tile size, f32 (the AVX2 path where the
    /// CPU has it) and f64 (the twin), against the twin, with strides wider
    /// than the block and untouched padding checked.
    #[test]
    fn transpose_matches_its_twin() {
        for rows in [1, 3, 8, 9, 16, 21] {
            for cols in [1, 7, 8, 12, 32, 33] {
                let (ss, ds) = (cols + 3, rows + 5);
                let src: Vec<f32> = (0..rows * ss).map(|v| v as f32 * 0.5 - 7.0).collect();
                let mut fast = vec![-1.0f32; cols * ds];
                let mut slow = fast.clone();
                transpose(&src, ss, rows, cols, &mut fast, ds);
                naive_transpose(&src, ss, rows, cols, &mut slow, ds);
                assert_eq!(fast, slow, "{rows}×{cols}");
                for j in 0..cols {
                    for i in 0..ds {
                        let expected = if i < rows { src[i * ss + j] } else { -1.0 };
                        assert_eq!(fast[j * ds + i], expected, "{rows}×{cols} at ({i}, {j})");
                    }
                }
                let src64: Vec<f64> = src.iter().map(|&v| v as f64).collect();
                let mut out64 = vec![-1.0f64; cols * ds];
                transpose(&src64, ss, rows, cols, &mut out64, ds);
                let fast64: Vec<f64> = fast.iter().map(|&v| v as f64).collect();
                assert_eq!(out64, fast64, "{rows}×{cols} f64");
            }
        }
    }
}
