//! FeatureNet: the three-scale FPN feature extractor (SPEC §3.2), prefix `feature.`.

use autograd::Var;
use layers::modules::{Conv, ConvBnRelu, Mode, ParamVars};
use layers::{Init, Params};
use tensor::Element;

use crate::error::Result;

/// The per-view feature extractor: stage-1 `[B, 32, H/4, W/4]`, stage-2
/// `[B, 16, H/2, W/2]`, stage-3 `[B, 8, H, W]` (base 8 channels).
#[derive(Debug, Clone)]
pub struct FeatureNet {
    conv0: [ConvBnRelu; 2],
    conv1: [ConvBnRelu; 3],
    conv2: [ConvBnRelu; 3],
    out1: Conv,
    inner1: Conv,
    inner2: Conv,
    out2: Conv,
    out3: Conv,
}

impl Default for FeatureNet {
    fn default() -> Self {
        Self::new()
    }
}

impl FeatureNet {
    /// The layer table of SPEC §3.2 under the official names.
    pub fn new() -> Self {
        let cbr = ConvBnRelu::cbr2d;
        FeatureNet {
            conv0: [
                cbr("feature.conv0.0", 3, 8, 3, 1, 1),
                cbr("feature.conv0.1", 8, 8, 3, 1, 1),
            ],
            conv1: [
                cbr("feature.conv1.0", 8, 16, 5, 2, 2),
                cbr("feature.conv1.1", 16, 16, 3, 1, 1),
                cbr("feature.conv1.2", 16, 16, 3, 1, 1),
            ],
            conv2: [
                cbr("feature.conv2.0", 16, 32, 5, 2, 2),
                cbr("feature.conv2.1", 32, 32, 3, 1, 1),
                cbr("feature.conv2.2", 32, 32, 3, 1, 1),
            ],
            out1: Conv::conv2d("feature.out1", 32, 32, 1, 1, 0, false),
            inner1: Conv::conv2d("feature.inner1", 16, 32, 1, 1, 0, true),
            inner2: Conv::conv2d("feature.inner2", 8, 32, 1, 1, 0, true),
            out2: Conv::conv2d("feature.out2", 32, 16, 3, 1, 1, false),
            out3: Conv::conv2d("feature.out3", 32, 8, 3, 1, 1, false),
        }
    }

    /// Registers every entry in the reference's registration order
    /// (conv0, conv1, conv2, out1, inner1, inner2, out2, out3).
    pub fn init<T: Element>(&self, params: &mut Params<T>, init: &mut Init) -> Result<()> {
        for block in self.conv0.iter().chain(&self.conv1).chain(&self.conv2) {
            block.init(params, init)?;
        }
        for conv in [
            &self.out1,
            &self.inner1,
            &self.inner2,
            &self.out2,
            &self.out3,
        ] {
            conv.init(params, init)?;
        }
        Ok(())
    }

    /// `image [B, 3, H, W]` → `[f¹, f², f³]`, coarse → fine.
    pub fn forward<T: Element>(
        &self,
        vars: &mut ParamVars<T>,
        image: &Var<T>,
        mode: Mode,
    ) -> Result<[Var<T>; 3]> {
        // 1. Bottom-up: c0 at full, c1 at half, c2 at quarter resolution.
        let mut c0 = image.clone();
        for block in &self.conv0 {
            c0 = block.forward(vars, &c0, mode)?; // [B, 8, H, W]
        }
        let mut c1 = c0.clone();
        for block in &self.conv1 {
            c1 = block.forward(vars, &c1, mode)?; // [B, 16, H/2, W/2]
        }
        let mut c2 = c1.clone();
        for block in &self.conv2 {
            c2 = block.forward(vars, &c2, mode)?; // [B, 32, H/4, W/4]
        }
        // 2. Stage-1 head.
        let f1 = self.out1.forward(vars, &c2)?; // [B, 32, H/4, W/4]
                                                // 3. Top-down: nearest ×2 plus lateral 1×1, no activation.
        let t2 = c2
            .upsample_nearest2x()?
            .add(&self.inner1.forward(vars, &c1)?)?; // [B, 32, H/2, W/2]
        let f2 = self.out2.forward(vars, &t2)?; // [B, 16, H/2, W/2]
        let t3 = t2
            .upsample_nearest2x()?
            .add(&self.inner2.forward(vars, &c0)?)?; // [B, 32, H, W]
        let f3 = self.out3.forward(vars, &t3)?; // [B, 8, H, W]
        Ok([f1, f2, f3])
    }
}
