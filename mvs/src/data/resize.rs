//! The three resampling rules of the data pipeline:
//!
//! * [`bilinear_half_pixel`]: test-time image resize (SPEC §8.1), the
//!   `align_corners = False` convention of §5.6 without anti-aliasing
//!   (OpenCV `cv2.resize(…, INTER_LINEAR)` on a float image).
//! * [`nearest_every_nth`]: ground-truth depth and mask downsampling
//!   (§7.2): `src = min(⌊dst · in/out⌋, in − 1)`, no centring, no averaging
//!   (OpenCV `INTER_NEAREST`, NumPy `a[::n]` for integer ratios).
//! * [`crop`]: the DTU centre crop.

use crate::error::{MvsError, Result};
use tensor::Tensor;

/// Source index and weight of the half-pixel bilinear rule along one axis:
/// `src = max(0, (o + 0.5)·in/out − 0.5)`, `i0 = ⌊src⌋`,
/// `i1 = min(i0 + 1, in − 1)`, `λ = src − i0`.
fn half_pixel_taps(input: usize, output: usize) -> Vec<(usize, usize, f32)> {
    let scale = input as f64 / output as f64;
    (0..output)
        .map(|o| {
            let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(input - 1);
            let i1 = (i0 + 1).min(input - 1);
            (i0, i1, (src - i0 as f64) as f32)
        })
        .collect()
}

/// Resizes `[C, H, W]` to `[C, out_h, out_w]` with the half-pixel bilinear
/// rule, separable in x and y. PyTorch: `F.interpolate(x[None], (out_h,
/// out_w), mode="bilinear", align_corners=False, antialias=False)[0]`.
pub fn bilinear_half_pixel(image: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let (c, h, w) = match image.shape() {
        &[c, h, w] if h > 0 && w > 0 => (c, h, w),
        other => {
            return Err(MvsError::invalid(
                "image",
                format!("bilinear resize needs a non-empty [C, H, W] tensor, got {other:?}"),
            ))
        }
    };
    if out_h == 0 || out_w == 0 {
        return Err(MvsError::invalid(
            "size",
            format!("cannot resize to {out_h} x {out_w}"),
        ));
    }
    if (out_h, out_w) == (h, w) {
        return Ok(image.clone());
    }
    let xs = half_pixel_taps(w, out_w);
    let ys = half_pixel_taps(h, out_h);
    let src = image.data();
    let mut out = vec![0f32; c * out_h * out_w];
    for ch in 0..c {
        let plane = &src[ch * h * w..(ch + 1) * h * w];
        for (oy, &(y0, y1, ly)) in ys.iter().enumerate() {
            let row = &mut out[(ch * out_h + oy) * out_w..(ch * out_h + oy + 1) * out_w];
            for (ox, &(x0, x1, lx)) in xs.iter().enumerate() {
                let top = (1.0 - lx) * plane[y0 * w + x0] + lx * plane[y0 * w + x1];
                let bottom = (1.0 - lx) * plane[y1 * w + x0] + lx * plane[y1 * w + x1];
                row[ox] = (1.0 - ly) * top + ly * bottom;
            }
        }
    }
    Ok(Tensor::from_vec(&[c, out_h, out_w], out)?)
}

/// The nearest "every n-th" index map: `src = min(⌊dst · in/out⌋, in − 1)`
/// (`input`, `output` > 0, checked by the caller).
fn nearest_index(input: usize, output: usize, dst: usize) -> usize {
    (dst * input / output).min(input - 1)
}

/// Downsamples (or upsamples) `[H, W]` to `[out_h, out_w]` by the nearest
/// "every n-th" rule (SPEC §7.2). PyTorch/NumPy: `a[::n, ::n]` for integer
/// ratios; OpenCV `cv2.resize(a, (out_w, out_h), interpolation=INTER_NEAREST)`.
pub fn nearest_every_nth(map: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let (h, w) = match map.shape() {
        &[h, w] if h > 0 && w > 0 => (h, w),
        other => {
            return Err(MvsError::invalid(
                "map",
                format!("nearest resize needs a non-empty [H, W] tensor, got {other:?}"),
            ))
        }
    };
    if out_h == 0 || out_w == 0 {
        return Err(MvsError::invalid(
            "size",
            format!("cannot resize to {out_h} x {out_w}"),
        ));
    }
    let src = map.data();
    let cols: Vec<usize> = (0..out_w).map(|x| nearest_index(w, out_w, x)).collect();
    let mut out = Vec::with_capacity(out_h * out_w);
    for y in 0..out_h {
        let sy = nearest_index(h, out_h, y);
        out.extend(cols.iter().map(|&sx| src[sy * w + sx]));
    }
    Ok(Tensor::from_vec(&[out_h, out_w], out)?)
}

/// Rows `top .. top + out_h`, columns `left .. left + out_w` of `[H, W]`.
pub fn crop(map: &Tensor, top: usize, left: usize, out_h: usize, out_w: usize) -> Result<Tensor> {
    let (h, w) = match map.shape() {
        &[h, w] => (h, w),
        other => {
            return Err(MvsError::invalid(
                "map",
                format!("crop needs [H, W], got {other:?}"),
            ))
        }
    };
    if top + out_h > h || left + out_w > w {
        return Err(MvsError::invalid(
            "crop",
            format!(
                "rows {top}..{} x columns {left}..{} exceed a {h} x {w} map",
                top + out_h,
                left + out_w
            ),
        ));
    }
    let src = map.data();
    let mut out = Vec::with_capacity(out_h * out_w);
    for y in top..top + out_h {
        out.extend_from_slice(&src[y * w + left..y * w + left + out_w]);
    }
    Ok(Tensor::from_vec(&[out_h, out_w], out)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_pixel_upsample_matches_hand_values() {
        // [1, 1, 2] -> width 4: src = max(0, (o+0.5)/2 - 0.5) = 0, 0.25, 0.75, 1.25→i0=1
        let t = Tensor::from_vec(&[1, 1, 2], vec![0.0, 4.0]).unwrap();
        let r = bilinear_half_pixel(&t, 1, 4).unwrap();
        assert_eq!(r.data(), &[0.0, 1.0, 3.0, 4.0]);
    }

    #[test]
    fn every_nth_takes_first_of_each_block() {
        let t = Tensor::from_fn(&[4, 6], |i| i as f32);
        let r = nearest_every_nth(&t, 2, 3).unwrap();
        assert_eq!(r.data(), &[0.0, 2.0, 4.0, 12.0, 14.0, 16.0]);
    }
}
