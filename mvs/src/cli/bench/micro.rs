//! `lamvs bench micro`: single kernels of `tensor` on the shapes of
//! bench_torch.py's micro case, each with its GFLOP/s where it has FLOPs.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Map, Value};
use std::time::Instant;
use tensor::ops::batch_norm::{batch_norm_eval, BN_EPS};
use tensor::ops::conv::{
    conv2d, conv3d, conv3d_backward, conv_transpose3d, Conv2dParams, Conv3dParams,
};
use tensor::ops::cost_volume::{cost_volume, cost_volume_backward, Homography};
use tensor::ops::elementwise::{unary, UnaryOp};
use tensor::ops::grid_sample::{grid_sample, grid_sample_backward_input};
use tensor::ops::matmul::matmul;
use tensor::Tensor;

use super::machine::{median, round, wait_until_idle, Contention};
use super::BenchArgs;
use crate::error::Result;

/// Uniform in `[-√3, √3]` (zero mean, unit variance), seeded.
fn random(shape: &[usize], rng: &mut ChaCha8Rng) -> Tensor<f32> {
    let a = 3f32.sqrt();
    Tensor::from_fn(shape, |_| rng.gen_range(-a..a))
}

/// The reference's `run`: 3 warm-ups, then at least 5 runs and 1 s (at most 200).
fn micro_case(
    out: &mut Map<String, Value>,
    name: &str,
    kernel: &str,
    flops: Option<f64>,
    mut f: impl FnMut() -> Result<()>,
) -> Result<()> {
    for _ in 0..3 {
        f()?;
    }
    let mut ts = Vec::new();
    let all = Instant::now();
    let c = Contention::start();
    while ts.len() < 5 || all.elapsed().as_secs_f64() < 1.0 {
        let t0 = Instant::now();
        f()?;
        ts.push(t0.elapsed().as_secs_f64());
        if ts.len() >= 200 {
            break;
        }
    }
    let r = c.stop();
    let mut sorted = ts.clone();
    sorted.sort_by(f64::total_cmp);
    let med = median(&sorted);
    let mut rec = json!({
        "median_ms": med * 1e3,
        "min_ms": sorted[0] * 1e3,
        "reps": ts.len(),
        "own_cores": round(r.own_cores, 2),
        "others_cpu_frac": round(r.others_frac, 3),
        "kernels": [kernel],
    });
    if let Some(fl) = flops {
        rec["gflop"] = json!(fl / 1e9);
        rec["gflops_per_s"] = json!(fl / med / 1e9);
    }
    eprintln!(
        "  {name:<58} {:9.3} ms{}  (others {:.0}%) {kernel}",
        med * 1e3,
        flops.map_or(String::new(), |fl| format!(
            "  {:7.1} GFLOP/s",
            fl / med / 1e9
        )),
        100.0 * r.others_frac
    );
    out.insert(name.into(), rec);
    Ok(())
}

/// The micro case: the kernels of bench_torch.py's micro case, in its order.
pub(super) fn micro(args: &BenchArgs) -> Result<Value> {
    let mut out = Map::new();
    if args.wait_idle > 0.0 {
        out.insert(
            "waited_for_idle_s_and_busy_frac".into(),
            json!(wait_until_idle(args.wait_idle)),
        );
    }
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    for step in [
        sgemm,
        conv3d_strided,
        conv3d_padded,
        conv_transpose3d_up,
        grid_sample_warp,
        conv2d_full,
        bn_relu,
        fused_cost,
    ] {
        step(&mut out, &mut rng)?;
    }
    Ok(Value::Object(out))
}

/// Square sgemm, 1024³ and 2048³.
fn sgemm(o: &mut Map<String, Value>, rng: &mut ChaCha8Rng) -> Result<()> {
    for n in [1024usize, 2048] {
        let (a, b) = (random(&[n, n], rng), random(&[n, n], rng));
        let fl = 2.0 * (n as f64).powi(3);
        micro_case(
            o,
            &format!("mm {n}x{n} fp32"),
            "tensor::ops::matmul::matmul (matrixmultiply sgemm)",
            Some(fl),
            || {
                drop(matmul(&a, &b)?);
                Ok(())
            },
        )?;
    }
    Ok(())
}

/// Conv3d(8→16, k3, s2, p1) at stage-1 size: forward + backward, and forward.
fn conv3d_strided(o: &mut Map<String, Value>, rng: &mut ChaCha8Rng) -> Result<()> {
    // Conv3d(8→16, k3, s2, p1): forward, and forward + backward (d_x, d_w).
    let x = random(&[1, 8, 48, 128, 160], rng);
    let wt = random(&[16, 8, 3, 3, 3], rng);
    let s2 = Conv3dParams::uniform(2, 1);
    let y = conv3d(&x, &wt, None, &s2)?;
    let gy = random(y.shape(), rng);
    let fwd = 2.0 * y.numel() as f64 * 8.0 * 27.0;
    drop(y);
    micro_case(
        o,
        "Conv3d 8->16 k3 s2 fwd+bwd (1,8,48,128,160)",
        "tensor::ops::conv::conv3d + conv3d_backward",
        Some(3.0 * fwd),
        || {
            drop(conv3d(&x, &wt, None, &s2)?);
            drop(conv3d_backward(&x, &wt, &s2, &gy)?);
            Ok(())
        },
    )?;
    micro_case(
        o,
        "Conv3d 8->16 k3 s2 fwd (1,8,48,128,160)",
        "tensor::ops::conv::conv3d",
        Some(fwd),
        || {
            drop(conv3d(&x, &wt, None, &s2)?);
            Ok(())
        },
    )?;
    drop((x, wt, gy));
    Ok(())
}

/// Conv3d k3 p1 forward: the cost conv 32→1 and two U-Net shapes.
fn conv3d_padded(o: &mut Map<String, Value>, rng: &mut ChaCha8Rng) -> Result<()> {
    let p1 = Conv3dParams::uniform(1, 1);
    let conv3d_case = |o: &mut Map<String, Value>,
                       rng: &mut ChaCha8Rng,
                       name: &str,
                       x_shape: [usize; 5],
                       cout: usize|
     -> Result<()> {
        let x = random(&x_shape, rng);
        let wt = random(&[cout, x_shape[1], 3, 3, 3], rng);
        let fl =
            2.0 * (x_shape[2] * x_shape[3] * x_shape[4]) as f64 * (cout * x_shape[1] * 27) as f64;
        micro_case(o, name, "tensor::ops::conv::conv3d", Some(fl), || {
            drop(conv3d(&x, &wt, None, &p1)?);
            Ok(())
        })
    };
    conv3d_case(
        o,
        rng,
        "Conv3d 32->1 k3 p1 fwd (1,32,48,128,160)",
        [1, 32, 48, 128, 160],
        1,
    )?;
    conv3d_case(
        o,
        rng,
        "Conv3d 8->1 k3 p1 fwd (1,8,8,512,640)",
        [1, 8, 8, 512, 640],
        1,
    )?;
    conv3d_case(
        o,
        rng,
        "Conv3d 4->8 k3 p1 fwd (1,4,8,512,640)",
        [1, 4, 8, 512, 640],
        8,
    )?;
    Ok(())
}

/// ConvTranspose3d k3 s2 (output padding 1): the U-Net's first and last decoder shapes.
fn conv_transpose3d_up(o: &mut Map<String, Value>, rng: &mut ChaCha8Rng) -> Result<()> {
    let up = Conv3dParams::uniform(2, 1).with_output_padding([1, 1, 1]);
    for (name, shape, cout) in [
        (
            "ConvTranspose3d 64->32 k3 s2 fwd (1,64,6,16,20)",
            [1usize, 64, 6, 16, 20],
            32usize,
        ),
        (
            "ConvTranspose3d 16->8 k3 s2 fwd (1,16,16,128,160)",
            [1, 16, 16, 128, 160],
            8,
        ),
    ] {
        let x = random(&shape, rng);
        let wt = random(&[shape[1], cout, 3, 3, 3], rng);
        let fl = 2.0 * x.numel() as f64 * cout as f64 * 27.0;
        micro_case(
            o,
            name,
            "tensor::ops::conv::conv_transpose3d",
            Some(fl),
            || {
                drop(conv_transpose3d(&x, &wt, None, &up)?);
                Ok(())
            },
        )?;
    }
    Ok(())
}

/// grid_sample (align_corners) of one stage-1 source view over 48 planes: forward, and forward + input backward.
fn grid_sample_warp(o: &mut Map<String, Value>, rng: &mut ChaCha8Rng) -> Result<()> {
    // grid_sample: the stage-1 warp of one source view, 48 planes.
    let fea = random(&[1, 32, 128, 160], rng);
    let grid = Tensor::from_fn(&[1, 48 * 128, 160, 2], |_| rng.gen_range(-1.1f32..1.1));
    let gs_name = "grid_sample bilinear (1,32,128,160) x 48 planes fwd";
    micro_case(
        o,
        gs_name,
        "tensor::ops::grid_sample::grid_sample",
        None,
        || {
            drop(grid_sample(&fea, &grid, true)?);
            Ok(())
        },
    )?;
    let ms = o[gs_name]["median_ms"].as_f64().unwrap_or(f64::NAN);
    o.get_mut(gs_name).and_then(Value::as_object_mut).map(|r| {
        r.insert(
            "gsamples_per_s".into(),
            json!(32.0 * 48.0 * 128.0 * 160.0 / ms / 1e6),
        )
    });
    let g_out = random(&[1, 32, 48 * 128, 160], rng);
    micro_case(
        o,
        "grid_sample bilinear (1,32,128,160) x 48 planes fwd+bwd",
        "tensor::ops::grid_sample::grid_sample + grid_sample_backward_input",
        None,
        || {
            drop(grid_sample(&fea, &grid, true)?);
            drop(grid_sample_backward_input(
                fea.shape(),
                &grid,
                true,
                &g_out,
            )?);
            Ok(())
        },
    )?;
    drop((grid, g_out));
    Ok(())
}

/// Conv2d k3 p1 at full 512×640 resolution, 3→8 and 32→8.
fn conv2d_full(o: &mut Map<String, Value>, rng: &mut ChaCha8Rng) -> Result<()> {
    let c2 = Conv2dParams::uniform(1, 1);
    for (name, cin) in [
        ("Conv2d 3->8 k3 p1 fwd (1,3,512,640)", 3usize),
        ("Conv2d 32->8 k3 p1 fwd (1,32,512,640)", 32),
    ] {
        let x = random(&[1, cin, 512, 640], rng);
        let wt = random(&[8, cin, 3, 3], rng);
        let fl = 2.0 * 512.0 * 640.0 * 8.0 * cin as f64 * 9.0;
        micro_case(o, name, "tensor::ops::conv::conv2d", Some(fl), || {
            drop(conv2d(&x, &wt, None, &c2)?);
            Ok(())
        })?;
    }
    Ok(())
}

/// BatchNorm3d (eval) + ReLU on a stage-3 U-Net activation.
fn bn_relu(o: &mut Map<String, Value>, rng: &mut ChaCha8Rng) -> Result<()> {
    // BN (eval) + ReLU on a stage-3 U-Net activation: two passes, like F.relu(bn(x)).
    let x = random(&[1, 8, 8, 512, 640], rng);
    let (mean, var) = (Tensor::zeros(&[8]), Tensor::full(&[8], 1.0));
    let (gamma, beta) = (Tensor::full(&[8], 1.0), Tensor::zeros(&[8]));
    micro_case(
        o,
        "BatchNorm3d(eval)+ReLU (1,8,8,512,640)",
        "tensor::ops::batch_norm::batch_norm_eval + unary(Relu)",
        None,
        || {
            let y = batch_norm_eval(&x, &mean, &var, &gamma, &beta, BN_EPS)?;
            drop(unary(UnaryOp::Relu, &y));
            Ok(())
        },
    )?;
    drop(x);
    Ok(())
}

/// The fused per-source cost kernel at stage 1 of 512×640.
fn fused_cost(o: &mut Map<String, Value>, rng: &mut ChaCha8Rng) -> Result<()> {
    // The fused per-source cost kernel at stage 1 of 512x640 (warp + bilinear
    // + Hadamard + Conv3d 32→1); reference equivalent: grid_sample + mul + conv3d.
    let (d, h, w) = (48usize, 128usize, 160usize);
    let ref_feat = random(&[1, 32, h, w], rng);
    let src_feat = random(&[1, 32, h, w], rng);
    let hyp = Tensor::from_fn(&[1, d, h, w], |i| {
        425.0 + (931.0 - 425.0) * (i / (h * w)) as f32 / (d - 1) as f32
    });
    // A sideways camera shift: 5–12 px of disparity over the depth range.
    let homography = [Homography {
        rot: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        trans: [5000.0, 300.0, 0.0],
    }];
    let wt = random(&[1, 32, 3, 3, 3], rng);
    let fl = 2.0 * (d * h * w) as f64 * 32.0 * 27.0;
    micro_case(
        o,
        "cost_volume fused stage-1 fwd (1,32,128,160) x 48 planes",
        "tensor::ops::cost_volume::cost_volume",
        Some(fl),
        || {
            drop(cost_volume(&ref_feat, &src_feat, &homography, &hyp, &wt)?);
            Ok(())
        },
    )?;
    let d_out = random(&[1, 1, d, h, w], rng);
    micro_case(
        o,
        "cost_volume fused stage-1 fwd+bwd (1,32,128,160) x 48 planes",
        "tensor::ops::cost_volume::cost_volume + cost_volume_backward",
        Some(3.0 * fl),
        || {
            drop(cost_volume(&ref_feat, &src_feat, &homography, &hyp, &wt)?);
            drop(cost_volume_backward(
                &ref_feat,
                &src_feat,
                &homography,
                &hyp,
                &wt,
                &d_out,
            )?);
            Ok(())
        },
    )?;
    Ok(())
}
