//! [`ConvBnRelu`]: the CBR2d / CBR3d / DBR3d blocks (SPEC §3.1):
//! CBR2d is `ConvConfig::conv2d(cin, cout, k).stride(s).padding(p).bias(false)`,
//! CBR3d `ConvConfig::conv3d(cin, cout, 3).stride(s).padding(1).bias(false)`,
//! DBR3d `ConvConfig::conv_transpose3d(cin, cout, 3).stride(2).padding(1)
//! .output_padding(1).bias(false)` (exactly doubles D, H, W).

use autograd::Var;
use tensor::Element;

use super::{join, BatchNorm, Conv, ConvConfig, Mode, ParamVars};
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

    /// `relu(bn(conv(x)))`. In [`Mode::Train`] the batch norm and the ReLU
    /// run as one fused op over the convolution's buffer
    /// ([`BatchNorm::forward_relu_train`]), except while auditing, where the
    /// unfused ops give the per-module (`bn`, then the block) records the
    /// PyTorch trace is compared with.
    pub fn forward<T: Element>(
        &self,
        vars: &mut ParamVars<T>,
        x: &Var<T>,
        mode: Mode,
    ) -> Result<Var<T>> {
        let _scope = autograd::module_scope(self.conv.prefix.trim_end_matches(".conv"));
        let y = self.conv.forward(vars, x)?;
        if mode == Mode::Train && !autograd::is_auditing() {
            return self.bn.forward_relu_train(vars, y);
        }
        let y = self.bn.forward(vars, &y, mode)?;
        Ok(y.relu()?)
    }
}
