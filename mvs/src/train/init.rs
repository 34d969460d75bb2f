//! Initial weights from a safetensors file, with the policy for starting a
//! model of another view count (SPEC §7.3's shape conflict).
//!
//! Under late aggregation `cost_regularization.{s}.conv0.conv.weight` has
//! shape `(8, N_t − 1, 3, 3, 3)`: one input channel per source view. The
//! DTU model has `N_t = 5` (4 channels), the BlendedMVS fine-tune `N_t = 9`
//! (8 channels), so strict loading fails. Policy (documented, the authors'
//! choice is unknown): every other tensor loads strictly; each of the three
//! `conv0` weights is **tiled over the source channels and rescaled**,
//!
//! ```text
//! W_new[o, j, …] = W_old[o, j mod C_old, …] · C_old / C_new      (C = N_t − 1)
//! ```
//!
//! so a cost volume whose sources all agree (every channel equal) gives the
//! same `conv0` response as before, and each source keeps a learned filter
//! (sources are shuffled in training, so their order carries no meaning).

use std::path::Path;

use layers::{Array, ArrayData};

use crate::error::{MvsError, Result};
use crate::model::LamvsNet;

/// `true` for the names whose input-channel count depends on `N_t`.
pub fn is_view_dependent(name: &str) -> bool {
    name.starts_with("cost_regularization.") && name.ends_with(".conv0.conv.weight")
}

/// Tiles `old` `(O, C_old, k…)` to `(O, C_new, k…)` by the policy above.
pub fn adapt_conv0(old: &Array, new_shape: &[usize]) -> Result<Array> {
    let ArrayData::F32(data) = &old.data else {
        return Err(MvsError::invalid("init", "conv0 weights must be float32"));
    };
    let s = &old.shape;
    if s.len() != new_shape.len() || s.len() < 2 || s[0] != new_shape[0] || s[2..] != new_shape[2..]
    {
        return Err(MvsError::invalid(
            "init",
            format!("cannot adapt a conv0 weight {s:?} to {new_shape:?}: only the input channels may differ"),
        ));
    }
    let (o, c_old, c_new) = (s[0], s[1], new_shape[1]);
    let k: usize = s[2..].iter().product();
    let scale = c_old as f32 / c_new as f32;
    let mut out = Vec::with_capacity(o * c_new * k);
    for oi in 0..o {
        for j in 0..c_new {
            let src = (oi * c_old + j % c_old) * k;
            out.extend(data[src..src + k].iter().map(|&v| v * scale));
        }
    }
    Ok(Array::new(new_shape, ArrayData::F32(out))?)
}

/// Loads `path` into `net`: strictly, except the `conv0` weights of another
/// view count, which are adapted by [`adapt_conv0`]. Returns the names adapted.
pub fn load_init(net: &mut LamvsNet, path: &Path) -> Result<Vec<String>> {
    let file = layers::safetensors::read(path)?;
    let mut adapted = Vec::new();
    let mut tensors = Vec::with_capacity(file.tensors.len());
    for (name, array) in file.tensors {
        let target = net.params().get(&name).map(|e| e.value().shape().to_vec());
        match target {
            Some(shape) if is_view_dependent(&name) && shape != array.shape => {
                tensors.push((name.clone(), adapt_conv0(&array, &shape)?));
                adapted.push(name);
            }
            _ => tensors.push((name, array)),
        }
    }
    net.params_mut()
        .load_arrays(&tensors)
        .map_err(|e| MvsError::dataset(path, e.to_string()))?;
    Ok(adapted)
}
