//! Winograd F(2×2,3×3) and F(4×4,3×3) against the direct AVX-512 kernel, in
//! one process, on the network's 3×3 stride-1 2-D convolutions (FeatureNet at
//! 5 views), forward, f32.
//!
//! ```text
//! cargo run --release -p tensor --example winograd_bench -- [--threads N] [--reps R] [--size HxW] [--filter TEXT]
//! ```
//!
//! Per layer the three kernels (`ConvImpl::Direct`, `WinogradF2`,
//! `WinogradF4`) run alternately (`--reps` times each, default 7, after one
//! warm-up each); it prints the medians, the *effective* GFLOP/s (the direct
//! convolution's 2 × multiply-adds over the time), the speed-ups over direct,
//! and the float32 error of each kernel against float64 on ReLU-like inputs
//! (uniform in [0, 2)) and Kaiming-uniform weights: max |y32 − y64| over
//! max |y64|, and max |y32 − y64| over (1 + |y64|) (the golden tests' metric).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;
use tensor::ops::conv::{conv2d_with, Conv2dParams, ConvImpl};
use tensor::ops::simd::fma_peak_gflops;
use tensor::Tensor;

fn random(shape: &[usize], seed: u64, lo: f64, hi: f64) -> Tensor<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Tensor::from_fn(shape, |_| rng.gen_range(lo..hi))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// (name, c_in, c_out, divisor of H and W, runs per inference)
fn layers() -> Vec<(&'static str, usize, usize, usize, usize)> {
    vec![
        ("conv0.0", 3, 8, 1, 5),
        ("conv0.1", 8, 8, 1, 5),
        ("conv1.1", 16, 16, 2, 5),
        ("conv1.2", 16, 16, 2, 5),
        ("conv2.1", 32, 32, 4, 5),
        ("conv2.2", 32, 32, 4, 5),
        ("out2", 32, 16, 2, 5),
        ("out3", 32, 8, 1, 5),
    ]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let threads: usize = value("--threads").and_then(|v| v.parse().ok()).unwrap_or(2);
    let reps: usize = value("--reps").and_then(|v| v.parse().ok()).unwrap_or(7);
    let (h, w) = value("--size")
        .and_then(|v| {
            let (a, b) = v.split_once('x')?;
            Some((a.parse().ok()?, b.parse().ok()?))
        })
        .unwrap_or((512, 640));
    let filter = value("--filter");
    let batch: usize = value("--batch").and_then(|v| v.parse().ok()).unwrap_or(1);
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .expect("one global pool");
    let peak = fma_peak_gflops(threads, 0.3);
    println!(
        "threads {threads}, reps {reps}, input {h}x{w}, batch {batch}; FMA peak {peak:.0} GFLOP/s"
    );
    println!("| layer | shape | direct ms | F2 ms | F4 ms | direct GFLOP/s | F2 eff. GFLOP/s | F4 eff. GFLOP/s | F2 × | F4 × | err direct | err F2 | err F4 |");
    let imps = [ConvImpl::Direct, ConvImpl::WinogradF2, ConvImpl::WinogradF4];
    let mut totals = [0.0f64; 3];
    for (i, &(name, c_in, c_out, div, count)) in layers().iter().enumerate() {
        if let Some(f) = &filter {
            if !name.contains(f.as_str()) {
                continue;
            }
        }
        let shape = [batch, c_in, h / div, w / div];
        let x64 = random(&shape, i as u64, 0.0, 2.0);
        let bound = (6.0 / (c_in * 9) as f64).sqrt();
        let w64 = random(&[c_out, c_in, 3, 3], 100 + i as u64, -bound, bound);
        let (x, wt) = (x64.cast::<f32>(), w64.cast::<f32>());
        let p = Conv2dParams::uniform(1, 1);
        let run = |imp| {
            let t0 = Instant::now();
            let y = conv2d_with(&x, &wt, None, &p, imp).expect("valid shapes");
            (t0.elapsed().as_secs_f64() * 1e3, y)
        };
        let ys: Vec<Tensor<f32>> = imps.iter().map(|&imp| run(imp).1).collect();
        let mut times = vec![Vec::new(); 3];
        for _ in 0..reps {
            for (k, &imp) in imps.iter().enumerate() {
                times[k].push(run(imp).0);
            }
        }
        let med: Vec<f64> = times.into_iter().map(median).collect();
        let exact = conv2d_with(&x64, &w64, None, &p, ConvImpl::Portable).expect("valid shapes");
        let err = |y: &Tensor<f32>| {
            let (mut max_e, mut max_y, mut rel) = (0.0f64, 0.0f64, 0.0f64);
            for (a, b) in y.data().iter().zip(exact.data()) {
                let e = (*a as f64 - b).abs();
                max_e = max_e.max(e);
                max_y = max_y.max(b.abs());
                rel = rel.max(e / (1.0 + b.abs()));
            }
            format!("{:.1e} / {:.1e}", max_e / max_y, rel)
        };
        let gflop = 2.0 * (batch * c_in * c_out * 9 * (h / div) * (w / div)) as f64 / 1e9;
        println!(
            "| {name} | {c_in}→{c_out} {:?} | {:.2} | {:.2} | {:.2} | {:.0} | {:.0} | {:.0} | {:.2} | {:.2} | {} | {} | {} |",
            shape,
            med[0],
            med[1],
            med[2],
            gflop / med[0] * 1e3,
            gflop / med[1] * 1e3,
            gflop / med[2] * 1e3,
            med[0] / med[1],
            med[0] / med[2],
            err(&ys[0]),
            err(&ys[1]),
            err(&ys[2]),
        );
        for k in 0..3 {
            totals[k] += med[k] * count as f64 / batch as f64;
        }
    }
    println!(
        "total (x runs per inference, 5 views): direct {:.1} ms, F2 {:.1} ms, F4 {:.1} ms",
        totals[0], totals[1], totals[2]
    );
}
