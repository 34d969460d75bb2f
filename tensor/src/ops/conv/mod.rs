//! Convolutions: `conv2d`, `conv3d` and their transposes, forward and backward.
//!
//! # Math (one spatial dimension shown; the others multiply in)
//!
//! Convolution (a cross-correlation, as in PyTorch), input `x [B, C_in, n]`,
//! weight `w [C_out, C_in, k]`, stride `s`, padding `p`:
//!
//! ```text
//! y[b, o, j] = bias[o] + Σ_{i, κ} w[o, i, κ] · x[b, i, j·s − p + κ]      (x = 0 outside 0..n)
//! n_out      = ⌊(n + 2p − k) / s⌋ + 1
//! ```
//!
//! Transposed convolution, weight stored input-channels first `wt [C_in, C_out, k]`:
//!
//! ```text
//! y[b, o, z] = bias[o] + Σ_{i} Σ_{j, κ : j·s − p + κ = z} x[b, i, j] · wt[i, o, κ]
//! n_out      = (n − 1)·s − 2p + k + output_padding,        output_padding < s
//! ```
//!
//! It is the adjoint (the input gradient) of the convolution with the same
//! weight memory read as `[C_out = C_in_t, C_in = C_out_t, k]`, and it is
//! computed that way here: `dcol = wᵀ · x` followed by a col2im scatter, with no
//! zero insertion.
//!
//! PyTorch equivalents (dilation 1, groups 1, `padding_mode="zeros"`):
//! `F.conv2d(x, w, b, stride, padding)`, `F.conv3d(x, w, b, stride, padding)`,
//! `F.conv_transpose2d(x, w, b, stride, padding, output_padding)`,
//! `F.conv_transpose3d(x, w, b, stride, padding, output_padding)`.
//!
//! # Kernels
//!
//! Everything runs on one 3-D geometry (2-D is depth 1). The forward is
//! im2col + GEMM on tiles of output rows: each rayon task gathers a
//! `[C_in·k³, n]` column tile into its own reusable buffer and calls a
//! single-threaded `T::gemm` (the GEMMs are thin, `M = C_out`, so splitting the
//! N axis across threads is what scales). The weight gradient is
//! `dW = Σ dY·colᵀ` on the same tiles with a per-task accumulator; the input
//! gradient is `dcol = Wᵀ·dY` then col2im, parallel over `(batch, input
//! channel)` planes so the scatter never races. Convolutions with one or two
//! output channels use direct row-AXPY / row-dot kernels instead (a GEMM with
//! `M = 1` is bandwidth-bound on the column buffer), which stream the input
//! rows per output plane; they fall back to the GEMM path when there are too
//! few planes to share out (a 2-D conv at batch 1). Strided convs first
//! rewrite each input row phase by phase (`x[0], x[s], …, x[1], x[1+s], …`)
//! so every tap reads a contiguous run.
//!
//! On x86-64 CPUs with AVX-512F, f32 convolutions with at least 8 output
//! channels and more than one tap run forward on a direct register-blocked kernel instead (`simd.rs`:
//! 8 output channels × 48 columns of accumulators, masked loads for the
//! padding, no column buffer); [`ConvImpl::Portable`] forces the portable
//! path above, its twin. Stride-1 input gradients (and stride-1 transposed
//! convs) with at least 8 input channels run on the same kernel, as the
//! convolution of `dy` with the flipped, channel-swapped weight; strided ones
//! (the DBR3d transposed convs, the strided convs' input gradients) run on it
//! phase by phase (`simd_backward.rs`: each output phase `z mod s` is a
//! stride-1 correlation with its subset of the taps). Weight gradients with
//! at least 8 output channels run on a direct register-blocked kernel
//! (`simd_backward.rs`: 8 output channels × 3 taps of accumulators over fixed
//! chunks of output rows, summed in chunk order). Without AVX-512F, CPUs with
//! AVX2 + FMA run the same schemes on 8-lane vectors (`avx2.rs`), except the
//! adjoints of narrow rows (strided ones below 128 columns, stride-1 ones of
//! 10 columns or fewer), where most of the AVX2 block's lanes would be masked
//! and the GEMM path measured faster (`kernels::direct_adjoint_pays`).
//!
//! 3×3 stride-1 2-D f32 convolutions with at least 16 input and 8 output
//! channels (forward and, through the same entry, stride-1 input gradients)
//! run on Winograd F(2×2, 3×3) instead (`winograd.rs`: AVX-512 with a
//! portable twin; the measured rule `ConvImpl::Auto` picks F(2,3) over
//! F(4×4, 3×3), which is as fast and less exact; [`ConvImpl::Direct`] keeps
//! the direct kernel, [`ConvImpl::WinogradF2`] / [`ConvImpl::WinogradF4`]
//! force a variant).
//!
//! Every forward stores through an [`Epilogue`] (per-channel bias, optional
//! ReLU), applied in registers by the AVX-512 kernel and on each finished
//! tile or plane by the portable ones; the `*_fused` functions expose it
//! (eval-mode `conv → BN → ReLU` with the BN folded into the weights is one
//! `conv*_fused` call). Outputs come from the buffer pool ([`crate::pool`]).
//!
//! The `naive_*` functions are direct loops straight from the formulas above;
//! they are the oracle of the tests.

#[cfg(target_arch = "x86_64")]
mod avx2;
mod epilogue;
mod kernels;
mod naive;
#[cfg(target_arch = "x86_64")]
mod simd;
#[cfg(target_arch = "x86_64")]
mod simd_backward;
#[cfg(test)]
mod tests;
mod winograd;
#[cfg(test)]
mod winograd_tests;

pub use epilogue::Epilogue;
pub use naive::{
    naive_conv2d, naive_conv3d, naive_conv3d_backward, naive_conv_transpose2d,
    naive_conv_transpose3d, naive_conv_transpose3d_backward,
};

use crate::element::Element;
use crate::error::{Result, TensorError};
use crate::Tensor;
use kernels::Geometry;

/// Stride, padding and output padding per spatial dimension (`N` = 2 or 3),
/// in the order (D,) H, W. Dilation is 1 and groups is 1.
///
/// `output_padding` only exists for the transposed convolutions (PyTorch's
/// `output_padding`, extra size added on one side of the output; it must be
/// smaller than the stride). For plain convolutions it must be all zeros.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvParams<const N: usize> {
    /// Step between output positions, in input samples; every entry ≥ 1.
    pub stride: [usize; N],
    /// Implicit zeros added on both sides of every spatial dimension.
    pub padding: [usize; N],
    /// Transposed convs only: extra output rows at the high end, `< stride`.
    pub output_padding: [usize; N],
}

/// Parameters of a 2-D (transposed) convolution: `[H, W]` entries.
pub type Conv2dParams = ConvParams<2>;
/// Parameters of a 3-D (transposed) convolution: `[D, H, W]` entries.
pub type Conv3dParams = ConvParams<3>;

impl<const N: usize> ConvParams<N> {
    /// Stride and padding per dimension, output padding 0.
    pub fn new(stride: [usize; N], padding: [usize; N]) -> Self {
        ConvParams {
            stride,
            padding,
            output_padding: [0; N],
        }
    }

    /// The same stride and padding on every dimension, output padding 0.
    pub fn uniform(stride: usize, padding: usize) -> Self {
        Self::new([stride; N], [padding; N])
    }

    /// The same parameters with the given output padding (transposed convs).
    pub fn with_output_padding(mut self, output_padding: [usize; N]) -> Self {
        self.output_padding = output_padding;
        self
    }
}

/// Which forward kernel family a convolution may use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ConvImpl {
    /// The fastest kernel for the shape, type and CPU (AVX-512 direct kernel
    /// for f32 when available, else the portable kernels).
    #[default]
    Auto,
    /// Only the portable kernels (im2col + GEMM, row-AXPY): the twin of the
    /// SIMD kernels, for tests and same-process benchmarks.
    Portable,
    /// [`ConvImpl::Auto`] without Winograd (the direct AVX-512 kernel where it
    /// applies), for comparisons.
    Direct,
    /// Winograd F(2×2, 3×3) wherever it applies (f32 3×3 stride-1 2-D convs,
    /// padding ≤ 2; AVX-512 when available, else its portable twin), else as
    /// [`ConvImpl::Direct`].
    WinogradF2,
    /// Winograd F(4×4, 3×3), as [`ConvImpl::WinogradF2`].
    WinogradF4,
}

fn invalid(op: &'static str, message: String) -> TensorError {
    TensorError::InvalidArgument { op, message }
}

/// Lifts `N`-dim spatial parameters to the 3-D geometry (2-D = depth 1).
fn lift<const N: usize>(values: [usize; N], fill: usize) -> [usize; 3] {
    let mut out = [fill; 3];
    out[3 - N..].copy_from_slice(&values);
    out
}

/// Checks ranks, channel counts, strides and the output size of a plain
/// convolution; returns its geometry.
fn conv_geometry<const N: usize>(
    op: &'static str,
    x_shape: &[usize],
    w_shape: &[usize],
    p: &ConvParams<N>,
) -> Result<Geometry> {
    let rank = N + 2;
    if x_shape.len() != rank {
        return Err(TensorError::BadRank {
            op,
            shape: x_shape.to_vec(),
            expected: format!("input of rank {rank} [B, C_in, spatial×{N}]"),
        });
    }
    if w_shape.len() != rank {
        return Err(TensorError::BadRank {
            op,
            shape: w_shape.to_vec(),
            expected: format!("weight of rank {rank} [C_out, C_in, kernel×{N}]"),
        });
    }
    if x_shape[1] != w_shape[1] {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: x_shape.to_vec(),
            rhs: w_shape.to_vec(),
            expected: "input channels x[1] == weight[1]".into(),
        });
    }
    if p.output_padding.iter().any(|&o| o != 0) {
        return Err(invalid(
            op,
            format!(
                "output_padding {:?} is only defined for transposed convolutions",
                p.output_padding
            ),
        ));
    }
    check_common(op, x_shape, w_shape, p)?;
    let input = lift::<N>(x_shape[2..].try_into().expect("rank checked"), 1);
    let kernel = lift::<N>(w_shape[2..].try_into().expect("rank checked"), 1);
    let stride = lift(p.stride, 1);
    let padding = lift(p.padding, 0);
    let mut output = [0; 3];
    for a in 0..3 {
        if input[a] + 2 * padding[a] < kernel[a] {
            return Err(invalid(
                op,
                format!(
                    "output size < 1: input {:?} with padding {:?} is smaller than kernel {:?}",
                    &x_shape[2..],
                    p.padding,
                    &w_shape[2..]
                ),
            ));
        }
        output[a] = (input[a] + 2 * padding[a] - kernel[a]) / stride[a] + 1;
    }
    Ok(Geometry {
        batch: x_shape[0],
        c_in: x_shape[1],
        c_out: w_shape[0],
        input,
        kernel,
        stride,
        padding,
        output,
    })
}

/// Checks the shapes of a transposed convolution; returns the geometry of the
/// convolution it is the adjoint of (whose *input* is the transposed conv's
/// output, and whose *output* is the transposed conv's input).
fn conv_transpose_geometry<const N: usize>(
    op: &'static str,
    x_shape: &[usize],
    w_shape: &[usize],
    p: &ConvParams<N>,
) -> Result<Geometry> {
    let rank = N + 2;
    if x_shape.len() != rank {
        return Err(TensorError::BadRank {
            op,
            shape: x_shape.to_vec(),
            expected: format!("input of rank {rank} [B, C_in, spatial×{N}]"),
        });
    }
    if w_shape.len() != rank {
        return Err(TensorError::BadRank {
            op,
            shape: w_shape.to_vec(),
            expected: format!("weight of rank {rank} [C_in, C_out, kernel×{N}]"),
        });
    }
    if x_shape[1] != w_shape[0] {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: x_shape.to_vec(),
            rhs: w_shape.to_vec(),
            expected: "input channels x[1] == weight[0] (transposed weight is [C_in, C_out, k…])"
                .into(),
        });
    }
    check_common(op, x_shape, w_shape, p)?;
    for a in 0..N {
        if p.output_padding[a] >= p.stride[a] {
            return Err(invalid(
                op,
                format!(
                    "output_padding {:?} must be smaller than stride {:?}",
                    p.output_padding, p.stride
                ),
            ));
        }
    }
    let small = lift::<N>(x_shape[2..].try_into().expect("rank checked"), 1);
    let kernel = lift::<N>(w_shape[2..].try_into().expect("rank checked"), 1);
    let stride = lift(p.stride, 1);
    let padding = lift(p.padding, 0);
    let output_padding = lift(p.output_padding, 0);
    let mut big = [0; 3];
    for a in 0..3 {
        let full = (small[a] - 1) * stride[a] + kernel[a] + output_padding[a];
        if full <= 2 * padding[a] {
            return Err(invalid(
                op,
                format!(
                    "output size < 1: input {:?}, kernel {:?}, stride {:?}, padding {:?}, output_padding {:?}",
                    &x_shape[2..], &w_shape[2..], p.stride, p.padding, p.output_padding
                ),
            ));
        }
        big[a] = full - 2 * padding[a];
    }
    Ok(Geometry {
        batch: x_shape[0],
        c_in: w_shape[1],
        c_out: w_shape[0],
        input: big,
        kernel,
        stride,
        padding,
        output: small,
    })
}

/// Checks shared by both kinds: positive strides, channels, kernel and input sizes.
fn check_common<const N: usize>(
    op: &'static str,
    x_shape: &[usize],
    w_shape: &[usize],
    p: &ConvParams<N>,
) -> Result<()> {
    if p.stride.contains(&0) {
        return Err(invalid(
            op,
            format!("stride {:?} must be ≥ 1 everywhere", p.stride),
        ));
    }
    if w_shape[..2].contains(&0) || w_shape[2..].contains(&0) {
        return Err(invalid(
            op,
            format!("weight {w_shape:?} has an empty channel or kernel axis"),
        ));
    }
    if x_shape[2..].contains(&0) {
        return Err(invalid(
            op,
            format!("input {x_shape:?} has an empty spatial axis"),
        ));
    }
    Ok(())
}

/// The shape `[B, C, spatial…]` of a tensor on one side of the geometry.
fn shape_of<const N: usize>(batch: usize, channels: usize, dims: [usize; 3]) -> Vec<usize> {
    let mut shape = vec![batch, channels];
    shape.extend_from_slice(&dims[3 - N..]);
    shape
}

fn check_bias<T: Element>(op: &'static str, bias: Option<&Tensor<T>>, c_out: usize) -> Result<()> {
    check_bias_shape(op, bias.map(|b| b.shape()), c_out)
}

fn check_bias_shape(op: &'static str, shape: Option<&[usize]>, c_out: usize) -> Result<()> {
    if let Some(shape) = shape {
        if shape != [c_out] {
            return Err(TensorError::ShapeMismatch {
                op,
                lhs: shape.to_vec(),
                rhs: vec![c_out],
                expected: "bias of shape [C_out]".into(),
            });
        }
    }
    Ok(())
}

/// A forward's bias: a tensor argument (whose shape is checked) or an
/// epilogue's slice, plus the ReLU flag.
struct Store<'a, T> {
    bias_shape: Option<Vec<usize>>,
    ep: Epilogue<'a, T>,
}

impl<'a, T: Element> Store<'a, T> {
    fn of_bias(bias: Option<&'a Tensor<T>>) -> Self {
        Store {
            bias_shape: bias.map(|b| b.shape().to_vec()),
            ep: Epilogue::bias(bias.map(|b| b.data())),
        }
    }

    fn of_epilogue(ep: Epilogue<'a, T>) -> Self {
        Store {
            bias_shape: ep.bias.map(|b| vec![b.len()]),
            ep,
        }
    }
}

fn check_same(op: &'static str, what: &str, got: &[usize], expected: &[usize]) -> Result<()> {
    if got != expected {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: got.to_vec(),
            rhs: expected.to_vec(),
            expected: format!("{what} of the shape on the right"),
        });
    }
    Ok(())
}

fn conv_nd<T: Element, const N: usize>(
    op: &'static str,
    x: &Tensor<T>,
    weight: &Tensor<T>,
    store: Store<'_, T>,
    p: &ConvParams<N>,
    imp: ConvImpl,
) -> Result<Tensor<T>> {
    let g = conv_geometry(op, x.shape(), weight.shape(), p)?;
    check_bias_shape(op, store.bias_shape.as_deref(), g.c_out)?;
    let ep = &store.ep;
    // fully overwritten by the kernel, so a reused buffer needs no zeroing
    let mut out = crate::pool::take(g.batch * g.c_out * g.out_plane());
    if winograd::dispatch(&g, x.data(), weight.data(), &mut out, ep, imp) {
        return Tensor::from_vec(&shape_of::<N>(g.batch, g.c_out, g.output), out);
    }
    kernels::conv_forward(
        &g,
        x.data(),
        weight.data(),
        &mut out,
        imp != ConvImpl::Portable,
        ep,
    );
    Tensor::from_vec(&shape_of::<N>(g.batch, g.c_out, g.output), out)
}

fn conv_nd_backward_input<T: Element, const N: usize>(
    op: &'static str,
    x_shape: &[usize],
    weight: &Tensor<T>,
    p: &ConvParams<N>,
    d_out: &Tensor<T>,
    imp: ConvImpl,
) -> Result<Tensor<T>> {
    let g = conv_geometry(op, x_shape, weight.shape(), p)?;
    check_same(
        op,
        "d_out",
        d_out.shape(),
        &shape_of::<N>(g.batch, g.c_out, g.output),
    )?;
    let mut d_x = vec![T::zero(); g.batch * g.c_in * g.in_plane()];
    kernels::conv_adjoint(
        &g,
        d_out.data(),
        weight.data(),
        &mut d_x,
        imp != ConvImpl::Portable,
        &Epilogue::none(),
    );
    Tensor::from_vec(x_shape, d_x)
}

fn conv_nd_backward_weight<T: Element, const N: usize>(
    op: &'static str,
    x: &Tensor<T>,
    weight_shape: &[usize],
    p: &ConvParams<N>,
    d_out: &Tensor<T>,
    imp: ConvImpl,
) -> Result<(Tensor<T>, Tensor<T>)> {
    let g = conv_geometry(op, x.shape(), weight_shape, p)?;
    check_same(
        op,
        "d_out",
        d_out.shape(),
        &shape_of::<N>(g.batch, g.c_out, g.output),
    )?;
    let d_w = kernels::conv_weight_grad(&g, x.data(), d_out.data(), imp != ConvImpl::Portable);
    let d_b = kernels::bias_grad(d_out.data(), g.batch, g.c_out, g.out_plane());
    Ok((
        Tensor::from_vec(weight_shape, d_w)?,
        Tensor::from_vec(&[g.c_out], d_b)?,
    ))
}

fn conv_transpose_nd<T: Element, const N: usize>(
    op: &'static str,
    x: &Tensor<T>,
    weight: &Tensor<T>,
    store: Store<'_, T>,
    p: &ConvParams<N>,
    imp: ConvImpl,
) -> Result<Tensor<T>> {
    let g = conv_transpose_geometry(op, x.shape(), weight.shape(), p)?;
    check_bias_shape(op, store.bias_shape.as_deref(), g.c_in)?;
    let ep = &store.ep;
    // the col2im scatter accumulates, so the buffer must start at zero
    let mut out = crate::pool::zeroed(g.batch * g.c_in * g.in_plane());
    kernels::conv_adjoint(
        &g,
        x.data(),
        weight.data(),
        &mut out,
        imp != ConvImpl::Portable,
        ep,
    );
    Tensor::from_vec(&shape_of::<N>(g.batch, g.c_in, g.input), out)
}

fn conv_transpose_nd_backward_input<T: Element, const N: usize>(
    op: &'static str,
    x_shape: &[usize],
    weight: &Tensor<T>,
    p: &ConvParams<N>,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    let g = conv_transpose_geometry(op, x_shape, weight.shape(), p)?;
    check_same(
        op,
        "d_out",
        d_out.shape(),
        &shape_of::<N>(g.batch, g.c_in, g.input),
    )?;
    let mut d_x = vec![T::zero(); g.batch * g.c_out * g.out_plane()];
    kernels::conv_forward(
        &g,
        d_out.data(),
        weight.data(),
        &mut d_x,
        true,
        &Epilogue::none(),
    );
    Tensor::from_vec(x_shape, d_x)
}

fn conv_transpose_nd_backward_weight<T: Element, const N: usize>(
    op: &'static str,
    x: &Tensor<T>,
    weight_shape: &[usize],
    p: &ConvParams<N>,
    d_out: &Tensor<T>,
    imp: ConvImpl,
) -> Result<(Tensor<T>, Tensor<T>)> {
    let g = conv_transpose_geometry(op, x.shape(), weight_shape, p)?;
    check_same(
        op,
        "d_out",
        d_out.shape(),
        &shape_of::<N>(g.batch, g.c_in, g.input),
    )?;
    // The adjoint conv's "input" is d_out and its "output gradient" is x.
    let d_w = kernels::conv_weight_grad(&g, d_out.data(), x.data(), imp != ConvImpl::Portable);
    let d_b = kernels::bias_grad(d_out.data(), g.batch, g.c_in, g.in_plane());
    Ok((
        Tensor::from_vec(weight_shape, d_w)?,
        Tensor::from_vec(&[g.c_in], d_b)?,
    ))
}

macro_rules! conv_family {
    (
        $n:literal, $params:ident,
        $fwd:ident, $fwd_with:ident, $bwd:ident, $bwd_in:ident, $bwd_in_with:ident, $bwd_w:ident,
        $bwd_w_with:ident, $tfwd:ident, $tfwd_with:ident, $tbwd:ident, $tbwd_in:ident, $tbwd_w:ident,
        $tbwd_w_with:ident, $fused:ident, $fused_with:ident, $tfused:ident, $tfused_with:ident,
        $torch:literal, $torch_t:literal, $x:literal, $w:literal, $wt:literal
    ) => {
        #[doc = concat!("Convolution forward, `", $torch, "(x, weight, bias, stride, padding)`.")]
        ///
        #[doc = concat!("`x ", $x, "`, `weight ", $w, "`, optional `bias [C_out]`; ")]
        /// output size per dim `⌊(n + 2p − k)/s⌋ + 1`. See the module docs for the math.
        /// Errors on wrong ranks, a channel mismatch, zero stride, nonzero
        /// output padding or an output smaller than 1.
        pub fn $fwd<T: Element>(
            x: &Tensor<T>,
            weight: &Tensor<T>,
            bias: Option<&Tensor<T>>,
            params: &$params,
        ) -> Result<Tensor<T>> {
            conv_nd::<T, $n>(stringify!($fwd), x, weight, Store::of_bias(bias), params, ConvImpl::Auto)
        }

        #[doc = concat!("[`", stringify!($fwd), "`] with an [`Epilogue`] applied as the output is stored: `ep(conv(x, weight))`, i.e. `max(conv + bias[o], 0)` with `relu`.")]
        ///
        /// Errors as the plain convolution, and on an epilogue bias whose
        /// length is not `C_out`.
        pub fn $fused<T: Element>(
            x: &Tensor<T>,
            weight: &Tensor<T>,
            epilogue: Epilogue<'_, T>,
            params: &$params,
        ) -> Result<Tensor<T>> {
            conv_nd::<T, $n>(stringify!($fused), x, weight, Store::of_epilogue(epilogue), params, ConvImpl::Auto)
        }

        #[doc = concat!("[`", stringify!($fused), "`] on the chosen kernel family ([`ConvImpl::Portable`]: the portable twin).")]
        pub fn $fused_with<T: Element>(
            x: &Tensor<T>,
            weight: &Tensor<T>,
            epilogue: Epilogue<'_, T>,
            params: &$params,
            imp: ConvImpl,
        ) -> Result<Tensor<T>> {
            conv_nd::<T, $n>(stringify!($fused), x, weight, Store::of_epilogue(epilogue), params, imp)
        }

        #[doc = concat!("[`", stringify!($tfwd), "`] with an [`Epilogue`] (bias indexed by the output channel, `weight[1]`) applied to each finished output plane.")]
        pub fn $tfused<T: Element>(
            x: &Tensor<T>,
            weight: &Tensor<T>,
            epilogue: Epilogue<'_, T>,
            params: &$params,
        ) -> Result<Tensor<T>> {
            conv_transpose_nd::<T, $n>(stringify!($tfused), x, weight, Store::of_epilogue(epilogue), params, ConvImpl::Auto)
        }

        #[doc = concat!("[`", stringify!($tfused), "`] on the chosen kernel family ([`ConvImpl::Portable`]: the portable twin).")]
        pub fn $tfused_with<T: Element>(
            x: &Tensor<T>,
            weight: &Tensor<T>,
            epilogue: Epilogue<'_, T>,
            params: &$params,
            imp: ConvImpl,
        ) -> Result<Tensor<T>> {
            conv_transpose_nd::<T, $n>(stringify!($tfused), x, weight, Store::of_epilogue(epilogue), params, imp)
        }

        #[doc = concat!("[`", stringify!($fwd), "`] on the chosen kernel family ([`ConvImpl::Portable`]: the portable twin).")]
        pub fn $fwd_with<T: Element>(
            x: &Tensor<T>,
            weight: &Tensor<T>,
            bias: Option<&Tensor<T>>,
            params: &$params,
            imp: ConvImpl,
        ) -> Result<Tensor<T>> {
            conv_nd::<T, $n>(stringify!($fwd), x, weight, Store::of_bias(bias), params, imp)
        }

        #[doc = concat!("Backward of [`", stringify!($fwd), "`]: returns `(d_x, d_weight, d_bias)`.")]
        ///
        /// `d_bias [C_out]` is always computed (ignore it for a bias-free conv).
        pub fn $bwd<T: Element>(
            x: &Tensor<T>,
            weight: &Tensor<T>,
            params: &$params,
            d_out: &Tensor<T>,
        ) -> Result<(Tensor<T>, Tensor<T>, Tensor<T>)> {
            let d_x = $bwd_in(x.shape(), weight, params, d_out)?;
            let (d_w, d_b) = $bwd_w(x, weight.shape(), params, d_out)?;
            Ok((d_x, d_w, d_b))
        }

        #[doc = concat!("Input gradient of [`", stringify!($fwd), "`]: `dcol = Wᵀ·dY`, then col2im.")]
        pub fn $bwd_in<T: Element>(
            x_shape: &[usize],
            weight: &Tensor<T>,
            params: &$params,
            d_out: &Tensor<T>,
        ) -> Result<Tensor<T>> {
            conv_nd_backward_input::<T, $n>(stringify!($bwd_in), x_shape, weight, params, d_out, ConvImpl::Auto)
        }

        #[doc = concat!("[`", stringify!($bwd_in), "`] on the chosen kernel family ([`ConvImpl::Portable`]: the portable twin).")]
        pub fn $bwd_in_with<T: Element>(
            x_shape: &[usize],
            weight: &Tensor<T>,
            params: &$params,
            d_out: &Tensor<T>,
            imp: ConvImpl,
        ) -> Result<Tensor<T>> {
            conv_nd_backward_input::<T, $n>(stringify!($bwd_in), x_shape, weight, params, d_out, imp)
        }

        #[doc = concat!("Weight and bias gradients of [`", stringify!($fwd), "`]: `(dW = Σ dY·colᵀ, d_bias = Σ dY)`.")]
        pub fn $bwd_w<T: Element>(
            x: &Tensor<T>,
            weight_shape: &[usize],
            params: &$params,
            d_out: &Tensor<T>,
        ) -> Result<(Tensor<T>, Tensor<T>)> {
            conv_nd_backward_weight::<T, $n>(stringify!($bwd_w), x, weight_shape, params, d_out, ConvImpl::Auto)
        }

        #[doc = concat!("[`", stringify!($bwd_w), "`] on the chosen kernel family ([`ConvImpl::Portable`]: the portable twin).")]
        pub fn $bwd_w_with<T: Element>(
            x: &Tensor<T>,
            weight_shape: &[usize],
            params: &$params,
            d_out: &Tensor<T>,
            imp: ConvImpl,
        ) -> Result<(Tensor<T>, Tensor<T>)> {
            conv_nd_backward_weight::<T, $n>(stringify!($bwd_w), x, weight_shape, params, d_out, imp)
        }

        #[doc = concat!("Transposed convolution forward, `", $torch_t, "(x, weight, bias, stride, padding, output_padding)`.")]
        ///
        #[doc = concat!("`x ", $x, "`, `weight ", $wt, "` (input channels first), optional `bias [C_out]`; ")]
        /// output size per dim `(n − 1)·s − 2p + k + output_padding`. Computed as the
        /// adjoint of the convolution (`Wᵀ·x` then col2im), without zero insertion.
        /// Errors on wrong ranks, a channel mismatch, zero stride,
        /// `output_padding ≥ stride` or an output smaller than 1.
        pub fn $tfwd<T: Element>(
            x: &Tensor<T>,
            weight: &Tensor<T>,
            bias: Option<&Tensor<T>>,
            params: &$params,
        ) -> Result<Tensor<T>> {
            conv_transpose_nd::<T, $n>(stringify!($tfwd), x, weight, Store::of_bias(bias), params, ConvImpl::Auto)
        }

        #[doc = concat!("[`", stringify!($tfwd), "`] on the chosen kernel family ([`ConvImpl::Portable`]: the portable twin).")]
        pub fn $tfwd_with<T: Element>(
            x: &Tensor<T>,
            weight: &Tensor<T>,
            bias: Option<&Tensor<T>>,
            params: &$params,
            imp: ConvImpl,
        ) -> Result<Tensor<T>> {
            conv_transpose_nd::<T, $n>(stringify!($tfwd), x, weight, Store::of_bias(bias), params, imp)
        }

        #[doc = concat!("Backward of [`", stringify!($tfwd), "`]: returns `(d_x, d_weight, d_bias)`.")]
        pub fn $tbwd<T: Element>(
            x: &Tensor<T>,
            weight: &Tensor<T>,
            params: &$params,
            d_out: &Tensor<T>,
        ) -> Result<(Tensor<T>, Tensor<T>, Tensor<T>)> {
            let d_x = $tbwd_in(x.shape(), weight, params, d_out)?;
            let (d_w, d_b) = $tbwd_w(x, weight.shape(), params, d_out)?;
            Ok((d_x, d_w, d_b))
        }

        #[doc = concat!("Input gradient of [`", stringify!($tfwd), "`]: a plain convolution of `d_out` with the same weight.")]
        pub fn $tbwd_in<T: Element>(
            x_shape: &[usize],
            weight: &Tensor<T>,
            params: &$params,
            d_out: &Tensor<T>,
        ) -> Result<Tensor<T>> {
            conv_transpose_nd_backward_input::<T, $n>(stringify!($tbwd_in), x_shape, weight, params, d_out)
        }

        #[doc = concat!("Weight and bias gradients of [`", stringify!($tfwd), "`]: `(Σ x·col(d_out)ᵀ, Σ d_out)`.")]
        pub fn $tbwd_w<T: Element>(
            x: &Tensor<T>,
            weight_shape: &[usize],
            params: &$params,
            d_out: &Tensor<T>,
        ) -> Result<(Tensor<T>, Tensor<T>)> {
            conv_transpose_nd_backward_weight::<T, $n>(stringify!($tbwd_w), x, weight_shape, params, d_out, ConvImpl::Auto)
        }

        #[doc = concat!("[`", stringify!($tbwd_w), "`] on the chosen kernel family ([`ConvImpl::Portable`]: the portable twin).")]
        pub fn $tbwd_w_with<T: Element>(
            x: &Tensor<T>,
            weight_shape: &[usize],
            params: &$params,
            d_out: &Tensor<T>,
            imp: ConvImpl,
        ) -> Result<(Tensor<T>, Tensor<T>)> {
            conv_transpose_nd_backward_weight::<T, $n>(stringify!($tbwd_w), x, weight_shape, params, d_out, imp)
        }
    };
}

conv_family!(
    2,
    Conv2dParams,
    conv2d,
    conv2d_with,
    conv2d_backward,
    conv2d_backward_input,
    conv2d_backward_input_with,
    conv2d_backward_weight,
    conv2d_backward_weight_with,
    conv_transpose2d,
    conv_transpose2d_with,
    conv_transpose2d_backward,
    conv_transpose2d_backward_input,
    conv_transpose2d_backward_weight,
    conv_transpose2d_backward_weight_with,
    conv2d_fused,
    conv2d_fused_with,
    conv_transpose2d_fused,
    conv_transpose2d_fused_with,
    "F.conv2d",
    "F.conv_transpose2d",
    "[B, C_in, H, W]",
    "[C_out, C_in, kH, kW]",
    "[C_in, C_out, kH, kW]"
);

conv_family!(
    3,
    Conv3dParams,
    conv3d,
    conv3d_with,
    conv3d_backward,
    conv3d_backward_input,
    conv3d_backward_input_with,
    conv3d_backward_weight,
    conv3d_backward_weight_with,
    conv_transpose3d,
    conv_transpose3d_with,
    conv_transpose3d_backward,
    conv_transpose3d_backward_input,
    conv_transpose3d_backward_weight,
    conv_transpose3d_backward_weight_with,
    conv3d_fused,
    conv3d_fused_with,
    conv_transpose3d_fused,
    conv_transpose3d_fused_with,
    "F.conv3d",
    "F.conv_transpose3d",
    "[B, C_in, D, H, W]",
    "[C_out, C_in, kD, kH, kW]",
    "[C_in, C_out, kD, kH, kW]"
);
