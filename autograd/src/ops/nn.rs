//! Network ops: convolutions (2-D/3-D, plain and transposed), batch norm
//! (train and eval), bilinear `grid_sample`, nearest ×2 upsampling and
//! bilinear resize. Kernels and their math live in `tensor::ops::{conv,
//! batch_norm, grid_sample, interpolate}`.
//!
//! What is saved: a convolution keeps `x` only if the weight needs a gradient
//! and the weight only if `x` does (`d_bias = Σ d_out` needs neither); batch
//! norm keeps `x`, `γ` and its `[C]` statistics; `grid_sample` keeps the grid,
//! and the input only if the grid needs a gradient; resizes keep only shapes.

use crate::backward::{one, InputGrads};
use crate::error::Result;
use crate::op::{Input, Op, Saved};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::batch_norm as bn;
use tensor::ops::conv::{self, Conv2dParams, Conv3dParams};
use tensor::ops::{grid_sample as gs, interpolate, reduce};
use tensor::{Element, Tensor};

/// Which convolution ran, with its parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ConvKind {
    Conv2d(Conv2dParams),
    Conv3d(Conv3dParams),
    ConvTranspose2d(Conv2dParams),
    ConvTranspose3d(Conv3dParams),
}

impl ConvKind {
    pub(crate) fn name(self) -> &'static str {
        match self {
            ConvKind::Conv2d(_) => "conv2d",
            ConvKind::Conv3d(_) => "conv3d",
            ConvKind::ConvTranspose2d(_) => "conv_transpose2d",
            ConvKind::ConvTranspose3d(_) => "conv_transpose3d",
        }
    }

    /// `stride=[..] padding=[..]` (and `output_padding` for transposed convs).
    pub(crate) fn attributes(self) -> String {
        fn plain<const N: usize>(p: &conv::ConvParams<N>) -> String {
            format!("stride={:?} padding={:?}", p.stride, p.padding)
        }
        fn transposed<const N: usize>(p: &conv::ConvParams<N>) -> String {
            format!("{} output_padding={:?}", plain(p), p.output_padding)
        }
        match self {
            ConvKind::Conv2d(p) => plain(&p),
            ConvKind::Conv3d(p) => plain(&p),
            ConvKind::ConvTranspose2d(p) => transposed(&p),
            ConvKind::ConvTranspose3d(p) => transposed(&p),
        }
    }

    fn forward<T: Element>(
        self,
        x: &Tensor<T>,
        w: &Tensor<T>,
        b: Option<&Tensor<T>>,
    ) -> tensor::Result<Tensor<T>> {
        match self {
            ConvKind::Conv2d(p) => conv::conv2d(x, w, b, &p),
            ConvKind::Conv3d(p) => conv::conv3d(x, w, b, &p),
            ConvKind::ConvTranspose2d(p) => conv::conv_transpose2d(x, w, b, &p),
            ConvKind::ConvTranspose3d(p) => conv::conv_transpose3d(x, w, b, &p),
        }
    }

    fn backward_input<T: Element>(
        self,
        x_shape: &[usize],
        w: &Tensor<T>,
        d_out: &Tensor<T>,
    ) -> tensor::Result<Tensor<T>> {
        match self {
            ConvKind::Conv2d(p) => conv::conv2d_backward_input(x_shape, w, &p, d_out),
            ConvKind::Conv3d(p) => conv::conv3d_backward_input(x_shape, w, &p, d_out),
            ConvKind::ConvTranspose2d(p) => {
                conv::conv_transpose2d_backward_input(x_shape, w, &p, d_out)
            }
            ConvKind::ConvTranspose3d(p) => {
                conv::conv_transpose3d_backward_input(x_shape, w, &p, d_out)
            }
        }
    }

    fn backward_weight<T: Element>(
        self,
        x: &Tensor<T>,
        w_shape: &[usize],
        d_out: &Tensor<T>,
    ) -> tensor::Result<(Tensor<T>, Tensor<T>)> {
        match self {
            ConvKind::Conv2d(p) => conv::conv2d_backward_weight(x, w_shape, &p, d_out),
            ConvKind::Conv3d(p) => conv::conv3d_backward_weight(x, w_shape, &p, d_out),
            ConvKind::ConvTranspose2d(p) => {
                conv::conv_transpose2d_backward_weight(x, w_shape, &p, d_out)
            }
            ConvKind::ConvTranspose3d(p) => {
                conv::conv_transpose3d_backward_weight(x, w_shape, &p, d_out)
            }
        }
    }
}

/// The batch statistics of a train-mode batch norm, for the caller's
/// running-statistics update (`running = (1 − momentum)·running + momentum·batch`).
#[derive(Debug, Clone, PartialEq)]
pub struct BatchStats<T: Element = f32> {
    /// `[C]` batch mean.
    pub mean: Tensor<T>,
    /// `[C]` unbiased batch variance (`N/(N − 1)` times the biased one).
    pub var_unbiased: Tensor<T>,
}

impl<T: Element> Var<T> {
    fn convolution(
        &self,
        kind: ConvKind,
        weight: &Var<T>,
        bias: Option<&Var<T>>,
    ) -> Result<Var<T>> {
        let inputs: Vec<&Var<T>> = match bias {
            Some(b) => vec![self, weight, b],
            None => vec![self, weight],
        };
        let ctx = OpCtx::new(kind.name(), &inputs)?;
        let out = kind.forward(self.value(), weight.value(), bias.map(|b| b.value()));
        let out = Rc::new(ctx.check(out)?);
        let (x, w, b) = (
            ctx.id(0),
            ctx.id(1),
            if bias.is_some() { ctx.id(2) } else { None },
        );
        Ok(ctx.finish(out, || Op::Conv {
            kind,
            x,
            weight: w,
            has_bias: bias.is_some(),
            bias: b,
            x_shape: self.shape().to_vec(),
            weight_shape: weight.shape().to_vec(),
            x_value: w.map(|_| self.shared_value().clone()),
            weight_value: x.map(|_| weight.shared_value().clone()),
        }))
    }

    /// 2-D convolution (cross-correlation), `x [B, C_in, H, W]`,
    /// `weight [C_out, C_in, kH, kW]`, optional `bias [C_out]`.
    /// PyTorch: `F.conv2d(x, weight, bias, stride, padding)` (dilation 1, groups 1).
    pub fn conv2d(
        &self,
        weight: &Var<T>,
        bias: Option<&Var<T>>,
        params: &Conv2dParams,
    ) -> Result<Var<T>> {
        self.convolution(ConvKind::Conv2d(*params), weight, bias)
    }

    /// 3-D convolution, `x [B, C_in, D, H, W]`, `weight [C_out, C_in, kD, kH, kW]`,
    /// optional `bias [C_out]`. PyTorch: `F.conv3d(x, weight, bias, stride, padding)`.
    pub fn conv3d(
        &self,
        weight: &Var<T>,
        bias: Option<&Var<T>>,
        params: &Conv3dParams,
    ) -> Result<Var<T>> {
        self.convolution(ConvKind::Conv3d(*params), weight, bias)
    }

    /// 2-D transposed convolution, `weight [C_in, C_out, kH, kW]`. PyTorch:
    /// `F.conv_transpose2d(x, weight, bias, stride, padding, output_padding)`.
    pub fn conv_transpose2d(
        &self,
        weight: &Var<T>,
        bias: Option<&Var<T>>,
        params: &Conv2dParams,
    ) -> Result<Var<T>> {
        self.convolution(ConvKind::ConvTranspose2d(*params), weight, bias)
    }

    /// 3-D transposed convolution, `weight [C_in, C_out, kD, kH, kW]`. PyTorch:
    /// `F.conv_transpose3d(x, weight, bias, stride, padding, output_padding)`.
    pub fn conv_transpose3d(
        &self,
        weight: &Var<T>,
        bias: Option<&Var<T>>,
        params: &Conv3dParams,
    ) -> Result<Var<T>> {
        self.convolution(ConvKind::ConvTranspose3d(*params), weight, bias)
    }

    /// Train-mode batch norm over `x [B, C, …]` with the batch statistics:
    /// `y = γ·(x − μ)/√(σ² + eps) + β` (biased σ²). Also returns the batch
    /// mean and unbiased variance as plain tensors for the running update.
    /// PyTorch: `F.batch_norm(x, running_mean, running_var, weight, bias,
    /// training=True, momentum, eps)` (the running update is the caller's).
    pub fn batch_norm_train(
        &self,
        weight: &Var<T>,
        bias: &Var<T>,
        eps: f64,
    ) -> Result<(Var<T>, BatchStats<T>)> {
        let ctx = OpCtx::new("batch_norm_train", &[self, weight, bias])?;
        let bn::BatchNormTrain {
            out,
            mean,
            var_unbiased,
            inv_std,
        } = ctx.check(bn::batch_norm_train(
            self.value(),
            weight.value(),
            bias.value(),
            eps,
        ))?;
        let (x, w, b) = (ctx.id(0), ctx.id(1), ctx.id(2));
        let saved_mean = ctx.recording().then(|| mean.clone());
        let y = ctx.finish(Rc::new(out), || Op::BatchNormTrain {
            x,
            weight: w,
            bias: b,
            x_value: self.shared_value().clone(),
            weight_value: weight.shared_value().clone(),
            mean: saved_mean.expect("saved when recording"),
            inv_std,
        });
        Ok((y, BatchStats { mean, var_unbiased }))
    }

    /// Eval-mode batch norm with running statistics (constants):
    /// `y = γ·(x − running_mean)/√(running_var + eps) + β`. PyTorch:
    /// `F.batch_norm(x, running_mean, running_var, weight, bias, training=False, eps=eps)`.
    pub fn batch_norm_eval(
        &self,
        running_mean: &Tensor<T>,
        running_var: &Tensor<T>,
        weight: &Var<T>,
        bias: &Var<T>,
        eps: f64,
    ) -> Result<Var<T>> {
        let ctx = OpCtx::new("batch_norm_eval", &[self, weight, bias])?;
        let out = bn::batch_norm_eval(
            self.value(),
            running_mean,
            running_var,
            weight.value(),
            bias.value(),
            eps,
        );
        let out = Rc::new(ctx.check(out)?);
        let (x, w, b) = (ctx.id(0), ctx.id(1), ctx.id(2));
        Ok(ctx.finish(out, || Op::BatchNormEval {
            x,
            weight: w,
            bias: b,
            x_value: self.shared_value().clone(),
            weight_value: weight.shared_value().clone(),
            running_mean: running_mean.clone(),
            running_var: running_var.clone(),
            eps,
        }))
    }

    /// Bilinear sampling of `self [B, C, H_in, W_in]` at `grid [B, H_out, W_out, 2]`
    /// (x then y in `[-1, 1]`), zero padding. PyTorch: `F.grid_sample(input,
    /// grid, mode="bilinear", padding_mode="zeros", align_corners=align_corners)`.
    pub fn grid_sample(&self, grid: &Var<T>, align_corners: bool) -> Result<Var<T>> {
        let ctx = OpCtx::new("grid_sample", &[self, grid])?;
        let out = Rc::new(ctx.check(gs::grid_sample(self.value(), grid.value(), align_corners))?);
        let (input, g) = (ctx.id(0), ctx.id(1));
        Ok(ctx.finish(out, || Op::GridSample {
            input,
            grid: g,
            input_shape: self.shape().to_vec(),
            input_value: g.map(|_| self.shared_value().clone()),
            grid_value: grid.shared_value().clone(),
            align_corners,
        }))
    }

    /// Nearest-neighbour ×2 upsampling, `[B, C, H, W] → [B, C, 2H, 2W]`.
    /// PyTorch: `F.interpolate(x, scale_factor=2, mode="nearest")`.
    pub fn upsample_nearest2x(&self) -> Result<Var<T>> {
        let ctx = OpCtx::new("upsample_nearest2x", &[self])?;
        let out = Rc::new(ctx.check(interpolate::upsample_nearest2x(self.value()))?);
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::UpsampleNearest2x { x }))
    }

    /// Bilinear resize to `[B, C, out_h, out_w]`. PyTorch: `F.interpolate(x,
    /// size=(out_h, out_w), mode="bilinear", align_corners=align_corners)`.
    pub fn resize_bilinear(
        &self,
        out_h: usize,
        out_w: usize,
        align_corners: bool,
    ) -> Result<Var<T>> {
        let ctx = OpCtx::new("resize_bilinear", &[self])?;
        let out = interpolate::resize_bilinear(self.value(), out_h, out_w, align_corners);
        let out = Rc::new(ctx.check(out)?);
        let x = ctx.id(0);
        Ok(ctx.finish(out, || Op::ResizeBilinear {
            x,
            x_shape: self.shape().to_vec(),
            align_corners,
        }))
    }
}

/// `d_x` by the input-gradient kernel (needs the weight), `d_weight` and
/// `d_bias` by the weight-gradient kernel (needs `x`); `d_bias = Σ d_out` over
/// every axis but the channel when the weight needs no gradient.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv_vjp<T: Element>(
    kind: ConvKind,
    x: Input,
    weight: Input,
    bias: Input,
    x_shape: &[usize],
    weight_shape: &[usize],
    x_value: Option<Saved<T>>,
    weight_value: Option<Saved<T>>,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let mut grads = Vec::with_capacity(3);
    if let (Some(id), Some(w)) = (x, &weight_value) {
        grads.push((id, kind.backward_input(x_shape, w, &d_out)?));
    }
    drop(weight_value);
    let mut d_bias = None;
    if let (Some(id), Some(xv)) = (weight, &x_value) {
        let (d_w, d_b) = kind.backward_weight(xv, weight_shape, &d_out)?;
        grads.push((id, d_w));
        d_bias = Some(d_b);
    }
    if let Some(id) = bias {
        let d_b = match d_bias {
            Some(d_b) => d_b,
            None => {
                let axes: Vec<isize> = (0..d_out.rank() as isize).filter(|&a| a != 1).collect();
                reduce::sum(&d_out, &axes, false)?
            }
        };
        grads.push((id, d_b));
    }
    Ok(grads)
}

/// `(d_x, d_γ, d_β)` from the saved batch statistics.
pub(crate) fn batch_norm_train_vjp<T: Element>(
    inputs: [Input; 3],
    x_value: &Tensor<T>,
    weight_value: &Tensor<T>,
    mean: &Tensor<T>,
    inv_std: &Tensor<T>,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let grads = bn::batch_norm_train_backward(x_value, weight_value, mean, inv_std, &d_out)?;
    Ok(three(inputs, grads))
}

/// `(d_x, d_γ, d_β)` with the running statistics as constants.
#[allow(clippy::too_many_arguments)]
pub(crate) fn batch_norm_eval_vjp<T: Element>(
    inputs: [Input; 3],
    x_value: &Tensor<T>,
    weight_value: &Tensor<T>,
    running_mean: &Tensor<T>,
    running_var: &Tensor<T>,
    eps: f64,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let grads = bn::batch_norm_eval_backward(
        x_value,
        running_mean,
        running_var,
        weight_value,
        eps,
        &d_out,
    )?;
    Ok(three(inputs, grads))
}

fn three<T: Element>(
    inputs: [Input; 3],
    (a, b, c): (Tensor<T>, Tensor<T>, Tensor<T>),
) -> InputGrads<T> {
    inputs
        .into_iter()
        .zip([a, b, c])
        .filter_map(|(id, g)| id.map(|id| (id, g)))
        .collect()
}

/// `d_input` by scatter (needs the grid), `d_grid` by the sampling
/// derivatives (needs input and grid).
pub(crate) fn grid_sample_vjp<T: Element>(
    input: Input,
    grid: Input,
    input_shape: &[usize],
    input_value: Option<Saved<T>>,
    grid_value: &Tensor<T>,
    align_corners: bool,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    let mut grads = Vec::with_capacity(2);
    if let Some(id) = input {
        let d_input =
            gs::grid_sample_backward_input(input_shape, grid_value, align_corners, &d_out)?;
        grads.push((id, d_input));
    }
    if let (Some(id), Some(input_value)) = (grid, input_value) {
        let d_grid =
            gs::grid_sample_backward_grid(&input_value, grid_value, align_corners, &d_out)?;
        grads.push((id, d_grid));
    }
    Ok(grads)
}

/// `d_x[y, x] = Σ` of its 2×2 block of `d_out`.
pub(crate) fn upsample_nearest2x_vjp<T: Element>(
    x: Input,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(x, interpolate::upsample_nearest2x_backward(&d_out)?))
}

/// `d_out` scattered back with the forward's bilinear weights.
pub(crate) fn resize_bilinear_vjp<T: Element>(
    x: Input,
    x_shape: &[usize],
    align_corners: bool,
    d_out: Tensor<T>,
) -> tensor::Result<InputGrads<T>> {
    Ok(one(
        x,
        interpolate::resize_bilinear_backward(x_shape, align_corners, &d_out)?,
    ))
}
