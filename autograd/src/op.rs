//! The closed set of recorded operations. Each variant names its inputs
//! (`None` = a constant input: no gradient flows there) and exactly what its
//! vector-Jacobian product needs — saved tensors are `Rc`s shared with the
//! values they came from, never copies. `backward.rs` matches on this enum
//! exhaustively, so an op cannot be added without its backward.

use crate::ops::nn::ConvKind;
use crate::tape::NodeId;
use crate::var::LeafState;
use std::rc::Rc;
use tensor::ops::cost_volume::Homography;
use tensor::ops::index::Indices;
use tensor::{Element, Tensor};

/// An op input: its node, or `None` for a constant.
pub(crate) type Input = Option<NodeId>;

/// A saved tensor, shared with the `Var` it came from.
pub(crate) type Saved<T> = Rc<Tensor<T>>;

pub(crate) enum Op<T: Element> {
    /// A leaf: backward adds the incoming gradient into the leaf's `grad`.
    Leaf { leaf: Rc<LeafState<T>> },

    // ---- elementwise.rs ----
    /// `a + b` (broadcast): only the shapes, to undo broadcasting.
    Add {
        a: Input,
        b: Input,
        a_shape: Vec<usize>,
        b_shape: Vec<usize>,
    },
    /// `a - b` (broadcast).
    Sub {
        a: Input,
        b: Input,
        a_shape: Vec<usize>,
        b_shape: Vec<usize>,
    },
    /// `a * b` (broadcast): `a_value` is saved only if `b` needs a gradient
    /// and `b_value` only if `a` does.
    Mul {
        a: Input,
        b: Input,
        a_shape: Vec<usize>,
        b_shape: Vec<usize>,
        a_value: Option<Saved<T>>,
        b_value: Option<Saved<T>>,
    },
    /// `a / b` (broadcast): `b` always, the output only if `b` needs a
    /// gradient (`d_b = -d_out · out / b`).
    Div {
        a: Input,
        b: Input,
        a_shape: Vec<usize>,
        b_shape: Vec<usize>,
        b_value: Saved<T>,
        out: Option<Saved<T>>,
    },
    /// `-x`: nothing saved.
    Neg { x: Input },
    /// `exp(x)`: the output (`d_x = d_out · out`).
    Exp { x: Input, out: Saved<T> },
    /// `ln(x)`: the input (`d_x = d_out / x`).
    Log { x: Input, input: Saved<T> },
    /// `sqrt(x)`: the output (`d_x = d_out / (2 out)`).
    Sqrt { x: Input, out: Saved<T> },
    /// `max(x, 0)`: the output, whose positive entries are the mask.
    Relu { x: Input, out: Saved<T> },
    /// `|x|`: the input (its sign).
    Abs { x: Input, input: Saved<T> },
    /// `clamp(x, min, max)`: the input, to know which entries were inside.
    Clamp {
        x: Input,
        input: Saved<T>,
        min: Option<T>,
        max: Option<T>,
    },
    /// `x + s`: nothing saved (`s` is kept for the dump).
    AddScalar { x: Input, s: T },
    /// `x · s`: the scalar.
    MulScalar { x: Input, s: T },
    /// `x^s`: the input and the exponent.
    PowScalar { x: Input, input: Saved<T>, s: T },
    /// `where(mask, a, b)`: the mask and the operand shapes.
    Where {
        mask: Saved<T>,
        a: Input,
        b: Input,
        a_shape: Vec<usize>,
        b_shape: Vec<usize>,
    },
    /// `broadcast_to(x, shape)` (= `expand`): the input shape.
    BroadcastTo { x: Input, x_shape: Vec<usize> },

    // ---- matmul.rs ----
    /// `a · b`, `[M,K]·[K,N]`: `a_value` iff `b` needs a gradient, `b_value`
    /// iff `a` does.
    Matmul {
        a: Input,
        b: Input,
        a_value: Option<Saved<T>>,
        b_value: Option<Saved<T>>,
    },
    /// Batched `a · b`, `[B,M,K]·[B,K,N]`; saved as for `Matmul`.
    Bmm {
        a: Input,
        b: Input,
        a_value: Option<Saved<T>>,
        b_value: Option<Saved<T>>,
    },

    // ---- reduce.rs ----
    /// `sum(x, axes, keepdim)`: only the input shape.
    Sum {
        x: Input,
        x_shape: Vec<usize>,
        axes: Vec<isize>,
        keepdim: bool,
    },
    /// `mean(x, axes, keepdim)`: only the input shape.
    Mean {
        x: Input,
        x_shape: Vec<usize>,
        axes: Vec<isize>,
        keepdim: bool,
    },
    /// `max(x, axis, keepdim)` values: the argmax.
    Max {
        x: Input,
        x_shape: Vec<usize>,
        axis: isize,
        keepdim: bool,
        argmax: Indices,
    },

    // ---- softmax.rs ----
    /// `softmax(x, axis)`: the output.
    Softmax {
        x: Input,
        out: Saved<T>,
        axis: isize,
    },
    /// `log_softmax(x, axis)`: the output.
    LogSoftmax {
        x: Input,
        out: Saved<T>,
        axis: isize,
    },

    // ---- layout.rs ----
    /// `reshape(x, shape)`: the input shape.
    Reshape { x: Input, x_shape: Vec<usize> },
    /// `permute(x, perm)`: the permutation.
    Permute { x: Input, perm: Vec<usize> },
    /// `concat(xs, axis)`: every input's shape.
    Concat {
        xs: Vec<Input>,
        shapes: Vec<Vec<usize>>,
        axis: isize,
    },
    /// `narrow(x, axis, start, len)`: the input shape and the window start.
    Narrow {
        x: Input,
        x_shape: Vec<usize>,
        axis: isize,
        start: usize,
        len: usize,
    },
    /// `repeat(x, reps)`: the input shape and the repetitions.
    Repeat {
        x: Input,
        x_shape: Vec<usize>,
        reps: Vec<usize>,
    },

    // ---- index.rs ----
    /// `index_select(x, axis, index)`: the input shape and the index.
    IndexSelect {
        x: Input,
        x_shape: Vec<usize>,
        axis: isize,
        index: Indices,
    },
    /// `gather(x, axis, index)`: the input shape and the index.
    Gather {
        x: Input,
        x_shape: Vec<usize>,
        axis: isize,
        index: Indices,
    },

    // ---- nn.rs ----
    /// A (transposed) convolution: `x_value` iff the weight needs a gradient,
    /// `weight_value` iff `x` does.
    Conv {
        kind: ConvKind,
        x: Input,
        weight: Input,
        /// `false` for a bias-free convolution (then `bias` is `None`).
        has_bias: bool,
        bias: Input,
        x_shape: Vec<usize>,
        weight_shape: Vec<usize>,
        x_value: Option<Saved<T>>,
        weight_value: Option<Saved<T>>,
    },
    /// Train-mode batch norm: `x`, `γ`, the batch mean and `1/√(σ² + eps)`.
    BatchNormTrain {
        x: Input,
        weight: Input,
        bias: Input,
        x_value: Saved<T>,
        weight_value: Saved<T>,
        mean: Tensor<T>,
        inv_std: Tensor<T>,
    },
    /// Eval-mode batch norm: `x`, `γ` and the running statistics.
    BatchNormEval {
        x: Input,
        weight: Input,
        bias: Input,
        x_value: Saved<T>,
        weight_value: Saved<T>,
        running_mean: Tensor<T>,
        running_var: Tensor<T>,
        eps: f64,
    },
    /// Bilinear `grid_sample`: the grid; the input iff the grid needs a gradient.
    GridSample {
        input: Input,
        grid: Input,
        input_shape: Vec<usize>,
        input_value: Option<Saved<T>>,
        grid_value: Saved<T>,
        align_corners: bool,
    },
    /// The fused per-source cost: the three differentiable inputs and the
    /// warp (homographies and hypotheses), from which backward recomputes
    /// the sampled volume.
    CostVolume {
        ref_feat: Input,
        src_feat: Input,
        weight: Input,
        ref_value: Saved<T>,
        src_value: Saved<T>,
        weight_value: Saved<T>,
        homographies: Vec<Homography>,
        hypotheses: Tensor<T>,
    },
    /// Nearest ×2 upsampling: nothing saved.
    UpsampleNearest2x { x: Input },
    /// Bilinear resize: the input shape.
    ResizeBilinear {
        x: Input,
        x_shape: Vec<usize>,
        align_corners: bool,
    },
}

impl<T: Element> Op<T> {
    /// The op's name as printed by `dump()` and used in errors.
    pub(crate) fn name(&self) -> &'static str {
        match self {
            Op::Leaf { .. } => "leaf",
            Op::Add { .. } => "add",
            Op::Sub { .. } => "sub",
            Op::Mul { .. } => "mul",
            Op::Div { .. } => "div",
            Op::Neg { .. } => "neg",
            Op::Exp { .. } => "exp",
            Op::Log { .. } => "log",
            Op::Sqrt { .. } => "sqrt",
            Op::Relu { .. } => "relu",
            Op::Abs { .. } => "abs",
            Op::Clamp { .. } => "clamp",
            Op::AddScalar { .. } => "add_scalar",
            Op::MulScalar { .. } => "mul_scalar",
            Op::PowScalar { .. } => "pow_scalar",
            Op::Where { .. } => "where",
            Op::BroadcastTo { .. } => "broadcast_to",
            Op::Matmul { .. } => "matmul",
            Op::Bmm { .. } => "bmm",
            Op::Sum { .. } => "sum",
            Op::Mean { .. } => "mean",
            Op::Max { .. } => "max",
            Op::Softmax { .. } => "softmax",
            Op::LogSoftmax { .. } => "log_softmax",
            Op::Reshape { .. } => "reshape",
            Op::Permute { .. } => "permute",
            Op::Concat { .. } => "concat",
            Op::Narrow { .. } => "narrow",
            Op::Repeat { .. } => "repeat",
            Op::IndexSelect { .. } => "index_select",
            Op::Gather { .. } => "gather",
            Op::Conv { kind, .. } => kind.name(),
            Op::BatchNormTrain { .. } => "batch_norm_train",
            Op::BatchNormEval { .. } => "batch_norm_eval",
            Op::GridSample { .. } => "grid_sample",
            Op::CostVolume { .. } => "cost_volume",
            Op::UpsampleNearest2x { .. } => "upsample_nearest2x",
            Op::ResizeBilinear { .. } => "resize_bilinear",
        }
    }

    /// The inputs in order (constants as `None`).
    pub(crate) fn inputs(&self) -> Vec<Input> {
        match self {
            Op::Leaf { .. } => Vec::new(),
            Op::Add { a, b, .. }
            | Op::Sub { a, b, .. }
            | Op::Mul { a, b, .. }
            | Op::Div { a, b, .. }
            | Op::Matmul { a, b, .. }
            | Op::Bmm { a, b, .. } => vec![*a, *b],
            Op::Where { a, b, .. } => vec![None, *a, *b],
            Op::Neg { x }
            | Op::Exp { x, .. }
            | Op::Log { x, .. }
            | Op::Sqrt { x, .. }
            | Op::Relu { x, .. }
            | Op::Abs { x, .. }
            | Op::Clamp { x, .. }
            | Op::AddScalar { x, .. }
            | Op::MulScalar { x, .. }
            | Op::PowScalar { x, .. }
            | Op::BroadcastTo { x, .. }
            | Op::Sum { x, .. }
            | Op::Mean { x, .. }
            | Op::Max { x, .. }
            | Op::Softmax { x, .. }
            | Op::LogSoftmax { x, .. }
            | Op::Reshape { x, .. }
            | Op::Permute { x, .. }
            | Op::Narrow { x, .. }
            | Op::Repeat { x, .. }
            | Op::IndexSelect { x, .. }
            | Op::Gather { x, .. } => vec![*x],
            Op::Concat { xs, .. } => xs.clone(),
            Op::Conv {
                x,
                weight,
                has_bias: false,
                ..
            } => vec![*x, *weight],
            Op::Conv {
                x, weight, bias, ..
            }
            | Op::BatchNormTrain {
                x, weight, bias, ..
            }
            | Op::BatchNormEval {
                x, weight, bias, ..
            } => vec![*x, *weight, *bias],
            Op::GridSample { input, grid, .. } => vec![*input, *grid],
            Op::CostVolume {
                ref_feat,
                src_feat,
                weight,
                ..
            } => vec![*ref_feat, *src_feat, *weight],
            Op::UpsampleNearest2x { x } | Op::ResizeBilinear { x, .. } => vec![*x],
        }
    }

    /// The non-tensor arguments, for the dump (`axes=[1] keepdim`); empty
    /// when there are none.
    pub(crate) fn attributes(&self) -> String {
        match self {
            Op::Clamp { min, max, .. } => format!("min={min:?} max={max:?}"),
            Op::AddScalar { s, .. } | Op::MulScalar { s, .. } | Op::PowScalar { s, .. } => {
                format!("s={s}")
            }
            Op::Sum { axes, keepdim, .. } | Op::Mean { axes, keepdim, .. } => {
                format!("axes={axes:?} keepdim={keepdim}")
            }
            Op::Max { axis, keepdim, .. } => format!("axis={axis} keepdim={keepdim}"),
            Op::Softmax { axis, .. } | Op::LogSoftmax { axis, .. } | Op::Concat { axis, .. } => {
                format!("axis={axis}")
            }
            Op::Permute { perm, .. } => format!("perm={perm:?}"),
            Op::Narrow {
                axis, start, len, ..
            } => format!("axis={axis} start={start} len={len}"),
            Op::Repeat { reps, .. } => format!("reps={reps:?}"),
            Op::IndexSelect { axis, .. } | Op::Gather { axis, .. } => format!("axis={axis}"),
            Op::Conv { kind, .. } => kind.attributes(),
            Op::BatchNormEval { eps, .. } => format!("eps={eps}"),
            Op::GridSample { align_corners, .. } | Op::ResizeBilinear { align_corners, .. } => {
                format!("align_corners={align_corners}")
            }
            _ => String::new(),
        }
    }
}
