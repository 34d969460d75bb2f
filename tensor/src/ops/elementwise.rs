//! Elementwise kernels: binary arithmetic with NumPy broadcasting, `broadcast_to`
//! and its inverse `sum_to_shape`, unary maps, `clamp`, tensor-scalar ops and
//! `where_`, each followed by its backward.
//!
//! Broadcasting (NumPy / PyTorch): shapes align from the right, missing axes
//! count as size 1, and each pair of sizes must be equal or one of them 1. The
//! backward of a broadcast input sums the gradient over the axes it was
//! repeated along ([`sum_to_shape`]).

use crate::error::{Result, TensorError};
use crate::ops::reduce;
use crate::ops::strided::{broadcast_strides, fill_chunks, strided_copy, StridedWalk};
use crate::shape::{broadcast_shapes, numel};
use crate::{Element, Tensor};

/// Builds the broadcast output of `N` operands with `f` applied per position.
///
/// Same-shape operands are zipped as flat slices. Otherwise a [`StridedWalk`]
/// cuts the output into runs along its innermost (coalesced) axis; an operand
/// that does not advance contiguously along a run (a broadcast constant, step
/// 0, or a strided one) is first staged into a small contiguous scratch
/// buffer, so the arithmetic loop always zips plain slices and vectorises.
fn broadcast_map<T, const N: usize, F>(
    inputs: [&Tensor<T>; N],
    out_shape: &[usize],
    f: F,
) -> Tensor<T>
where
    T: Element,
    F: Fn([T; N]) -> T + Sync + Send,
{
    // every chunk is filled below, so a reused buffer needs no zeroing
    let mut out = crate::pool::take(numel(out_shape));
    if inputs.iter().all(|t| t.shape() == out_shape) {
        fill_chunks(&mut out, 1, |start, chunk| {
            let n = chunk.len();
            let srcs: [&[T]; N] = std::array::from_fn(|k| &inputs[k].data()[start..start + n]);
            zip_apply(chunk, srcs, &f);
        });
    } else {
        let stride_lists: [Vec<usize>; N] =
            std::array::from_fn(|k| broadcast_strides(inputs[k].shape(), out_shape));
        let walk: StridedWalk<N> =
            StridedWalk::new(out_shape, std::array::from_fn(|k| &stride_lists[k][..]));
        let steps = walk.inner_strides();
        fill_chunks(&mut out, 1, |start, chunk| {
            // One scratch buffer per staged operand, reused by every run of the chunk.
            let mut scratch: [Vec<T>; N] = std::array::from_fn(|k| {
                if steps[k] == 1 {
                    Vec::new()
                } else {
                    Vec::with_capacity(chunk.len())
                }
            });
            walk.for_each_run(start, start + chunk.len(), |pos, len, offsets| {
                for k in (0..N).filter(|&k| steps[k] != 1) {
                    let data = inputs[k].data();
                    scratch[k].clear();
                    if steps[k] == 0 {
                        scratch[k].resize(len, data[offsets[k]]);
                    } else {
                        let strided = data[offsets[k]..].iter().step_by(steps[k]).take(len);
                        scratch[k].extend(strided);
                    }
                }
                let srcs: [&[T]; N] = std::array::from_fn(|k| {
                    if steps[k] == 1 {
                        &inputs[k].data()[offsets[k]..offsets[k] + len]
                    } else {
                        &scratch[k][..]
                    }
                });
                zip_apply(&mut chunk[pos - start..pos - start + len], srcs, &f);
            });
        });
    }
    Tensor::from_vec(out_shape, out).expect("output buffer has the broadcast length")
}

/// `dst[j] = f([srcs[0][j], …])`; every slice has `dst`'s length.
#[inline(always)]
fn zip_apply<T: Element, const N: usize>(dst: &mut [T], srcs: [&[T]; N], f: &impl Fn([T; N]) -> T) {
    let n = dst.len();
    // Re-slicing to `n` lets the compiler drop the bounds checks.
    let srcs: [&[T]; N] = std::array::from_fn(|k| &srcs[k][..n]);
    for (j, o) in dst.iter_mut().enumerate() {
        *o = f(std::array::from_fn(|k| srcs[k][j]));
    }
}

/// Errors unless `d_out` has the shape the forward produced.
fn check_grad_shape(op: &'static str, d_out: &[usize], out: &[usize]) -> Result<()> {
    if d_out != out {
        return Err(TensorError::ShapeMismatch {
            op,
            lhs: d_out.to_vec(),
            rhs: out.to_vec(),
            expected: "d_out in the forward output's shape".into(),
        });
    }
    Ok(())
}

/// The four broadcasting arithmetic operators.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BinaryOp {
    /// `a + b` (`torch.add`, `alpha=1`).
    Add,
    /// `a - b` (`torch.sub`, `alpha=1`).
    Sub,
    /// `a · b` (`torch.mul`).
    Mul,
    /// `a / b` (`torch.div`, `rounding_mode=None`: true division).
    Div,
}

impl BinaryOp {
    fn name(self) -> &'static str {
        match self {
            BinaryOp::Add => "add",
            BinaryOp::Sub => "sub",
            BinaryOp::Mul => "mul",
            BinaryOp::Div => "div",
        }
    }
}

/// `y = a ∘ b` elementwise with NumPy broadcasting; `y` has the broadcast shape.
///
/// PyTorch: `torch.add / sub / mul / div(a, b)` (`alpha=1`, `rounding_mode=None`).
pub fn binary<T: Element>(op: BinaryOp, a: &Tensor<T>, b: &Tensor<T>) -> Result<Tensor<T>> {
    let shape = broadcast_shapes(op.name(), a.shape(), b.shape())?;
    Ok(match op {
        BinaryOp::Add => broadcast_map([a, b], &shape, |[x, y]| x + y),
        BinaryOp::Sub => broadcast_map([a, b], &shape, |[x, y]| x - y),
        BinaryOp::Mul => broadcast_map([a, b], &shape, |[x, y]| x * y),
        BinaryOp::Div => broadcast_map([a, b], &shape, |[x, y]| x / y),
    })
}

/// Backward of [`binary`]: `(d_a, d_b)` in `a`'s and `b`'s shapes.
///
/// `add: (g, g)`, `sub: (g, −g)`, `mul: (g·b, g·a)`, `div: (g/b, −g·a/b²)`, each
/// then summed over the axes its input was broadcast along.
pub fn binary_backward<T: Element>(
    op: BinaryOp,
    a: &Tensor<T>,
    b: &Tensor<T>,
    d_out: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>)> {
    let shape = broadcast_shapes(op.name(), a.shape(), b.shape())?;
    check_grad_shape(op.name(), d_out.shape(), &shape)?;
    let (d_a, d_b) = match op {
        BinaryOp::Add => (d_out.clone(), d_out.clone()),
        BinaryOp::Sub => (d_out.clone(), unary(UnaryOp::Neg, d_out)),
        BinaryOp::Mul => (
            broadcast_map([d_out, b], &shape, |[g, y]| g * y),
            broadcast_map([d_out, a], &shape, |[g, x]| g * x),
        ),
        BinaryOp::Div => (
            broadcast_map([d_out, b], &shape, |[g, y]| g / y),
            broadcast_map([d_out, a, b], &shape, |[g, x, y]| -g * x / (y * y)),
        ),
    };
    Ok((
        sum_to_shape_owned(d_a, a.shape())?,
        sum_to_shape_owned(d_b, b.shape())?,
    ))
}

/// `a + b` with broadcasting (see [`binary`]).
pub fn add<T: Element>(a: &Tensor<T>, b: &Tensor<T>) -> Result<Tensor<T>> {
    binary(BinaryOp::Add, a, b)
}

/// `a − b` with broadcasting (see [`binary`]).
pub fn sub<T: Element>(a: &Tensor<T>, b: &Tensor<T>) -> Result<Tensor<T>> {
    binary(BinaryOp::Sub, a, b)
}

/// `a · b` with broadcasting (see [`binary`]).
pub fn mul<T: Element>(a: &Tensor<T>, b: &Tensor<T>) -> Result<Tensor<T>> {
    binary(BinaryOp::Mul, a, b)
}

/// `a / b` with broadcasting (see [`binary`]).
pub fn div<T: Element>(a: &Tensor<T>, b: &Tensor<T>) -> Result<Tensor<T>> {
    binary(BinaryOp::Div, a, b)
}

/// Undoes broadcasting: sums `x` over the axes along which `shape` was
/// broadcast to `x`'s shape, giving a tensor of `shape`.
///
/// `shape` must broadcast to `x.shape()`. PyTorch: `x.sum_to_size(shape)`
/// (what autograd applies to the gradient of a broadcast input).
pub fn sum_to_shape<T: Element>(x: &Tensor<T>, shape: &[usize]) -> Result<Tensor<T>> {
    let mismatch = || TensorError::ShapeMismatch {
        op: "sum_to_shape",
        lhs: x.shape().to_vec(),
        rhs: shape.to_vec(),
        expected: "a target shape that broadcasts to the input's shape".into(),
    };
    if x.shape() == shape {
        return Ok(x.clone());
    }
    if broadcast_shapes("sum_to_shape", shape, x.shape()).map_err(|_| mismatch())? != x.shape() {
        return Err(mismatch());
    }
    let pad = x.rank() - shape.len();
    let axes: Vec<isize> = (0..x.rank())
        .filter(|&d| d < pad || (shape[d - pad] == 1 && x.shape()[d] != 1))
        .map(|d| d as isize)
        .collect();
    reduce::sum(x, &axes, true)?.reshape(shape)
}

/// [`sum_to_shape`] for an owned gradient: moves it through untouched when no
/// axis was broadcast (the common case), instead of copying it.
fn sum_to_shape_owned<T: Element>(x: Tensor<T>, shape: &[usize]) -> Result<Tensor<T>> {
    if x.shape() == shape {
        return Ok(x);
    }
    sum_to_shape(&x, shape)
}

/// Repeats `x` along its size-1 (or missing leading) axes to reach `shape`.
///
/// PyTorch: `x.expand(shape)` / `torch.broadcast_to(x, shape)`, except that
/// the result is a contiguous copy. Backward: [`sum_to_shape`] to `x`'s shape.
pub fn broadcast_to<T: Element>(x: &Tensor<T>, shape: &[usize]) -> Result<Tensor<T>> {
    let reached = broadcast_shapes("broadcast_to", x.shape(), shape)?;
    if reached != shape {
        return Err(TensorError::ShapeMismatch {
            op: "broadcast_to",
            lhs: x.shape().to_vec(),
            rhs: shape.to_vec(),
            expected: "an input that broadcasts to exactly the target shape".into(),
        });
    }
    let data = strided_copy(x.data(), shape, &broadcast_strides(x.shape(), shape));
    Tensor::from_vec(shape, data)
}

/// Backward of [`broadcast_to`]: `d_x = sum_to_shape(d_out, x_shape)`.
pub fn broadcast_to_backward<T: Element>(
    x_shape: &[usize],
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    sum_to_shape(d_out, x_shape)
}

/// Elementwise maps of one tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UnaryOp {
    /// `−x` (`torch.neg`).
    Neg,
    /// `eˣ` (`torch.exp`).
    Exp,
    /// `ln x` (`torch.log`; NaN below 0, −∞ at 0).
    Log,
    /// `√x` (`torch.sqrt`).
    Sqrt,
    /// `max(x, 0)` (`torch.relu`; NaN stays NaN, see [`relu`]).
    Relu,
    /// `|x|` (`torch.abs`).
    Abs,
}

/// `max(x, 0)` as `torch.relu` computes it: NaN stays NaN (a bare `x > 0`
/// test would turn it into 0 and hide a broken input from the finiteness
/// checks downstream), and −0 becomes +0. Every ReLU in the crate, scalar or
/// in a convolution's epilogue, rounds through this rule.
#[inline(always)]
pub fn relu<T: Element>(x: T) -> T {
    if x <= T::zero() {
        T::zero()
    } else {
        x
    }
}

impl UnaryOp {
    fn apply<T: Element>(self, x: T) -> T {
        match self {
            UnaryOp::Neg => -x,
            UnaryOp::Exp => x.exp(),
            UnaryOp::Log => x.ln(),
            UnaryOp::Sqrt => x.sqrt(),
            UnaryOp::Relu => relu(x),
            UnaryOp::Abs => x.abs(),
        }
    }
}

/// Maps `src` into `dst` (equal lengths) with `f`, in parallel when large.
fn map_into<T: Element>(dst: &mut [T], src: &[T], f: impl Fn(T) -> T + Sync + Send) {
    fill_chunks(dst, 1, |start, chunk| {
        for (d, &s) in chunk.iter_mut().zip(&src[start..]) {
            *d = f(s);
        }
    });
}

/// `y = op(x)` elementwise; same shape. PyTorch: `torch.neg / exp / log / sqrt / relu / abs`.
pub fn unary<T: Element>(op: UnaryOp, x: &Tensor<T>) -> Tensor<T> {
    let mut out = crate::pool::take(x.numel()); // fully written by map_into
    match op {
        UnaryOp::Neg => map_into(&mut out, x.data(), |v| -v),
        UnaryOp::Exp => map_into(&mut out, x.data(), |v| v.exp()),
        _ => map_into(&mut out, x.data(), |v| op.apply(v)),
    }
    Tensor::from_vec(x.shape(), out).expect("same length as the input")
}

/// The one tensor [`unary_backward`] needs besides the gradient.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UnarySaved {
    /// Nothing (`neg`).
    Nothing,
    /// The input `x` (`log`, `abs`).
    Input,
    /// The output `op(x)` (`exp`, `sqrt`, `relu`: cheaper to keep than to
    /// recompute, and for `relu` positive exactly where `x` is).
    Output,
}

impl UnaryOp {
    /// What the backward of this op reads ([`unary_backward`]'s `saved`).
    pub fn saves(self) -> UnarySaved {
        match self {
            UnaryOp::Neg => UnarySaved::Nothing,
            UnaryOp::Log | UnaryOp::Abs => UnarySaved::Input,
            UnaryOp::Exp | UnaryOp::Sqrt | UnaryOp::Relu => UnarySaved::Output,
        }
    }
}

/// Backward of [`unary`], from the tensor [`UnaryOp::saves`] names (`x` or
/// `out = op(x)`; ignored for `neg`): `neg: −g`, `exp: g·out`, `log: g/x`,
/// `sqrt: g/(2·out)`, `relu: g·[out > 0]` (0 where the output is NaN, as
/// PyTorch's `threshold_backward`), `abs: g·sign(x)` (0 at 0, as PyTorch).
/// Returns `d_x`. The autograd tape calls this for every unary op.
pub fn unary_backward<T: Element>(
    op: UnaryOp,
    saved: &Tensor<T>,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    check_grad_shape("unary_backward", d_out.shape(), saved.shape())?;
    let zero = T::zero();
    Ok(match op {
        UnaryOp::Neg => unary(UnaryOp::Neg, d_out),
        UnaryOp::Exp => mul(d_out, saved)?,
        UnaryOp::Log => div(d_out, saved)?,
        UnaryOp::Sqrt => div(d_out, &scalar(ScalarOp::Mul, saved, T::of(2.0)))?,
        UnaryOp::Relu => broadcast_map([d_out, saved], saved.shape(), |[g, y]| {
            if y > zero {
                g
            } else {
                zero
            }
        }),
        UnaryOp::Abs => broadcast_map([d_out, saved], saved.shape(), |[g, v]| {
            if v > zero {
                g
            } else if v < zero {
                -g
            } else {
                zero
            }
        }),
    })
}

/// Checks clamp bounds: no NaN, and `min ≤ max` when both are given.
fn check_bounds<T: Element>(op: &'static str, min: Option<T>, max: Option<T>) -> Result<()> {
    let nan = min.is_some_and(|v| v.is_nan()) || max.is_some_and(|v| v.is_nan());
    let crossed = matches!((min, max), (Some(lo), Some(hi)) if lo > hi);
    if nan || crossed {
        return Err(TensorError::InvalidArgument {
            op,
            message: format!("bounds min {min:?}, max {max:?} must be numbers with min <= max"),
        });
    }
    Ok(())
}

/// `y = min(max(x, lo), hi)` elementwise; a missing bound is not applied.
///
/// PyTorch: `torch.clamp(x, min=lo, max=hi)`. Unlike PyTorch, `min > max` is
/// an error here (PyTorch silently returns `max` everywhere). NaN stays NaN.
pub fn clamp<T: Element>(x: &Tensor<T>, min: Option<T>, max: Option<T>) -> Result<Tensor<T>> {
    check_bounds("clamp", min, max)?;
    let lo = min.unwrap_or(T::neg_infinity());
    let hi = max.unwrap_or(T::infinity());
    let mut out = crate::pool::take(x.numel()); // fully written by map_into
    map_into(&mut out, x.data(), |v| {
        if v < lo {
            lo
        } else if v > hi {
            hi
        } else {
            v
        }
    });
    Tensor::from_vec(x.shape(), out)
}

/// Backward of [`clamp`]: `d_x = g · [lo ≤ x ≤ hi]` (the bounds themselves pass
/// the gradient, as PyTorch). Returns `d_x`.
pub fn clamp_backward<T: Element>(
    x: &Tensor<T>,
    min: Option<T>,
    max: Option<T>,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    check_bounds("clamp_backward", min, max)?;
    check_grad_shape("clamp_backward", d_out.shape(), x.shape())?;
    let lo = min.unwrap_or(T::neg_infinity());
    let hi = max.unwrap_or(T::infinity());
    let zero = T::zero();
    Ok(broadcast_map([d_out, x], x.shape(), |[g, v]| {
        if v >= lo && v <= hi {
            g
        } else {
            zero
        }
    }))
}

/// Tensor-scalar operators.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScalarOp {
    /// `x + s` (`torch.add(x, s)`).
    Add,
    /// `x · s` (`torch.mul(x, s)`).
    Mul,
    /// `xˢ` (`torch.pow(x, s)`; NaN for negative `x` and non-integer `s`).
    Pow,
}

/// `y = x ∘ s` elementwise with a scalar `s`; same shape.
/// PyTorch: `x + s`, `x * s`, `x ** s`.
pub fn scalar<T: Element>(op: ScalarOp, x: &Tensor<T>, s: T) -> Tensor<T> {
    let mut out = crate::pool::take(x.numel()); // fully written by map_into
    match op {
        ScalarOp::Add => map_into(&mut out, x.data(), |v| v + s),
        ScalarOp::Mul => map_into(&mut out, x.data(), |v| v * s),
        ScalarOp::Pow => map_into(&mut out, x.data(), |v| v.powf(s)),
    }
    Tensor::from_vec(x.shape(), out).expect("same length as the input")
}

/// Backward of [`scalar`] with respect to `x`: `add: g`, `mul: g·s`,
/// `pow: g·s·xˢ⁻¹` (exactly 0 for `s = 0`, as PyTorch). Returns `d_x`.
pub fn scalar_backward<T: Element>(
    op: ScalarOp,
    x: &Tensor<T>,
    s: T,
    d_out: &Tensor<T>,
) -> Result<Tensor<T>> {
    check_grad_shape("scalar_backward", d_out.shape(), x.shape())?;
    Ok(match op {
        ScalarOp::Add => d_out.clone(),
        ScalarOp::Mul => scalar(ScalarOp::Mul, d_out, s),
        ScalarOp::Pow if s == T::zero() => Tensor::zeros(x.shape()),
        ScalarOp::Pow => {
            let s_minus_one = s - T::one();
            broadcast_map([d_out, x], x.shape(), |[g, v]| g * s * v.powf(s_minus_one))
        }
    })
}

/// `y = mask ≠ 0 ? a : b` elementwise; all three broadcast together.
///
/// PyTorch: `torch.where(mask.bool(), a, b)` (the mask is a float tensor here;
/// any nonzero value, NaN included, selects `a`).
pub fn where_<T: Element>(mask: &Tensor<T>, a: &Tensor<T>, b: &Tensor<T>) -> Result<Tensor<T>> {
    let ab = broadcast_shapes("where", a.shape(), b.shape())?;
    let shape = broadcast_shapes("where", mask.shape(), &ab)?;
    let zero = T::zero();
    Ok(broadcast_map([mask, a, b], &shape, |[m, x, y]| {
        if m != zero {
            x
        } else {
            y
        }
    }))
}

/// Backward of [`where_`]: `d_a = sum_to_shape(g·[mask ≠ 0], a_shape)`,
/// `d_b = sum_to_shape(g·[mask = 0], b_shape)`. The mask gets no gradient.
pub fn where_backward<T: Element>(
    mask: &Tensor<T>,
    a_shape: &[usize],
    b_shape: &[usize],
    d_out: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>)> {
    let ab = broadcast_shapes("where_backward", a_shape, b_shape)?;
    let shape = broadcast_shapes("where_backward", mask.shape(), &ab)?;
    check_grad_shape("where_backward", d_out.shape(), &shape)?;
    let zero = T::zero();
    let d_a = broadcast_map(
        [d_out, mask],
        &shape,
        |[g, m]| if m != zero { g } else { zero },
    );
    let d_b = broadcast_map(
        [d_out, mask],
        &shape,
        |[g, m]| if m != zero { zero } else { g },
    );
    Ok((
        sum_to_shape_owned(d_a, a_shape)?,
        sum_to_shape_owned(d_b, b_shape)?,
    ))
}

/// Naive twin of [`binary`]: a full broadcast multi-index per element.
pub fn naive_binary<T: Element>(op: BinaryOp, a: &Tensor<T>, b: &Tensor<T>) -> Result<Tensor<T>> {
    let shape = broadcast_shapes(op.name(), a.shape(), b.shape())?;
    let pick = |t: &Tensor<T>, flat: usize| -> T {
        let pad = shape.len() - t.rank();
        let mut rest = flat;
        let mut index = vec![0; t.rank()];
        for d in (0..shape.len()).rev() {
            let coord = rest % shape[d];
            rest /= shape[d];
            if d >= pad {
                index[d - pad] = if t.shape()[d - pad] == 1 { 0 } else { coord };
            }
        }
        t.get(&index).expect("broadcast index is in range")
    };
    Ok(Tensor::from_fn(&shape, |flat| {
        let (x, y) = (pick(a, flat), pick(b, flat));
        match op {
            BinaryOp::Add => x + y,
            BinaryOp::Sub => x - y,
            BinaryOp::Mul => x * y,
            BinaryOp::Div => x / y,
        }
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relu_keeps_nan_and_maps_negative_zero_to_zero() {
        let x = Tensor::from_vec(&[4], vec![f32::NAN, -1.0, -0.0, 2.0]).unwrap();
        let y = unary(UnaryOp::Relu, &x);
        assert!(y.data()[0].is_nan());
        assert_eq!(
            y.data()[1..]
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>(),
            [0, 0, 2.0f32.to_bits()]
        );
    }
    use crate::ops::testing::{assert_close, check_gradient, random, t64};

    const OPS: [BinaryOp; 4] = [BinaryOp::Add, BinaryOp::Sub, BinaryOp::Mul, BinaryOp::Div];

    #[test]
    fn binary_forward_by_hand_with_broadcasting_both_ways() {
        // [[1], [2]] (2×1) with [10, 20, 30] (3): both operands broadcast.
        let a = t64(&[2, 1], &[1., 2.]);
        let b = t64(&[3], &[10., 20., 30.]);
        assert_eq!(
            add(&a, &b).unwrap(),
            t64(&[2, 3], &[11., 21., 31., 12., 22., 32.])
        );
        assert_eq!(
            sub(&b, &a).unwrap(),
            t64(&[2, 3], &[9., 19., 29., 8., 18., 28.])
        );
        assert_eq!(
            mul(&a, &b).unwrap(),
            t64(&[2, 3], &[10., 20., 30., 20., 40., 60.])
        );
        assert_eq!(
            div(&b, &a).unwrap(),
            t64(&[2, 3], &[10., 20., 30., 5., 10., 15.])
        );
        assert_eq!(
            mul(&Tensor::scalar(2.0), &a).unwrap(),
            t64(&[2, 1], &[2., 4.])
        );
    }

    #[test]
    fn binary_matches_naive_on_many_broadcasts() {
        let pairs: [(&[usize], &[usize]); 7] = [
            (&[2, 3, 4], &[2, 3, 4]),
            (&[2, 3, 4], &[4]),
            (&[2, 1, 4], &[3, 1]),
            (&[1, 3, 1, 5], &[2, 1, 4, 1]),
            (&[], &[3, 2]),
            (&[5, 1], &[]),
            (&[2, 3, 1, 1], &[1, 3, 5, 7]),
        ];
        for (i, (sa, sb)) in pairs.iter().enumerate() {
            let a = random(sa, i as u64, 0.5, 2.0);
            let b = random(sb, 100 + i as u64, 0.5, 2.0);
            for op in OPS {
                assert_close(
                    &binary(op, &a, &b).unwrap(),
                    &naive_binary(op, &a, &b).unwrap(),
                    0.0,
                );
                assert_close(
                    &binary(op, &b, &a).unwrap(),
                    &naive_binary(op, &b, &a).unwrap(),
                    0.0,
                );
            }
        }
        // Large enough to run in parallel chunks.
        let a = random(&[4, 100, 120], 7, 0.5, 2.0).cast::<f32>();
        let b = random(&[100, 1], 8, 0.5, 2.0).cast::<f32>();
        for op in OPS {
            assert_close(
                &binary(op, &a, &b).unwrap(),
                &naive_binary(op, &a, &b).unwrap(),
                0.0,
            );
        }
    }

    #[test]
    fn binary_backward_matches_finite_differences() {
        let shapes: [(&[usize], &[usize]); 4] = [
            (&[2, 3], &[2, 3]),
            (&[2, 3], &[3]),
            (&[3, 1], &[1, 4]),
            (&[2, 1, 3], &[]),
        ];
        for (sa, sb) in shapes {
            let a = random(sa, 1, 0.5, 2.0);
            let b = random(sb, 2, 0.5, 2.0);
            for op in OPS {
                check_gradient(
                    "binary d_a",
                    &a,
                    |a| binary(op, a, &b).unwrap(),
                    |d| binary_backward(op, &a, &b, d).unwrap().0,
                );
                check_gradient(
                    "binary d_b",
                    &b,
                    |b| binary(op, &a, b).unwrap(),
                    |d| binary_backward(op, &a, &b, d).unwrap().1,
                );
            }
        }
    }

    #[test]
    fn broadcast_to_and_sum_to_shape_are_adjoint() {
        let x = t64(&[2, 1], &[1., 2.]);
        let y = broadcast_to(&x, &[2, 2, 3]).unwrap();
        assert_eq!(y.data(), &[1., 1., 1., 2., 2., 2., 1., 1., 1., 2., 2., 2.]);
        let summed = sum_to_shape(&y, &[2, 1]).unwrap();
        assert_eq!(summed, t64(&[2, 1], &[6., 12.]));
        assert_eq!(sum_to_shape(&y, &[3]).unwrap(), t64(&[3], &[6., 6., 6.]));
        let x = random(&[3, 1, 2], 3, -1.0, 1.0);
        check_gradient(
            "broadcast_to",
            &x,
            |x| broadcast_to(x, &[2, 3, 4, 2]).unwrap(),
            |d| broadcast_to_backward(x.shape(), d).unwrap(),
        );
    }

    #[test]
    fn unary_forward_by_hand() {
        let x = t64(&[4], &[-2., -0.5, 0.25, 4.]);
        assert_eq!(unary(UnaryOp::Neg, &x).data(), &[2., 0.5, -0.25, -4.]);
        assert_eq!(unary(UnaryOp::Relu, &x).data(), &[0., 0., 0.25, 4.]);
        assert_eq!(unary(UnaryOp::Abs, &x).data(), &[2., 0.5, 0.25, 4.]);
        let pos = t64(&[3], &[1., 4., 0.25]);
        assert_eq!(unary(UnaryOp::Sqrt, &pos).data(), &[1., 2., 0.5]);
        assert_close(
            &unary(UnaryOp::Log, &pos),
            &t64(&[3], &[0., 4f64.ln(), -(4f64.ln())]),
            1e-15,
        );
        assert_close(
            &unary(UnaryOp::Exp, &t64(&[2], &[0., 1.])),
            &t64(&[2], &[1., std::f64::consts::E]),
            1e-15,
        );
    }

    #[test]
    fn unary_backward_matches_finite_differences() {
        // Away from the kinks of relu and abs at 0.
        let signed = t64(&[2, 3], &[-1.5, -0.7, -0.2, 0.3, 0.9, 1.7]);
        let positive = random(&[2, 3], 4, 0.5, 2.0);
        for op in [
            UnaryOp::Neg,
            UnaryOp::Exp,
            UnaryOp::Log,
            UnaryOp::Sqrt,
            UnaryOp::Relu,
            UnaryOp::Abs,
        ] {
            let x = if matches!(op, UnaryOp::Log | UnaryOp::Sqrt) {
                &positive
            } else {
                &signed
            };
            let out = unary(op, x);
            let saved = match op.saves() {
                UnarySaved::Output => &out,
                UnarySaved::Input | UnarySaved::Nothing => x,
            };
            check_gradient(
                "unary",
                x,
                |x| unary(op, x),
                |d| unary_backward(op, saved, d).unwrap(),
            );
        }
    }

    #[test]
    fn clamp_forward_backward() {
        let x = t64(&[5], &[-2., -0.5, 0.25, 0.9, 3.]);
        assert_eq!(
            clamp(&x, Some(-1.0), Some(1.0)).unwrap().data(),
            &[-1., -0.5, 0.25, 0.9, 1.]
        );
        assert_eq!(
            clamp(&x, None, Some(0.0)).unwrap().data(),
            &[-2., -0.5, 0., 0., 0.]
        );
        assert_eq!(
            clamp(&x, Some(0.0), None).unwrap().data(),
            &[0., 0., 0.25, 0.9, 3.]
        );
        let g = t64(&[5], &[1., 2., 3., 4., 5.]);
        let d = clamp_backward(&x, Some(-0.5), Some(1.0), &g).unwrap();
        assert_eq!(d.data(), &[0., 2., 3., 4., 0.]);
        for (lo, hi) in [
            (Some(-1.0), Some(1.0)),
            (None, Some(0.5)),
            (Some(0.1), None),
        ] {
            check_gradient(
                "clamp",
                &x,
                |x| clamp(x, lo, hi).unwrap(),
                |d| clamp_backward(&x, lo, hi, d).unwrap(),
            );
        }
        assert!(matches!(
            clamp(&x, Some(1.0), Some(0.0)),
            Err(TensorError::InvalidArgument { .. })
        ));
        assert!(clamp(&x, Some(f64::NAN), None).is_err());
    }

    #[test]
    fn scalar_ops_forward_backward() {
        let x = t64(&[3], &[0.5, 1., 2.]);
        assert_eq!(scalar(ScalarOp::Add, &x, 1.5).data(), &[2., 2.5, 3.5]);
        assert_eq!(scalar(ScalarOp::Mul, &x, -2.0).data(), &[-1., -2., -4.]);
        assert_eq!(scalar(ScalarOp::Pow, &x, 2.0).data(), &[0.25, 1., 4.]);
        let zero = Tensor::<f64>::zeros(&[3]);
        let d = scalar_backward(ScalarOp::Pow, &zero, 0.0, &Tensor::ones(&[3])).unwrap();
        assert_eq!(d.data(), &[0., 0., 0.]);
        for (op, s) in [
            (ScalarOp::Add, 0.7),
            (ScalarOp::Mul, -1.3),
            (ScalarOp::Pow, 2.5),
            (ScalarOp::Pow, -1.0),
        ] {
            check_gradient(
                "scalar",
                &x,
                |x| scalar(op, x, s),
                |d| scalar_backward(op, &x, s, d).unwrap(),
            );
        }
    }

    #[test]
    fn where_forward_backward_with_broadcasting() {
        let mask = t64(&[2, 1], &[1., 0.]);
        let a = t64(&[3], &[1., 2., 3.]);
        let b = t64(&[2, 3], &[-1., -2., -3., -4., -5., -6.]);
        let y = where_(&mask, &a, &b).unwrap();
        assert_eq!(y, t64(&[2, 3], &[1., 2., 3., -4., -5., -6.]));
        let mask = t64(&[2, 3], &[1., 0., 1., 0., 0., 1.]);
        let a = random(&[3], 5, -1.0, 1.0);
        let b = random(&[2, 1], 6, -1.0, 1.0);
        check_gradient(
            "where d_a",
            &a,
            |a| where_(&mask, a, &b).unwrap(),
            |d| where_backward(&mask, a.shape(), b.shape(), d).unwrap().0,
        );
        check_gradient(
            "where d_b",
            &b,
            |b| where_(&mask, &a, b).unwrap(),
            |d| where_backward(&mask, a.shape(), b.shape(), d).unwrap().1,
        );
    }

    #[test]
    fn mismatched_shapes_are_errors() {
        let a = Tensor::<f64>::zeros(&[2, 3]);
        let b = Tensor::<f64>::zeros(&[4]);
        for op in OPS {
            assert!(matches!(
                binary(op, &a, &b),
                Err(TensorError::ShapeMismatch { .. })
            ));
        }
        let d_wrong = Tensor::<f64>::zeros(&[3, 2]);
        assert!(binary_backward(BinaryOp::Mul, &a, &a, &d_wrong).is_err());
        assert!(broadcast_to(&a, &[3]).is_err());
        assert!(broadcast_to(&a, &[2, 1]).is_err());
        assert!(sum_to_shape(&a, &[4]).is_err());
        assert!(sum_to_shape(&a, &[1, 2, 3]).is_err());
        assert!(unary_backward(UnaryOp::Exp, &a, &d_wrong).is_err());
        assert!(where_(&b, &a, &a).is_err());
        let message = binary(BinaryOp::Add, &a, &b).unwrap_err().to_string();
        assert!(message.contains("add") && message.contains("[2, 3]") && message.contains("[4]"));
    }
}
