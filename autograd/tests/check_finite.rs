//! `check_finite`: the first op whose output or input gradient holds a NaN
//! or an infinity, with its node and dump line; nothing recorded when off.

use autograd::{check_finite, is_checking_finite, no_grad, Phase, Var};
use tensor::Tensor;

fn vec1(values: &[f64]) -> Tensor<f64> {
    Tensor::from_vec(&[values.len()], values.to_vec()).unwrap()
}

#[test]
fn log_of_a_negative_is_found_at_its_node_not_downstream() {
    let x = Var::leaf(vec1(&[1.0, -2.0, 3.0]));
    let ((y, dump), report) = check_finite(|| {
        let a = x.mul_scalar(2.0).unwrap(); // finite
        let b = a.log().unwrap(); // log(-4) = NaN
        let c = b.exp().unwrap().sum_all().unwrap(); // NaN propagates
        let dump = c.dump_graph();
        (c, dump)
    });
    assert!(y.value().item().unwrap().is_nan());
    let hit = report.forward.clone().expect("a forward hit");
    assert_eq!(hit.phase, Phase::Forward);
    assert_eq!(hit.op, "log");
    assert_eq!((hit.nan, hit.inf, hit.first_index), (1, 0, 1));
    assert_eq!(hit.shape, vec![3]);
    // The node is log's, and its line is the one the tape dump prints.
    let node = hit.node.expect("recorded");
    assert_eq!(hit.inputs.len(), 1);
    assert_eq!(hit.inputs[0].shape, vec![3]);
    let line = dump
        .lines()
        .find(|l| l.starts_with(&format!("{node} ")))
        .expect("node in dump");
    assert_eq!(hit.line, line);
    assert!(hit.line.contains("log("), "{}", hit.line);
    assert!(report.backward.is_none(), "no backward ran");
    assert_eq!(report.first(), Some(&hit));
    let text = hit.to_string();
    assert!(
        text.contains("log output [3] has 1 NaN and 0 infinite of 3 elements"),
        "{text}"
    );
}

#[test]
fn zero_over_zero_and_division_by_zero() {
    let x = Var::leaf(vec1(&[0.0, 1.0]));
    let zero = Var::constant(vec1(&[0.0, 0.0]));
    let (_, report) = check_finite(|| x.div(&zero).unwrap()); // [0/0, 1/0]
    let hit = report.forward.expect("hit");
    assert_eq!(hit.op, "div");
    assert_eq!((hit.nan, hit.inf, hit.first_index), (1, 1, 0));
    assert_eq!(hit.inputs[1].node, None, "the divisor is a constant");
}

#[test]
fn backward_infinity_is_found_at_the_vjp_that_made_it() {
    // sqrt(0) = 0 is finite, but d sqrt/dx = 1/(2·sqrt(x)) is +inf at 0.
    let x = Var::leaf(vec1(&[4.0, 0.0]));
    let ((), report) = check_finite(|| {
        let y = x
            .sqrt()
            .unwrap()
            .mul_scalar(3.0)
            .unwrap()
            .sum_all()
            .unwrap();
        y.backward().unwrap();
    });
    assert!(report.forward.is_none(), "the forward is finite");
    let hit = report.backward.expect("a backward hit");
    assert_eq!(hit.phase, Phase::Backward);
    assert_eq!(hit.op, "sqrt");
    assert_eq!((hit.nan, hit.inf, hit.first_index), (0, 1, 1));
    assert_eq!(
        hit.grad_of, hit.inputs[0].node,
        "the gradient of sqrt's input"
    );
    assert!(
        hit.line
            .starts_with(&format!("{} sqrt(", hit.node.unwrap())),
        "{}",
        hit.line
    );
    assert!(hit
        .to_string()
        .contains("sqrt gradient for input #0 [2] has 0 NaN and 1 infinite"));
    let g = x.grad().unwrap();
    assert!(g.data()[1].is_infinite());
}

#[test]
fn unrecorded_ops_are_checked_too() {
    let x = Var::constant(vec1(&[-1.0]));
    let (_, report) = check_finite(|| no_grad(|| x.sqrt().unwrap()));
    let hit = report.forward.expect("hit");
    assert_eq!((hit.op, hit.node), ("sqrt", None));
    assert_eq!(hit.line, "(unrecorded) sqrt(const) [1]");
}

#[test]
fn off_by_default_and_nesting_keeps_reports_apart() {
    assert!(!is_checking_finite());
    let x = Var::leaf(vec1(&[-1.0]));
    // Off: nothing is observed, and a later check starts clean.
    let _ = x.log().unwrap();
    let ((inner, after_inner), outer) = check_finite(|| {
        assert!(is_checking_finite());
        let (_, inner) = check_finite(|| x.log().unwrap());
        let after = x.sqrt().unwrap(); // NaN, seen by the outer check
        (inner, after)
    });
    assert!(!is_checking_finite());
    assert!(after_inner.value().data()[0].is_nan());
    assert_eq!(inner.forward.as_ref().unwrap().op, "log");
    assert_eq!(outer.forward.as_ref().unwrap().op, "sqrt");
    let (_, clean) = check_finite(|| x.mul_scalar(2.0).unwrap());
    assert!(clean.is_clean());
}

#[test]
fn finite_graph_reports_nothing() {
    let x = Var::leaf(vec1(&[1.0, 2.0]));
    let ((), report) = check_finite(|| {
        let y = x.log().unwrap().sum_all().unwrap();
        y.backward().unwrap();
    });
    assert!(report.is_clean());
    assert_eq!(report.first(), None);
}
