//! Tape semantics: when nodes are recorded, no-grad, detach, leaf gradient
//! accumulation, graph consumption and release.

use autograd::{dump, is_recording, no_grad, AutogradError, NoGradGuard, NodeId, Var};
use tensor::Tensor;

fn t(shape: &[usize], data: &[f64]) -> Tensor<f64> {
    Tensor::from_vec(shape, data.to_vec()).unwrap()
}

#[test]
fn constants_record_nothing() {
    let a = Var::constant(t(&[2], &[1.0, 2.0]));
    let b = a.exp().unwrap().add(&a).unwrap();
    assert!(!b.requires_grad());
    assert_eq!(b.node_id(), None);
    assert_eq!(dump::<f64>(), "");
}

#[test]
fn an_op_is_recorded_when_one_input_requires_grad() {
    let x = Var::leaf(t(&[2], &[1.0, 2.0]));
    let c = Var::constant(t(&[2], &[3.0, 4.0]));
    let y = x.mul(&c).unwrap();
    assert!(y.requires_grad());
    assert_eq!(x.node_id(), Some(NodeId(0)));
    assert_eq!(y.node_id(), Some(NodeId(1)));
    y.sum_all().unwrap().backward().unwrap();
    assert_eq!(x.grad().unwrap().data(), &[3.0, 4.0]);
    assert!(c.grad().is_none());
}

#[test]
fn no_grad_records_nothing_and_restores_the_mode() {
    let x = Var::leaf(t(&[2], &[1.0, 2.0]));
    let y = no_grad(|| {
        assert!(!is_recording());
        let inner = no_grad(|| x.exp().unwrap());
        assert!(!is_recording(), "nested no_grad keeps recording off");
        inner.mul(&x).unwrap()
    });
    assert!(is_recording());
    assert!(!y.requires_grad());
    assert_eq!(dump::<f64>(), "");
    {
        let _guard = NoGradGuard::new();
        assert!(!x.relu().unwrap().requires_grad());
    }
    assert!(x.relu().unwrap().requires_grad());
    assert!(matches!(
        y.backward_with(t(&[2], &[1.0, 1.0])),
        Err(AutogradError::NoGraph { .. })
    ));
}

#[test]
fn detach_stops_the_gradient() {
    let x = Var::leaf(t(&[3], &[1.0, 2.0, 3.0]));
    // y = detach(x)·x: dy/dx = detach(x) only, not 2x.
    let y = x.detach().mul(&x).unwrap().sum_all().unwrap();
    y.backward().unwrap();
    assert_eq!(x.grad().unwrap().data(), &[1.0, 2.0, 3.0]);
    assert!(!x.detach().requires_grad());
    assert_eq!(x.detach().value(), x.value());
}

#[test]
fn a_leaf_used_twice_is_one_node_and_accumulates() {
    let x = Var::leaf(t(&[2], &[0.5, -1.5]));
    let y = x.mul(&x).unwrap().add(&x).unwrap().sum_all().unwrap(); // Σ x² + x
    let lines: Vec<String> = y.dump_graph().lines().map(String::from).collect();
    assert_eq!(
        lines.iter().filter(|l| l.contains("leaf")).count(),
        1,
        "{lines:?}"
    );
    y.backward().unwrap();
    assert_eq!(x.grad().unwrap().data(), &[2.0, -2.0]); // 2x + 1
}

#[test]
fn gradients_accumulate_across_backward_calls() {
    let w = Var::leaf(t(&[2], &[1.0, 2.0]));
    let first = w.mul_scalar(3.0).unwrap().sum_all().unwrap();
    first.backward().unwrap();
    let second = w.mul(&w).unwrap().sum_all().unwrap(); // a new graph
    second.backward().unwrap();
    assert_eq!(w.grad().unwrap().data(), &[3.0 + 2.0, 3.0 + 4.0]);
    // Clones share the gradient; zero_grad forgets it.
    let alias = w.clone();
    assert_eq!(alias.grad(), w.grad());
    alias.zero_grad();
    assert!(w.grad().is_none());
    let third = w.sum_all().unwrap();
    third.backward().unwrap();
    assert_eq!(
        w.with_grad(|g| g.map(|g| g.data().to_vec())),
        Some(vec![1.0, 1.0])
    );
    assert_eq!(w.take_grad().unwrap().data(), &[1.0, 1.0]);
    assert!(w.grad().is_none());
    assert!(w.with_grad(|g| g.is_none()));
}

#[test]
fn backward_on_a_leaf_seeds_its_gradient() {
    let x = Var::leaf(t(&[1], &[4.0]));
    x.backward().unwrap();
    assert_eq!(x.grad().unwrap().data(), &[1.0]);
}

#[test]
fn backward_consumes_the_graph() {
    let x = Var::leaf(t(&[2], &[1.0, 2.0]));
    let h = x.exp().unwrap();
    let y = h.sum_all().unwrap();
    y.backward().unwrap();
    assert!(matches!(
        y.backward(),
        Err(AutogradError::GraphConsumed { .. })
    ));
    // A stale intermediate cannot silently join a new graph...
    let err = h.add(&x).unwrap_err();
    assert!(
        matches!(
            err,
            AutogradError::GraphConsumed {
                op: "add",
                node: NodeId(1)
            }
        ),
        "{err}"
    );
    // ...but its detached value can, and x starts a fresh tape.
    let z = h.detach().mul(&x).unwrap().sum_all().unwrap();
    assert_eq!(x.node_id(), Some(NodeId(0)));
    z.backward().unwrap();
    let e = [1f64.exp(), 2f64.exp()];
    let g = x.grad().unwrap();
    assert!((g.data()[0] - 2.0 * e[0]).abs() < 1e-12 && (g.data()[1] - 2.0 * e[1]).abs() < 1e-12);
}

#[test]
fn dropping_every_result_frees_the_tape() {
    let x = Var::leaf(t(&[2], &[1.0, 2.0]));
    {
        let _y = x.exp().unwrap().sqrt().unwrap();
        assert_eq!(dump::<f64>().lines().count(), 3);
    }
    assert_eq!(dump::<f64>(), "", "no result alive: the tape is gone");
    // The leaf is registered afresh on the next tape.
    let y = x.neg().unwrap();
    assert_eq!(x.node_id(), Some(NodeId(0)));
    assert_eq!(y.node_id(), Some(NodeId(1)));
}

#[test]
fn nodes_that_do_not_reach_the_output_get_no_gradient() {
    let x = Var::leaf(t(&[2], &[1.0, 2.0]));
    let u = Var::leaf(t(&[2], &[5.0, 6.0]));
    let y = x.mul_scalar(2.0).unwrap().sum_all().unwrap();
    let _unrelated = u.exp().unwrap(); // recorded after y, on the same tape
    y.backward().unwrap();
    assert_eq!(x.grad().unwrap().data(), &[2.0, 2.0]);
    assert!(u.grad().is_none());
}

#[test]
fn f32_and_f64_tapes_are_separate() {
    let a = Var::leaf(Tensor::<f32>::from_vec(&[1], vec![2.0]).unwrap());
    let b = Var::leaf(t(&[1], &[3.0]));
    let ya = a.mul(&a).unwrap();
    let yb = b.exp().unwrap();
    assert_eq!(dump::<f32>().lines().count(), 2);
    assert_eq!(dump::<f64>().lines().count(), 2);
    ya.backward().unwrap();
    yb.backward().unwrap();
    assert_eq!(a.grad().unwrap().data(), &[4.0]);
}

#[test]
fn set_value_keeps_the_leaf_identity() {
    let mut w = Var::leaf(t(&[1], &[1.0]));
    w.sum_all().unwrap().backward().unwrap();
    w.set_value(t(&[1], &[0.5]));
    w.value_mut().data_mut()[0] += 0.25;
    assert!(w.is_leaf());
    assert_eq!(w.value().data(), &[0.75]);
    assert_eq!(w.grad().unwrap().data(), &[1.0]);
}

#[test]
fn each_thread_records_its_own_tape() {
    let x = Var::leaf(t(&[2], &[1.0, 2.0]));
    let y = x.exp().unwrap();
    let other = std::thread::spawn(|| {
        // A fresh thread starts with no tape; its graph is invisible here.
        assert_eq!(dump::<f64>(), "");
        let z = Var::leaf(t(&[1], &[3.0]));
        let w = z.mul(&z).unwrap();
        w.backward().unwrap();
        z.grad().unwrap().data()[0]
    })
    .join()
    .unwrap();
    assert_eq!(other, 6.0);
    assert_eq!(
        dump::<f64>().lines().count(),
        2,
        "this thread's tape is untouched"
    );
    drop(y);
}
