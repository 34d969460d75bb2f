//! Errors name the op, the shapes and the node ids of the inputs, and wrap
//! the kernel's own error.

use autograd::{AutogradError, NodeId, OpFailure, Operand, Var};
use tensor::{Tensor, TensorError};

fn op_failure(err: &AutogradError) -> &OpFailure {
    match err {
        AutogradError::Op(failure) => failure,
        other => panic!("expected a kernel failure, got {other:?}"),
    }
}

fn ones(shape: &[usize]) -> Tensor<f32> {
    Tensor::ones(shape)
}

#[test]
fn shape_mismatch_names_op_shapes_and_ids() {
    let a = Var::leaf(ones(&[2, 3]));
    let h = a.exp().unwrap(); // #1
    let b = Var::constant(ones(&[4]));
    let err = h.add(&b).unwrap_err();
    let AutogradError::Op(failure) = &err else {
        panic!("expected an op error, got {err:?}");
    };
    assert_eq!(failure.op, "add");
    assert_eq!(
        &failure.inputs,
        &vec![
            Operand {
                node: Some(NodeId(1)),
                shape: vec![2, 3]
            },
            Operand {
                node: None,
                shape: vec![4]
            },
        ]
    );
    assert!(matches!(
        failure.source,
        TensorError::ShapeMismatch { op: "add", .. }
    ));
    let text = err.to_string();
    assert!(
        text.starts_with("add(#1 [2, 3], const [4]) failed: add: shapes [2, 3] and [4]"),
        "{text}"
    );
    // The failed op recorded nothing after the inputs.
    assert_eq!(h.dump_graph().lines().count(), 2);
}

#[test]
fn matmul_inner_dimension_mismatch() {
    let a = Var::leaf(ones(&[2, 3]));
    let b = Var::leaf(ones(&[4, 5]));
    let err = a.matmul(&b).unwrap_err();
    let text = err.to_string();
    assert!(
        text.starts_with("matmul(#0 [2, 3], #1 [4, 5]) failed: matmul"),
        "{text}"
    );
    let failure = op_failure(&err);
    assert_eq!(failure.op, "matmul");
    assert!(matches!(failure.source, TensorError::ShapeMismatch { .. }));
}

#[test]
fn bad_axis() {
    let x = Var::leaf(ones(&[2, 3]));
    let err = x.sum(&[2], false).unwrap_err();
    let failure = op_failure(&err);
    assert_eq!(failure.op, "sum");
    assert!(
        matches!(failure.source, TensorError::BadAxis { axis: 2, .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("#0 [2, 3]"), "{err}");
    assert_eq!(op_failure(&x.softmax(-3).unwrap_err()).op, "softmax");
    assert_eq!(op_failure(&x.max(5, false).unwrap_err()).op, "max");
    assert_eq!(op_failure(&x.narrow(0, 1, 2).unwrap_err()).op, "narrow");
}

#[test]
fn bad_reshape() {
    let x = Var::leaf(ones(&[2, 3]));
    let err = x.reshape(&[4, 2]).unwrap_err();
    let failure = op_failure(&err);
    assert_eq!(failure.op, "reshape");
    assert!(
        matches!(failure.source, TensorError::BadReshape { .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("cannot reshape [2, 3]"), "{err}");
}

#[test]
fn errors_without_recording_have_no_ids() {
    let a = Var::constant(ones(&[2]));
    let b = Var::constant(ones(&[3]));
    let err = a.mul(&b).unwrap_err();
    assert!(
        err.to_string()
            .starts_with("mul(const [2], const [3]) failed"),
        "{err}"
    );
}

#[test]
fn backward_needs_a_scalar_or_a_matching_seed() {
    let x = Var::leaf(ones(&[2, 2]));
    let y = x.exp().unwrap();
    assert!(matches!(
        y.backward(),
        Err(AutogradError::NotScalar {
            node: Some(NodeId(1)),
            ..
        })
    ));
    let err = y.backward_with(ones(&[4])).unwrap_err();
    assert!(matches!(err, AutogradError::SeedShape { .. }));
    assert!(err.to_string().contains("#1"), "{err}");
    let c = Var::constant(ones(&[1]));
    assert!(matches!(c.backward(), Err(AutogradError::NoGraph { .. })));
}

#[test]
fn a_leaf_whose_shape_changed_cannot_accumulate_into_its_old_gradient() {
    let mut w = Var::leaf(ones(&[2]));
    w.sum_all().unwrap().backward().unwrap();
    w.set_value(ones(&[3]));
    let err = w.sum_all().unwrap().backward().unwrap_err();
    assert!(
        matches!(
            err,
            AutogradError::Backward {
                op: "leaf",
                node: Some(NodeId(0)),
                ..
            }
        ),
        "{err:?}"
    );
    assert!(
        err.to_string().starts_with("backward of #0 leaf failed"),
        "{err}"
    );
    w.zero_grad();
    w.sum_all().unwrap().backward().unwrap();
    assert_eq!(w.grad().unwrap().shape(), &[3]);
}
