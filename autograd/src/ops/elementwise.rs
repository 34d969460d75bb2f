//! Elementwise ops: `add`/`sub`/`mul`/`div` with NumPy broadcasting, the
//! unary maps, `clamp`, scalar ops, `where_` and `broadcast_to`. Each op's
//! forward is followed by its saved state and its VJP.
//!
//! Broadcasting in backward: an operand that was broadcast receives the sum of
//! the gradient over the broadcast axes (`sum_to_shape`).

use crate::error::Result;
use crate::op::{Backward, Grads, Input, Saved, State};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::elementwise::{self as kernel, BinaryOp, ScalarOp, UnaryOp, UnarySaved};
use tensor::{Element, Tensor};

/// `g` summed down to `shape` (a no-op when it already has that shape).
fn reduce_to<T: Element>(g: Tensor<T>, shape: &[usize]) -> tensor::Result<Tensor<T>> {
    if g.shape() == shape {
        Ok(g)
    } else {
        kernel::sum_to_shape(&g, shape)
    }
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
        Ok(ctx.finish(out, || -> State<T> {
            match op {
                BinaryOp::Add | BinaryOp::Sub => AddSub {
                    a_shape,
                    b_shape,
                    negate_b: op == BinaryOp::Sub,
                }
                .into(),
                BinaryOp::Mul => Mul {
                    a_shape,
                    b_shape,
                    a_value: b.map(|_| self.shared_value().clone()),
                    b_value: a.map(|_| other.shared_value().clone()),
                }
                .into(),
                BinaryOp::Div => Div {
                    a_shape,
                    b_shape,
                    b_value: other.shared_value().clone(),
                    out: b.map(|_| saved_out),
                }
                .into(),
            }
        }))
    }
}

/// `a ± b` (broadcast) saves only the shapes, to undo broadcasting:
/// `d_a = Σ_bcast d_out`, `d_b = ±Σ_bcast d_out` (`negate_b` for `sub`).
pub(crate) struct AddSub {
    a_shape: Vec<usize>,
    b_shape: Vec<usize>,
    negate_b: bool,
}

impl<T: Element> Backward<T> for AddSub {
    fn vjp(self, inputs: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        // `d_out` itself goes to `a`; `b` gets a copy only if `a` needs it too.
        let (needs_a, needs_b) = (inputs[0].is_some(), inputs[1].is_some());
        let mut d_out = Some(d_out);
        let d_b = match (needs_a, needs_b) {
            (_, false) => None,
            (true, true) => d_out.clone(),
            (false, true) => d_out.take(),
        };
        let d_b = d_b
            .map(|g| {
                let g = reduce_to(g, &self.b_shape)?;
                Ok(if self.negate_b {
                    kernel::unary(UnaryOp::Neg, &g)
                } else {
                    g
                })
            })
            .transpose()?;
        let d_a = d_out.filter(|_| needs_a);
        Ok(vec![
            d_a.map(|g| reduce_to(g, &self.a_shape)).transpose()?,
            d_b,
        ])
    }

    fn attributes(&self) -> String {
        String::new()
    }
}

/// `a · b` (broadcast): `a_value` is saved only if `b` needs a gradient and
/// `b_value` only if `a` does. `d_a = Σ_bcast d_out · b`, `d_b = Σ_bcast d_out · a`.
pub(crate) struct Mul<T: Element> {
    a_value: Option<Saved<T>>,
    b_value: Option<Saved<T>>,
    a_shape: Vec<usize>,
    b_shape: Vec<usize>,
}

impl<T: Element> Backward<T> for Mul<T> {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let times =
            |other: Saved<T>, shape: &[usize]| reduce_to(kernel::mul(&d_out, &other)?, shape);
        let d_a = self.b_value.map(|b| times(b, &self.a_shape)).transpose()?;
        let d_b = self.a_value.map(|a| times(a, &self.b_shape)).transpose()?;
        Ok(vec![d_a, d_b])
    }

    fn attributes(&self) -> String {
        String::new()
    }
}

/// `a / b` (broadcast) saves `b` always and the output only if `b` needs a
/// gradient. With `q = d_out / b`: `d_a = Σ_bcast q`, `d_b = -Σ_bcast q · out`
/// (since `∂(a/b)/∂b = -a/b² = -out/b`).
pub(crate) struct Div<T: Element> {
    a_shape: Vec<usize>,
    b_shape: Vec<usize>,
    b_value: Saved<T>,
    out: Option<Saved<T>>,
}

impl<T: Element> Backward<T> for Div<T> {
    fn vjp(self, inputs: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let q = kernel::div(&d_out, &self.b_value)?;
        drop(d_out);
        let d_b = match self.out {
            Some(out) => {
                let q_out = kernel::mul(&q, &out)?;
                Some(kernel::unary(
                    UnaryOp::Neg,
                    &reduce_to(q_out, &self.b_shape)?,
                ))
            }
            None => None,
        };
        let d_a = match inputs[0] {
            Some(_) => Some(reduce_to(q, &self.a_shape)?),
            None => None,
        };
        Ok(vec![d_a, d_b])
    }

    fn attributes(&self) -> String {
        String::new()
    }
}

impl<T: Element> Var<T> {
    /// `-self`. PyTorch: `torch.neg(x)`.
    pub fn neg(&self) -> Result<Var<T>> {
        self.unary("neg", UnaryOp::Neg)
    }

    /// `e^self`. PyTorch: `torch.exp(x)`.
    pub fn exp(&self) -> Result<Var<T>> {
        self.unary("exp", UnaryOp::Exp)
    }

    /// Natural logarithm. PyTorch: `torch.log(x)`.
    pub fn log(&self) -> Result<Var<T>> {
        self.unary("log", UnaryOp::Log)
    }

    /// Square root. PyTorch: `torch.sqrt(x)`.
    pub fn sqrt(&self) -> Result<Var<T>> {
        self.unary("sqrt", UnaryOp::Sqrt)
    }

    /// `max(self, 0)`; the gradient is 0 where `self <= 0`.
    /// PyTorch: `torch.relu(x)`.
    pub fn relu(&self) -> Result<Var<T>> {
        self.unary("relu", UnaryOp::Relu)
    }

    /// `|self|`; the gradient is `sign(x)` (0 at 0). PyTorch: `torch.abs(x)`.
    pub fn abs(&self) -> Result<Var<T>> {
        self.unary("abs", UnaryOp::Abs)
    }

    fn unary(&self, name: &'static str, op: UnaryOp) -> Result<Var<T>> {
        let ctx = OpCtx::new(name, &[self])?;
        let out = Rc::new(kernel::unary(op, self.value()));
        let saved = match op.saves() {
            UnarySaved::Nothing => None,
            UnarySaved::Input => Some(self.shared_value().clone()),
            UnarySaved::Output => Some(out.clone()),
        };
        Ok(ctx.finish(out, || Unary { op, saved }))
    }
}

/// A unary map, saving the one tensor its derivative needs
/// ([`UnaryOp::saves`]: none for `neg`); the backward is
/// [`kernel::unary_backward`].
pub(crate) struct Unary<T: Element> {
    op: UnaryOp,
    saved: Option<Saved<T>>,
}

impl<T: Element> Backward<T> for Unary<T> {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let d_x = kernel::unary_backward(self.op, self.saved.as_deref().unwrap_or(&d_out), &d_out)?;
        Ok(vec![Some(d_x)])
    }

    fn attributes(&self) -> String {
        String::new()
    }
}

impl<T: Element> Var<T> {
    /// `min(max(self, min), max)` with either bound optional; the gradient is
    /// 1 inside `[min, max]` and 0 outside. PyTorch: `torch.clamp(x, min, max)`.
    pub fn clamp(&self, min: Option<T>, max: Option<T>) -> Result<Var<T>> {
        let ctx = OpCtx::new("clamp", &[self])?;
        let out = Rc::new(ctx.check(kernel::clamp(self.value(), min, max))?);
        Ok(ctx.finish(out, || Clamp {
            input: self.shared_value().clone(),
            min,
            max,
        }))
    }
}

/// `clamp(x, min, max)` saves the input, to know which entries were inside:
/// `d_x = d_out` where `min <= x <= max`, else 0.
pub(crate) struct Clamp<T: Element> {
    input: Saved<T>,
    min: Option<T>,
    max: Option<T>,
}

impl<T: Element> Backward<T> for Clamp<T> {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let d_x = kernel::clamp_backward(&self.input, self.min, self.max, &d_out)?;
        Ok(vec![Some(d_x)])
    }

    fn attributes(&self) -> String {
        format!("min={:?} max={:?}", self.min, self.max)
    }
}

impl<T: Element> Var<T> {
    /// `self + s`. PyTorch: `x + s`.
    pub fn add_scalar(&self, s: T) -> Result<Var<T>> {
        self.scalar("add_scalar", ScalarOp::Add, s)
    }

    /// `self · s`. PyTorch: `x * s`.
    pub fn mul_scalar(&self, s: T) -> Result<Var<T>> {
        self.scalar("mul_scalar", ScalarOp::Mul, s)
    }

    /// `self^s` (elementwise power, real exponent). PyTorch: `torch.pow(x, s)`.
    pub fn pow_scalar(&self, s: T) -> Result<Var<T>> {
        self.scalar("pow_scalar", ScalarOp::Pow, s)
    }

    fn scalar(&self, name: &'static str, op: ScalarOp, s: T) -> Result<Var<T>> {
        let ctx = OpCtx::new(name, &[self])?;
        let out = Rc::new(kernel::scalar(op, self.value(), s));
        Ok(ctx.finish(out, || match op {
            ScalarOp::Add => Scalar::Add { s },
            ScalarOp::Mul => Scalar::Mul { s },
            ScalarOp::Pow => Scalar::Pow {
                input: self.shared_value().clone(),
                s,
            },
        }))
    }
}

/// `x ∘ s` with a scalar `s` (kept for the dump; `pow` also saves the input).
pub(crate) enum Scalar<T: Element> {
    /// `d_x = d_out`.
    Add { s: T },
    /// `d_x = s · d_out`.
    Mul { s: T },
    /// `d_x = d_out · s · x^(s-1)`.
    Pow { input: Saved<T>, s: T },
}

impl<T: Element> Backward<T> for Scalar<T> {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let d_x = match self {
            Scalar::Add { .. } => d_out,
            Scalar::Mul { s } => kernel::scalar(ScalarOp::Mul, &d_out, s),
            Scalar::Pow { input, s } => kernel::scalar_backward(ScalarOp::Pow, &input, s, &d_out)?,
        };
        Ok(vec![Some(d_x)])
    }

    fn attributes(&self) -> String {
        let (Scalar::Add { s } | Scalar::Mul { s } | Scalar::Pow { s, .. }) = self;
        format!("s={s}")
    }
}

impl<T: Element> Var<T> {
    /// `mask ? a : b` elementwise (`mask` nonzero = true), all three broadcast
    /// together. No gradient flows into `mask`. PyTorch:
    /// `torch.where(mask.bool(), a, b)`.
    pub fn where_(mask: &Var<T>, a: &Var<T>, b: &Var<T>) -> Result<Var<T>> {
        let ctx = OpCtx::new("where", &[&mask.detach(), a, b])?;
        let out = Rc::new(ctx.check(kernel::where_(mask.value(), a.value(), b.value()))?);
        Ok(ctx.finish(out, || Where {
            mask: mask.shared_value().clone(),
            a_shape: a.shape().to_vec(),
            b_shape: b.shape().to_vec(),
        }))
    }
}

/// `where(mask, a, b)` saves the mask and the operand shapes:
/// `d_a = Σ_bcast (mask ? d_out : 0)`, `d_b = Σ_bcast (mask ? 0 : d_out)`;
/// the mask (input 0) is a constant.
pub(crate) struct Where<T: Element> {
    mask: Saved<T>,
    a_shape: Vec<usize>,
    b_shape: Vec<usize>,
}

impl<T: Element> Backward<T> for Where<T> {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let (d_a, d_b) = kernel::where_backward(&self.mask, &self.a_shape, &self.b_shape, &d_out)?;
        Ok(vec![None, Some(d_a), Some(d_b)])
    }

    fn attributes(&self) -> String {
        String::new()
    }
}

impl<T: Element> Var<T> {
    /// Broadcasts to `shape` (NumPy rules), copying. PyTorch:
    /// `x.expand(shape)` / `torch.broadcast_to(x, shape)`.
    pub fn broadcast_to(&self, shape: &[usize]) -> Result<Var<T>> {
        let ctx = OpCtx::new("broadcast_to", &[self])?;
        let out = Rc::new(ctx.check(kernel::broadcast_to(self.value(), shape))?);
        Ok(ctx.finish(out, || BroadcastTo {
            x_shape: self.shape().to_vec(),
        }))
    }

    /// Alias of [`broadcast_to`](Var::broadcast_to). PyTorch: `x.expand(shape)`.
    pub fn expand(&self, shape: &[usize]) -> Result<Var<T>> {
        self.broadcast_to(shape)
    }
}

/// `broadcast_to(x, shape)` (= `expand`) saves the input shape:
/// `d_x = Σ_bcast d_out`.
pub(crate) struct BroadcastTo {
    x_shape: Vec<usize>,
}

impl<T: Element> Backward<T> for BroadcastTo {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        Ok(vec![Some(reduce_to(d_out, &self.x_shape)?)])
    }

    fn attributes(&self) -> String {
        String::new()
    }
}
