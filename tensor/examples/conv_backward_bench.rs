//! The direct backward convolution kernels (`simd_backward.rs`: strided input
//! gradient / transposed conv by phases, register-blocked weight gradient)
//! against their portable twins (GEMM + col2im, Σ dY·colᵀ), in one process,
//! f32: the two micro cases of issue 16 and, with `--net`, every conv of the
//! network at the training size (FeatureNet 2-D convs, the CostRegNet 3-D
//! convs and transposed convs of the three stages).
//!
//! ```text
//! cargo run --release -p tensor --example conv_backward_bench -- [--threads N] [--reps R] [--size HxW] [--net] [--filter TEXT]
//! ```
//!
//! Per layer and pass (`fwd` the forward, `d_x` the input gradient, `d_w` the
//! weight + bias gradient, `tfwd` a transposed conv's forward) the portable
//! and the default (`Auto`) kernels run alternately, `--reps` times each
//! (default 5) after one warm-up; it prints the medians, GFLOP/s (2 ×
//! multiply-adds of the pass) and the speed-up, beside the machine's FMA peak,
//! and the median on-CPU time of all threads (what a shared machine's load
//! does not inflate as much as the wall time).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;
use tensor::ops::conv::{
    conv3d_backward_input_with, conv3d_backward_weight_with, conv3d_with,
    conv_transpose3d_backward_weight_with, conv_transpose3d_with, Conv3dParams, ConvImpl,
};
use tensor::ops::simd::fma_peak_gflops;
use tensor::Tensor;

fn random(shape: &[usize], seed: u64) -> Tensor<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Tensor::from_fn(shape, |_| rng.gen_range(-1.0f32..1.0))
}

/// On-CPU time of all threads of this process so far, in ms (Linux
/// `/proc/self/task/*/schedstat`; 0 elsewhere). On a shared machine it shows
/// the work a kernel does apart from the time it waits for a core.
fn cpu_ms() -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return 0.0;
    };
    let ns: u64 = tasks
        .flatten()
        .filter_map(|t| std::fs::read_to_string(t.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .sum();
    ns as f64 / 1e6
}

/// A named pass and how to run it on a kernel family.
type Pass<'a> = (&'static str, Box<dyn Fn(ConvImpl) + 'a>);

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// One conv layer: `c_in → c_out`, kernel 3 (or `k`) cubic on 3-D inputs,
/// square on 2-D (`input[0] == 1`); `transposed`: a ConvTranspose with
/// output padding `s − 1` (the DBR3d blocks).
struct Layer {
    name: String,
    c_in: usize,
    c_out: usize,
    k: usize,
    s: usize,
    p: usize,
    input: [usize; 3],
    transposed: bool,
}

fn layer(name: &str, c_in: usize, c_out: usize, k: usize, s: usize, input: [usize; 3]) -> Layer {
    Layer {
        name: name.into(),
        c_in,
        c_out,
        k,
        s,
        p: k / 2,
        input,
        transposed: false,
    }
}

fn net_layers(h: usize, w: usize) -> Vec<Layer> {
    let mut out = Vec::new();
    for (name, c_in, c_out, k, s, div) in [
        ("conv0.0", 3, 8, 3, 1, 1),
        ("conv0.1", 8, 8, 3, 1, 1),
        ("conv1.0", 8, 16, 5, 2, 1),
        ("conv1.1", 16, 16, 3, 1, 2),
        ("conv2.0", 16, 32, 5, 2, 2),
        ("conv2.1", 32, 32, 3, 1, 4),
        ("out2", 32, 16, 3, 1, 2),
        ("out3", 32, 8, 3, 1, 1),
    ] {
        out.push(layer(
            &format!("feature.{name}"),
            c_in,
            c_out,
            k,
            s,
            [1, h / div, w / div],
        ));
    }
    for (stage, d, div) in [(1, 48, 4), (2, 32, 2), (3, 8, 1)] {
        let (h0, w0) = (h / div, w / div);
        for (name, c_in, c_out, s, lvl, transposed) in [
            ("conv0", 4, 8, 1, 0, false),
            ("conv1", 8, 16, 2, 0, false),
            ("conv2", 16, 16, 1, 1, false),
            ("conv3", 16, 32, 2, 1, false),
            ("conv4", 32, 32, 1, 2, false),
            ("conv5", 32, 64, 2, 2, false),
            ("conv6", 64, 64, 1, 3, false),
            ("conv7", 64, 32, 2, 3, true),
            ("conv9", 32, 16, 2, 2, true),
            ("conv11", 16, 8, 2, 1, true),
        ] {
            let f = 1 << lvl;
            out.push(Layer {
                transposed,
                ..layer(
                    &format!("stage{stage}.{name}"),
                    c_in,
                    c_out,
                    3,
                    s,
                    [d / f, h0 / f, w0 / f],
                )
            });
        }
    }
    out
}

fn micro_layers() -> Vec<Layer> {
    vec![
        layer("micro.conv3d_s2", 8, 16, 3, 2, [48, 128, 160]),
        Layer {
            transposed: true,
            ..layer("micro.convT3d_s2", 16, 8, 3, 2, [16, 128, 160])
        },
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
    let reps: usize = value("--reps").and_then(|v| v.parse().ok()).unwrap_or(5);
    let (h, w) = value("--size")
        .and_then(|v| {
            let (a, b) = v.split_once('x')?;
            Some((a.parse().ok()?, b.parse().ok()?))
        })
        .unwrap_or((128, 160));
    let filter = value("--filter");
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .expect("one global pool");
    let peak = fma_peak_gflops(threads, 0.3);
    println!("threads {threads}, reps {reps}, net size {h}x{w}; FMA peak {peak:.0} GFLOP/s");
    println!("| layer | shape | pass | GFLOP | portable ms | direct ms | portable GFLOP/s | direct GFLOP/s | % peak | speed-up | portable cpu ms | direct cpu ms |");
    let mut layers = micro_layers();
    if args.iter().any(|a| a == "--net") {
        layers.extend(net_layers(h, w));
    }
    let (mut total_p, mut total_f) = (0.0, 0.0);
    for (i, l) in layers.iter().enumerate() {
        if let Some(f) = &filter {
            if !l.name.contains(f.as_str()) {
                continue;
            }
        }
        let two_d = l.input[0] == 1;
        let lift = |v: usize, flat: usize| if two_d { [flat, v, v] } else { [v; 3] };
        let (kernel, stride, padding) = (lift(l.k, 1), lift(l.s, 1), lift(l.p, 0));
        let x = random(&[1, l.c_in, l.input[0], l.input[1], l.input[2]], i as u64);
        let scale = 1.0 / ((l.c_in * kernel.iter().product::<usize>()) as f32).sqrt();
        let w_shape = if l.transposed {
            [l.c_in, l.c_out, kernel[0], kernel[1], kernel[2]]
        } else {
            [l.c_out, l.c_in, kernel[0], kernel[1], kernel[2]]
        };
        let wt = random(&w_shape, 100 + i as u64).map(|v| v * scale);
        let p = Conv3dParams::new(stride, padding);
        let pt = p.with_output_padding(stride.map(|s| s - 1));
        let y = if l.transposed {
            conv_transpose3d_with(&x, &wt, None, &pt, ConvImpl::Portable)
        } else {
            conv3d_with(&x, &wt, None, &p, ConvImpl::Portable)
        }
        .expect("valid shapes");
        let dy = random(y.shape(), 200 + i as u64);
        // multiply-adds of each pass: c_in·c_out·k_vol per position of the
        // small side (the conv's output, the transposed conv's input)
        let small: usize = if l.transposed {
            l.input.iter().product()
        } else {
            y.shape()[2..].iter().product()
        };
        let gflop =
            2.0 * (l.c_in * l.c_out * kernel.iter().product::<usize>() * small) as f64 / 1e9;
        let passes: Vec<Pass> = if l.transposed {
            vec![
                (
                    "tfwd",
                    Box::new(|imp| {
                        std::hint::black_box(
                            conv_transpose3d_with(&x, &wt, None, &pt, imp).expect("valid"),
                        );
                    }),
                ),
                (
                    "d_w",
                    Box::new(|imp| {
                        std::hint::black_box(
                            conv_transpose3d_backward_weight_with(&x, wt.shape(), &pt, &dy, imp)
                                .expect("valid"),
                        );
                    }),
                ),
            ]
        } else {
            vec![
                (
                    "fwd",
                    Box::new(|imp| {
                        std::hint::black_box(conv3d_with(&x, &wt, None, &p, imp).expect("valid"));
                    }),
                ),
                (
                    "d_x",
                    Box::new(|imp| {
                        std::hint::black_box(
                            conv3d_backward_input_with(x.shape(), &wt, &p, &dy, imp)
                                .expect("valid"),
                        );
                    }),
                ),
                (
                    "d_w",
                    Box::new(|imp| {
                        std::hint::black_box(
                            conv3d_backward_weight_with(&x, wt.shape(), &p, &dy, imp)
                                .expect("valid"),
                        );
                    }),
                ),
            ]
        };
        let (mut lp, mut lf) = (0.0, 0.0);
        for (pass, run) in &passes {
            let time = |imp| {
                let (t0, c0) = (Instant::now(), cpu_ms());
                run(imp);
                (t0.elapsed().as_secs_f64() * 1e3, cpu_ms() - c0)
            };
            time(ConvImpl::Portable);
            time(ConvImpl::Auto);
            let (mut tp, mut tf, mut cp, mut cf) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for _ in 0..reps {
                let (t, c) = time(ConvImpl::Portable);
                tp.push(t);
                cp.push(c);
                let (t, c) = time(ConvImpl::Auto);
                tf.push(t);
                cf.push(c);
            }
            let (mp, mf, mcp, mcf) = (median(tp), median(tf), median(cp), median(cf));
            lp += mp;
            lf += mf;
            println!(
                "| {} | {}→{} k{} s{} {:?} | {pass} | {gflop:.3} | {mp:.2} | {mf:.2} | {:.1} | {:.1} | {:.0} | {:.2}× | {mcp:.1} | {mcf:.1} |",
                l.name,
                l.c_in,
                l.c_out,
                l.k,
                l.s,
                l.input,
                gflop / mp * 1e3,
                gflop / mf * 1e3,
                100.0 * gflop / mf * 1e3 / peak.max(1e-9),
                mp / mf
            );
        }
        println!(
            "| {} | all passes | | | {lp:.2} | {lf:.2} | | | | {:.2}× |",
            l.name,
            lp / lf
        );
        total_p += lp;
        total_f += lf;
    }
    println!(
        "total (each layer once, all passes): portable {total_p:.1} ms, direct {total_f:.1} ms, {:.2}×",
        total_p / total_f
    );
}
