//! A recorded operation: its name, its inputs (`None` = a constant input: no
//! gradient flows there) and its saved state, one named struct per op that
//! holds exactly what the op's vector-Jacobian product needs. Saved tensors
//! are `Rc`s shared with the values they came from, never copies.
//!
//! Each state struct sits in `ops/<group>.rs` beside the op's forward and
//! implements [`Backward`] (its dump attributes and its VJP) there; the list
//! at the end of this file is the closed set of ops, and the dispatch over it
//! is generated, one line per op, so an op cannot be added without its
//! backward or its attributes.

use crate::backward::accumulate_leaf;
use crate::ops::{cost_volume, elementwise, index, layout, matmul, nn, reduce, softmax};
use crate::tape::NodeId;
use crate::var::LeafState;
use std::rc::Rc;
use tensor::{Element, Tensor};

/// An op input: its node, or `None` for a constant.
pub(crate) type Input = Option<NodeId>;

/// A saved tensor, shared with the `Var` it came from.
pub(crate) type Saved<T> = Rc<Tensor<T>>;

/// What a VJP returns: one gradient per input position, `None` where the
/// input is a constant (or its gradient is not needed).
pub(crate) type Grads<T> = Vec<Option<Tensor<T>>>;

/// Gradients paired with the nodes they belong to: `(input node, d_input)`.
/// An input may appear twice (`x * x`); both contributions are added.
pub(crate) type InputGrads<T> = Vec<(NodeId, Tensor<T>)>;

/// What every op's saved state provides.
pub(crate) trait Backward<T: Element> {
    /// `d_out` → the gradient of each input (`inputs`: the node's inputs in
    /// order; a VJP computes only the gradients of the `Some` ones). Consumes
    /// the state so its saved tensors are released on return.
    fn vjp(self, inputs: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>>;

    /// The non-tensor arguments as the dump prints them (`axes=[1]
    /// keepdim=true`); empty when there are none.
    fn attributes(&self) -> String;
}

/// One recorded op. `name` is the name its forward gave `OpCtx` (the dump's
/// `conv3d`), `inputs` the ids `OpCtx` resolved.
pub(crate) struct Op<T: Element> {
    name: &'static str,
    inputs: Vec<Input>,
    state: State<T>,
}

impl<T: Element> Op<T> {
    pub(crate) fn new(name: &'static str, inputs: Vec<Input>, state: State<T>) -> Self {
        Op {
            name,
            inputs,
            state,
        }
    }

    /// A leaf's node: backward adds the incoming gradient into `leaf.grad`.
    pub(crate) fn leaf(leaf: Rc<LeafState<T>>) -> Self {
        Op::new("leaf", Vec::new(), State::Leaf(Leaf { leaf }))
    }

    /// `true` for a leaf's node (printed without an input list).
    pub(crate) fn is_leaf(&self) -> bool {
        matches!(self.state, State::Leaf(_))
    }

    /// The op's name as printed by `dump()` and used in errors.
    pub(crate) fn name(&self) -> &'static str {
        self.name
    }

    /// The inputs in order (constants as `None`).
    pub(crate) fn inputs(&self) -> Vec<Input> {
        self.inputs.clone()
    }

    /// The non-tensor arguments, for the dump (`axes=[1] keepdim=true`);
    /// empty when there are none.
    pub(crate) fn attributes(&self) -> String {
        self.state.attributes()
    }

    /// The vector-Jacobian product: `d_out` → the gradients of the inputs
    /// that need one. Consumes the op so its saved tensors are released on
    /// return.
    pub(crate) fn vjp(self, d_out: Tensor<T>) -> tensor::Result<InputGrads<T>> {
        let grads = self.state.vjp(&self.inputs, d_out)?;
        Ok(self
            .inputs
            .iter()
            .zip(grads)
            .filter_map(|(input, g)| Some(((*input)?, g?)))
            .collect())
    }
}

/// The leaf's node: it saves the leaf's shared state and its backward adds
/// `d_out` into the leaf's gradient.
pub(crate) struct Leaf<T: Element> {
    leaf: Rc<LeafState<T>>,
}

impl<T: Element> Backward<T> for Leaf<T> {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        accumulate_leaf(&self.leaf.grad, d_out)?;
        Ok(Vec::new())
    }

    fn attributes(&self) -> String {
        String::new()
    }
}

/// Declares [`State`] with one variant per listed op, `From` each state
/// struct into it (so a forward's `finish` closure returns the bare struct),
/// and the exhaustive dispatch of [`Backward`] over the variants.
macro_rules! ops {
    ($($variant:ident($state:ty),)*) => {
        /// The saved state of one recorded op: the closed set of ops.
        pub(crate) enum State<T: Element> {
            $($variant($state),)*
        }

        $(impl<T: Element> From<$state> for State<T> {
            fn from(state: $state) -> Self {
                State::$variant(state)
            }
        })*

        impl<T: Element> State<T> {
            fn attributes(&self) -> String {
                match self {
                    $(State::$variant(s) => <$state as Backward<T>>::attributes(s),)*
                }
            }

            fn vjp(self, inputs: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
                match self {
                    $(State::$variant(s) => s.vjp(inputs, d_out),)*
                }
            }
        }
    };
}

ops! {
    Leaf(Leaf<T>),
    // elementwise.rs
    AddSub(elementwise::AddSub),
    Mul(elementwise::Mul<T>),
    Div(elementwise::Div<T>),
    Unary(elementwise::Unary<T>),
    Clamp(elementwise::Clamp<T>),
    Scalar(elementwise::Scalar<T>),
    Where(elementwise::Where<T>),
    BroadcastTo(elementwise::BroadcastTo),
    // matmul.rs
    Matmul(matmul::Matmul<T>),
    // reduce.rs
    Sum(reduce::Sum),
    Max(reduce::Max),
    // softmax.rs
    Softmax(softmax::Softmax<T>),
    // layout.rs
    Reshape(layout::Reshape),
    Permute(layout::Permute),
    Concat(layout::Concat),
    Narrow(layout::Narrow),
    Repeat(layout::Repeat),
    // index.rs
    Index(index::Index),
    // nn.rs
    Conv(nn::Conv<T>),
    BatchNormTrain(nn::BatchNormTrain<T>),
    BatchNormEval(nn::BatchNormEval<T>),
    GridSample(nn::GridSample<T>),
    UpsampleNearest2x(nn::UpsampleNearest2x),
    FpnMerge(nn::FpnMerge<T>),
    ResizeBilinear(nn::ResizeBilinear),
    // cost_volume.rs
    CostVolume(cost_volume::CostVolume<T>),
}
