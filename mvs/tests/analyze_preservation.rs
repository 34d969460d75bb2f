//! The per-source pairwise costs the preservation analysis reads
//! (`Intermediates::pairwise`) against the regulariser input the model really
//! used, on the committed golden case; the counting itself is tested in
//! `mvs::analyze::preservation` on hand-made volumes.

use crate::model_support;

use model_support::Case;
use mvs::model::{Intermediates, LamvsConfig, LamvsNet, Mode};
use tensor::ops::layout::narrow;

fn intermediates(net: &mut LamvsNet, views: &[usize]) -> Intermediates {
    let case = Case::open("s0_64x96_v5");
    let inputs = case.inputs().select_views(views).unwrap();
    let out = net.forward_with_intermediates(&inputs, Mode::Eval).unwrap();
    out.intermediates.unwrap()
}

#[test]
fn late_pairwise_costs_are_the_regulariser_input_channels() {
    let case = Case::open("s0_64x96_v5");
    let mut net =
        LamvsNet::from_safetensors(case.path("weights.safetensors"), LamvsConfig::default())
            .unwrap();
    let inter = intermediates(&mut net, &[0, 1, 2, 3, 4]);
    assert_eq!(inter.pairwise.len(), 3);
    for s in 0..3 {
        let cost = &inter.cost[s]; // [1, 4, D, h, w]
        let pair = &inter.pairwise[s]; // [4, 1, D, h, w]
        let &[1, 4, d, h, w] = cost.shape() else {
            panic!("cost {:?}", cost.shape())
        };
        assert_eq!(pair.shape(), &[4, 1, d, h, w], "stage {s}");
        for j in 0..4 {
            let channel = narrow(cost, 1, j, 1).unwrap();
            let row = narrow(pair, 0, j, 1).unwrap();
            assert_eq!(channel.data(), row.data(), "stage {s}, source {j}");
        }
    }
}

#[test]
fn variance_pairwise_cost_is_the_negated_channel_sum_of_the_pair_variance() {
    // With one source the model's variance volume is exactly the pair's.
    let mut net = LamvsNet::<f32>::new(LamvsConfig::variance_baseline(), 3).unwrap();
    let inter = intermediates(&mut net, &[0, 2]);
    for s in 0..3 {
        let cost = &inter.cost[s]; // [1, C, D, h, w]
        let pair = &inter.pairwise[s]; // [1, 1, D, h, w]
        let &[1, c, d, h, w] = cost.shape() else {
            panic!("cost {:?}", cost.shape())
        };
        assert_eq!(pair.shape(), &[1, 1, d, h, w], "stage {s}");
        let plane = d * h * w;
        let mut worst = 0f32;
        for i in 0..plane {
            let sum: f32 = (0..c).map(|ch| cost.data()[ch * plane + i]).sum();
            worst = worst.max((pair.data()[i] + sum).abs() / (1.0 + sum.abs()));
        }
        assert!(worst < 1e-5, "stage {s}: {worst}");
        assert!(
            pair.data().iter().all(|&v| v <= 0.0),
            "stage {s}: a negated variance"
        );
    }
}
