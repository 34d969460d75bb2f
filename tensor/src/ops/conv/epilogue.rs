//! [`Epilogue`]: what a convolution kernel applies to each output value as it
//! stores it, so that bias and ReLU cost no extra pass over the output.

use crate::element::Element;
use crate::ops::elementwise::relu;

/// The per-output-channel bias and the optional ReLU a convolution applies
/// when it stores its result:
///
/// ```text
/// y[b, o, ·] = max(conv(x, w)[b, o, ·] + bias[o], 0)    with `relu`
/// y[b, o, ·] =     conv(x, w)[b, o, ·] + bias[o]        without
/// ```
///
/// (no bias: `bias[o] = 0`). The bias is added once to the finished sum,
/// exactly as a separate `y + bias` pass would, so a plain convolution with a
/// bias rounds the same with or without this fusion; the ReLU is exact. It is
/// applied while the values are still in registers (the AVX-512 direct
/// kernel) or in cache (after each GEMM tile, after each col2im plane).
///
/// In eval mode a `conv → BatchNorm → ReLU` block is one convolution with the
/// BN folded into its weight and bias and this epilogue
/// (`layers::modules::ConvBnRelu`). PyTorch equivalent:
/// `F.relu(F.conv3d(x, w, bias, …))`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Epilogue<'a, T> {
    /// `bias [C_out]` added to every value of output channel `o`.
    pub bias: Option<&'a [T]>,
    /// Clamp below at zero after the bias.
    pub relu: bool,
}

impl<T> Default for Epilogue<'_, T> {
    fn default() -> Self {
        Epilogue {
            bias: None,
            relu: false,
        }
    }
}

impl<'a, T: Element> Epilogue<'a, T> {
    /// Nothing: the bare convolution.
    pub fn none() -> Self {
        Self::default()
    }

    /// `conv + bias` (no ReLU).
    pub fn bias(bias: Option<&'a [T]>) -> Self {
        Epilogue { bias, relu: false }
    }

    /// `true` if storing needs no work.
    pub(super) fn is_identity(&self) -> bool {
        self.bias.is_none() && !self.relu
    }

    /// The bias of output channel `o` (zero without one).
    #[inline]
    pub(super) fn bias_of(&self, o: usize) -> T {
        self.bias.map_or(T::zero(), |b| b[o])
    }

    /// Applies the epilogue to values of output channel `o`, in place.
    #[inline]
    pub(super) fn apply(&self, o: usize, values: &mut [T]) {
        if self.is_identity() {
            return;
        }
        let b = self.bias_of(o);
        match (self.bias.is_some(), self.relu) {
            (true, true) => values.iter_mut().for_each(|v| *v = relu(*v + b)),
            (true, false) => values.iter_mut().for_each(|v| *v += b),
            (false, true) => values.iter_mut().for_each(|v| *v = relu(*v)),
            (false, false) => {}
        }
    }
}

/// [`relu`] on 16 lanes: `max(v, 0)` (−0 → +0, as `vmaxps` with the zero
/// second gives), then the NaN lanes put back.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) unsafe fn relu_m512(v: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(v, v);
    _mm512_mask_mov_ps(_mm512_max_ps(v, _mm512_setzero_ps()), nan, v)
}

/// [`relu`] on 8 lanes (AVX2), as [`relu_m512`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(super) unsafe fn relu_m256(v: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let nan = _mm256_cmp_ps::<_CMP_UNORD_Q>(v, v);
    _mm256_blendv_ps(_mm256_max_ps(v, _mm256_setzero_ps()), v, nan)
}
