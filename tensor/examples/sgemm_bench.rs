//! Single-threaded sgemm throughput through `tensor::ops::matmul` (which calls
//! matrixmultiply's sgemm), at 256³ and 1024³.
//!
//! Run single-threaded (matrixmultiply's `threading` feature reads
//! `MATMUL_NUM_THREADS`; unset means "number of physical cores"):
//!
//! ```text
//! MATMUL_NUM_THREADS=1 cargo run --release -p tensor --example sgemm_bench
//! ```
//!
//! Prints the thread setting it saw, then one line per size: the median of
//! several timed repeats after a warm-up, in GFLOP/s (2·M·N·K flops per
//! product). Above ~100 GFLOP/s on one thread means the AVX-512 kernel runs;
//! the AVX2/FMA 8×8 kernel tops out around 65–85 here.

use std::time::Instant;
use tensor::ops::matmul::matmul;
use tensor::Tensor;

fn main() -> Result<(), tensor::TensorError> {
    let threads = std::env::var("MATMUL_NUM_THREADS").unwrap_or_else(|_| "unset".into());
    println!("MATMUL_NUM_THREADS={threads} (matrixmultiply reads it once, at the first product)");
    if threads != "1" {
        println!(
            "note: not single-threaded; rerun with MATMUL_NUM_THREADS=1 for the 1-thread figure"
        );
    }
    for (size, repeats) in [(256usize, 31usize), (1024, 7)] {
        // Deterministic, non-trivial values (no denormals, no zeros).
        let a = Tensor::<f32>::from_fn(&[size, size], |i| ((i * 7 + 3) % 13) as f32 * 0.1 - 0.6);
        let b = Tensor::<f32>::from_fn(&[size, size], |i| ((i * 5 + 1) % 11) as f32 * 0.1 - 0.5);
        let mut checksum = 0.0f64;
        for _ in 0..3 {
            checksum += matmul(&a, &b)?.data()[0] as f64; // warm-up
        }
        let mut seconds = Vec::with_capacity(repeats);
        for _ in 0..repeats {
            let start = Instant::now();
            let c = matmul(&a, &b)?;
            seconds.push(start.elapsed().as_secs_f64());
            checksum += c.data()[size * size - 1] as f64;
        }
        seconds.sort_by(f64::total_cmp);
        let median = seconds[repeats / 2];
        let gflops = 2.0 * (size as f64).powi(3) / median / 1e9;
        println!(
            "sgemm {size}x{size}x{size}: {gflops:7.1} GFLOP/s (median {:.3} ms of {repeats}, min {:.3} ms; checksum {checksum:.1})",
            median * 1e3,
            seconds[0] * 1e3
        );
    }
    Ok(())
}
