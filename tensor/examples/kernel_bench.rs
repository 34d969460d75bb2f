//! Micro-benchmarks of the network kernels, the Rust side of
//! `reference/bench_torch.py --case micro` (same cases, same names, same JSON fields).
//!
//! ```text
//! cargo run --release -p tensor --example kernel_bench -- [--threads N] [--json FILE] [--filter TEXT] [--extra]
//! ```
//!
//! Each case: 3 warm-ups (1 for cases over 0.5 s), then repeats until at least
//! 5 runs and 1 s; prints the median and GFLOP/s (FLOPs = 2 × multiply-adds, as
//! in the PyTorch script). `--extra` adds the backward passes and shapes the
//! PyTorch script times only in other forms.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::Write;
use std::time::Instant;
use tensor::ops::batch_norm::{batch_norm_eval, BN_EPS};
use tensor::ops::conv::{
    conv2d, conv3d, conv3d_backward, conv3d_backward_input, conv3d_backward_weight,
    conv_transpose3d, conv_transpose3d_backward, Conv2dParams, Conv3dParams,
};
use tensor::ops::grid_sample::{grid_sample, grid_sample_backward_input};
use tensor::Tensor;

fn random(shape: &[usize], seed: u64, lo: f32, hi: f32) -> Tensor<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Tensor::from_fn(shape, |_| rng.gen_range(lo..hi))
}

/// CPU time (user + system) of this process so far, in seconds, from
/// `/proc/self/stat` (clock ticks of 10 ms). Wall time on a shared machine
/// is inflated by other processes; CPU time per call is not.
fn process_cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name; utime and stime are the 12th and 13th.
    let after = stat.rsplit(')').next().unwrap_or("");
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (ticks(11) + ticks(12)) / 100.0
}

struct Bench {
    filter: Option<String>,
    records: Vec<String>,
}

impl Bench {
    fn run(&mut self, name: &str, flops: Option<f64>, mut f: impl FnMut()) {
        if let Some(filter) = &self.filter {
            if !name.contains(filter.as_str()) {
                return;
            }
        }
        let t0 = Instant::now();
        f();
        let first = t0.elapsed().as_secs_f64();
        let warmups = if first > 0.5 { 0 } else { 2 };
        for _ in 0..warmups {
            f();
        }
        let mut times = Vec::new();
        let cpu_start = process_cpu_seconds();
        let start = Instant::now();
        while times.len() < 5 || start.elapsed().as_secs_f64() < 1.0 {
            let t = Instant::now();
            f();
            times.push(t.elapsed().as_secs_f64());
            if times.len() >= 200 {
                break;
            }
        }
        let cpu_per_call = (process_cpu_seconds() - cpu_start) / times.len() as f64;
        times.sort_by(|a, b| a.total_cmp(b));
        let median = if times.len() % 2 == 1 {
            times[times.len() / 2]
        } else {
            0.5 * (times[times.len() / 2 - 1] + times[times.len() / 2])
        };
        let rate = flops.map(|fl| fl / median / 1e9);
        println!(
            "  {:<58} {:>9.3} ms{}   (CPU {:.1} ms/call)",
            name,
            median * 1e3,
            rate.map(|r| format!("  {r:7.1} GFLOP/s"))
                .unwrap_or_default(),
            cpu_per_call * 1e3
        );
        let mut rec = format!(
            "\"{name}\": {{\"median_ms\": {:.4}, \"min_ms\": {:.4}, \"reps\": {}, \"cpu_ms_per_call\": {:.3}",
            median * 1e3,
            times[0] * 1e3,
            times.len(),
            cpu_per_call * 1e3
        );
        if let (Some(fl), Some(r)) = (flops, rate) {
            rec += &format!(", \"gflop\": {:.4}, \"gflops_per_s\": {:.2}", fl / 1e9, r);
        }
        rec += "}";
        self.records.push(rec);
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let threads: usize = value("--threads").and_then(|v| v.parse().ok()).unwrap_or(2);
    let extra = args.iter().any(|a| a == "--extra");
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .expect("the global thread pool is built once");
    println!("kernel_bench: {threads} thread(s), f32");
    let mut bench = Bench {
        filter: value("--filter"),
        records: Vec::new(),
    };

    // Conv3d(8->16, k3, s2, p1) forward + backward (input and weight gradients)
    {
        let x = random(&[1, 8, 48, 128, 160], 1, -1.0, 1.0);
        let w = random(&[16, 8, 3, 3, 3], 2, -0.1, 0.1);
        let p = Conv3dParams::uniform(2, 1);
        let y = conv3d(&x, &w, None, &p).unwrap();
        let gy = random(y.shape(), 3, -1.0, 1.0);
        let fwd = 2.0 * y.numel() as f64 * 8.0 * 27.0;
        drop(y);
        bench.run(
            "Conv3d 8->16 k3 s2 fwd+bwd (1,8,48,128,160)",
            Some(3.0 * fwd),
            || {
                let y = conv3d(&x, &w, None, &p).unwrap();
                drop(y);
                let (dx, dw, _) = conv3d_backward(&x, &w, &p, &gy).unwrap();
                std::hint::black_box((dx, dw));
            },
        );
        bench.run("Conv3d 8->16 k3 s2 fwd (1,8,48,128,160)", Some(fwd), || {
            std::hint::black_box(conv3d(&x, &w, None, &p).unwrap());
        });
        if extra {
            bench.run(
                "  extra: Conv3d 8->16 k3 s2 bwd input only",
                Some(fwd),
                || {
                    std::hint::black_box(conv3d_backward_input(x.shape(), &w, &p, &gy).unwrap());
                },
            );
            bench.run(
                "  extra: Conv3d 8->16 k3 s2 bwd weight only",
                Some(fwd),
                || {
                    std::hint::black_box(conv3d_backward_weight(&x, w.shape(), &p, &gy).unwrap());
                },
            );
            let p1 = Conv3dParams::uniform(1, 1);
            let w8 = random(&[8, 8, 3, 3, 3], 4, -0.1, 0.1);
            let fwd1 = 2.0 * 8.0 * 48.0 * 128.0 * 160.0 * 8.0 * 27.0;
            bench.run(
                "  extra: Conv3d 8->8 k3 s1 fwd (1,8,48,128,160)",
                Some(fwd1),
                || {
                    std::hint::black_box(conv3d(&x, &w8, None, &p1).unwrap());
                },
            );
            bench.run(
                "  extra: Conv3d 8->8 k3 s1 fwd+bwd (1,8,48,128,160)",
                Some(3.0 * fwd1),
                || {
                    let y = conv3d(&x, &w8, None, &p1).unwrap();
                    let r = conv3d_backward(&x, &w8, &p1, &y).unwrap();
                    std::hint::black_box(r);
                },
            );
        }
    }

    // per-view cost conv of stage 1: Conv3d(32->1, k3, p1)
    {
        let x = random(&[1, 32, 48, 128, 160], 5, -1.0, 1.0);
        let w = random(&[1, 32, 3, 3, 3], 6, -0.1, 0.1);
        let p = Conv3dParams::uniform(1, 1);
        let fl = 2.0 * 48.0 * 128.0 * 160.0 * 32.0 * 27.0;
        bench.run("Conv3d 32->1 k3 p1 fwd (1,32,48,128,160)", Some(fl), || {
            std::hint::black_box(conv3d(&x, &w, None, &p).unwrap());
        });
        if extra {
            let gy = random(&[1, 1, 48, 128, 160], 7, -1.0, 1.0);
            bench.run(
                "  extra: Conv3d 32->1 k3 p1 bwd (dx, dW)",
                Some(2.0 * fl),
                || {
                    std::hint::black_box(conv3d_backward(&x, &w, &p, &gy).unwrap());
                },
            );
        }
    }
    if extra {
        let x = random(&[1, 8, 8, 512, 640], 8, -1.0, 1.0);
        let w = random(&[1, 8, 3, 3, 3], 9, -0.1, 0.1);
        let p = Conv3dParams::uniform(1, 1);
        bench.run(
            "Conv3d 8->1 k3 p1 fwd (1,8,8,512,640)",
            Some(2.0 * 8.0 * 512.0 * 640.0 * 8.0 * 27.0),
            || {
                std::hint::black_box(conv3d(&x, &w, None, &p).unwrap());
            },
        );
        let x = random(&[1, 4, 8, 512, 640], 10, -1.0, 1.0);
        let w = random(&[8, 4, 3, 3, 3], 11, -0.1, 0.1);
        bench.run(
            "Conv3d 4->8 k3 p1 fwd (1,4,8,512,640)",
            Some(2.0 * 8.0 * 8.0 * 512.0 * 640.0 * 4.0 * 27.0),
            || {
                std::hint::black_box(conv3d(&x, &w, None, &p).unwrap());
            },
        );
    }

    // deepest U-Net deconv of stage 1 at 512x640
    {
        let x = random(&[1, 64, 6, 16, 20], 12, -1.0, 1.0);
        let w = random(&[64, 32, 3, 3, 3], 13, -0.1, 0.1);
        let p = Conv3dParams::uniform(2, 1).with_output_padding([1; 3]);
        let fl = 2.0 * x.numel() as f64 * 32.0 * 27.0;
        bench.run(
            "ConvTranspose3d 64->32 k3 s2 fwd (1,64,6,16,20)",
            Some(fl),
            || {
                std::hint::black_box(conv_transpose3d(&x, &w, None, &p).unwrap());
            },
        );
        if extra {
            let gy = random(&[1, 32, 12, 32, 40], 14, -1.0, 1.0);
            bench.run(
                "  extra: ConvTranspose3d 64->32 bwd (dx, dW)",
                Some(2.0 * fl),
                || {
                    std::hint::black_box(conv_transpose3d_backward(&x, &w, &p, &gy).unwrap());
                },
            );
            let x = random(&[1, 16, 16, 128, 160], 15, -1.0, 1.0);
            let w = random(&[16, 8, 3, 3, 3], 16, -0.1, 0.1);
            bench.run(
                "ConvTranspose3d 16->8 k3 s2 fwd (1,16,16,128,160)",
                Some(2.0 * x.numel() as f64 * 8.0 * 27.0),
                || {
                    std::hint::black_box(conv_transpose3d(&x, &w, None, &p).unwrap());
                },
            );
        }
    }

    // grid_sample: stage-1 warp of one source view, 48 planes
    {
        let fea = random(&[1, 32, 128, 160], 17, -1.0, 1.0);
        let grid = random(&[1, 48 * 128, 160, 2], 18, -1.1, 1.1);
        let samples = 32.0 * 48.0 * 128.0 * 160.0;
        let name = "grid_sample bilinear (1,32,128,160) x 48 planes fwd";
        bench.run(name, None, || {
            std::hint::black_box(grid_sample(&fea, &grid, true).unwrap());
        });
        if let Some(last) = bench.records.last_mut() {
            if last.starts_with(&format!("\"{name}\"")) {
                let median: f64 = last
                    .split("\"median_ms\": ")
                    .nth(1)
                    .and_then(|s| s.split(',').next())
                    .and_then(|s| s.parse().ok())
                    .unwrap_or(f64::NAN);
                let rate = samples / median / 1e6;
                println!("  {:<58} {rate:9.3} G samples/s", "");
                last.pop();
                *last += &format!(", \"gsamples_per_s\": {rate:.4}}}");
            }
        }
        let g_out = random(&[1, 32, 48 * 128, 160], 19, -1.0, 1.0);
        bench.run(
            "grid_sample bilinear (1,32,128,160) x 48 planes fwd+bwd",
            None,
            || {
                let out = grid_sample(&fea, &grid, true).unwrap();
                drop(out);
                std::hint::black_box(
                    grid_sample_backward_input(fea.shape(), &grid, true, &g_out).unwrap(),
                );
            },
        );
    }

    // Conv2d 3->8 (FeatureNet conv0.0) and 32->8 (out3)
    {
        let x = random(&[1, 3, 512, 640], 20, 0.0, 1.0);
        let w = random(&[8, 3, 3, 3], 21, -0.2, 0.2);
        let p = Conv2dParams::uniform(1, 1);
        bench.run(
            "Conv2d 3->8 k3 p1 fwd (1,3,512,640)",
            Some(2.0 * 512.0 * 640.0 * 8.0 * 3.0 * 9.0),
            || {
                std::hint::black_box(conv2d(&x, &w, None, &p).unwrap());
            },
        );
        if extra {
            let x = random(&[1, 32, 512, 640], 22, -1.0, 1.0);
            let w = random(&[8, 32, 3, 3], 23, -0.1, 0.1);
            bench.run(
                "Conv2d 32->8 k3 p1 fwd (1,32,512,640)",
                Some(2.0 * 512.0 * 640.0 * 8.0 * 32.0 * 9.0),
                || {
                    std::hint::black_box(conv2d(&x, &w, None, &p).unwrap());
                },
            );
            let x = random(&[1, 8, 8, 512, 640], 24, -1.0, 1.0);
            let (rm, rv) = (Tensor::zeros(&[8]), Tensor::ones(&[8]));
            let (g, b) = (Tensor::ones(&[8]), Tensor::zeros(&[8]));
            bench.run("BatchNorm3d(eval) (1,8,8,512,640), no ReLU", None, || {
                std::hint::black_box(batch_norm_eval(&x, &rm, &rv, &g, &b, BN_EPS).unwrap());
            });
        }
    }

    if let Some(path) = value("--json") {
        let line = format!(
            "{{\"threads\": {threads}, \"result\": {{{}}}}}\n",
            bench.records.join(", ")
        );
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .expect("open the --json file");
        file.write_all(line.as_bytes())
            .expect("write the --json file");
    }
}
