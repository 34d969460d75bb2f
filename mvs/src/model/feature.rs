//! FeatureNet: the three-scale FPN feature extractor (SPEC §3.2), prefix `feature.`.

use autograd::Var;
use layers::modules::{Conv, ConvBnRelu, ConvConfig, Mode, ParamVars};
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

impl FeatureNet {
    /// Registers the layer table of SPEC §3.2 under the official names, in
    /// the reference's registration order (conv0, conv1, conv2, out1,
    /// inner1, inner2, out2, out3).
    pub fn new<T: Element>(params: &mut Params<T>, init: &mut Init) -> Result<Self> {
        // CBR2d: Conv2d(cin, cout, k, stride, padding, bias=False) + BN + ReLU.
        let mut cbr = |name: &str, cin, cout, k, stride, padding| {
            let conv = ConvConfig::conv2d(cin, cout, k)
                .stride(stride)
                .padding(padding)
                .bias(false);
            ConvBnRelu::new(params, init, &format!("feature.{name}"), conv)
        };
        let conv0 = [
            cbr("conv0.0", 3, 8, 3, 1, 1)?,
            cbr("conv0.1", 8, 8, 3, 1, 1)?,
        ];
        let conv1 = [
            cbr("conv1.0", 8, 16, 5, 2, 2)?,
            cbr("conv1.1", 16, 16, 3, 1, 1)?,
            cbr("conv1.2", 16, 16, 3, 1, 1)?,
        ];
        let conv2 = [
            cbr("conv2.0", 16, 32, 5, 2, 2)?,
            cbr("conv2.1", 32, 32, 3, 1, 1)?,
            cbr("conv2.2", 32, 32, 3, 1, 1)?,
        ];
        let mut conv = |name: &str, config: ConvConfig| {
            Conv::new(params, init, &format!("feature.{name}"), config)
        };
        Ok(FeatureNet {
            conv0,
            conv1,
            conv2,
            out1: conv("out1", ConvConfig::conv2d(32, 32, 1).bias(false))?,
            inner1: conv("inner1", ConvConfig::conv2d(16, 32, 1))?,
            inner2: conv("inner2", ConvConfig::conv2d(8, 32, 1))?,
            out2: conv("out2", ConvConfig::conv2d(32, 16, 3).padding(1).bias(false))?,
            out3: conv("out3", ConvConfig::conv2d(32, 8, 3).padding(1).bias(false))?,
        })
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
        let t2 = top_down(vars, &c2, &self.inner1, &c1)?; // [B, 32, H/2, W/2]
        let f2 = self.out2.forward(vars, &t2)?; // [B, 16, H/2, W/2]
        let t3 = top_down(vars, &t2, &self.inner2, &c0)?; // [B, 32, H, W]
        let f3 = self.out3.forward(vars, &t3)?; // [B, 8, H, W]
        Ok([f1, f2, f3])
    }
}

/// `up2(coarse) + inner(lateral)`: one fused pass (`fpn_merge`), except under
/// an audit, which records the lateral convolution's own output as the
/// module `inner*` (PyTorch's module hooks see it too) and so runs the parts.
fn top_down<T: Element>(
    vars: &ParamVars<T>,
    coarse: &Var<T>,
    inner: &Conv,
    lateral: &Var<T>,
) -> Result<Var<T>> {
    if autograd::is_auditing() {
        return Ok(coarse
            .upsample_nearest2x()?
            .add(&inner.forward(vars, lateral)?)?);
    }
    let weight = vars.get(inner.weight())?;
    let bias = inner.bias().map(|id| vars.get(id)).transpose()?;
    Ok(coarse.fpn_merge(lateral, weight, bias)?)
}
