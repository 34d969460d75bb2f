//! A short tour of `autograd`: a tiny classifier-like expression,
//! `y = Σ softmax(x·w + b) ⊙ t`, its value, its gradients and its tape.
//!
//! Run: `cargo run --release -p autograd --example tour`

use autograd::{no_grad, Var};
use tensor::Tensor;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // Inputs: x [2, 3] (two samples), weights w [3, 2], bias b [2], and a
    // constant target t [2, 2] (one-hot rows).
    let x = Var::leaf(Tensor::<f64>::from_vec(
        &[2, 3],
        vec![0.5, -1.0, 2.0, 1.5, 0.0, -0.5],
    )?);
    let w = Var::leaf(Tensor::from_vec(
        &[3, 2],
        vec![0.1, -0.2, 0.4, 0.3, -0.5, 0.2],
    )?);
    let b = Var::leaf(Tensor::from_vec(&[2], vec![0.05, -0.05])?);
    let t = Var::constant(Tensor::from_vec(&[2, 2], vec![1.0, 0.0, 0.0, 1.0])?);

    println!("x = {:?}", x.value());
    println!("w = {:?}", w.value());
    println!("b = {:?}", b.value());
    println!("t = {:?}", t.value());

    let logits = x.matmul(&w)?.add(&b)?; // [2, 2]
    let p = logits.softmax(-1)?; // [2, 2]
    let y = p.mul(&t)?.sum_all()?; // []
    println!("\nsoftmax(x·w + b) = {:?}", p.value());
    println!("y = Σ softmax(x·w + b) ⊙ t = {:.6}", y.value().item()?);

    println!("\ntape (id op(inputs) [shape] attributes):");
    print!("{}", y.dump_graph());

    y.backward()?;
    println!("\ndy/dx = {:?}", x.grad().expect("x is a leaf"));
    println!("dy/dw = {:?}", w.grad().expect("w is a leaf"));
    println!("dy/db = {:?}", b.grad().expect("b is a leaf"));
    println!("t is a constant: grad = {:?}", t.grad());

    // Under no_grad nothing is recorded: same value, no node.
    let again = no_grad(|| -> autograd::Result<Var<f64>> {
        x.matmul(&w)?.add(&b)?.softmax(-1)?.mul(&t)?.sum_all()
    })?;
    println!(
        "\nno_grad: y = {:.6}, requires_grad = {}, node = {:?}",
        again.value().item()?,
        again.requires_grad(),
        again.node_id()
    );

    // Errors name the op, the operands' nodes and shapes.
    let err = x.matmul(&x).unwrap_err();
    println!("\nerror example: {err}");
    Ok(())
}
