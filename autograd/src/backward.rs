//! Reverse-mode sweep: walk the tape backwards from the output, run each
//! node's vector-Jacobian product, accumulate into its inputs, and free the
//! node (with its saved tensors) right after.

use crate::check::{self, is_checking_finite, Phase, Site};
use crate::error::{AutogradError, Operand, Result};
use crate::op::Op;
use crate::ops::{cost_volume, elementwise, index, layout, matmul, nn, reduce, softmax};
use crate::tape::{format_node, NodeId};
use crate::var::{Origin, Var};
use std::cell::RefCell;
use tensor::{Element, Tensor, TensorError};

/// Gradients a VJP sends to its inputs: `(input node, d_input)`. An input may
/// appear twice (`x * x`); both contributions are added.
pub(crate) type InputGrads<T> = Vec<(NodeId, Tensor<T>)>;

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
                let mut nodes = {
                    let mut tape = tape.borrow_mut();
                    if tape.consumed {
                        return Err(AutogradError::GraphConsumed {
                            op: "backward",
                            node: *id,
                        });
                    }
                    tape.consumed = true;
                    std::mem::take(&mut tape.nodes)
                };
                // Nodes recorded after the output cannot contribute to it.
                nodes.truncate(id.0 + 1);
                let mut grads: Vec<Option<Tensor<T>>> = Vec::new();
                grads.resize_with(nodes.len(), || None);
                grads[id.0] = Some(seed);
                // Creation order is topological: by the time a node is
                // popped, every consumer of it has already been processed.
                while let Some(node) = nodes.pop() {
                    let node_id = NodeId(nodes.len());
                    let Some(d_out) = grads[node_id.0].take() else {
                        continue; // does not lead to the output
                    };
                    let op_name = node.op.name();
                    crate::tape::audit_backward(op_name, node_id, &d_out);
                    let wrap = |source: TensorError| AutogradError::Backward {
                        op: op_name,
                        node: Some(node_id),
                        source: Box::new(source),
                    };
                    // Under check_finite: what the report needs, before the
                    // VJP consumes the op.
                    let site = is_checking_finite().then(|| {
                        let inputs: Vec<Operand> = node
                            .op
                            .inputs()
                            .iter()
                            .map(|id| Operand {
                                node: *id,
                                shape: id.map_or_else(Vec::new, |id| nodes[id.0].shape.clone()),
                            })
                            .collect();
                        (inputs, format_node(node_id, &node))
                    });
                    for (input, d_input) in vjp(node.op, d_out).map_err(wrap)? {
                        if let Some((inputs, line)) = &site {
                            check::observe(Phase::Backward, &d_input, || Site {
                                op: op_name,
                                node: Some(node_id),
                                inputs: inputs.clone(),
                                grad_of: Some(input),
                                line: line.clone(),
                            });
                        }
                        accumulate(&mut grads[input.0], d_input).map_err(wrap)?;
                    }
                    // `node` (and the tensors it saved) is dropped here.
                }
                Ok(())
            }
        }
    }
}

/// The vector-Jacobian product of one node: `d_out` → gradients of its
/// inputs. Consumes the op so its saved tensors are released on return.
fn vjp<T: Element>(op: Op<T>, d_out: Tensor<T>) -> tensor::Result<InputGrads<T>> {
    match op {
        Op::Leaf { leaf } => {
            accumulate_leaf(&leaf.grad, d_out)?;
            Ok(Vec::new())
        }
        Op::Add {
            a,
            b,
            a_shape,
            b_shape,
        } => elementwise::add_vjp(a, b, &a_shape, &b_shape, d_out),
        Op::Sub {
            a,
            b,
            a_shape,
            b_shape,
        } => elementwise::sub_vjp(a, b, &a_shape, &b_shape, d_out),
        Op::Mul {
            a,
            b,
            a_shape,
            b_shape,
            a_value,
            b_value,
        } => elementwise::mul_vjp(a, b, &a_shape, &b_shape, a_value, b_value, d_out),
        Op::Div {
            a,
            b,
            a_shape,
            b_shape,
            b_value,
            out,
        } => elementwise::div_vjp(a, b, &a_shape, &b_shape, &b_value, out, d_out),
        Op::Neg { x } => elementwise::neg_vjp(x, d_out),
        Op::Exp { x, out } => elementwise::exp_vjp(x, &out, d_out),
        Op::Log { x, input } => elementwise::log_vjp(x, &input, d_out),
        Op::Sqrt { x, out } => elementwise::sqrt_vjp(x, &out, d_out),
        Op::Relu { x, out } => elementwise::relu_vjp(x, &out, d_out),
        Op::Abs { x, input } => elementwise::abs_vjp(x, &input, d_out),
        Op::Clamp { x, input, min, max } => elementwise::clamp_vjp(x, &input, min, max, d_out),
        Op::AddScalar { x, s: _ } => Ok(one(x, d_out)),
        Op::MulScalar { x, s } => elementwise::mul_scalar_vjp(x, s, d_out),
        Op::PowScalar { x, input, s } => elementwise::pow_scalar_vjp(x, &input, s, d_out),
        Op::Where {
            mask,
            a,
            b,
            a_shape,
            b_shape,
        } => elementwise::where_vjp(&mask, a, b, &a_shape, &b_shape, d_out),
        Op::BroadcastTo { x, x_shape } => elementwise::broadcast_to_vjp(x, &x_shape, d_out),
        Op::Matmul {
            a,
            b,
            a_value,
            b_value,
        } => matmul::matmul_vjp(a, b, a_value, b_value, d_out),
        Op::Bmm {
            a,
            b,
            a_value,
            b_value,
        } => matmul::bmm_vjp(a, b, a_value, b_value, d_out),
        Op::Sum {
            x,
            x_shape,
            axes,
            keepdim,
        } => reduce::sum_vjp(x, &x_shape, &axes, keepdim, d_out),
        Op::Mean {
            x,
            x_shape,
            axes,
            keepdim,
        } => reduce::mean_vjp(x, &x_shape, &axes, keepdim, d_out),
        Op::Max {
            x,
            x_shape,
            axis,
            keepdim,
            argmax,
        } => reduce::max_vjp(x, &x_shape, axis, keepdim, &argmax, d_out),
        Op::Softmax { x, out, axis } => softmax::softmax_vjp(x, &out, axis, d_out),
        Op::LogSoftmax { x, out, axis } => softmax::log_softmax_vjp(x, &out, axis, d_out),
        Op::Reshape { x, x_shape } => layout::reshape_vjp(x, &x_shape, d_out),
        Op::Permute { x, perm } => layout::permute_vjp(x, &perm, d_out),
        Op::Concat { xs, shapes, axis } => layout::concat_vjp(&xs, &shapes, axis, d_out),
        Op::Narrow {
            x,
            x_shape,
            axis,
            start,
            len: _,
        } => layout::narrow_vjp(x, &x_shape, axis, start, d_out),
        Op::Repeat { x, x_shape, reps } => layout::repeat_vjp(x, &x_shape, &reps, d_out),
        Op::IndexSelect {
            x,
            x_shape,
            axis,
            index,
        } => index::index_select_vjp(x, &x_shape, axis, &index, d_out),
        Op::Gather {
            x,
            x_shape,
            axis,
            index,
        } => index::gather_vjp(x, &x_shape, axis, &index, d_out),
        Op::Conv {
            kind,
            x,
            weight,
            has_bias: _,
            bias,
            x_shape,
            weight_shape,
            x_value,
            weight_value,
        } => nn::conv_vjp(
            kind,
            x,
            weight,
            bias,
            &x_shape,
            &weight_shape,
            x_value,
            weight_value,
            d_out,
        ),
        Op::BatchNormTrain {
            x,
            weight,
            bias,
            x_value,
            weight_value,
            mean,
            inv_std,
        } => nn::batch_norm_train_vjp(
            [x, weight, bias],
            &x_value,
            &weight_value,
            &mean,
            &inv_std,
            d_out,
        ),
        Op::BatchNormEval {
            x,
            weight,
            bias,
            x_value,
            weight_value,
            running_mean,
            running_var,
            eps,
        } => nn::batch_norm_eval_vjp(
            [x, weight, bias],
            &x_value,
            &weight_value,
            &running_mean,
            &running_var,
            eps,
            d_out,
        ),
        Op::GridSample {
            input,
            grid,
            input_shape,
            input_value,
            grid_value,
            align_corners,
        } => nn::grid_sample_vjp(
            input,
            grid,
            &input_shape,
            input_value,
            &grid_value,
            align_corners,
            d_out,
        ),
        Op::CostVolume {
            ref_feat,
            src_feat,
            weight,
            ref_value,
            src_value,
            weight_value,
            homographies,
            hypotheses,
        } => cost_volume::cost_volume_vjp(
            [ref_feat, src_feat, weight],
            &ref_value,
            &src_value,
            &weight_value,
            &homographies,
            &hypotheses,
            d_out,
        ),
        Op::UpsampleNearest2x { x } => nn::upsample_nearest2x_vjp(x, d_out),
        Op::ResizeBilinear {
            x,
            x_shape,
            align_corners,
        } => nn::resize_bilinear_vjp(x, &x_shape, align_corners, d_out),
    }
}

/// The gradient of a one-input op whose Jacobian is the identity.
pub(crate) fn one<T: Element>(x: Option<NodeId>, d_x: Tensor<T>) -> InputGrads<T> {
    x.map(|id| (id, d_x)).into_iter().collect()
}

/// Adds `g` into a leaf's gradient cell.
fn accumulate_leaf<T: Element>(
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
