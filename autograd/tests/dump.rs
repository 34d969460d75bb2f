//! The tape dump: `#id op(inputs) [shape] attributes`, one line per node.

use autograd::{dump, Var};
use tensor::Tensor;

#[test]
fn dump_lists_every_node_with_inputs_and_shape() {
    let x = Var::leaf(Tensor::<f32>::ones(&[4, 3]));
    let w = Var::leaf(Tensor::<f32>::ones(&[3, 5]));
    let b = Var::constant(Tensor::<f32>::zeros(&[5]));
    let logits = x.matmul(&w).unwrap().add(&b).unwrap();
    let loss = logits
        .log_softmax(-1)
        .unwrap()
        .mean(&[0], false)
        .unwrap()
        .sum_all()
        .unwrap();
    let expected = "\
#0 leaf [4,3]
#1 leaf [3,5]
#2 matmul(#0,#1) [4,5]
#3 add(#2,const) [4,5]
#4 log_softmax(#3) [4,5] axis=-1
#5 mean(#4) [5] axes=[0] keepdim=false
#6 sum(#5) [] axes=[] keepdim=false
";
    assert_eq!(loss.dump_graph(), expected);
    assert_eq!(dump::<f32>(), expected);
    loss.backward().unwrap();
    assert_eq!(dump::<f32>(), "", "backward consumed the tape");
    assert_eq!(loss.dump_graph(), "(tape consumed by backward)\n");
}
