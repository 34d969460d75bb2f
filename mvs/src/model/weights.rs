//! Weight files: safetensors with the official state_dict names (stages are
//! 0-based in the names, `cost_regularization.0` = stage 1).

use std::collections::BTreeMap;
use std::path::Path;

use layers::Params;
use tensor::Element;

use crate::error::Result;

/// Strictly loads `path` into `params` (PyTorch `load_state_dict(...,
/// strict=True)`): every missing, unexpected or mis-shaped tensor is listed
/// in the error by name; on error nothing changes. float32 files load into
/// either precision; `num_batches_tracked` must be an integer tensor.
pub fn load_weights<T: Element>(params: &mut Params<T>, path: impl AsRef<Path>) -> Result<()> {
    Ok(layers::safetensors::load_params(params, path)?)
}

/// Writes every parameter and buffer under its name, in state_dict order
/// (`safetensors.torch.load_file` + `load_state_dict(strict=True)` reads it).
pub fn save_weights<T: Element>(params: &Params<T>, path: impl AsRef<Path>) -> Result<()> {
    let mut metadata = BTreeMap::new();
    metadata.insert("format".to_string(), "pt".to_string());
    Ok(layers::safetensors::save_params(params, path, &metadata)?)
}

/// `(name, shape, dtype)` of every entry, in state_dict order.
pub fn state_dict_layout<T: Element>(
    params: &Params<T>,
) -> Vec<(String, Vec<usize>, &'static str)> {
    params
        .iter()
        .map(|(n, e)| (n.to_string(), e.value().shape().to_vec(), e.value().dtype()))
        .collect()
}

/// The I/O name of 0-based stage `s`: `"stage1"` … `"stage3"`.
pub fn stage_key(s: usize) -> String {
    format!("stage{}", s + 1)
}
