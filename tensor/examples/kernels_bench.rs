//! Throughput of the general kernels at LAMVSNet-like sizes (f32): elementwise
//! with and without broadcasting, reductions over inner and outer axes,
//! softmax over the depth axis, argmax, permute, concat.
//!
//! ```text
//! cargo run --release -p tensor --example kernels_bench
//! ```
//!
//! One line per kernel: the median of several timed repeats after a warm-up,
//! and the effective bandwidth (bytes read + written per second).

use std::time::Instant;
use tensor::ops::{elementwise, layout, reduce, softmax};
use tensor::{Tensor, TensorError};

/// Times `run` (median of `repeats` after one warm-up) and prints a line.
fn time(
    name: &str,
    bytes: usize,
    repeats: usize,
    mut run: impl FnMut() -> Result<(), TensorError>,
) -> Result<(), TensorError> {
    run()?;
    let mut seconds = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let start = Instant::now();
        run()?;
        seconds.push(start.elapsed().as_secs_f64());
    }
    seconds.sort_by(f64::total_cmp);
    let median = seconds[repeats / 2];
    println!(
        "{name:<44} {:8.2} ms  {:6.1} GB/s",
        median * 1e3,
        bytes as f64 / median / 1e9
    );
    Ok(())
}

fn main() -> Result<(), TensorError> {
    println!("rayon threads: {}", rayon::current_num_threads());
    let volume_shape = [1, 8, 48, 128, 160]; // [B, C, D, H, W]
    let volume = Tensor::<f32>::from_fn(&volume_shape, |i| ((i * 7919) % 1000) as f32 * 1e-3);
    let n = volume.numel();
    let f = std::mem::size_of::<f32>();
    let bias = Tensor::<f32>::from_fn(&[1, 8, 1, 1, 1], |i| i as f32);
    let repeats = 7;

    time("add [1,8,48,128,160] + same", 3 * n * f, repeats, || {
        elementwise::add(&volume, &volume).map(drop)
    })?;
    time(
        "add [1,8,48,128,160] + [1,8,1,1,1]",
        2 * n * f,
        repeats,
        || elementwise::add(&volume, &bias).map(drop),
    )?;
    time("exp [1,8,48,128,160]", 2 * n * f, repeats, || {
        elementwise::unary(elementwise::UnaryOp::Exp, &volume);
        Ok(())
    })?;
    time(
        "sum over C (outer axis, inner = D·H·W)",
        n * f,
        repeats,
        || reduce::sum(&volume, &[1], false).map(drop),
    )?;
    time("sum over W (inner axis)", n * f, repeats, || {
        reduce::sum(&volume, &[4], false).map(drop)
    })?;
    time("sum over all", n * f, repeats, || {
        reduce::sum(&volume, &[], false).map(drop)
    })?;
    time("mean over C and H (split axes)", n * f, repeats, || {
        reduce::mean(&volume, &[1, 3], true).map(drop)
    })?;
    let prob_shape = [1, 48, 128, 160]; // [B, D, H, W]
    let logits = Tensor::<f32>::from_fn(&prob_shape, |i| ((i * 131) % 97) as f32 * 0.05);
    let m = logits.numel();
    time(
        "softmax over D of [1,48,128,160]",
        2 * m * f,
        repeats,
        || softmax::softmax(&logits, 1).map(drop),
    )?;
    time(
        "log_softmax over D of [1,48,128,160]",
        2 * m * f,
        repeats,
        || softmax::log_softmax(&logits, 1).map(drop),
    )?;
    let probs = softmax::softmax(&logits, 1)?;
    time("softmax_backward over D", 3 * m * f, repeats, || {
        softmax::softmax_backward(&probs, 1, &logits).map(drop)
    })?;
    time("argmax over D of [1,48,128,160]", m * f, repeats, || {
        reduce::argmax(&logits, 1, false).map(drop)
    })?;
    time(
        "permute [1,8,48,128,160] -> (0,2,1,3,4)",
        2 * n * f,
        repeats,
        || layout::permute(&volume, &[0, 2, 1, 3, 4]).map(drop),
    )?;
    time(
        "permute [1,8,48,128,160] -> (0,1,2,4,3)",
        2 * n * f,
        repeats,
        || layout::permute(&volume, &[0, 1, 2, 4, 3]).map(drop),
    )?;
    time("concat 2x[1,8,48,128,160] on C", 4 * n * f, repeats, || {
        layout::concat(&[&volume, &volume], 1).map(drop)
    })?;
    Ok(())
}
