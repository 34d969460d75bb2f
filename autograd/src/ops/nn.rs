//! Network ops: convolutions (2-D/3-D, plain and transposed), batch norm
//! (train and eval), bilinear `grid_sample`, nearest ×2 upsampling and
//! bilinear resize. Kernels and their math live in `tensor::ops::{conv,
//! batch_norm, grid_sample, interpolate}`.
//!
//! What is saved: a convolution keeps `x` only if the weight needs a gradient
//! and the weight only if `x` does (`d_bias = Σ d_out` needs neither); batch
//! norm keeps `x`, `γ` and its `[C]` statistics; `grid_sample` keeps the grid,
//! and the input only if the grid needs a gradient; resizes keep only shapes.
//! Each op's forward is followed by its saved state and its VJP.

use crate::error::Result;
use crate::op::{Backward, Grads, Input, Saved};
use crate::var::{OpCtx, Var};
use std::rc::Rc;
use tensor::ops::batch_norm as bn;
use tensor::ops::conv::{self, Conv2dParams, Conv3dParams};
use tensor::ops::{fpn, grid_sample as gs, interpolate, reduce};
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
        let (x, w) = (ctx.id(0), ctx.id(1));
        Ok(ctx.finish(out, || Conv {
            kind,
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
}

/// A (transposed) convolution, inputs `[x, weight]` or `[x, weight, bias]`:
/// `x_value` is saved iff the weight needs a gradient, `weight_value` iff `x`
/// does (`d_bias = Σ d_out` needs neither). `d_x` comes from the
/// input-gradient kernel (needs the weight), `d_weight` and `d_bias` from the
/// weight-gradient kernel (needs `x`); `d_bias = Σ d_out` over every axis but
/// the channel when the weight needs no gradient.
pub(crate) struct Conv<T: Element> {
    kind: ConvKind,
    x_shape: Vec<usize>,
    weight_shape: Vec<usize>,
    x_value: Option<Saved<T>>,
    weight_value: Option<Saved<T>>,
}

impl<T: Element> Backward<T> for Conv<T> {
    fn vjp(self, inputs: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let d_x = match &self.weight_value {
            Some(w) => Some(self.kind.backward_input(&self.x_shape, w, &d_out)?),
            None => None,
        };
        drop(self.weight_value);
        let (d_weight, d_bias) = match &self.x_value {
            Some(xv) => {
                let (d_w, d_b) = self.kind.backward_weight(xv, &self.weight_shape, &d_out)?;
                (Some(d_w), Some(d_b))
            }
            None => (None, None),
        };
        let d_bias = match (inputs.get(2).copied().flatten(), d_bias) {
            (None, _) => None,
            (Some(_), Some(d_b)) => Some(d_b),
            (Some(_), None) => {
                let axes: Vec<isize> = (0..d_out.rank() as isize).filter(|&a| a != 1).collect();
                Some(reduce::sum(&d_out, &axes, false)?)
            }
        };
        Ok(vec![d_x, d_weight, d_bias])
    }

    fn attributes(&self) -> String {
        self.kind.attributes()
    }
}

impl<T: Element> Var<T> {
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
        let saved_mean = ctx.recording().then(|| mean.clone());
        let y = ctx.finish(Rc::new(out), || BatchNormTrain {
            x_value: self.shared_value().clone(),
            weight_value: weight.shared_value().clone(),
            mean: saved_mean.expect("saved when recording"),
            inv_std,
        });
        Ok((y, BatchStats { mean, var_unbiased }))
    }
}

/// Train-mode batch norm, inputs `[x, γ, β]`: saves `x`, `γ`, the batch mean
/// and `1/√(σ² + eps)`, from which the kernel gives `(d_x, d_γ, d_β)`.
pub(crate) struct BatchNormTrain<T: Element> {
    x_value: Saved<T>,
    weight_value: Saved<T>,
    mean: Tensor<T>,
    inv_std: Tensor<T>,
}

impl<T: Element> Backward<T> for BatchNormTrain<T> {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let (x, w) = (&self.x_value, &self.weight_value);
        let grads = bn::batch_norm_train_backward(x, w, &self.mean, &self.inv_std, &d_out)?;
        Ok(all_three(grads))
    }

    fn attributes(&self) -> String {
        String::new()
    }
}

impl<T: Element> Var<T> {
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
        Ok(ctx.finish(out, || BatchNormEval {
            x_value: self.shared_value().clone(),
            weight_value: weight.shared_value().clone(),
            running_mean: running_mean.clone(),
            running_var: running_var.clone(),
            eps,
        }))
    }
}

/// Eval-mode batch norm, inputs `[x, γ, β]`: saves `x`, `γ` and the running
/// statistics, constants in the kernel's `(d_x, d_γ, d_β)`.
pub(crate) struct BatchNormEval<T: Element> {
    x_value: Saved<T>,
    weight_value: Saved<T>,
    running_mean: Tensor<T>,
    running_var: Tensor<T>,
    eps: f64,
}

impl<T: Element> Backward<T> for BatchNormEval<T> {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let grads = bn::batch_norm_eval_backward(
            &self.x_value,
            &self.running_mean,
            &self.running_var,
            &self.weight_value,
            self.eps,
            &d_out,
        )?;
        Ok(all_three(grads))
    }

    fn attributes(&self) -> String {
        format!("eps={}", self.eps)
    }
}

/// A kernel's `(d_x, d_γ, d_β)` by position.
fn all_three<T: Element>((d_x, d_w, d_b): (Tensor<T>, Tensor<T>, Tensor<T>)) -> Grads<T> {
    vec![Some(d_x), Some(d_w), Some(d_b)]
}

impl<T: Element> Var<T> {
    /// Bilinear sampling of `self [B, C, H_in, W_in]` at `grid [B, H_out, W_out, 2]`
    /// (x then y in `[-1, 1]`), zero padding. PyTorch: `F.grid_sample(input,
    /// grid, mode="bilinear", padding_mode="zeros", align_corners=align_corners)`.
    pub fn grid_sample(&self, grid: &Var<T>, align_corners: bool) -> Result<Var<T>> {
        let ctx = OpCtx::new("grid_sample", &[self, grid])?;
        let out = Rc::new(ctx.check(gs::grid_sample(self.value(), grid.value(), align_corners))?);
        let g = ctx.id(1);
        Ok(ctx.finish(out, || GridSample {
            input_shape: self.shape().to_vec(),
            input_value: g.map(|_| self.shared_value().clone()),
            grid_value: grid.shared_value().clone(),
            align_corners,
        }))
    }
}

/// Bilinear `grid_sample`, inputs `[input, grid]`: saves the grid, and the
/// input iff the grid needs a gradient. `d_input` by scatter (needs the
/// grid), `d_grid` by the sampling derivatives (needs input and grid).
pub(crate) struct GridSample<T: Element> {
    input_shape: Vec<usize>,
    input_value: Option<Saved<T>>,
    grid_value: Saved<T>,
    align_corners: bool,
}

impl<T: Element> Backward<T> for GridSample<T> {
    fn vjp(self, inputs: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let (grid, corners) = (&self.grid_value, self.align_corners);
        let d_input = match inputs[0] {
            Some(_) => Some(gs::grid_sample_backward_input(
                &self.input_shape,
                grid,
                corners,
                &d_out,
            )?),
            None => None,
        };
        let d_grid = match &self.input_value {
            Some(input) => Some(gs::grid_sample_backward_grid(input, grid, corners, &d_out)?),
            None => None,
        };
        Ok(vec![d_input, d_grid])
    }

    fn attributes(&self) -> String {
        format!("align_corners={}", self.align_corners)
    }
}

impl<T: Element> Var<T> {
    /// Nearest-neighbour ×2 upsampling, `[B, C, H, W] → [B, C, 2H, 2W]`.
    /// PyTorch: `F.interpolate(x, scale_factor=2, mode="nearest")`.
    pub fn upsample_nearest2x(&self) -> Result<Var<T>> {
        let ctx = OpCtx::new("upsample_nearest2x", &[self])?;
        let out = Rc::new(ctx.check(interpolate::upsample_nearest2x(self.value()))?);
        Ok(ctx.finish(out, || UpsampleNearest2x))
    }
}

/// Nearest ×2 upsampling saves nothing: `d_x[y, x] = Σ` of its 2×2 block of
/// `d_out`.
pub(crate) struct UpsampleNearest2x;

impl<T: Element> Backward<T> for UpsampleNearest2x {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        Ok(vec![Some(interpolate::upsample_nearest2x_backward(
            &d_out,
        )?)])
    }

    fn attributes(&self) -> String {
        String::new()
    }
}

impl<T: Element> Var<T> {
    /// The FPN's top-down merge in one pass, with `self` the coarse map
    /// `[B, C, h, w]`: `up2(self) + conv1x1(lateral, weight) + bias`, `lateral
    /// [B, C_l, 2h, 2w]`, `weight [C, C_l, 1, 1]`, `bias [C]`. PyTorch:
    /// `F.interpolate(self, scale_factor=2, mode="nearest") + F.conv2d(lateral,
    /// weight, bias)`; see `tensor::ops::fpn`.
    pub fn fpn_merge(
        &self,
        lateral: &Var<T>,
        weight: &Var<T>,
        bias: Option<&Var<T>>,
    ) -> Result<Var<T>> {
        let mut inputs = vec![self, lateral, weight];
        inputs.extend(bias);
        let ctx = OpCtx::new("fpn_merge", &inputs)?;
        let out = fpn::fpn_merge(
            self.value(),
            lateral.value(),
            weight.value(),
            bias.map(|b| b.value()),
        );
        let out = Rc::new(ctx.check(out)?);
        Ok(ctx.finish(out, || FpnMerge {
            lateral: lateral.shared_value().clone(),
            weight: weight.shared_value().clone(),
        }))
    }
}

/// The merge keeps `lateral` (for `d_weight`) and `weight` (for `d_lateral`);
/// both are alive anyway as inputs of other ops or parameters.
pub(crate) struct FpnMerge<T: Element> {
    lateral: Saved<T>,
    weight: Saved<T>,
}

impl<T: Element> Backward<T> for FpnMerge<T> {
    fn vjp(self, inputs: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let d = fpn::fpn_merge_backward(&self.lateral, &self.weight, &d_out)?;
        let grads = [d.coarse, d.lateral, d.weight, d.bias];
        Ok(inputs
            .iter()
            .zip(grads)
            .map(|(input, grad)| input.map(|_| grad))
            .collect())
    }

    fn attributes(&self) -> String {
        String::new()
    }
}

impl<T: Element> Var<T> {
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
        Ok(ctx.finish(out, || ResizeBilinear {
            x_shape: self.shape().to_vec(),
            align_corners,
        }))
    }
}

/// Bilinear resize saves the input shape: `d_out` is scattered back with the
/// forward's bilinear weights.
pub(crate) struct ResizeBilinear {
    x_shape: Vec<usize>,
    align_corners: bool,
}

impl<T: Element> Backward<T> for ResizeBilinear {
    fn vjp(self, _: &[Input], d_out: Tensor<T>) -> tensor::Result<Grads<T>> {
        let (shape, corners) = (&self.x_shape, self.align_corners);
        let d_x = interpolate::resize_bilinear_backward(shape, corners, &d_out)?;
        Ok(vec![Some(d_x)])
    }

    fn attributes(&self) -> String {
        format!("align_corners={}", self.align_corners)
    }
}
