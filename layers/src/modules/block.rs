//! [`ConvBnRelu`]: the CBR2d / CBR3d / DBR3d blocks (SPEC §3.1):
//! CBR2d is `ConvConfig::conv2d(cin, cout, k).stride(s).padding(p).bias(false)`,
//! CBR3d `ConvConfig::conv3d(cin, cout, 3).stride(s).padding(1).bias(false)`,
//! DBR3d `ConvConfig::conv_transpose3d(cin, cout, 3).stride(2).padding(1)
//! .output_padding(1).bias(false)` (exactly doubles D, H, W).

use autograd::Var;
use tensor::ops::conv::{self as kernels, Conv2dParams, Conv3dParams, Epilogue};
use tensor::{Element, Tensor};

use super::{join, BatchNorm, Conv, ConvConfig, ConvKind, Mode, ParamVars};
use crate::error::Result;
use crate::init::Init;
use crate::params::Params;

/// `relu(bn(conv(x)))` (the reference's convolutions are bias-free); sub-names `conv.*`
/// and `bn.*`. PyTorch: the reference's `ConvBnReLU(conv, bn)` module,
/// `F.relu(self.bn(self.conv(x)))`.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvBnRelu {
    pub conv: Conv,
    pub bn: BatchNorm,
}

impl ConvBnRelu {
    /// Registers the convolution `{prefix}.conv.*` (as `conv` configures it;
    /// the reference's CBR2d / CBR3d / DBR3d blocks are bias-free,
    /// `.bias(false)`) and then `BatchNorm(conv.out_channels)` at
    /// `{prefix}.bn.*`, in PyTorch's registration order.
    pub fn new<T: Element>(
        params: &mut Params<T>,
        init: &mut Init,
        prefix: &str,
        conv: ConvConfig,
    ) -> Result<Self> {
        Ok(ConvBnRelu {
            conv: Conv::new(params, init, &join(prefix, "conv"), conv)?,
            bn: BatchNorm::new(params, &join(prefix, "bn"), conv.out_channels)?,
        })
    }

    /// Number of trainable scalars.
    pub fn num_parameters(&self) -> usize {
        self.conv.num_parameters() + self.bn.num_parameters()
    }

    /// `relu(bn(conv(x)))`.
    ///
    /// In eval mode with nothing recorded, audited or checked (inference
    /// under `no_grad`), one convolution with the BN folded in and the ReLU
    /// in its epilogue ([`Self::forward_folded`]); otherwise the three ops.
    pub fn forward<T: Element>(
        &self,
        vars: &mut ParamVars<T>,
        x: &Var<T>,
        mode: Mode,
    ) -> Result<Var<T>> {
        if mode == Mode::Eval
            && !autograd::is_recording()
            && !autograd::is_auditing()
            && !autograd::is_checking_finite()
        {
            return Ok(Var::constant(self.forward_folded(vars, x.value())?));
        }
        let _scope = autograd::module_scope(self.conv.prefix.trim_end_matches(".conv"));
        let y = self.conv.forward(vars, x)?;
        let y = self.bn.forward(vars, &y, mode)?;
        Ok(y.relu()?)
    }

    /// Eval-mode `relu(bn(conv(x)))` as one fused convolution. With the BN's
    /// per-channel affine map `bn(y)[o] = scale[o]·y[o] + shift[o]`
    /// ([`BatchNorm::eval_affine`]) and `conv` linear in its weight:
    ///
    /// ```text
    /// w'[o, …] = scale[o] · w[o, …]          (transposed convs: w'[i, o, …], axis 1)
    /// b'[o]    = shift[o] + scale[o] · b[o]   (b = 0 without a conv bias)
    /// y        = max(conv(x, w') + b', 0)    (the ReLU in the conv's epilogue)
    /// ```
    ///
    /// Folded in f64, rounded once to `T`; equal to the unfolded ops up to
    /// `T`'s rounding (tests: ~1e-12 relative in f64). The weights are folded
    /// per call: they are at most 64·64·27 values, negligible beside the
    /// convolution, and always match the current parameters.
    pub fn forward_folded<T: Element>(
        &self,
        vars: &ParamVars<T>,
        x: &Tensor<T>,
    ) -> Result<Tensor<T>> {
        let (scale, shift) = self.bn.eval_affine(vars)?;
        let c = *self.conv.config();
        let weight = vars.get(self.conv.weight())?.value();
        let channels = c.out_channels;
        // weight = [outer, middle, k_vol]: o is the outer index of a conv's
        // weight [C_out, C_in, k…] and the middle one of a transposed conv's [C_in, C_out, k…]
        let k_vol: usize = weight.shape()[2..].iter().product();
        let middle = weight.shape()[1];
        let folded: Vec<T> = weight
            .data()
            .iter()
            .enumerate()
            .map(|(f, &w)| {
                let row = f / k_vol;
                let o = if c.is_transposed() {
                    row % middle
                } else {
                    row / middle
                };
                T::of(w.as_f64() * scale[o])
            })
            .collect();
        let folded = Tensor::from_vec(weight.shape(), folded)?;
        let conv_bias = self.conv.bias().map(|id| vars.get(id)).transpose()?;
        let bias: Vec<T> = (0..channels)
            .map(|o| {
                let b = conv_bias.map_or(0.0, |b| b.value().data()[o].as_f64());
                T::of(shift[o] + scale[o] * b)
            })
            .collect();
        let ep = Epilogue {
            bias: Some(&bias),
            relu: true,
        };
        let (s, p) = (c.stride, c.padding);
        let y = match c.kind {
            ConvKind::Conv2d => {
                kernels::conv2d_fused(x, &folded, ep, &Conv2dParams::uniform(s, p))?
            }
            ConvKind::Conv3d => {
                kernels::conv3d_fused(x, &folded, ep, &Conv3dParams::uniform(s, p))?
            }
            ConvKind::ConvTranspose2d => {
                let params = Conv2dParams::uniform(s, p).with_output_padding([c.output_padding; 2]);
                kernels::conv_transpose2d_fused(x, &folded, ep, &params)?
            }
            ConvKind::ConvTranspose3d => {
                let params = Conv3dParams::uniform(s, p).with_output_padding([c.output_padding; 3]);
                kernels::conv_transpose3d_fused(x, &folded, ep, &params)?
            }
        };
        Ok(y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Params;

    /// A block with nontrivial BN statistics and affine parameters, and an input.
    fn block<T: Element>(
        config: ConvConfig,
        x_shape: &[usize],
    ) -> (ConvBnRelu, Params<T>, Tensor<T>) {
        let mut params = Params::new();
        let mut init = Init::new(3);
        let b = ConvBnRelu::new(&mut params, &mut init, "b", config).unwrap();
        let c = config.out_channels;
        for (name, lo, hi) in [
            ("b.bn.weight", 0.5, 1.5),
            ("b.bn.bias", -0.3, 0.3),
            ("b.bn.running_mean", -0.2, 0.2),
            ("b.bn.running_var", 0.3, 2.0),
        ] {
            let u: Tensor<T> = init.uniform(&[c], 1.0);
            let v = u.map(|v| T::of(lo + (hi - lo) * (v.as_f64() + 1.0) / 2.0));
            params.set_tensor(name, v).unwrap();
        }
        let x = init.uniform(x_shape, 1.0);
        (b, params, x)
    }

    /// `relu(bn(conv(x)))` as three separate ops.
    fn unfolded<T: Element>(b: &ConvBnRelu, vars: &mut ParamVars<T>, x: &Tensor<T>) -> Tensor<T> {
        let x = Var::constant(x.clone());
        let y = b.conv.forward(vars, &x).unwrap();
        let y = b.bn.forward(vars, &y, Mode::Eval).unwrap();
        y.relu().unwrap().into_value()
    }

    fn configs() -> Vec<(ConvConfig, Vec<usize>)> {
        vec![
            (
                ConvConfig::conv2d(3, 8, 3).stride(2).padding(1).bias(false),
                vec![2, 3, 9, 11],
            ),
            (ConvConfig::conv2d(4, 2, 5).padding(2), vec![1, 4, 8, 7]),
            (
                ConvConfig::conv3d(8, 16, 3).padding(1).bias(false),
                vec![1, 8, 4, 6, 5],
            ),
            (
                ConvConfig::conv3d(4, 8, 3).stride(2).padding(1),
                vec![1, 4, 5, 6, 7],
            ),
            (
                ConvConfig::conv_transpose3d(16, 8, 3)
                    .stride(2)
                    .padding(1)
                    .output_padding(1)
                    .bias(false),
                vec![1, 16, 2, 3, 4],
            ),
            (
                ConvConfig::conv_transpose3d(8, 8, 3).padding(1),
                vec![1, 8, 3, 4, 5],
            ),
            (
                ConvConfig::conv_transpose2d(4, 3, 3).stride(2).padding(1),
                vec![1, 4, 5, 6],
            ),
        ]
    }

    #[test]
    fn folded_equals_unfolded_in_f64() {
        for (config, shape) in configs() {
            let (b, params, x) = block::<f64>(config, &shape);
            let mut vars = ParamVars::constants(&params);
            let want = unfolded(&b, &mut vars, &x);
            let got = b.forward_folded(&vars, &x).unwrap();
            assert_eq!(got.shape(), want.shape());
            let scale = want.data().iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let err = got
                .data()
                .iter()
                .zip(want.data())
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(scale > 0.1, "{config:?}: degenerate output");
            assert!(
                err <= 1e-12 * scale,
                "{config:?}: folded differs by {err:e} (scale {scale})"
            );
        }
    }

    #[test]
    fn folded_equals_unfolded_in_f32_within_rounding() {
        for (config, shape) in configs() {
            let (b, params, x) = block::<f32>(config, &shape);
            let mut vars = ParamVars::constants(&params);
            let want = unfolded(&b, &mut vars, &x);
            let got = b.forward_folded(&vars, &x).unwrap();
            let err = got
                .data()
                .iter()
                .zip(want.data())
                .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(err <= 2e-6, "{config:?}: folded differs by {err:e}");
        }
    }

    #[test]
    fn eval_forward_folds_only_without_a_tape() {
        let (config, shape) = configs().swap_remove(2);
        let (b, params, x) = block::<f32>(config, &shape);
        let mut vars = ParamVars::constants(&params);
        let folded = b.forward_folded(&vars, &x).unwrap();
        let xv = Var::constant(x.clone());
        let inference = autograd::no_grad(|| b.forward(&mut vars, &xv, Mode::Eval).unwrap());
        assert_eq!(
            inference.value(),
            &folded,
            "no_grad eval runs the folded conv"
        );
        let recorded = b.forward(&mut vars, &xv, Mode::Eval).unwrap();
        assert_eq!(
            recorded.value(),
            &unfolded(&b, &mut vars, &x),
            "recording keeps the three ops"
        );
    }
}
