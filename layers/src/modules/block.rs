//! [`ConvBnRelu`]: the CBR2d / CBR3d / DBR3d blocks (SPEC §3.1).

use autograd::Var;
use tensor::Element;

use super::{join, BatchNorm, Conv, Mode, ParamVars};
use crate::error::Result;
use crate::init::Init;
use crate::params::Params;

/// `relu(bn(conv(x)))` with a bias-free convolution; sub-names `conv.weight`
/// and `bn.*`. PyTorch: the reference's `ConvBnReLU(conv, bn)` module,
/// `F.relu(self.bn(self.conv(x)))`.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvBnRelu {
    pub conv: Conv,
    pub bn: BatchNorm,
}

impl ConvBnRelu {
    /// CBR2d: `Conv2d(cin, cout, k, stride, padding, bias=False)` + `BatchNorm2d(cout)` + ReLU.
    pub fn cbr2d(
        prefix: &str,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        padding: usize,
    ) -> Self {
        ConvBnRelu {
            conv: Conv::conv2d(&join(prefix, "conv"), cin, cout, k, stride, padding, false),
            bn: BatchNorm::new(&join(prefix, "bn"), cout),
        }
    }

    /// CBR3d: `Conv3d(cin, cout, 3, stride, padding=1, bias=False)` + `BatchNorm3d(cout)` + ReLU.
    pub fn cbr3d(prefix: &str, cin: usize, cout: usize, stride: usize) -> Self {
        ConvBnRelu {
            conv: Conv::conv3d(&join(prefix, "conv"), cin, cout, 3, stride, 1, false),
            bn: BatchNorm::new(&join(prefix, "bn"), cout),
        }
    }

    /// DBR3d: `ConvTranspose3d(cin, cout, 3, stride=2, padding=1, output_padding=1,
    /// bias=False)` (exactly doubles D, H, W) + `BatchNorm3d(cout)` + ReLU.
    pub fn dbr3d(prefix: &str, cin: usize, cout: usize) -> Self {
        ConvBnRelu {
            conv: Conv::conv_transpose3d(&join(prefix, "conv"), cin, cout, 3, 2, 1, 1, false),
            bn: BatchNorm::new(&join(prefix, "bn"), cout),
        }
    }

    /// Number of trainable scalars.
    pub fn num_parameters(&self) -> usize {
        self.conv.num_parameters() + self.bn.num_parameters()
    }

    /// Registers `conv.weight` then the five `bn.*` entries (PyTorch order).
    pub fn init<T: Element>(&self, params: &mut Params<T>, init: &mut Init) -> Result<()> {
        self.conv.init(params, init)?;
        self.bn.init(params)
    }

    /// `relu(bn(conv(x)))`.
    pub fn forward<T: Element>(
        &self,
        vars: &mut ParamVars<T>,
        x: &Var<T>,
        mode: Mode,
    ) -> Result<Var<T>> {
        let _scope = autograd::module_scope(self.conv.prefix.trim_end_matches(".conv"));
        let y = self.conv.forward(vars, x)?;
        let y = self.bn.forward(vars, &y, mode)?;
        Ok(y.relu()?)
    }
}
