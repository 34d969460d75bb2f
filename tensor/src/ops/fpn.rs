//! The FPN's top-down merge (SPEC §3.2) in one pass: a coarse map upsampled
//! ×2 (nearest) plus a 1×1 lateral convolution of the finer map.
//!
//! # Math
//!
//! `coarse [B, C, h, w]`, `lateral [B, C_l, 2h, 2w]`, `weight [C, C_l, 1, 1]`,
//! `bias [C]` (optional):
//!
//! ```text
//! out[b, o, y, x] = coarse[b, o, ⌊y/2⌋, ⌊x/2⌋] + bias[o] + Σ_i weight[o, i] · lateral[b, i, y, x]
//! ```
//!
//! PyTorch (the reference's FeatureNet): `F.interpolate(coarse, scale_factor=2,
//! mode="nearest") + F.conv2d(lateral, weight, bias)`.
//!
//! The backward is that of its two parts: `d_coarse` sums each 2×2 block of
//! `d_out` ([`upsample_nearest2x_backward`]), and `d_lateral`, `d_weight`,
//! `d_bias` are the 1×1 convolution's gradients of `d_out`.
//!
//! # Why fused
//!
//! At full resolution the three separate results (the upsampled map, the
//! lateral convolution and their sum) are each `C = 32` channels of the image
//! size, the largest tensors of FeatureNet; writing one instead of three and
//! reading the lateral rows while they are in cache is most of the gain. The
//! kernel works on output rows: for each row it reads the `C_l` lateral rows
//! once and writes the `C` output rows, in a fixed order (`coarse + bias`
//! first, then the lateral terms in channel order, each a separate multiply
//! and add), so the result does not depend on the thread count or the CPU.

use crate::element::Element;
use crate::error::{Result, TensorError};
use crate::ops::conv::{self, Conv2dParams};
use crate::ops::interpolate::{upsample_nearest2x, upsample_nearest2x_backward};
use crate::ops::parallel::SharedMut;
use crate::ops::simd::simd_dispatch;
use crate::Tensor;
use rayon::prelude::*;

/// The shapes of a merge: `[B, C, h, w]` and `C_l`, after checking them.
fn check(
    op: &'static str,
    coarse: &[usize],
    lateral: &[usize],
    weight: &[usize],
    bias: Option<&[usize]>,
) -> Result<([usize; 4], usize)> {
    if coarse.len() != 4 || lateral.len() != 4 || weight.len() != 4 {
        let (shape, what) = if coarse.len() != 4 {
            (coarse, "coarse map [B, C, h, w]")
        } else if lateral.len() != 4 {
            (lateral, "lateral map [B, C_l, 2h, 2w]")
        } else {
            (weight, "1×1 weight [C, C_l, 1, 1]")
        };
        return Err(TensorError::BadRank {
            op,
            shape: shape.to_vec(),
            expected: format!("rank 4: {what}"),
        });
    }
    let [b, c, h, w] = [coarse[0], coarse[1], coarse[2], coarse[3]];
    let c_l = lateral[1];
    let mismatch = |lhs: &[usize], rhs: Vec<usize>, expected: &str| TensorError::ShapeMismatch {
        op,
        lhs: lhs.to_vec(),
        rhs,
        expected: expected.into(),
    };
    if lateral != [b, c_l, 2 * h, 2 * w] {
        return Err(mismatch(
            lateral,
            vec![b, c_l, 2 * h, 2 * w],
            "lateral [B, C_l, 2h, 2w] for coarse [B, C, h, w]",
        ));
    }
    if weight != [c, c_l, 1, 1] {
        return Err(mismatch(
            weight,
            vec![c, c_l, 1, 1],
            "1×1 weight [C, C_l, 1, 1]",
        ));
    }
    if let Some(bias) = bias {
        if bias != [c] {
            return Err(mismatch(bias, vec![c], "bias [C]"));
        }
    }
    Ok(([b, c, h, w], c_l))
}

/// `up2(coarse) + conv1x1(lateral, weight) + bias` (see the module docs).
/// Errors on shapes that do not fit together.
pub fn fpn_merge<T: Element>(
    coarse: &Tensor<T>,
    lateral: &Tensor<T>,
    weight: &Tensor<T>,
    bias: Option<&Tensor<T>>,
) -> Result<Tensor<T>> {
    let ([b, c, h, w], c_l) = check(
        "fpn_merge",
        coarse.shape(),
        lateral.shape(),
        weight.shape(),
        bias.map(|t| t.shape()),
    )?;
    let (h2, w2) = (2 * h, 2 * w);
    let plane = h2 * w2;
    let mut out = vec![T::zero(); b * c * plane];
    let zeros = vec![T::zero(); c];
    let bias = bias.map_or(&zeros[..], |t| t.data());
    let (coarse, lateral, weight) = (coarse.data(), lateral.data(), weight.data());
    // SAFETY: task (image, y) writes row y of every output channel of its
    // image, which no other task writes.
    let out_ptr = unsafe { SharedMut::new(&mut out) };
    (0..b * h2).into_par_iter().for_each(|row| {
        let (image, y) = (row / h2, row % h2);
        for o in 0..c {
            let src = &coarse[((image * c + o) * h + y / 2) * w..][..w];
            // row y of channel o of this image belongs to this task only
            let dst = out_ptr.slice(((image * c + o) * h2 + y) * w2, w2);
            let lateral_rows = |i: usize| &lateral[((image * c_l + i) * h2 + y) * w2..][..w2];
            merge_row(dst, src, bias[o], &weight[o * c_l..][..c_l], &lateral_rows);
        }
    });
    Tensor::from_vec(&[b, c, h2, w2], out)
}

/// One output row: `dst[x] = src[x/2] + bias`, then `dst += weight[i] · lateral(i)`
/// for every lateral channel `i` in order.
fn merge_row<'a, T: Element>(
    dst: &mut [T],
    src: &[T],
    bias: T,
    weight: &[T],
    lateral: &dyn Fn(usize) -> &'a [T],
) {
    for (pair, &v) in dst.chunks_exact_mut(2).zip(src) {
        pair[0] = v + bias;
        pair[1] = v + bias;
    }
    for (i, &wi) in weight.iter().enumerate() {
        axpy_simd(dst, lateral(i), wi);
    }
}

simd_dispatch!(avx2: axpy_simd => axpy(dst: &mut [T], x: &[T], a: T));

/// `dst += a · x` (a multiply then an add, as on every dispatch level).
#[inline(always)]
fn axpy<T: Element>(dst: &mut [T], x: &[T], a: T) {
    for (d, &v) in dst.iter_mut().zip(x) {
        *d += a * v;
    }
}

/// The merge from its definition, through the separate ops (the oracle of
/// the tests): `upsample_nearest2x(coarse) + (conv2d(lateral, weight) + bias)`.
pub fn naive_fpn_merge<T: Element>(
    coarse: &Tensor<T>,
    lateral: &Tensor<T>,
    weight: &Tensor<T>,
    bias: Option<&Tensor<T>>,
) -> Result<Tensor<T>> {
    check(
        "naive_fpn_merge",
        coarse.shape(),
        lateral.shape(),
        weight.shape(),
        bias.map(|t| t.shape()),
    )?;
    let up = upsample_nearest2x(coarse)?;
    let side = conv::naive_conv2d(lateral, weight, bias, &Conv2dParams::uniform(1, 0))?;
    crate::ops::elementwise::add(&up, &side)
}

/// The gradients of [`fpn_merge`] with respect to each of its inputs.
#[derive(Debug, Clone)]
pub struct FpnMergeGrads<T: Element> {
    pub coarse: Tensor<T>,
    pub lateral: Tensor<T>,
    pub weight: Tensor<T>,
    pub bias: Tensor<T>,
}

/// Backward of [`fpn_merge`]. `lateral` is needed for `d_weight`, `weight`
/// for `d_lateral`.
pub fn fpn_merge_backward<T: Element>(
    lateral: &Tensor<T>,
    weight: &Tensor<T>,
    d_out: &Tensor<T>,
) -> Result<FpnMergeGrads<T>> {
    let op = "fpn_merge_backward";
    let d = d_out.shape();
    if d.len() != 4 || !d[2].is_multiple_of(2) || !d[3].is_multiple_of(2) {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!("d_out {d:?} must be [B, C, 2h, 2w]"),
        });
    }
    let coarse_shape = [d[0], d[1], d[2] / 2, d[3] / 2];
    check(op, &coarse_shape, lateral.shape(), weight.shape(), None)?;
    let params = Conv2dParams::uniform(1, 0);
    let (d_weight, d_bias) = conv::conv2d_backward_weight(lateral, weight.shape(), &params, d_out)?;
    Ok(FpnMergeGrads {
        coarse: upsample_nearest2x_backward(d_out)?,
        lateral: conv::conv2d_backward_input(lateral.shape(), weight, &params, d_out)?,
        weight: d_weight,
        bias: d_bias,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::assert_close;

    fn values(shape: &[usize], seed: u64) -> Tensor<f64> {
        let mut s = seed;
        Tensor::from_fn(shape, |_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        })
    }

    #[test]
    fn matches_the_separate_ops() {
        for &(b, c, c_l, h, w, with_bias) in &[
            (1, 1, 1, 1, 1, false),
            (2, 3, 5, 3, 4, true),
            (1, 32, 8, 5, 7, true),
            (3, 4, 16, 2, 9, false),
        ] {
            let coarse = values(&[b, c, h, w], 1);
            let lateral = values(&[b, c_l, 2 * h, 2 * w], 2);
            let weight = values(&[c, c_l, 1, 1], 3);
            let bias = values(&[c], 4);
            let bias = with_bias.then_some(&bias);
            let fused = fpn_merge(&coarse, &lateral, &weight, bias).unwrap();
            let naive = naive_fpn_merge(&coarse, &lateral, &weight, bias).unwrap();
            assert_eq!(fused.shape(), naive.shape());
            assert_close(&fused, &naive, 1e-14);
        }
    }

    #[test]
    fn f32_result_does_not_depend_on_the_thread_count() {
        let to32 = |t: Tensor<f64>| Tensor::from_fn(t.shape(), |i| t.data()[i] as f32);
        let coarse = to32(values(&[2, 32, 6, 10], 5));
        let lateral = to32(values(&[2, 8, 12, 20], 6));
        let weight = to32(values(&[32, 8, 1, 1], 7));
        let bias = to32(values(&[32], 8));
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| fpn_merge(&coarse, &lateral, &weight, Some(&bias)).unwrap())
        };
        let one = run(1);
        assert_eq!(one.data(), run(3).data());
        let naive = naive_fpn_merge(&coarse, &lateral, &weight, Some(&bias)).unwrap();
        assert_close(&one, &naive, 1e-5);
    }

    #[test]
    fn backward_is_that_of_the_parts() {
        let lateral = values(&[2, 3, 4, 6], 9);
        let weight = values(&[5, 3, 1, 1], 10);
        let d_out = values(&[2, 5, 4, 6], 11);
        let FpnMergeGrads {
            coarse: d_coarse,
            lateral: d_lateral,
            weight: d_weight,
            bias: d_bias,
        } = fpn_merge_backward(&lateral, &weight, &d_out).unwrap();
        assert_eq!(d_coarse.shape(), [2, 5, 2, 3]);
        // d_coarse[b, o, y, x] = Σ of the 2×2 block; d_bias = Σ d_out per channel.
        let at = |t: &Tensor<f64>, i: [usize; 4]| {
            let s = t.shape();
            t.data()[((i[0] * s[1] + i[1]) * s[2] + i[2]) * s[3] + i[3]]
        };
        let block: f64 = (0..2)
            .flat_map(|a| (0..2).map(move |c| (a, c)))
            .map(|(a, c)| at(&d_out, [1, 4, 2 + a, 4 + c]))
            .sum();
        assert!((at(&d_coarse, [1, 4, 1, 2]) - block).abs() < 1e-14);
        let sum_c2: f64 = (0..2)
            .map(|b| {
                (0..24)
                    .map(|p| d_out.data()[(b * 5 + 2) * 24 + p])
                    .sum::<f64>()
            })
            .sum();
        assert!((d_bias.data()[2] - sum_c2).abs() < 1e-13);
        // d_lateral[b, i, p] = Σ_o w[o, i] d_out[b, o, p]; d_w[o, i] = Σ d_out[o] lateral[i].
        let dl: f64 = (0..5)
            .map(|o| weight.data()[o * 3 + 1] * d_out.data()[(5 + o) * 24 + 7])
            .sum();
        assert!((d_lateral.data()[(3 + 1) * 24 + 7] - dl).abs() < 1e-14);
        let dw: f64 = (0..2)
            .map(|b| {
                (0..24)
                    .map(|p| {
                        d_out.data()[(b * 5 + 3) * 24 + p] * lateral.data()[(b * 3 + 2) * 24 + p]
                    })
                    .sum::<f64>()
            })
            .sum();
        assert!((d_weight.data()[3 * 3 + 2] - dw).abs() < 1e-13);
    }

    #[test]
    fn mismatched_shapes_are_errors() {
        let coarse = values(&[1, 4, 3, 3], 1);
        let lateral = values(&[1, 2, 6, 5], 2);
        let weight = values(&[4, 2, 1, 1], 3);
        assert!(fpn_merge(&coarse, &lateral, &weight, None).is_err());
        let lateral = values(&[1, 2, 6, 6], 2);
        let bad_weight = values(&[4, 3, 1, 1], 3);
        assert!(fpn_merge(&coarse, &lateral, &bad_weight, None).is_err());
        let bad_bias = values(&[5], 4);
        assert!(fpn_merge(&coarse, &lateral, &weight, Some(&bad_bias)).is_err());
        assert!(fpn_merge(&values(&[4, 3, 3], 1), &lateral, &weight, None).is_err());
    }
}
