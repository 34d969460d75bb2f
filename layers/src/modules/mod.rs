//! Layer modules: the building blocks of the LAMVSNet network, each knowing
//! its PyTorch `state_dict` sub-names.
//!
//! A module is its shape (channels, kernel, stride, as named options) plus
//! the [`ParamId`](crate::ParamId)s of its entries; the tensors live in a
//! [`Params`](crate::Params). Two steps:
//!
//! 1. construction, `Conv::new(&mut params, &mut init, prefix, config)`,
//!    registers the module's entries under `prefix` with PyTorch's default
//!    initialisation, in PyTorch's registration order, and keeps their ids
//!    (the only time a module deals with names);
//! 2. `forward(&mut vars, &x, mode)` runs it on a [`ParamVars`], the per-pass
//!    view of the parameters as autograd values (leaves when training,
//!    constants at inference), addressed by id.
//!
//! | module | PyTorch | sub-names |
//! |---|---|---|
//! | [`Conv`] with [`ConvConfig::conv2d`] / [`ConvConfig::conv3d`] | `nn.Conv2d` / `nn.Conv3d` | `weight`, `bias` (optional) |
//! | [`Conv`] with [`ConvConfig::conv_transpose3d`] | `nn.ConvTranspose3d` | `weight` `[C_in, C_out, k, k, k]`, `bias` |
//! | [`BatchNorm`] | `nn.BatchNorm2d` / `nn.BatchNorm3d` | `weight`, `bias`, `running_mean`, `running_var`, `num_batches_tracked` |
//! | [`ConvBnRelu`] (CBR2d, CBR3d, DBR3d) | `conv → bn → relu` | `conv.*`, `bn.*` |
//!
//! [`Mode`] is explicit: batch norm normalises with batch statistics and
//! updates its running statistics in [`Mode::Train`], and uses the running
//! statistics in [`Mode::Eval`] (PyTorch `module.train()` / `module.eval()`).

mod batch_norm;
mod block;
mod conv;
mod param_vars;

pub use batch_norm::BatchNorm;
pub use block::ConvBnRelu;
pub use conv::{Conv, ConvConfig, ConvKind};
pub use param_vars::ParamVars;

/// Train or eval behaviour of the layers that differ (batch norm).
/// PyTorch: `module.train()` / `module.eval()`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Mode {
    /// Batch statistics; running statistics updated.
    Train,
    /// Running statistics; nothing updated.
    Eval,
}

/// `"{prefix}.{name}"`, or `name` alone for an empty prefix.
pub(crate) fn join(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}
