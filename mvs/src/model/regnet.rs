//! CostRegNet: the per-stage 3-D U-Net (SPEC §3.4), prefix `cost_regularization.{s}.`.

use autograd::Var;
use layers::modules::{Conv, ConvBnRelu, ConvConfig, Mode, ParamVars};
use layers::{Init, Params};
use tensor::Element;

use crate::error::Result;

/// `[B', C_in, D, h, w]` → logits `[B', 1, D, h, w]`; `D, h, w` divisible by 8.
#[derive(Debug, Clone)]
pub struct CostRegNet {
    conv0: ConvBnRelu,
    conv1: ConvBnRelu,
    conv2: ConvBnRelu,
    conv3: ConvBnRelu,
    conv4: ConvBnRelu,
    conv5: ConvBnRelu,
    conv6: ConvBnRelu,
    conv7: ConvBnRelu,
    conv9: ConvBnRelu,
    conv11: ConvBnRelu,
    prob: Conv,
}

impl CostRegNet {
    /// Registers stage `stage` (0-based) with `in_channels` inputs, base 8
    /// channels, in the reference's order (conv0 … conv11, prob).
    pub fn new<T: Element>(
        params: &mut Params<T>,
        init: &mut Init,
        stage: usize,
        in_channels: usize,
    ) -> Result<Self> {
        let p = |name: &str| format!("cost_regularization.{stage}.{name}");
        // CBR3d: Conv3d(cin, cout, 3, stride, padding=1, bias=False) + BN + ReLU.
        let cbr3d = |cin, cout, stride| {
            ConvConfig::conv3d(cin, cout, 3)
                .stride(stride)
                .padding(1)
                .bias(false)
        };
        // DBR3d: ConvTranspose3d(cin, cout, 3, stride=2, padding=1,
        // output_padding=1, bias=False) + BN + ReLU: exactly doubles D, h, w.
        let dbr3d = |cin, cout| {
            ConvConfig::conv_transpose3d(cin, cout, 3)
                .stride(2)
                .padding(1)
                .output_padding(1)
                .bias(false)
        };
        let mut block = |name: &str, conv| ConvBnRelu::new(params, init, &p(name), conv);
        let blocks = [
            block("conv0", cbr3d(in_channels, 8, 1))?,
            block("conv1", cbr3d(8, 16, 2))?,
            block("conv2", cbr3d(16, 16, 1))?,
            block("conv3", cbr3d(16, 32, 2))?,
            block("conv4", cbr3d(32, 32, 1))?,
            block("conv5", cbr3d(32, 64, 2))?,
            block("conv6", cbr3d(64, 64, 1))?,
            block("conv7", dbr3d(64, 32))?,
            block("conv9", dbr3d(32, 16))?,
            block("conv11", dbr3d(16, 8))?,
        ];
        let prob = ConvConfig::conv3d(8, 1, 3).padding(1).bias(false);
        let prob = Conv::new(params, init, &p("prob"), prob)?;
        let [conv0, conv1, conv2, conv3, conv4, conv5, conv6, conv7, conv9, conv11] = blocks;
        Ok(CostRegNet {
            conv0,
            conv1,
            conv2,
            conv3,
            conv4,
            conv5,
            conv6,
            conv7,
            conv9,
            conv11,
            prob,
        })
    }

    /// The U-Net; skip additions come after the DBR block's ReLU.
    pub fn forward<T: Element>(
        &self,
        vars: &mut ParamVars<T>,
        x: &Var<T>,
        mode: Mode,
    ) -> Result<Var<T>> {
        let _step = autograd::scope("CostRegNet");
        // 1. Encoder.
        let a0 = self.conv0.forward(vars, x, mode)?; // [B, 8, D, h, w]
        let a2 = self.conv1.forward(vars, &a0, mode)?; // [B, 16, D/2, h/2, w/2]
        let a2 = self.conv2.forward(vars, &a2, mode)?; // [B, 16, D/2, h/2, w/2]
        let a4 = self.conv3.forward(vars, &a2, mode)?; // [B, 32, D/4, h/4, w/4]
        let a4 = self.conv4.forward(vars, &a4, mode)?; // [B, 32, D/4, h/4, w/4]
        let z = self.conv5.forward(vars, &a4, mode)?; // [B, 64, D/8, h/8, w/8]
        let z = self.conv6.forward(vars, &z, mode)?; // [B, 64, D/8, h/8, w/8]
                                                     // 2. Decoder with skip additions.
        let z = a4.add(&self.conv7.forward(vars, &z, mode)?)?; // [B, 32, D/4, h/4, w/4]
        let z = a2.add(&self.conv9.forward(vars, &z, mode)?)?; // [B, 16, D/2, h/2, w/2]
        let z = a0.add(&self.conv11.forward(vars, &z, mode)?)?; // [B, 8, D, h, w]
                                                                // 3. One logit per hypothesis.
        Ok(self.prob.forward(vars, &z)?) // [B, 1, D, h, w]
    }
}
