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
    pub fn forward_folded<T: Element>(&self, vars: &ParamVars<T>, x: &Tensor<T>) -> Result<Tensor<T>> {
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
                let o = if c.is_transposed() { row % middle } else { row / middle };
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
            ConvKind::Conv2d => kernels::conv2d_fused(x, &folded, ep, &Conv2dParams::uniform(s, p))?,
            ConvKind::Conv3d => kernels::conv3d_fused(x, &folded, ep, &Conv3dParams::uniform(s, p))?,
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
