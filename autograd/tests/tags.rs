//! Node tags and `time_backward`: each node's backward time goes to the tag
//! that was current when it was recorded; without `time_backward` nothing is
//! timed; tags and timing never change a gradient.

use autograd::{current_tag, tag, time_backward, Var};
use tensor::ops::conv::Conv2dParams;
use tensor::Tensor;

fn ramp(shape: &[usize], scale: f32) -> Tensor<f32> {
    let n: usize = shape.iter().product();
    let data = (0..n)
        .map(|i| scale * ((i * 7 % 11) as f32 - 5.0))
        .collect();
    Tensor::from_vec(shape, data).unwrap()
}

/// conv2d → relu under tag 1, matmul under tag 2, the reduction untagged;
/// returns the gradients of the two weights and the loss's `time_backward`
/// record (`None` if not timed).
fn step(tagged: bool, timed: bool) -> (Tensor<f32>, Tensor<f32>, Option<autograd::TagTimes>) {
    let x = Var::constant(ramp(&[1, 2, 6, 6], 0.1)); // [1, 2, 6, 6]
    let w = Var::leaf(ramp(&[3, 2, 3, 3], 0.05)); // [3, 2, 3, 3]
    let m = Var::leaf(ramp(&[36, 4], 0.02)); // [36, 4]
    let h = {
        let _t = tagged.then(|| tag(1));
        x.conv2d(&w, None, &Conv2dParams::uniform(1, 1))
            .unwrap()
            .relu()
            .unwrap() // [1, 3, 6, 6]
    };
    let y = {
        let _t = tagged.then(|| tag(2));
        h.reshape(&[3, 36]).unwrap().matmul(&m).unwrap() // [3, 4]
    };
    let loss = y.mul(&y).unwrap().sum_all().unwrap(); // []
    let times = if timed {
        let (done, times) = time_backward(|| loss.backward());
        done.unwrap();
        Some(times)
    } else {
        loss.backward().unwrap();
        None
    };
    (w.grad().unwrap(), m.grad().unwrap(), times)
}

#[test]
fn backward_time_goes_to_the_tag_of_each_node() {
    assert_eq!(current_tag(), 0, "untagged by default");
    let (_, _, times) = step(true, true);
    let times = times.unwrap();
    // tag 1: the leaf w, conv2d, relu; tag 2: reshape, the leaf m, matmul;
    // untagged: mul, sum.
    assert_eq!(times.nodes_of(1), 3, "{times:?}");
    assert_eq!(times.nodes_of(2), 3, "{times:?}");
    assert_eq!(times.nodes_of(0), 2, "{times:?}");
    assert_eq!(times.nodes_of(3), 0);
    assert!(times.seconds_of(1) > 0.0 && times.seconds_of(2) > 0.0);
    assert_eq!(times.seconds_of(9), 0.0);
    assert_eq!(current_tag(), 0, "the guards restored the tag");
}

#[test]
fn untagged_nodes_and_untimed_backward() {
    // Without guards every node is untagged.
    let (_, _, times) = step(false, true);
    let times = times.unwrap();
    assert_eq!(times.nodes_of(0), 8, "{times:?}");
    assert_eq!(times.nodes.len(), 1);
    // A backward outside time_backward records nothing into a later one.
    let _ = step(true, false);
    let (_, empty) = time_backward(|| ());
    assert_eq!(empty, autograd::TagTimes::default());
}

#[test]
fn tags_nest_and_restore() {
    let outer = tag(4);
    {
        let _inner = tag(6);
        assert_eq!(current_tag(), 6);
    }
    assert_eq!(current_tag(), 4);
    drop(outer);
    assert_eq!(current_tag(), 0);
}

#[test]
fn tags_and_timing_leave_gradients_bit_identical() {
    let (w0, m0, _) = step(false, false);
    let (w1, m1, _) = step(true, true);
    let bits = |t: &Tensor<f32>| t.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&w0), bits(&w1));
    assert_eq!(bits(&m0), bits(&m1));
}
