//! The audit hook: a recorder installed by `record_ops` sees every op's
//! output with the scope stack, probes and backward gradients; without one,
//! scopes push nothing.

use std::cell::RefCell;
use std::rc::Rc;

use autograd::{
    module_scope, probe, record_ops, scope, scope_with, OpEvent, Phase, Recorder, Values, Var,
};
use tensor::Tensor;

/// One recorded event: phase, op, scope path, output shape, first value.
type Event = (Phase, &'static str, Vec<String>, Vec<usize>, f64);

#[derive(Default)]
struct Seen(Vec<Event>);

impl Recorder for Seen {
    fn record(&mut self, e: &OpEvent<'_>) {
        let (shape, first) = match e.value {
            Values::F64(t) => (t.shape().to_vec(), t.data()[0]),
            Values::F32(t) => (t.shape().to_vec(), t.data()[0] as f64),
            Values::Other(s) => (s.to_vec(), f64::NAN),
        };
        let labels = e.scopes.iter().map(|s| s.label.clone()).collect();
        self.0.push((e.phase, e.op, labels, shape, first));
    }
}

#[test]
fn recorder_sees_ops_scopes_probes_and_gradients() {
    let x = Var::leaf(Tensor::<f64>::from_vec(&[2], vec![1.0, 2.0]).unwrap());
    let seen = Rc::new(RefCell::new(Seen::default()));
    record_ops(seen.clone(), || {
        let _s = scope("outer");
        let y = {
            let _m = module_scope("block.0");
            x.mul(&x).unwrap() // [2]
        };
        let _k = scope_with(|| format!("k = {}", 3));
        probe("plain", &Tensor::<f32>::from_vec(&[1], vec![7.0]).unwrap());
        let z = y.sum_all().unwrap();
        z.backward().unwrap();
    });
    let seen = seen.borrow();
    let ops: Vec<(&'static str, Vec<String>)> = seen
        .0
        .iter()
        .filter(|s| s.0 == Phase::Forward)
        .map(|s| (s.1, s.2.clone()))
        .collect();
    assert_eq!(
        ops,
        [
            ("mul", vec!["outer".to_string(), "block.0".to_string()]),
            ("plain", vec!["outer".into(), "k = 3".into()]),
            ("sum", vec!["outer".into(), "k = 3".into()]),
        ]
    );
    // Backward: d z / d z = 1 at the sum, then d z / d y = [1, 1], then the leaf's 2x.
    let back: Vec<(&'static str, f64)> = seen
        .0
        .iter()
        .filter(|s| s.0 == Phase::Backward)
        .map(|s| (s.1, s.4))
        .collect();
    assert_eq!(back, [("sum", 1.0), ("mul", 1.0), ("leaf", 2.0)]);
}

#[test]
fn without_a_recorder_nothing_is_seen_and_scopes_are_inert() {
    assert!(!autograd::is_auditing());
    let _s = scope_with(|| panic!("a label is never built when auditing is off"));
    let x = Var::constant(Tensor::<f32>::from_vec(&[1], vec![1.0]).unwrap());
    let seen = Rc::new(RefCell::new(Seen::default()));
    let _ = x.exp().unwrap();
    record_ops(seen.clone(), || {
        // The scope opened before recording started is not on the stack.
        let _ = x.exp().unwrap();
    });
    assert!(!autograd::is_auditing());
    let seen = seen.borrow();
    assert_eq!(seen.0.len(), 1);
    assert!(seen.0[0].2.is_empty());
}
