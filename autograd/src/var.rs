//! [`Var`]: a tensor value plus where it came from (constant, leaf, or a node
//! on a tape), and the recording context every op wrapper goes through.

use crate::check::{self, Phase, Site};
use crate::error::{AutogradError, OpFailure, Operand, Result};
use crate::op::{Op, State};
use crate::tape::{current_tape, is_recording, live_tape, NodeId, TapeRef};
use std::cell::{Cell, RefCell};
use std::rc::Rc;
use tensor::{Element, Tensor, TensorError};

/// A differentiable value. Cloning is cheap (the tensor is shared by `Rc`),
/// and saving an input for backward shares it the same way, never copies.
///
/// Three kinds:
/// - a **constant** (`Var::constant`, results under `no_grad`, `detach()`):
///   no gradient flows into or through it;
/// - a **leaf** (`Var::leaf`): requires grad; `backward` adds its gradient
///   into the leaf, readable with [`grad`](Var::grad) — clones of a leaf
///   share that gradient, calling `backward` on several graphs accumulates;
/// - a **recorded** result: an op with at least one input requiring grad,
///   stored as a node on this thread's tape.
pub struct Var<T: Element = f32> {
    value: Rc<Tensor<T>>,
    origin: Origin<T>,
}

pub(crate) enum Origin<T: Element> {
    Constant,
    Leaf(Rc<LeafState<T>>),
    Recorded { tape: TapeRef<T>, id: NodeId },
}

/// The state a leaf shares among its clones and with the tape.
pub(crate) struct LeafState<T: Element> {
    /// Accumulated gradient, `None` until the first backward that reaches it.
    pub(crate) grad: RefCell<Option<Tensor<T>>>,
    /// The leaf's node on the tape with this serial, so that using a leaf
    /// twice on one tape records one leaf node.
    on_tape: Cell<Option<(u64, NodeId)>>,
}

impl<T: Element> Clone for Var<T> {
    fn clone(&self) -> Self {
        Var {
            value: self.value.clone(),
            origin: match &self.origin {
                Origin::Constant => Origin::Constant,
                Origin::Leaf(leaf) => Origin::Leaf(leaf.clone()),
                Origin::Recorded { tape, id } => Origin::Recorded {
                    tape: tape.clone(),
                    id: *id,
                },
            },
        }
    }
}

impl<T: Element> std::fmt::Debug for Var<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let kind = match &self.origin {
            Origin::Constant => "const".to_string(),
            Origin::Leaf(_) => "leaf".to_string(),
            Origin::Recorded { id, .. } => id.to_string(),
        };
        write!(f, "Var({kind}, {:?})", self.value)
    }
}

impl<T: Element> Var<T> {
    /// A value that never receives a gradient (input images, targets, masks).
    pub fn constant(value: Tensor<T>) -> Self {
        Var {
            value: Rc::new(value),
            origin: Origin::Constant,
        }
    }

    /// A leaf that requires grad (a parameter, or an input under gradcheck).
    /// PyTorch: `torch.tensor(..., requires_grad=True)`.
    pub fn leaf(value: Tensor<T>) -> Self {
        Var {
            value: Rc::new(value),
            origin: Origin::Leaf(Rc::new(LeafState {
                grad: RefCell::new(None),
                on_tape: Cell::new(None),
            })),
        }
    }

    /// A constant or a leaf, chosen by a flag.
    pub fn new(value: Tensor<T>, requires_grad: bool) -> Self {
        if requires_grad {
            Self::leaf(value)
        } else {
            Self::constant(value)
        }
    }

    pub(crate) fn from_parts(value: Rc<Tensor<T>>, origin: Origin<T>) -> Self {
        Var { value, origin }
    }

    pub(crate) fn origin(&self) -> &Origin<T> {
        &self.origin
    }

    pub(crate) fn shared_value(&self) -> &Rc<Tensor<T>> {
        &self.value
    }

    /// The value.
    pub fn value(&self) -> &Tensor<T> {
        &self.value
    }

    /// The value's shape.
    pub fn shape(&self) -> &[usize] {
        self.value.shape()
    }

    /// The value as an owned tensor (copies only if it is shared).
    pub fn into_value(self) -> Tensor<T> {
        Rc::try_unwrap(self.value).unwrap_or_else(|shared| (*shared).clone())
    }

    /// Gives up the value's `Rc` (for the zero-copy `into_reshape`).
    pub(crate) fn into_parts(self) -> (Rc<Tensor<T>>, Origin<T>) {
        (self.value, self.origin)
    }

    /// Replaces the value of this `Var` (e.g. an optimiser step on a leaf);
    /// its identity (gradient, kind) is kept. Other clones keep the old value.
    pub fn set_value(&mut self, value: Tensor<T>) {
        self.value = Rc::new(value);
    }

    /// The value, mutably. Copies first if the tensor is shared (with a clone
    /// of this `Var` or a live tape), so a recorded graph is never altered.
    pub fn value_mut(&mut self) -> &mut Tensor<T> {
        Rc::make_mut(&mut self.value)
    }

    /// `true` for leaves and recorded results: gradients flow through it.
    pub fn requires_grad(&self) -> bool {
        !matches!(self.origin, Origin::Constant)
    }

    /// `true` for a leaf created with [`Var::leaf`].
    pub fn is_leaf(&self) -> bool {
        matches!(self.origin, Origin::Leaf(_))
    }

    /// This value's node: a recorded result's id, or a leaf's id on the
    /// current tape if the leaf is used there; `None` otherwise.
    pub fn node_id(&self) -> Option<NodeId> {
        match &self.origin {
            Origin::Constant => None,
            Origin::Recorded { id, .. } => Some(*id),
            Origin::Leaf(leaf) => {
                let serial = live_tape::<T>()?.borrow().serial;
                leaf.on_tape
                    .get()
                    .and_then(|(s, id)| (s == serial).then_some(id))
            }
        }
    }

    /// The same value as a constant: gradients stop here. PyTorch: `x.detach()`.
    pub fn detach(&self) -> Var<T> {
        Var {
            value: self.value.clone(),
            origin: Origin::Constant,
        }
    }

    /// A leaf's accumulated gradient (a copy); `None` for non-leaves and for a
    /// leaf no backward has reached yet. PyTorch: `x.grad`.
    pub fn grad(&self) -> Option<Tensor<T>> {
        self.with_grad(|g| g.cloned())
    }

    /// Runs `f` on a leaf's accumulated gradient without copying it
    /// (`None` for non-leaves and before the first backward).
    pub fn with_grad<R>(&self, f: impl FnOnce(Option<&Tensor<T>>) -> R) -> R {
        match &self.origin {
            Origin::Leaf(leaf) => f(leaf.grad.borrow().as_ref()),
            _ => f(None),
        }
    }

    /// Takes a leaf's gradient out, leaving none (the next backward starts
    /// from zero). PyTorch: reading `x.grad` then `x.grad = None`.
    pub fn take_grad(&self) -> Option<Tensor<T>> {
        match &self.origin {
            Origin::Leaf(leaf) => leaf.grad.borrow_mut().take(),
            _ => None,
        }
    }

    /// Forgets a leaf's gradient. PyTorch: `optimizer.zero_grad(set_to_none=True)`.
    pub fn zero_grad(&self) {
        self.take_grad();
    }

    /// The dump of the tape this value was recorded on (empty for constants
    /// and leaves): one line per node, `#12 conv3d(#9,#11) [1,8,8,32,40]`.
    pub fn dump_graph(&self) -> String {
        match &self.origin {
            Origin::Recorded { tape, .. } => tape.borrow().dump(),
            _ => String::new(),
        }
    }
}

/// What an op wrapper learns before running its kernel: the ids of its
/// inputs (`None` = no gradient flows to that input) and whether to record.
pub(crate) struct OpCtx<T: Element> {
    op: &'static str,
    /// Set iff the result must be recorded.
    tape: Option<TapeRef<T>>,
    ids: Vec<Option<NodeId>>,
    shapes: Vec<Vec<usize>>,
    /// While auditing: the input values' addresses (empty otherwise).
    addrs: Vec<usize>,
}

impl<T: Element> OpCtx<T> {
    /// Resolves the inputs of `op`. Records only if grad mode is on and at
    /// least one input requires grad; then every leaf input gets its node on
    /// the tape (once per tape), and recorded inputs must be on the live tape.
    pub(crate) fn new(op: &'static str, inputs: &[&Var<T>]) -> Result<Self> {
        let shapes = inputs.iter().map(|v| v.shape().to_vec()).collect();
        let addrs = if crate::tape::is_auditing() {
            inputs
                .iter()
                .map(|v| Rc::as_ptr(&v.value) as usize)
                .collect()
        } else {
            Vec::new()
        };
        let needs_graph = is_recording() && inputs.iter().any(|v| v.requires_grad());
        if !needs_graph {
            return Ok(OpCtx {
                op,
                tape: None,
                ids: vec![None; inputs.len()],
                shapes,
                addrs,
            });
        }
        let mut tape: Option<TapeRef<T>> = None;
        for input in inputs {
            if let Origin::Recorded { tape: t, id } = &input.origin {
                if t.borrow().consumed {
                    return Err(AutogradError::GraphConsumed { op, node: *id });
                }
                match &tape {
                    None => tape = Some(t.clone()),
                    // Only one unconsumed tape per thread and type can be
                    // alive, so two distinct live tapes cannot meet.
                    Some(existing) => assert!(Rc::ptr_eq(existing, t), "two live tapes met"),
                }
            }
        }
        let tape = tape.unwrap_or_else(current_tape::<T>);
        let ids = inputs
            .iter()
            .map(|input| match &input.origin {
                Origin::Constant => None,
                Origin::Recorded { id, .. } => Some(*id),
                Origin::Leaf(leaf) => Some(register_leaf(&tape, leaf, input.shape())),
            })
            .collect();
        Ok(OpCtx {
            op,
            tape: Some(tape),
            ids,
            shapes,
            addrs,
        })
    }

    /// The id of input `i` if a gradient must flow to it.
    pub(crate) fn id(&self, i: usize) -> Option<NodeId> {
        self.ids[i]
    }

    /// `true` if the result will be recorded.
    pub(crate) fn recording(&self) -> bool {
        self.tape.is_some()
    }

    /// Wraps a kernel error with this op's name and operands.
    pub(crate) fn fail(&self, source: TensorError) -> AutogradError {
        AutogradError::Op(Box::new(OpFailure {
            op: self.op,
            inputs: operands(&self.ids, &self.shapes),
            source,
        }))
    }

    /// Runs a kernel result through [`fail`](Self::fail).
    pub(crate) fn check<R>(&self, result: tensor::Result<R>) -> Result<R> {
        result.map_err(|e| self.fail(e))
    }

    /// The result `Var`: recorded with the saved state built by `save`
    /// (called only when recording, so nothing is saved otherwise) under this
    /// op's name and inputs, or a constant.
    /// Under [`check_finite`](crate::check_finite) the value is scanned for
    /// NaN and infinities here, where every op's result passes.
    pub(crate) fn finish<S: Into<State<T>>>(
        self,
        value: Rc<Tensor<T>>,
        save: impl FnOnce() -> S,
    ) -> Var<T> {
        match self.tape {
            None => {
                crate::tape::audit_forward(self.op, None, &self.addrs, &self.shapes, &value);
                check::observe(Phase::Forward, &value, || {
                    let operands = operands(&self.ids, &self.shapes);
                    let line = format!(
                        "(unrecorded) {}({}) {:?}",
                        self.op,
                        operands
                            .iter()
                            .map(|o| o.node.map_or_else(|| "const".into(), |id| id.to_string()))
                            .collect::<Vec<String>>()
                            .join(","),
                        value.shape()
                    );
                    Site {
                        op: self.op,
                        node: None,
                        inputs: operands,
                        grad_of: None,
                        line,
                    }
                });
                Var::from_parts(value, Origin::Constant)
            }
            Some(tape) => {
                let op = Op::new(self.op, self.ids.clone(), save().into());
                let id = tape.borrow_mut().push(op, value.shape().to_vec());
                crate::tape::audit_forward(self.op, Some(id), &self.addrs, &self.shapes, &value);
                check::observe(Phase::Forward, &value, || Site {
                    op: self.op,
                    node: Some(id),
                    inputs: operands(&self.ids, &self.shapes),
                    grad_of: None,
                    line: tape.borrow().line(id),
                });
                Var::from_parts(value, Origin::Recorded { tape, id })
            }
        }
    }
}

/// The operands of an op as the errors and reports show them.
fn operands(ids: &[Option<NodeId>], shapes: &[Vec<usize>]) -> Vec<Operand> {
    ids.iter()
        .zip(shapes)
        .map(|(node, shape)| Operand {
            node: *node,
            shape: shape.clone(),
        })
        .collect()
}

fn register_leaf<T: Element>(
    tape: &TapeRef<T>,
    leaf: &Rc<LeafState<T>>,
    shape: &[usize],
) -> NodeId {
    let mut tape = tape.borrow_mut();
    if let Some((serial, id)) = leaf.on_tape.get() {
        if serial == tape.serial {
            return id;
        }
    }
    let id = tape.push(Op::leaf(leaf.clone()), shape.to_vec());
    leaf.on_tape.set(Some((tape.serial, id)));
    id
}
