//! [`Conv`]: 2-D / 3-D convolution and transposed convolution with square
//! kernels and the same stride and padding on every spatial dimension.

use autograd::Var;
use tensor::ops::conv::{Conv2dParams, Conv3dParams};
use tensor::Element;

use super::{join, ParamVars};
use crate::error::{LayersError, Result};
use crate::init::Init;
use crate::params::Params;

/// Which convolution a [`Conv`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvKind {
    /// `nn.Conv2d`: weight `[C_out, C_in, k, k]`.
    Conv2d,
    /// `nn.Conv3d`: weight `[C_out, C_in, k, k, k]`.
    Conv3d,
    /// `nn.ConvTranspose2d`: weight `[C_in, C_out, k, k]` (input channels first).
    ConvTranspose2d,
    /// `nn.ConvTranspose3d`: weight `[C_in, C_out, k, k, k]` (input channels first).
    ConvTranspose3d,
}

/// A convolution layer: `{prefix}.weight` and, with `bias`, `{prefix}.bias`.
///
/// Output size per spatial dim of input length `n`:
/// convolution `⌊(n + 2p − k)/s⌋ + 1`; transposed `(n − 1)s − 2p + k + output_padding`.
/// PyTorch: `nn.Conv2d(cin, cout, k, stride, padding, bias=bias)`,
/// `nn.Conv3d(...)`, `nn.ConvTranspose2d/3d(cin, cout, k, stride, padding,
/// output_padding, bias=bias)` (dilation 1, groups 1, zero padding).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Conv {
    pub prefix: String,
    pub kind: ConvKind,
    pub in_channels: usize,
    pub out_channels: usize,
    /// Kernel size on every spatial dim.
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
    /// Transposed only: extra output samples at the high end (`< stride`).
    pub output_padding: usize,
    pub bias: bool,
}

impl Conv {
    /// `nn.Conv2d(cin, cout, kernel, stride, padding, bias=bias)` at `prefix`.
    pub fn conv2d(
        prefix: &str,
        cin: usize,
        cout: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        bias: bool,
    ) -> Self {
        Self::with_kind(
            ConvKind::Conv2d,
            prefix,
            cin,
            cout,
            kernel,
            stride,
            padding,
            0,
            bias,
        )
    }

    /// `nn.Conv3d(cin, cout, kernel, stride, padding, bias=bias)` at `prefix`.
    pub fn conv3d(
        prefix: &str,
        cin: usize,
        cout: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        bias: bool,
    ) -> Self {
        Self::with_kind(
            ConvKind::Conv3d,
            prefix,
            cin,
            cout,
            kernel,
            stride,
            padding,
            0,
            bias,
        )
    }

    /// `nn.ConvTranspose2d(cin, cout, kernel, stride, padding, output_padding, bias=bias)`.
    #[allow(clippy::too_many_arguments)]
    pub fn conv_transpose2d(
        prefix: &str,
        cin: usize,
        cout: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        output_padding: usize,
        bias: bool,
    ) -> Self {
        Self::with_kind(
            ConvKind::ConvTranspose2d,
            prefix,
            cin,
            cout,
            kernel,
            stride,
            padding,
            output_padding,
            bias,
        )
    }

    /// `nn.ConvTranspose3d(cin, cout, kernel, stride, padding, output_padding, bias=bias)`.
    #[allow(clippy::too_many_arguments)]
    pub fn conv_transpose3d(
        prefix: &str,
        cin: usize,
        cout: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        output_padding: usize,
        bias: bool,
    ) -> Self {
        Self::with_kind(
            ConvKind::ConvTranspose3d,
            prefix,
            cin,
            cout,
            kernel,
            stride,
            padding,
            output_padding,
            bias,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn with_kind(
        kind: ConvKind,
        prefix: &str,
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        output_padding: usize,
        bias: bool,
    ) -> Self {
        Conv {
            prefix: prefix.to_string(),
            kind,
            in_channels,
            out_channels,
            kernel,
            stride,
            padding,
            output_padding,
            bias,
        }
    }

    /// `{prefix}.weight`.
    pub fn weight_name(&self) -> String {
        join(&self.prefix, "weight")
    }

    /// `{prefix}.bias`.
    pub fn bias_name(&self) -> String {
        join(&self.prefix, "bias")
    }

    /// The weight shape as PyTorch stores it.
    pub fn weight_shape(&self) -> Vec<usize> {
        let k = self.kernel;
        match self.kind {
            ConvKind::Conv2d => vec![self.out_channels, self.in_channels, k, k],
            ConvKind::Conv3d => vec![self.out_channels, self.in_channels, k, k, k],
            ConvKind::ConvTranspose2d => vec![self.in_channels, self.out_channels, k, k],
            ConvKind::ConvTranspose3d => vec![self.in_channels, self.out_channels, k, k, k],
        }
    }

    /// Number of trainable scalars (weight and bias).
    pub fn num_parameters(&self) -> usize {
        self.weight_shape().iter().product::<usize>()
            + if self.bias { self.out_channels } else { 0 }
    }

    /// Registers `weight` (and `bias`) with PyTorch's default init (SPEC §3.6).
    pub fn init<T: Element>(&self, params: &mut Params<T>, init: &mut Init) -> Result<()> {
        if self.in_channels == 0 || self.out_channels == 0 || self.kernel == 0 || self.stride == 0 {
            return Err(LayersError::InvalidArgument {
                op: "Conv::init",
                message: format!(
                    "{}: channels, kernel and stride must be positive: {self:?}",
                    self.prefix
                ),
            });
        }
        let transposed = matches!(
            self.kind,
            ConvKind::ConvTranspose2d | ConvKind::ConvTranspose3d
        );
        init.add_conv(
            params,
            &self.prefix,
            &self.weight_shape(),
            transposed,
            self.bias,
        )
    }

    /// `y = conv(x, weight) (+ bias)`: `x [B, C_in, (D,) H, W]` → `[B, C_out, (D',) H', W']`.
    pub fn forward<T: Element>(&self, vars: &ParamVars<T>, x: &Var<T>) -> Result<Var<T>> {
        let _scope = autograd::module_scope(&self.prefix);
        let weight = vars.get(&self.weight_name())?;
        let bias = if self.bias {
            Some(vars.get(&self.bias_name())?)
        } else {
            None
        };
        let (s, p) = (self.stride, self.padding);
        let y = match self.kind {
            ConvKind::Conv2d => x.conv2d(weight, bias, &Conv2dParams::uniform(s, p))?,
            ConvKind::Conv3d => x.conv3d(weight, bias, &Conv3dParams::uniform(s, p))?,
            ConvKind::ConvTranspose2d => {
                let params =
                    Conv2dParams::uniform(s, p).with_output_padding([self.output_padding; 2]);
                x.conv_transpose2d(weight, bias, &params)?
            }
            ConvKind::ConvTranspose3d => {
                let params =
                    Conv3dParams::uniform(s, p).with_output_padding([self.output_padding; 3]);
                x.conv_transpose3d(weight, bias, &params)?
            }
        };
        Ok(y)
    }
}
