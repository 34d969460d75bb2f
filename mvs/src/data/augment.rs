//! BlendedMVS training augmentation (SPEC §7.3), drawn independently per
//! view and per sample:
//!
//! 1. Colour jitter on the 8-bit image, brightness and contrast in random
//!    order. Brightness `img · β`, `β ~ U[0.75, 1.25]`; contrast
//!    `μ + γ (img − μ)`, `γ ~ U[0.3, 1.5]`, `μ` = mean grey value (PIL's
//!    `L` conversion, ITU-R 601 in 16-bit fixed point) rounded to an integer.
//!    Each step clips to `[0, 255]` and truncates to 8 bits. (torchvision
//!    `ColorJitter(brightness=0.25, contrast=(0.3, 1.5))` on a PIL image.)
//! 2. Motion blur on the float image (0–255): direction from {horizontal,
//!    vertical, `\`, `/`}, size `κ ∈ {1, 3}` (1 = identity); kernel = ones on
//!    that line × `exp(−((i−c)² + (j−c)²)/(2σ²))`, `σ² = κ²/16`,
//!    `c = (κ−1)/2`, normalised to sum 1; 2-D correlation per channel with
//!    reflect-101 borders (`cv2.filter2D` defaults). Then ÷ 255.
//!
//! The random numbers come from ChaCha8, not from PyTorch's generator: the
//! distributions match the reference, the individual draws do not.

use crate::error::{MvsError, Result};
use rand::Rng;

/// Direction of the motion-blur line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BlurDirection {
    Horizontal,
    Vertical,
    /// Main diagonal `\`.
    Diagonal,
    /// Anti-diagonal `/`.
    AntiDiagonal,
}

/// One view's augmentation draw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Augmentation {
    pub brightness_first: bool,
    /// `β`.
    pub brightness: f64,
    /// `γ`.
    pub contrast: f64,
    pub blur_direction: BlurDirection,
    /// `κ ∈ {1, 3}`.
    pub blur_size: usize,
}

impl Augmentation {
    /// Draws the parameters with the §7.3 distributions.
    pub fn draw(rng: &mut impl Rng) -> Self {
        Augmentation {
            brightness_first: rng.gen_bool(0.5),
            brightness: rng.gen_range(0.75..=1.25),
            contrast: rng.gen_range(0.3..=1.5),
            blur_direction: [
                BlurDirection::Horizontal,
                BlurDirection::Vertical,
                BlurDirection::Diagonal,
                BlurDirection::AntiDiagonal,
            ][rng.gen_range(0..4)],
            blur_size: [1, 3][rng.gen_range(0..2)],
        }
    }

    /// Applies jitter then blur to interleaved 8-bit RGB (`h · w · 3`);
    /// returns the planar `[3, H, W]` image in `[0, 1]`.
    pub fn apply(&self, rgb: &mut [u8], h: usize, w: usize) -> Result<Vec<f32>> {
        if rgb.len() != h * w * 3 || h == 0 || w == 0 {
            return Err(MvsError::invalid(
                "rgb",
                format!("{} bytes for a {h} x {w} RGB image", rgb.len()),
            ));
        }
        if ![1, 3, 5, 7, 9].contains(&self.blur_size) {
            return Err(MvsError::invalid(
                "blur_size",
                format!("need an odd kernel size 1..=9, got {}", self.blur_size),
            ));
        }
        if self.brightness_first {
            brightness(rgb, self.brightness);
            contrast(rgb, self.contrast);
        } else {
            contrast(rgb, self.contrast);
            brightness(rgb, self.brightness);
        }
        let mut planar = vec![0f32; 3 * h * w];
        for (i, px) in rgb.chunks_exact(3).enumerate() {
            for c in 0..3 {
                planar[c * h * w + i] = px[c] as f32;
            }
        }
        let kernel = motion_kernel(self.blur_direction, self.blur_size);
        let mut out = correlate_reflect101(&planar, 3, h, w, &kernel, self.blur_size);
        for v in &mut out {
            *v /= 255.0;
        }
        Ok(out)
    }
}

/// PIL's blend `a + f (b − a)` with truncation and clipping to 8 bits.
fn blend8(a: f64, b: f64, factor: f64) -> u8 {
    (a + factor * (b - a)).trunc().clamp(0.0, 255.0) as u8
}

/// Brightness: blend with black, i.e. `v · β`.
pub fn brightness(rgb: &mut [u8], factor: f64) {
    for v in rgb.iter_mut() {
        *v = blend8(0.0, *v as f64, factor);
    }
}

/// Contrast: blend with the rounded mean grey level.
pub fn contrast(rgb: &mut [u8], factor: f64) {
    let n = (rgb.len() / 3).max(1);
    let grey_sum: u64 = rgb
        .chunks_exact(3)
        .map(|p| (p[0] as u64 * 19595 + p[1] as u64 * 38470 + p[2] as u64 * 7471 + 0x8000) >> 16)
        .sum();
    let mean = (grey_sum as f64 / n as f64 + 0.5).floor();
    for v in rgb.iter_mut() {
        *v = blend8(mean, *v as f64, factor);
    }
}

/// The `κ × κ` kernel (row-major), normalised to sum 1.
pub fn motion_kernel(direction: BlurDirection, size: usize) -> Vec<f64> {
    let c = (size as f64 - 1.0) / 2.0;
    let sigma2 = (size * size) as f64 / 16.0;
    let mut k = vec![0.0; size * size];
    for i in 0..size {
        for j in 0..size {
            let on_line = match direction {
                BlurDirection::Horizontal => i as f64 == c,
                BlurDirection::Vertical => j as f64 == c,
                BlurDirection::Diagonal => i == j,
                BlurDirection::AntiDiagonal => i + j == size - 1,
            };
            if on_line {
                let r2 = (i as f64 - c).powi(2) + (j as f64 - c).powi(2);
                k[i * size + j] = (-r2 / (2.0 * sigma2)).exp();
            }
        }
    }
    let sum: f64 = k.iter().sum();
    k.iter().map(|v| v / sum).collect()
}

/// OpenCV `BORDER_REFLECT_101`: `…, 2, 1 | 0, 1, 2, … n−1 | n−2, …`.
pub fn reflect101(i: isize, n: usize) -> usize {
    if n == 1 {
        return 0;
    }
    let n = n as isize;
    let mut i = i;
    loop {
        if i < 0 {
            i = -i;
        } else if i >= n {
            i = 2 * n - 2 - i;
        } else {
            return i as usize;
        }
    }
}

/// `out[c, y, x] = Σ k[i, j] · img[c, y + i − r, x + j − r]` with reflect-101
/// borders, `r = κ / 2`.
fn correlate_reflect101(
    img: &[f32],
    channels: usize,
    h: usize,
    w: usize,
    k: &[f64],
    size: usize,
) -> Vec<f32> {
    if size == 1 {
        return img.to_vec();
    }
    let r = (size / 2) as isize;
    let mut out = vec![0f32; img.len()];
    for ch in 0..channels {
        let plane = &img[ch * h * w..(ch + 1) * h * w];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0f64;
                for i in 0..size {
                    let sy = reflect101(y as isize + i as isize - r, h);
                    for j in 0..size {
                        let weight = k[i * size + j];
                        if weight != 0.0 {
                            let sx = reflect101(x as isize + j as isize - r, w);
                            acc += weight * plane[sy * w + sx] as f64;
                        }
                    }
                }
                out[ch * h * w + y * w + x] = acc as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_match_spec_weights() {
        let h = motion_kernel(BlurDirection::Horizontal, 3);
        for (got, want) in h[3..6].iter().zip([0.22561, 0.54878, 0.22561]) {
            assert!((got - want).abs() < 1e-5, "{h:?}");
        }
        assert_eq!(h[0] + h[1] + h[2] + h[6] + h[7] + h[8], 0.0);
        let d = motion_kernel(BlurDirection::AntiDiagonal, 3);
        for (got, want) in [d[2], d[4], d[6]].iter().zip([0.12632, 0.74737, 0.12632]) {
            assert!((got - want).abs() < 1e-5, "{d:?}");
        }
        assert_eq!(motion_kernel(BlurDirection::Vertical, 1), vec![1.0]);
    }

    #[test]
    fn reflect101_mirrors_without_repeating_the_edge() {
        let idx: Vec<usize> = (-2..6).map(|i| reflect101(i, 4)).collect();
        assert_eq!(idx, vec![2, 1, 0, 1, 2, 3, 2, 1]);
        assert_eq!(reflect101(-1, 1), 0);
    }

    #[test]
    fn jitter_truncates_and_clips() {
        let mut px = vec![100, 200, 3];
        brightness(&mut px, 1.25);
        assert_eq!(px, vec![125, 250, 3]); // 3.75 truncates to 3
        brightness(&mut px, 1.1);
        assert_eq!(px, vec![137, 255, 3]); // 275 clips
                                           // One grey pixel (50, 50, 50) and one (150, 150, 150): μ = 100.
        let mut img = vec![50, 50, 50, 150, 150, 150];
        contrast(&mut img, 1.5);
        assert_eq!(img, vec![25, 25, 25, 175, 175, 175]);
    }

    #[test]
    fn blur_preserves_constants_and_identity_draw_is_exact() {
        let (h, w) = (4, 5);
        let mut rgb: Vec<u8> = (0..h * w * 3).map(|i| (i * 7 % 256) as u8).collect();
        let original = rgb.clone();
        let identity = Augmentation {
            brightness_first: true,
            brightness: 1.0,
            contrast: 1.0,
            blur_direction: BlurDirection::Diagonal,
            blur_size: 1,
        };
        let out = identity.apply(&mut rgb, h, w).unwrap();
        for (i, px) in original.chunks_exact(3).enumerate() {
            for c in 0..3 {
                assert_eq!(out[c * h * w + i], px[c] as f32 / 255.0);
            }
        }
        let flat = vec![120f32; 3 * h * w];
        let k = motion_kernel(BlurDirection::AntiDiagonal, 3);
        for v in correlate_reflect101(&flat, 3, h, w, &k, 3) {
            assert!((v - 120.0).abs() < 1e-4);
        }
    }
}
