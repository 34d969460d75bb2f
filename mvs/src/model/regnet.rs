//! CostRegNet: the per-stage 3-D U-Net (SPEC §3.4), prefix `cost_regularization.{s}.`.

use autograd::Var;
use layers::modules::{Conv, ConvBnRelu, Mode, ParamVars};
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
    /// Stage `stage` (0-based) with `in_channels` inputs, base 8 channels.
    pub fn new(stage: usize, in_channels: usize) -> Self {
        let p = |name: &str| format!("cost_regularization.{stage}.{name}");
        let cbr = |name: &str, cin, cout, stride| ConvBnRelu::cbr3d(&p(name), cin, cout, stride);
        CostRegNet {
            conv0: cbr("conv0", in_channels, 8, 1),
            conv1: cbr("conv1", 8, 16, 2),
            conv2: cbr("conv2", 16, 16, 1),
            conv3: cbr("conv3", 16, 32, 2),
            conv4: cbr("conv4", 32, 32, 1),
            conv5: cbr("conv5", 32, 64, 2),
            conv6: cbr("conv6", 64, 64, 1),
            conv7: ConvBnRelu::dbr3d(&p("conv7"), 64, 32),
            conv9: ConvBnRelu::dbr3d(&p("conv9"), 32, 16),
            conv11: ConvBnRelu::dbr3d(&p("conv11"), 16, 8),
            prob: Conv::conv3d(&p("prob"), 8, 1, 3, 1, 1, false),
        }
    }

    fn blocks(&self) -> [&ConvBnRelu; 10] {
        [
            &self.conv0,
            &self.conv1,
            &self.conv2,
            &self.conv3,
            &self.conv4,
            &self.conv5,
            &self.conv6,
            &self.conv7,
            &self.conv9,
            &self.conv11,
        ]
    }

    /// Registers the entries in the reference's order (conv0 … conv11, prob).
    pub fn init<T: Element>(&self, params: &mut Params<T>, init: &mut Init) -> Result<()> {
        for block in self.blocks() {
            block.init(params, init)?;
        }
        self.prob.init(params, init)?;
        Ok(())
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
