//! The AVX-512 direct convolution kernel against its portable twin, in one
//! process: every FeatureNet conv layer (and with `--3d` the CostRegNet convs
//! of the three stages) at the network's shapes, forward, f32.
//!
//! ```text
//! cargo run --release -p tensor --example conv_simd_bench -- [--threads N] [--reps R] [--size HxW] [--3d] [--error] [--filter TEXT]
//! ```
//!
//! Per layer the two kernels run alternately (`--reps` times each, default 7,
//! after one warm-up each); it prints the medians, GFLOP/s (2 × multiply-adds)
//! and the speed-up, then the FeatureNet (5 views) totals. First it measures
//! the machine's FMA peak on this thread count (a register-only loop of
//! independent 16-lane FMAs). `--error` adds, per layer, the float32 error of
//! both kernels against float64 (max |y32 − y64| over max |y64|, and the RMS
//! of the error over the RMS of y64).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;
use tensor::ops::conv::{conv3d_with, Conv3dParams, ConvImpl};
use tensor::ops::simd::fma_peak_gflops;
use tensor::Tensor;

fn random(shape: &[usize], seed: u64, scale: f64) -> Tensor<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Tensor::from_fn(shape, |_| rng.gen_range(-scale..scale))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

struct Layer {
    name: String,
    c_in: usize,
    c_out: usize,
    k: [usize; 3],
    s: usize,
    p: [usize; 3],
    input: [usize; 3],
    /// how many times the network runs it (5 views for FeatureNet)
    count: usize,
}

fn feature_layers(h: usize, w: usize) -> Vec<Layer> {
    let l = |name: &str, c_in, c_out, k: usize, s, p: usize, div: usize| Layer {
        name: format!("feature.{name}"),
        c_in,
        c_out,
        k: [1, k, k],
        s,
        p: [0, p, p],
        input: [1, h / div, w / div],
        count: 5,
    };
    vec![
        l("conv0.0", 3, 8, 3, 1, 1, 1),
        l("conv0.1", 8, 8, 3, 1, 1, 1),
        l("conv1.0", 8, 16, 5, 2, 2, 1),
        l("conv1.1", 16, 16, 3, 1, 1, 2),
        l("conv1.2", 16, 16, 3, 1, 1, 2),
        l("conv2.0", 16, 32, 5, 2, 2, 2),
        l("conv2.1", 32, 32, 3, 1, 1, 4),
        l("conv2.2", 32, 32, 3, 1, 1, 4),
        l("out1", 32, 32, 1, 1, 0, 4),
        l("inner1", 16, 32, 1, 1, 0, 2),
        l("inner2", 8, 32, 1, 1, 0, 1),
        l("out2", 32, 16, 3, 1, 1, 2),
        l("out3", 32, 8, 3, 1, 1, 1),
    ]
}

/// The CostRegNet convs (not the transposed ones) of each stage: 4 views, D = 48 / 32 / 8 at 1/4, 1/2, 1.
fn regnet_layers(h: usize, w: usize) -> Vec<Layer> {
    let mut out = Vec::new();
    for (stage, d, div) in [(1, 48, 4), (2, 32, 2), (3, 8, 1)] {
        let (h0, w0) = (h / div, w / div);
        for (name, c_in, c_out, s, lvl) in [
            ("conv0", 4, 8, 1, 0),
            ("conv1", 8, 16, 2, 0),
            ("conv2", 16, 16, 1, 1),
            ("conv3", 16, 32, 2, 1),
            ("conv4", 32, 32, 1, 2),
            ("conv5", 32, 64, 2, 2),
            ("conv6", 64, 64, 1, 3),
        ] {
            let f = 1 << lvl;
            out.push(Layer {
                name: format!("stage{stage}.{name}"),
                c_in,
                c_out,
                k: [3; 3],
                s,
                p: [1; 3],
                input: [d / f, h0 / f, w0 / f],
                count: 1,
            });
        }
    }
    out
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
    let error = args.iter().any(|a| a == "--error");
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .expect("one global pool");
    let peak = fma_peak_gflops(threads, 0.3);
    println!("threads {threads}, reps {reps}, input {h}x{w}; FMA peak {peak:.0} GFLOP/s (AVX-512, {threads} thread(s))");
    let mut layers = feature_layers(h, w);
    if args.iter().any(|a| a == "--3d") {
        layers.extend(regnet_layers(h, w));
    }
    println!("| layer | shape | GFLOP | portable ms | direct ms | portable GFLOP/s | direct GFLOP/s | % peak | speed-up |{}", if error { " f32 err max/rms portable | direct |" } else { "" });
    let mut totals = std::collections::BTreeMap::<String, (f64, f64)>::new();
    for (i, l) in layers.iter().enumerate() {
        if let Some(f) = &filter {
            if !l.name.contains(f.as_str()) {
                continue;
            }
        }
        let x64 = random(
            &[1, l.c_in, l.input[0], l.input[1], l.input[2]],
            i as u64,
            1.0,
        );
        let fan_in = (l.c_in * l.k.iter().product::<usize>()) as f64;
        let w64 = random(
            &[l.c_out, l.c_in, l.k[0], l.k[1], l.k[2]],
            100 + i as u64,
            (3.0 / fan_in).sqrt(),
        );
        let (x, wt) = (x64.cast::<f32>(), w64.cast::<f32>());
        let s = if l.input[0] == 1 {
            [1, l.s, l.s]
        } else {
            [l.s; 3]
        };
        let p = Conv3dParams::new(s, l.p);
        let run = |imp| {
            let t0 = Instant::now();
            let y = conv3d_with(&x, &wt, None, &p, imp).expect("valid shapes");
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            (ms, y)
        };
        let (_, y_fast) = run(ConvImpl::Auto);
        let (_, y_port) = run(ConvImpl::Portable);
        let (mut tp, mut tf) = (Vec::new(), Vec::new());
        for _ in 0..reps {
            tp.push(run(ConvImpl::Portable).0);
            tf.push(run(ConvImpl::Auto).0);
        }
        let (mp, mf) = (median(tp), median(tf));
        let out: usize = y_fast.shape()[2..].iter().product();
        let gflop = 2.0 * (l.c_in * l.c_out * l.k.iter().product::<usize>() * out) as f64 / 1e9;
        let mut line = format!(
            "| {} | {}→{} k{} s{} {:?} | {:.3} | {:.2} | {:.2} | {:.1} | {:.1} | {:.0} | {:.2}× |",
            l.name,
            l.c_in,
            l.c_out,
            l.k[2],
            l.s,
            l.input,
            gflop,
            mp,
            mf,
            gflop / mp * 1e3,
            gflop / mf * 1e3,
            100.0 * gflop / mf * 1e3 / peak.max(1e-9),
            mp / mf
        );
        if error {
            let exact =
                conv3d_with(&x64, &w64, None, &p, ConvImpl::Portable).expect("valid shapes");
            let err = |y: &Tensor<f32>| {
                let (mut max_e, mut max_y, mut se, mut sy) = (0.0f64, 0.0f64, 0.0, 0.0);
                for (a, b) in y.data().iter().zip(exact.data()) {
                    let e = (*a as f64 - b).abs();
                    max_e = max_e.max(e);
                    max_y = max_y.max(b.abs());
                    se += e * e;
                    sy += b * b;
                }
                (max_e / max_y, (se / sy).sqrt())
            };
            let (ep, rp) = err(&y_port);
            let (ef, rf) = err(&y_fast);
            line += &format!(" {ep:.1e} / {rp:.1e} | {ef:.1e} / {rf:.1e} |");
        }
        println!("{line}");
        let part = l.name.split('.').next().unwrap_or("").to_string();
        let e = totals.entry(part).or_default();
        e.0 += mp * l.count as f64;
        e.1 += mf * l.count as f64;
    }
    for (part, (p, f)) in totals {
        println!(
            "total {part} (× runs per inference): portable {:.1} ms, direct {:.1} ms, {:.2}×",
            p,
            f,
            p / f
        );
    }
}
