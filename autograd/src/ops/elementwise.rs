//! Elementwise ops: `add`/`sub`/`mul`/`div` with NumPy broadcasting, the
//! unary maps, `clamp`, scalar ops, `where_` and `broadcast_to`.
//!
//! Broadcasting in backward: an operand that was broadcast receives the sum of
//! the gradient over the broadcast axes (`sum_to_shape`).

use crate::backward::{one, InputGrads};
use crate::error::Result;
use crate::op::{Input, Op};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::elementwise::{self as kernel, BinaryOp, ScalarOp, UnaryOp};
use tensor::{Element, Tensor};

/// `g` summed down to `shape` (a no-op when it already has that shape).
fn reduce_to<T: Element>(g: Tensor<T>, shape: &[usize]) -> tensor::Result<Tensor<T>> {
    if g.shape() == shape {
        Ok(g)
    } else {
        kernel::sum_to_shape(&g, shape)
    }
}

/// `(id, g)` pairs for whichever of two inputs need a gradient.
fn two<T: Element>(
    a: Input,
    d_a: Option<Tensor<T>>,
    b: Input,
    d_b: Option<Tensor<T>>,
) -> InputGrads<T> {
    let mut grads = Vec::with_capacity(2);
    if let (Some(id), Some(g)) = (a, d_a) {
        grads.push((id, g));
    }
    if let (Some(id), Some(g)) = (b, d_b) {
        grads.push((id, g));
    }
    grads
}

impl<T: Element> Var<T> {
    /// `self + other` with NumPy broadcasting. PyTorch: `torch.add(a, b)`.
    pub fn add(&self, other: &Var<T>) -> Result<Var<T>> {
        self.binary("add", BinaryOp::Add, other)
    }

    /// `self - other` with NumPy broadcasting. PyTorch: `torch.sub(a, b)`.
    pub fn sub(&self, other: &Var<T>) -> Result<Var<T>> {
        self.binary("sub", BinaryOp::Sub, other)
    }

    /// `self * other` (elementwise) with NumPy broadcasting. PyTorch: `torch.mul(a, b)`.
    pub fn mul(&self, other: &Var<T>) -> Result<Var<T>> {
        self.binary("mul", BinaryOp::Mul, other)
    }

    /// `self / other` (elementwise) with NumPy broadcasting. PyTorch: `torch.div(a, b)`.
    pub fn div(&self, other: &Var<T>) -> Result<Var<T>> {
        self.binary("div", BinaryOp::Div, other)
    }

    fn binary(&self, name: &'static str, op: BinaryOp, other: &Var<T>) -> Result<Var<T>> {
        let ctx = OpCtx::new(name, &[self, other])?;
        let out = Rc::new(ctx.check(kernel::binary(op, self.value(), other.value()))?);
        let (a, b) = (ctx.id(0), ctx.id(1));
        let a_shape = self.shape().to_vec();
        let b_shape = other.shape().to_vec();
        let saved_out = out.clone();
        Ok(ctx.finish(out, || match op {
            BinaryOp::Add => Op::Add {
                a,
                b,
                a_shape,
                b_shape,
            },
            BinaryOp::Sub => Op::Sub {
                a,
                b,
                a_shape,
                b_shape,
            },
            BinaryOp::Mul => Op::Mul {
                a,
                b,
                a_shape,
                b_shape,
                a_value: b.map(|_| self.shared_value().clone()),
                b_value: a.map(|_| other.shared_value().clone()),
            },
            BinaryOp::Div => Op::Div {
                a,
                b,
                a_shape,
                b_shape,
                b_value: other.shared_value().clone(),
                out: b.map(|_| saved_out),
            },
        }))
    }

    /// `-self`. PyTorch: `torch.neg(x)`.
    pub fn neg(&self) -> Result<Var<T>> {
        let ctx = OpCtx::new("neg", &[self])?;
        let out = Rc::new(kernel::unary(UnaryOp::Neg, self.value()));
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::Neg { x }))
    }

    /// `e^self`. PyTorch: `torch.exp(x)`.
    pub fn exp(&self) -> Result<Var<T>> {
        let ctx = OpCtx::new("exp", &[self])?;
        let out = Rc::new(kernel::unary(UnaryOp::Exp, self.value()));
        let (x, saved) = (ctx.id(0), out.clone());
        Ok(ctx.finish(out, || Op::Exp { x, out: saved }))
    }

    /// Natural logarithm. PyTorch: `torch.log(x)`.
    pub fn log(&self) -> Result<Var<T>> {
        let ctx = OpCtx::new("log", &[self])?;
        let out = Rc::new(kernel::unary(UnaryOp::Log, self.value()));
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::Log {
            x,
            input: self.shared_value().clone(),
        }))
    }

    /// Square root. PyTorch: `torch.sqrt(x)`.
    pub fn sqrt(&self) -> Result<Var<T>> {
        let ctx = OpCtx::new("sqrt", &[self])?;
        let out = Rc::new(kernel::unary(UnaryOp::Sqrt, self.value()));
        let (x, saved) = (ctx.id(0), out.clone());
        Ok(ctx.finish(out, || Op::Sqrt { x, out: saved }))
    }

    /// `max(self, 0)`; the gradient is 0 where `self <= 0`.
    /// PyTorch: `torch.relu(x)`.
    pub fn relu(&self) -> Result<Var<T>> {
        let ctx = OpCtx::new("relu", &[self])?;
        let out = Rc::new(kernel::unary(UnaryOp::Relu, self.value()));
        let (x, saved) = (ctx.id(0), out.clone());
        Ok(ctx.finish(out, || Op::Relu { x, out: saved }))
    }

    /// `|self|`; the gradient is `sign(x)` (0 at 0). PyTorch: `torch.abs(x)`.
    pub fn abs(&self) -> Result<Var<T>> {
        let ctx = OpCtx::new("abs", &[self])?;
        let out = Rc::new(kernel::unary(UnaryOp::Abs, self.value()));
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::Abs {
            x,
            input: self.shared_value().clone(),
        }))
    }

    /// `min(max(self, min), max)` with either bound optional; the gradient is
    /// 1 inside `[min, max]` and 0 outside. PyTorch: `torch.clamp(x, min, max)`.
    pub fn clamp(&self, min: Option<T>, max: Option<T>) -> Result<Var<T>> {
        let ctx = OpCtx::new("clamp", &[self])?;
        let out = Rc::new(ctx.check(kernel::clamp(self.value(), min, max))?);
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::Clamp {
            x,
            input: self.shared_value().clone(),
            min,
            max,
        }))
    }

    /// `self + s`. PyTorch: `x + s`.
    pub fn add_scalar(&self, s: T) -> Result<Var<T>> {
        let ctx = OpCtx::new("add_scalar", &[self])?;
        let out = Rc::new(kernel::scalar(ScalarOp::Add, self.value(), s));
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::AddScalar { x, s }))
    }

    /// `self · s`. PyTorch: `x * s`.
    pub fn mul_scalar(&self, s: T) -> Result<Var<T>> {
        let ctx = OpCtx::new("mul_scalar", &[self])?;
        let out = Rc::new(kernel::scalar(ScalarOp::Mul, self.value(), s));
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::MulScalar { x, s }))
    }

    /// `self^s` (elementwise power, real exponent). PyTorch: `torch.pow(x, s)`.
    pub fn pow_scalar(&self, s: T) -> Result<Var<T>> {
        let ctx = OpCtx::new("pow_scalar", &[self])?;
        let out = Rc::new(kernel::scalar(ScalarOp::Pow, self.value(), s));
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::PowScalar {
            x,
            input: self.shared_value().clone(),
            s,
        }))
    }

    /// `mask ? a : b` elementwise (`mask` nonzero = true), all three broadcast
    /// together. No gradient flows into `mask`. PyTorch:
    /// `torch.where(mask.bool(), a, b)`.
    pub fn where_(mask: &Var<T>, a: &Var<T>, b: &Var<T>) -> Result<Var<T>> {
        let ctx = OpCtx::new("where", &[&mask.detach(), a, b])?;
        let out = Rc::new(ctx.check(kernel::where_(mask.value(), a.value(), b.value()))?);
        let (a_id, b_id) = (ctx.id(1), ctx.id(2));
        Ok(ctx.finish(out, || Op::Where {
            mask: mask.shared_value().clone(),
            a: a_id,
            b: b_id,
            a_shape: a.shape().to_vec(),
            b_shape: b.shape().to_vec(),
        }))
    }

    /// Broadcasts to `shape` (NumPy rules), copying. PyTorch:
    /// `x.expand(shape)` / `torch.broadcast_to(x, shape)`.
    pub fn broadcast_to(&self, shape: &[usize]) -> Result<Var<T>> {
        let ctx = OpCtx::new("broadcast_to", &[self])?;
        let out = Rc::new(ctx.check(kernel::broadcast_to(self.value(), shape))?);
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::BroadcastTo {
            x,
            x_shape: self.shape().to_vec(),
        }))
    }

    /// Alias of [`broadcast_to`](Var::broadcast_to). PyTorch: `x.expand(shape)`.
    pub fn expand(&self, shape: &[usize]) -> Result<Var<T>> {
        self.broadcast_to(shape)
    }
}

/// `d_out` for `b` (a copy only if `a` needs it too): the gradient of `b`
/// before undoing broadcasting.
fn share_for_b<T: Element>(a: Input, b: Input, d_out: &mut Option<Tensor<T>>) -> Option<Tensor<T>> {
    match (a, b) {
        (_, None) => None,
        (Some(_), Some(_)) => d_out.clone(),
        (None, Some(_)) => d_out.take(),
    }
}

/// `d_a = Σ_bcast d_out`, `d_b = Σ_bcast d_out`.
pub(crate) fn add_vjp<T: Element>(
    a: Input,
    b: Input,
    a_shape: &[usize],
    b_shape: &[usize],
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let mut d_out = Some(d_out);
    let d_b = share_for_b(a, b, &mut d_out)
        .map(|g| reduce_to(g, b_shape))
        .transpose()?;
    let d_a = a.and(d_out).map(|g| reduce_to(g, a_shape)).transpose()?;
    Ok(two(a, d_a, b, d_b))
}

/// `d_a = Σ_bcast d_out`, `d_b = -Σ_bcast d_out`.
pub(crate) fn sub_vjp<T: Element>(
    a: Input,
    b: Input,
    a_shape: &[usize],
    b_shape: &[usize],
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let mut d_out = Some(d_out);
    let d_b = share_for_b(a, b, &mut d_out)
        .map(|g| reduce_to(g, b_shape).map(|g| kernel::unary(UnaryOp::Neg, &g)))
        .transpose()?;
    let d_a = a.and(d_out).map(|g| reduce_to(g, a_shape)).transpose()?;
    Ok(two(a, d_a, b, d_b))
}

/// `d_a = Σ_bcast d_out · b`, `d_b = Σ_bcast d_out · a`.
pub(crate) fn mul_vjp<T: Element>(
    a: Input,
    b: Input,
    a_shape: &[usize],
    b_shape: &[usize],
    a_value: Option<Rc<Tensor<T>>>,
    b_value: Option<Rc<Tensor<T>>>,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let d_a = match b_value {
        Some(b_value) => Some(reduce_to(kernel::mul(&d_out, &b_value)?, a_shape)?),
        None => None,
    };
    let d_b = match a_value {
        Some(a_value) => Some(reduce_to(kernel::mul(&d_out, &a_value)?, b_shape)?),
        None => None,
    };
    Ok(two(a, d_a, b, d_b))
}

/// With `q = d_out / b`: `d_a = Σ_bcast q`, `d_b = -Σ_bcast q · out`
/// (since `∂(a/b)/∂b = -a/b² = -out/b`).
pub(crate) fn div_vjp<T: Element>(
    a: Input,
    b: Input,
    a_shape: &[usize],
    b_shape: &[usize],
    b_value: &Tensor<T>,
    out: Option<Rc<Tensor<T>>>,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let q = kernel::div(&d_out, b_value)?;
    drop(d_out);
    let d_b = match out {
        Some(out) => {
            let q_out = kernel::mul(&q, &out)?;
            Some(kernel::unary(UnaryOp::Neg, &reduce_to(q_out, b_shape)?))
        }
        None => None,
    };
    let d_a = match a {
        Some(_) => Some(reduce_to(q, a_shape)?),
        None => None,
    };
    Ok(two(a, d_a, b, d_b))
}

/// `d_x = -d_out`.
pub(crate) fn neg_vjp<T: Element>(x: Input, d_out: Tensor<T>) -> tensor::Result<InputGrads<T>> {
    Ok(one(x, kernel::unary(UnaryOp::Neg, &d_out)))
}

/// `d_x = d_out · out` (`out = e^x`).
pub(crate) fn exp_vjp<T: Element>(
    x: Input,
    out: &Tensor<T>,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(x, kernel::mul(&d_out, out)?))
}

/// `d_x = d_out / x`.
pub(crate) fn log_vjp<T: Element>(
    x: Input,
    input: &Tensor<T>,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(x, kernel::div(&d_out, input)?))
}

/// `d_x = d_out / (2 · out)` (`out = √x`).
pub(crate) fn sqrt_vjp<T: Element>(
    x: Input,
    out: &Tensor<T>,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let twice_out = kernel::scalar(ScalarOp::Mul, out, T::of(2.0));
    Ok(one(x, kernel::div(&d_out, &twice_out)?))
}

/// `d_x = d_out` where `out > 0`, else 0 (`out = relu(x)` is positive exactly
/// where `x` is, so the output serves as the mask).
pub(crate) fn relu_vjp<T: Element>(
    x: Input,
    out: &Tensor<T>,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let zero = Tensor::scalar(T::zero());
    Ok(one(x, kernel::where_(out, &d_out, &zero)?))
}

/// `d_x = d_out · sign(x)` (0 at 0, as PyTorch).
pub(crate) fn abs_vjp<T: Element>(
    x: Input,
    input: &Tensor<T>,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let out = kernel::unary(UnaryOp::Abs, input);
    Ok(one(
        x,
        kernel::unary_backward(UnaryOp::Abs, input, &out, &d_out)?,
    ))
}

/// `d_x = d_out` where `min <= x <= max`, else 0.
pub(crate) fn clamp_vjp<T: Element>(
    x: Input,
    input: &Tensor<T>,
    min: Option<T>,
    max: Option<T>,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(x, kernel::clamp_backward(input, min, max, &d_out)?))
}

/// `d_x = s · d_out`.
pub(crate) fn mul_scalar_vjp<T: Element>(
    x: Input,
    s: T,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(x, kernel::scalar(ScalarOp::Mul, &d_out, s)))
}

/// `d_x = d_out · s · x^(s-1)`.
pub(crate) fn pow_scalar_vjp<T: Element>(
    x: Input,
    input: &Tensor<T>,
    s: T,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(
        x,
        kernel::scalar_backward(ScalarOp::Pow, input, s, &d_out)?,
    ))
}

/// `d_a = Σ_bcast (mask ? d_out : 0)`, `d_b = Σ_bcast (mask ? 0 : d_out)`.
pub(crate) fn where_vjp<T: Element>(
    mask: &Tensor<T>,
    a: Input,
    b: Input,
    a_shape: &[usize],
    b_shape: &[usize],
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let (d_a, d_b) = kernel::where_backward(mask, a_shape, b_shape, &d_out)?;
    Ok(two(a, Some(d_a), b, Some(d_b)))
}

/// `d_x = Σ_bcast d_out`.
pub(crate) fn broadcast_to_vjp<T: Element>(
    x: Input,
    x_shape: &[usize],
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(x, reduce_to(d_out, x_shape)?))
}
