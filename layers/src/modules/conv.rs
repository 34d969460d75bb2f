//! [`Conv`]: 2-D / 3-D convolution and transposed convolution with square
//! kernels and the same stride and padding on every spatial dimension,
//! configured by named options ([`ConvConfig`]).

use autograd::Var;
use tensor::ops::conv::{Conv2dParams, Conv3dParams};
use tensor::Element;

use super::{join, ParamVars};
use crate::error::{LayersError, Result};
use crate::init::Init;
use crate::params::{ParamId, Params};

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

/// The shape of a convolution layer, with PyTorch's defaults for the
/// options: stride 1, padding 0, output padding 0, with bias. Built like
/// `nn.Conv3d(16, 8, 3, stride=2, padding=1, bias=False)`:
///
/// ```
/// # use layers::modules::ConvConfig;
/// let c = ConvConfig::conv3d(16, 8, 3).stride(2).padding(1).bias(false);
/// assert_eq!(c.weight_shape(), [8, 16, 3, 3, 3]);
/// ```
///
/// Output size per spatial dim of input length `n`: convolution
/// `⌊(n + 2p − k)/s⌋ + 1`; transposed `(n − 1)s − 2p + k + output_padding`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvConfig {
    pub kind: ConvKind,
    pub in_channels: usize,
    pub out_channels: usize,
    /// Kernel size on every spatial dim.
    pub kernel: usize,
    /// Default 1.
    pub stride: usize,
    /// Zero padding on both sides of every spatial dim. Default 0.
    pub padding: usize,
    /// Transposed only: extra output samples at the high end (`< stride`). Default 0.
    pub output_padding: usize,
    /// A learned bias per output channel. Default `true` (PyTorch's default).
    pub bias: bool,
}

impl ConvConfig {
    fn of(kind: ConvKind, in_channels: usize, out_channels: usize, kernel: usize) -> Self {
        ConvConfig {
            kind,
            in_channels,
            out_channels,
            kernel,
            stride: 1,
            padding: 0,
            output_padding: 0,
            bias: true,
        }
    }

    /// `nn.Conv2d(cin, cout, kernel)`.
    pub fn conv2d(cin: usize, cout: usize, kernel: usize) -> Self {
        Self::of(ConvKind::Conv2d, cin, cout, kernel)
    }

    /// `nn.Conv3d(cin, cout, kernel)`.
    pub fn conv3d(cin: usize, cout: usize, kernel: usize) -> Self {
        Self::of(ConvKind::Conv3d, cin, cout, kernel)
    }

    /// `nn.ConvTranspose2d(cin, cout, kernel)`.
    pub fn conv_transpose2d(cin: usize, cout: usize, kernel: usize) -> Self {
        Self::of(ConvKind::ConvTranspose2d, cin, cout, kernel)
    }

    /// `nn.ConvTranspose3d(cin, cout, kernel)`.
    pub fn conv_transpose3d(cin: usize, cout: usize, kernel: usize) -> Self {
        Self::of(ConvKind::ConvTranspose3d, cin, cout, kernel)
    }

    /// `stride=`.
    pub fn stride(self, stride: usize) -> Self {
        ConvConfig { stride, ..self }
    }

    /// `padding=`.
    pub fn padding(self, padding: usize) -> Self {
        ConvConfig { padding, ..self }
    }

    /// `output_padding=` (transposed convolutions).
    pub fn output_padding(self, output_padding: usize) -> Self {
        ConvConfig {
            output_padding,
            ..self
        }
    }

    /// `bias=`.
    pub fn bias(self, bias: bool) -> Self {
        ConvConfig { bias, ..self }
    }

    /// `true` for the transposed kinds.
    pub fn is_transposed(&self) -> bool {
        matches!(
            self.kind,
            ConvKind::ConvTranspose2d | ConvKind::ConvTranspose3d
        )
    }

    /// The weight shape as PyTorch stores it.
    pub fn weight_shape(&self) -> Vec<usize> {
        let k = self.kernel;
        let (cin, cout) = (self.in_channels, self.out_channels);
        match self.kind {
            ConvKind::Conv2d => vec![cout, cin, k, k],
            ConvKind::Conv3d => vec![cout, cin, k, k, k],
            ConvKind::ConvTranspose2d => vec![cin, cout, k, k],
            ConvKind::ConvTranspose3d => vec![cin, cout, k, k, k],
        }
    }

    /// Number of trainable scalars (weight and bias).
    pub fn num_parameters(&self) -> usize {
        self.weight_shape().iter().product::<usize>()
            + if self.bias { self.out_channels } else { 0 }
    }
}

/// A convolution layer registered in a [`Params`]: `{prefix}.weight` and,
/// with a bias, `{prefix}.bias`, held by their [`ParamId`]s.
///
/// PyTorch: `nn.Conv2d(cin, cout, k, stride, padding, bias=bias)`,
/// `nn.Conv3d(...)`, `nn.ConvTranspose2d/3d(cin, cout, k, stride, padding,
/// output_padding, bias=bias)` (dilation 1, groups 1, zero padding).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Conv {
    config: ConvConfig,
    /// `{prefix}`, the audit scope of its forward.
    pub(crate) prefix: String,
    weight: ParamId,
    bias: Option<ParamId>,
}

impl Conv {
    /// Registers `{prefix}.weight` (and `{prefix}.bias`) in `params` with
    /// PyTorch's default init (SPEC §3.6) drawn from `init`, and keeps their ids.
    pub fn new<T: Element>(
        params: &mut Params<T>,
        init: &mut Init,
        prefix: &str,
        config: ConvConfig,
    ) -> Result<Self> {
        let c = &config;
        if c.in_channels == 0 || c.out_channels == 0 || c.kernel == 0 || c.stride == 0 {
            return Err(LayersError::InvalidArgument {
                op: "Conv::new",
                message: format!(
                    "{prefix}: channels, kernel and stride must be positive: {config:?}"
                ),
            });
        }
        init.add_conv(params, prefix, &c.weight_shape(), c.is_transposed(), c.bias)?;
        let id = |sub: &str| {
            let name = join(prefix, sub);
            params.id(&name).ok_or(LayersError::UnknownName {
                op: "Conv::new",
                name,
            })
        };
        Ok(Conv {
            weight: id("weight")?,
            bias: if c.bias { Some(id("bias")?) } else { None },
            prefix: prefix.to_string(),
            config,
        })
    }

    /// The layer's shape and options.
    pub fn config(&self) -> &ConvConfig {
        &self.config
    }

    /// `{prefix}`: the layer's name in the state dict.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The id of `{prefix}.weight`.
    pub fn weight(&self) -> ParamId {
        self.weight
    }

    /// The id of `{prefix}.bias`, if the layer has one.
    pub fn bias(&self) -> Option<ParamId> {
        self.bias
    }

    /// Number of trainable scalars (weight and bias).
    pub fn num_parameters(&self) -> usize {
        self.config.num_parameters()
    }

    /// `y = conv(x, weight) (+ bias)`: `x [B, C_in, (D,) H, W]` → `[B, C_out, (D',) H', W']`.
    pub fn forward<T: Element>(&self, vars: &ParamVars<T>, x: &Var<T>) -> Result<Var<T>> {
        let _scope = autograd::module_scope(&self.prefix);
        let weight = vars.get(self.weight)?;
        let bias = self.bias.map(|id| vars.get(id)).transpose()?;
        let c = &self.config;
        let (s, p) = (c.stride, c.padding);
        let y = match c.kind {
            ConvKind::Conv2d => x.conv2d(weight, bias, &Conv2dParams::uniform(s, p))?,
            ConvKind::Conv3d => x.conv3d(weight, bias, &Conv3dParams::uniform(s, p))?,
            ConvKind::ConvTranspose2d => {
                let params = Conv2dParams::uniform(s, p).with_output_padding([c.output_padding; 2]);
                x.conv_transpose2d(weight, bias, &params)?
            }
            ConvKind::ConvTranspose3d => {
                let params = Conv3dParams::uniform(s, p).with_output_padding([c.output_padding; 3]);
                x.conv_transpose3d(weight, bias, &params)?
            }
        };
        Ok(y)
    }
}
