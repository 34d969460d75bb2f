//! PyTorch's default initialisation (SPEC §3.6), seeded and reproducible.
//!
//! * Conv / ConvTranspose weights: `kaiming_uniform_(w, a=√5)`, which is
//!   `U(−1/√fan_in, +1/√fan_in)` with `fan_in = w.shape[1] · prod(kernel)`.
//!   For a convolution (`[C_out, C_in, k…]`) that is `C_in · k^dims`; for a
//!   transposed convolution (`[C_in, C_out, k…]`) PyTorch uses the same
//!   formula, so `fan_in = C_out · k^dims`.
//! * Biases: `U(−1/√fan_in, +1/√fan_in)` with the weight's `fan_in`.
//! * BatchNorm: γ = 1, β = 0, running mean 0, running variance 1,
//!   `num_batches_tracked` = 0 (int64).
//!
//! The random stream is ChaCha8 seeded with a `u64`: the same seed gives
//! bit-identical tensors on every platform and run. It does **not**
//! reproduce `torch.manual_seed`'s stream (a Mersenne-Twister/Philox
//! implementation detail of PyTorch); only the distributions match. To run
//! with PyTorch's exact numbers, load its weights (safetensors).

use rand::RngCore;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tensor::{Element, Tensor};

use crate::error::{LayersError, Result};
use crate::params::{IntTensor, Params};

/// Seeded source of initial values.
#[derive(Debug, Clone)]
pub struct Init {
    rng: ChaCha8Rng,
}

impl Init {
    /// A generator whose whole stream is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        Init {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// A uniform double in `[0, 1)` from the top 53 bits of one `u64` (spelled
    /// out here so the stream does not depend on `rand`'s distribution code).
    fn unit(&mut self) -> f64 {
        (self.rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// `U(−bound, bound)` (PyTorch `tensor.uniform_(-bound, bound)`): drawn in
    /// `f64`, then rounded to `T`.
    pub fn uniform<T: Element>(&mut self, shape: &[usize], bound: f64) -> Tensor<T> {
        Tensor::from_fn(shape, |_| T::of((2.0 * self.unit() - 1.0) * bound))
    }

    /// A convolution or transposed-convolution weight with PyTorch's default
    /// bound `1/√fan_in`, `fan_in = shape[1] · prod(shape[2..])`.
    pub fn conv_weight<T: Element>(&mut self, shape: &[usize]) -> Result<Tensor<T>> {
        let bound = 1.0 / (fan_in("Init::conv_weight", shape)? as f64).sqrt();
        Ok(self.uniform(shape, bound))
    }

    /// A convolution bias of `len` values for a weight of `weight_shape`
    /// (bound `1/√fan_in` of that weight).
    pub fn conv_bias<T: Element>(
        &mut self,
        weight_shape: &[usize],
        len: usize,
    ) -> Result<Tensor<T>> {
        let bound = 1.0 / (fan_in("Init::conv_bias", weight_shape)? as f64).sqrt();
        Ok(self.uniform(&[len], bound))
    }

    /// Registers `{prefix}.weight` (and `{prefix}.bias` if `bias`) of a
    /// Conv{2,3}d with weight `[C_out, C_in, k…]` or a ConvTranspose{2,3}d
    /// with weight `[C_in, C_out, k…]`, in PyTorch's order (weight, bias).
    /// The bias length is the number of output channels: `shape[0]` for a
    /// convolution, `shape[1]` for a transposed one.
    pub fn add_conv<T: Element>(
        &mut self,
        params: &mut Params<T>,
        prefix: &str,
        weight_shape: &[usize],
        transposed: bool,
        bias: bool,
    ) -> Result<()> {
        let weight = self.conv_weight(weight_shape)?;
        params.add_parameter(&format!("{prefix}.weight"), weight)?;
        if bias {
            let out_channels = weight_shape[usize::from(transposed)];
            let b = self.conv_bias(weight_shape, out_channels)?;
            params.add_parameter(&format!("{prefix}.bias"), b)?;
        }
        Ok(())
    }
}

/// PyTorch's `_calculate_fan_in_and_fan_out(w)[0]`: `shape[1] · prod(shape[2..])`.
pub fn fan_in(op: &'static str, weight_shape: &[usize]) -> Result<usize> {
    if weight_shape.len() < 2 || weight_shape.contains(&0) {
        return Err(LayersError::InvalidArgument {
            op,
            message: format!(
                "a conv weight needs rank >= 2 and no zero-sized axis, got shape {weight_shape:?}"
            ),
        });
    }
    Ok(weight_shape[1..].iter().product())
}

/// Registers the five entries of a BatchNorm{2,3}d over `channels` channels
/// in PyTorch's state_dict order: `{prefix}.weight` (γ = 1), `.bias`
/// (β = 0), `.running_mean` (0), `.running_var` (1), `.num_batches_tracked`
/// (int64 0).
pub fn add_batch_norm<T: Element>(
    params: &mut Params<T>,
    prefix: &str,
    channels: usize,
) -> Result<()> {
    params.add_parameter(&format!("{prefix}.weight"), Tensor::ones(&[channels]))?;
    params.add_parameter(&format!("{prefix}.bias"), Tensor::zeros(&[channels]))?;
    params.add_buffer(
        &format!("{prefix}.running_mean"),
        Tensor::zeros(&[channels]),
    )?;
    params.add_buffer(&format!("{prefix}.running_var"), Tensor::ones(&[channels]))?;
    params.add_int_buffer(
        &format!("{prefix}.num_batches_tracked"),
        IntTensor::scalar(0),
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_bits_other_seed_other_values() {
        let a: Tensor<f32> = Init::new(7).conv_weight(&[8, 3, 3, 3]).unwrap();
        let b: Tensor<f32> = Init::new(7).conv_weight(&[8, 3, 3, 3]).unwrap();
        let c: Tensor<f32> = Init::new(8).conv_weight(&[8, 3, 3, 3]).unwrap();
        let bits = |t: &Tensor<f32>| t.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a), bits(&b));
        assert_ne!(bits(&a), bits(&c));
    }

    #[test]
    fn bounds_follow_pytorch_fan_in() {
        // feature.conv1.0: [16, 8, 5, 5] -> 1/sqrt(200).
        let w: Tensor<f64> = Init::new(1).conv_weight(&[16, 8, 5, 5]).unwrap();
        let bound = 1.0 / 200f64.sqrt();
        let max = w.data().iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(
            max <= bound && max > 0.95 * bound,
            "max {max}, bound {bound}"
        );
        // Roughly uniform: mean near 0, variance near bound²/3.
        let n = w.numel() as f64;
        let mean = w.data().iter().sum::<f64>() / n;
        let var = w.data().iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 0.05 * bound);
        assert!((var / (bound * bound / 3.0) - 1.0).abs() < 0.1, "var {var}");
        // conv7 (transposed, [64, 32, 3, 3, 3]): fan_in = 32 * 27.
        assert_eq!(fan_in("t", &[64, 32, 3, 3, 3]).unwrap(), 864);
        assert!(fan_in("t", &[4]).is_err());
    }

    #[test]
    fn conv_and_bn_entries_are_named_and_ordered_like_pytorch() {
        let mut p = Params::<f32>::new();
        let mut init = Init::new(0);
        init.add_conv(&mut p, "feature.inner1", &[32, 16, 1, 1], false, true)
            .unwrap();
        init.add_conv(&mut p, "up.conv", &[64, 32, 3, 3, 3], true, true)
            .unwrap();
        add_batch_norm(&mut p, "up.bn", 32).unwrap();
        let names: Vec<_> = p.names().collect();
        assert_eq!(
            names,
            [
                "feature.inner1.weight",
                "feature.inner1.bias",
                "up.conv.weight",
                "up.conv.bias",
                "up.bn.weight",
                "up.bn.bias",
                "up.bn.running_mean",
                "up.bn.running_var",
                "up.bn.num_batches_tracked"
            ]
        );
        let bias = p.tensor("feature.inner1.bias").unwrap();
        assert_eq!(bias.shape(), &[32]);
        assert!(bias.data().iter().all(|v| v.abs() <= 0.25));
        assert_eq!(p.tensor("up.conv.bias").unwrap().shape(), &[32]);
        assert_eq!(p.tensor("up.bn.running_var").unwrap().data(), &[1.0; 32]);
        assert_eq!(p.counter("up.bn.num_batches_tracked").unwrap(), 0);
    }
}
