//! Reverse-mode sweep: walk the tape backwards from the output, run each
//! node's vector-Jacobian product, accumulate into its inputs, and free the
//! node (with its saved tensors) right after.

use crate::check::{self, is_checking_finite, Phase, Site};
use crate::error::{AutogradError, Operand, Result};
use crate::tape::{format_node, Node, NodeId, TapeRef};
use crate::var::{Origin, Var};
use std::cell::RefCell;
use tensor::{Element, Tensor, TensorError};

impl<T: Element> Var<T> {
    /// Back-propagates from this one-element output (a loss): adds
    /// `d self / d leaf` into every leaf's gradient, then frees the graph.
    /// PyTorch: `loss.backward()`.
    pub fn backward(&self) -> Result<()> {
        if self.value().numel() != 1 {
            return Err(AutogradError::NotScalar {
                node: self.node_id(),
                shape: self.shape().to_vec(),
            });
        }
        self.backward_with(Tensor::ones(self.shape()))
    }

    /// Back-propagates a given output gradient `seed` (same shape as the
    /// value): leaves receive `seedᵀ · d self / d leaf`. PyTorch:
    /// `y.backward(gradient=seed)`.
    ///
    /// The whole tape this value was recorded on is consumed, including nodes
    /// that do not lead to it; later nodes are dropped unvisited. Calling it
    /// again on the same graph is a [`AutogradError::GraphConsumed`] error.
    pub fn backward_with(&self, seed: Tensor<T>) -> Result<()> {
        if seed.shape() != self.shape() {
            return Err(AutogradError::SeedShape {
                node: self.node_id(),
                shape: self.shape().to_vec(),
                seed_shape: seed.shape().to_vec(),
            });
        }
        match self.origin() {
            Origin::Constant => Err(AutogradError::NoGraph {
                shape: self.shape().to_vec(),
            }),
            Origin::Leaf(leaf) => {
                accumulate_leaf(&leaf.grad, seed).map_err(|source| AutogradError::Backward {
                    op: "leaf",
                    node: None,
                    source: Box::new(source),
                })
            }
            Origin::Recorded { tape, id } => {
                let mut nodes = take_nodes(tape, *id)?;
                let mut grads: Vec<Option<Tensor<T>>> = Vec::new();
                grads.resize_with(nodes.len(), || None);
                grads[id.0] = Some(seed);
                let timing = crate::tape::is_timing_backward();
                // Creation order is topological: by the time a node is
                // popped, every consumer of it has already been processed.
                while let Some(node) = nodes.pop() {
                    let node_id = NodeId(nodes.len());
                    let Some(d_out) = grads[node_id.0].take() else {
                        continue; // does not lead to the output
                    };
                    if timing {
                        let (tag, start) = (node.tag, std::time::Instant::now());
                        step(node_id, node, d_out, &nodes, &mut grads)?;
                        crate::tape::add_backward_time(tag, start.elapsed().as_secs_f64());
                    } else {
                        step(node_id, node, d_out, &nodes, &mut grads)?;
                    }
                    // `node` (and the tensors it saved) was dropped by `step`.
                }
                Ok(())
            }
        }
    }
}

/// Marks the tape consumed and takes its nodes up to the output `id` (nodes
/// recorded after the output cannot contribute to it).
fn take_nodes<T: Element>(tape: &TapeRef<T>, id: NodeId) -> Result<Vec<Node<T>>> {
    let mut tape = tape.borrow_mut();
    if tape.consumed {
        return Err(AutogradError::GraphConsumed {
            op: "backward",
            node: id,
        });
    }
    tape.consumed = true;
    let mut nodes = std::mem::take(&mut tape.nodes);
    nodes.truncate(id.0 + 1);
    Ok(nodes)
}

/// One node of the sweep: its VJP on `d_out`, each input gradient scanned
/// under `check_finite` and added into `grads`. `earlier` are the nodes
/// before it (its inputs among them). Consumes the node, freeing its saved
/// tensors.
fn step<T: Element>(
    node_id: NodeId,
    node: Node<T>,
    d_out: Tensor<T>,
    earlier: &[Node<T>],
    grads: &mut [Option<Tensor<T>>],
) -> Result<()> {
    let op_name = node.op.name();
    crate::tape::audit_backward(op_name, node_id, &d_out);
    let wrap = |source: TensorError| AutogradError::Backward {
        op: op_name,
        node: Some(node_id),
        source: Box::new(source),
    };
    // Under check_finite: what the report needs, before the VJP consumes the op.
    let site = is_checking_finite().then(|| finite_site(node_id, &node, earlier));
    for (input, d_input) in node.op.vjp(d_out).map_err(wrap)? {
        if let Some(site) = &site {
            check::observe(Phase::Backward, &d_input, || Site {
                grad_of: Some(input),
                ..site.clone()
            });
        }
        accumulate(&mut grads[input.0], d_input).map_err(wrap)?;
    }
    Ok(())
}

/// The report site of a node's VJP: its op, inputs (with their shapes, from
/// `earlier`) and dump line; `grad_of` is filled per input.
fn finite_site<T: Element>(node_id: NodeId, node: &Node<T>, earlier: &[Node<T>]) -> Site {
    let inputs: Vec<Operand> = node
        .op
        .inputs()
        .iter()
        .map(|id| Operand {
            node: *id,
            shape: id.map_or_else(Vec::new, |id| earlier[id.0].shape.clone()),
        })
        .collect();
    Site {
        op: node.op.name(),
        node: Some(node_id),
        inputs,
        grad_of: None,
        line: format_node(node_id, node),
    }
}

/// Adds `g` into a leaf's gradient cell.
pub(crate) fn accumulate_leaf<T: Element>(
    cell: &RefCell<Option<Tensor<T>>>,
    g: Tensor<T>,
) -> tensor::Result<()> {
    let mut slot = cell
        .try_borrow_mut()
        .map_err(|_| TensorError::InvalidArgument {
            op: "backward",
            message: "a leaf's gradient is being read (with_grad) during backward".into(),
        })?;
    accumulate(&mut slot, g)
}

/// `slot += g`, in place; the first contribution is moved in. (A plain loop:
/// `tensor` has no in-place add kernel, and this runs once per fan-in.)
fn accumulate<T: Element>(slot: &mut Option<Tensor<T>>, g: Tensor<T>) -> tensor::Result<()> {
    match slot {
        None => *slot = Some(g),
        Some(acc) => {
            if acc.shape() != g.shape() {
                return Err(TensorError::ShapeMismatch {
                    op: "accumulate_grad",
                    lhs: acc.shape().to_vec(),
                    rhs: g.shape().to_vec(),
                    expected: "gradient contributions of one shape".into(),
                });
            }
            for (a, &b) in acc.data_mut().iter_mut().zip(g.data()) {
                *a += b;
            }
        }
    }
    Ok(())
}
