//! Fused per-source cost (`cost_volume`) against the unfused composition
//! (`homography_grid` + `grid_sample` + `mul` + `conv3d`), forward and
//! backward, at the two extreme stages of a 512×640 image: stage 1 (C = 32,
//! D = 48, 128×160) and stage 3 (C = 8, D = 8, 512×640), one source view.
//!
//! ```text
//! cargo run --release -p tensor --example cost_bench -- [--filter TEXT] [--reps N]
//! ```
//!
//! Each case: one warm-up, then `reps` timed runs (default 5; backward of the
//! unfused path: 3); prints the median wall time, the effective GFLOP/s of
//! the convolution alone (`2·C·27` FLOPs per output; backward counted as 2×
//! that) and the CPU time per run (steadier on a shared machine). PyTorch
//! (docs/PERFORMANCE.md, 2 threads): Conv3d C→1 alone 272 ms = 6.2 GFLOP/s at
//! stage 1 and 168 ms = 6.8 GFLOP/s at stage 3; grid_sample alone at stage 1
//! 186 ms (617 ms with its backward).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;
use tensor::ops::cost_volume::{
    cost_volume, cost_volume_backward, naive_cost_volume, naive_cost_volume_backward, Homography,
};
use tensor::Tensor;

fn random(shape: &[usize], seed: u64, lo: f32, hi: f32) -> Tensor<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Tensor::from_fn(shape, |_| rng.gen_range(lo..hi))
}

/// A plausible source view of a DTU-like stage: a small rotation about y and
/// a baseline along x, in pixels of a `w`-wide stage (focal ≈ 0.9·w).
fn homography(h: usize, w: usize) -> Homography {
    let (f, cx, cy) = (0.9 * w as f64, w as f64 / 2.0, h as f64 / 2.0);
    let (s, c) = (0.08f64.sin(), 0.08f64.cos());
    // K·R·K⁻¹ for R = rotation about y, then t' = K·t with t = (−60, 0, 5).
    let k = [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]];
    let k_inv = [
        [1.0 / f, 0.0, -cx / f],
        [0.0, 1.0 / f, -cy / f],
        [0.0, 0.0, 1.0],
    ];
    let r = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]];
    let mul = |a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]| {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|t| a[i][t] * b[t][j]).sum();
            }
        }
        m
    };
    let rot = mul(&mul(&k, &r), &k_inv);
    let t = [-60.0, 0.0, 5.0];
    let trans = [0, 1, 2].map(|i| (0..3).map(|j| k[i][j] * t[j]).sum());
    Homography { rot, trans }
}

/// CPU time (user + system, all threads) of this process in ms, from
/// `/proc/self/stat` (10 ms ticks); `None` where that file does not exist.
fn cpu_ms() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks * 10.0)
}

/// `(median wall ms, mean CPU ms per run)`. The CPU time is the steadier
/// figure on a shared machine: waiting for a core does not count.
fn measure(reps: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let cpu0 = cpu_ms();
    let mut times: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    let cpu = match (cpu0, cpu_ms()) {
        (Some(a), Some(b)) => (b - a) / reps as f64,
        _ => f64::NAN,
    };
    times.sort_by(|a, b| a.total_cmp(b));
    (times[times.len() / 2], cpu)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let filter = value("--filter");
    let reps: usize = value("--reps").map_or(5, |v| v.parse().expect("--reps N"));
    println!("threads: {}", rayon::current_num_threads());
    for (stage, c, d, h, w) in [("stage1", 32, 48, 128, 160), ("stage3", 8, 8, 512, 640)] {
        let ref_feat = random(&[1, c, h, w], 1, -1.0, 1.0);
        let src_feat = random(&[1, c, h, w], 2, -1.0, 1.0);
        // Depths 425–935 (DTU-like), varying per pixel as later stages do.
        let hyp = random(&[1, d, h, w], 3, 425.0, 935.0);
        let weight = random(&[1, c, 3, 3, 3], 4, -0.2, 0.2);
        let homs = [homography(h, w)];
        let conv_gflop = 2.0 * (c * 27 * d * h * w) as f64 / 1e9;
        let d_out = random(&[1, 1, d, h, w], 5, -1.0, 1.0);
        let run = |name: &str, flops: f64, reps: usize, f: &mut dyn FnMut()| {
            let full = format!("{stage} {name}");
            if filter.as_ref().is_some_and(|f| !full.contains(f.as_str())) {
                return;
            }
            let (ms, cpu) = measure(reps, f);
            println!(
                "{full:<22} C={c:<2} D={d:<2} {h}x{w}: {ms:8.1} ms wall {:6.1} GFLOP/s | {cpu:8.1} ms CPU",
                flops / (ms / 1e3)
            );
        };
        run("fused forward", conv_gflop, reps, &mut || {
            cost_volume(&ref_feat, &src_feat, &homs, &hyp, &weight).unwrap();
        });
        run("naive forward", conv_gflop, reps, &mut || {
            naive_cost_volume(&ref_feat, &src_feat, &homs, &hyp, &weight).unwrap();
        });
        run("fused backward", 2.0 * conv_gflop, reps, &mut || {
            cost_volume_backward(&ref_feat, &src_feat, &homs, &hyp, &weight, &d_out).unwrap();
        });
        run("naive backward", 2.0 * conv_gflop, reps.min(3), &mut || {
            naive_cost_volume_backward(&ref_feat, &src_feat, &homs, &hyp, &weight, &d_out).unwrap();
        });
    }
}
