//! Per-view camera response: exposure, white balance, gamma, blur and
//! sensor noise, so views of one scene differ photometrically as real
//! photographs do (and the network cannot rely on exact colour constancy).
//!
//! For a rendered linear value `x` of channel `c`:
//! `y = clamp(gain · wb_c · x, 0, 1)^γ`, then a separable Gaussian blur
//! of standard deviation `blur` pixels (radius `⌈2.5 σ⌉`, edge-clamped),
//! then `round(255 y + n)` with Gaussian noise `n ~ N(0, noise²)` in 8-bit
//! levels. With amplitude `a` the parameters are drawn per view as
//! `gain = e^{U(−0.3, 0.3)·a}`, `wb_c = e^{U(−0.08, 0.08)·a}`,
//! `γ = e^{U(−0.12, 0.12)·a}`, `blur = U(0, 0.9)·a` pixels with
//! probability ½ (else 0). `a = 0` is the identity (the original generator).

use super::write::quantise;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One view's camera response.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Response {
    pub gain: f64,
    pub white_balance: [f64; 3],
    pub gamma: f64,
    /// Gaussian blur σ in pixels (0 = none).
    pub blur: f64,
}

impl Response {
    /// The identity response.
    pub const IDENTITY: Response = Response {
        gain: 1.0,
        white_balance: [1.0; 3],
        gamma: 1.0,
        blur: 0.0,
    };

    /// The response of view `view` for amplitude `amplitude` under `seed`.
    pub fn draw(seed: u64, view: usize, amplitude: f64) -> Response {
        if amplitude <= 0.0 {
            return Response::IDENTITY;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xF070_0000_0000_0000 ^ view as u64);
        let a = amplitude;
        let mut e = |r: f64| (rng.gen_range(-r..r) * a).exp();
        let gain = e(0.3);
        let white_balance = [e(0.08), e(0.08), e(0.08)];
        let gamma = e(0.12);
        let blur = if rng.gen_bool(0.5) {
            rng.gen_range(0.0..0.9) * a
        } else {
            0.0
        };
        Response {
            gain,
            white_balance,
            gamma,
            blur,
        }
    }

    /// Applies the response to interleaved RGB `rgb` (`h · w · 3`, linear
    /// `[0, 1]`) and quantises to 8 bits with noise σ `noise` levels.
    pub fn apply(
        &self,
        rgb: &[f64],
        height: usize,
        width: usize,
        noise: f64,
        seed: u64,
    ) -> Vec<u8> {
        if *self == Response::IDENTITY {
            return quantise(rgb, noise, seed);
        }
        let mut y: Vec<f64> = rgb
            .iter()
            .enumerate()
            .map(|(i, &x)| {
                (self.gain * self.white_balance[i % 3] * x)
                    .clamp(0.0, 1.0)
                    .powf(self.gamma)
            })
            .collect();
        if self.blur > 0.05 {
            blur(&mut y, height, width, self.blur);
        }
        quantise(&y, noise, seed)
    }
}

/// Separable Gaussian blur of interleaved RGB in place.
fn blur(img: &mut [f64], height: usize, width: usize, sigma: f64) {
    let r = (2.5 * sigma).ceil() as i64;
    let taps: Vec<f64> = (-r..=r)
        .map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f64 = taps.iter().sum();
    let taps: Vec<f64> = taps.iter().map(|t| t / sum).collect();
    let mut tmp = vec![0.0; img.len()];
    for y in 0..height {
        for x in 0..width {
            for c in 0..3 {
                let mut acc = 0.0;
                for (i, t) in taps.iter().enumerate() {
                    let xx = (x as i64 + i as i64 - r).clamp(0, width as i64 - 1) as usize;
                    acc += t * img[(y * width + xx) * 3 + c];
                }
                tmp[(y * width + x) * 3 + c] = acc;
            }
        }
    }
    for y in 0..height {
        for x in 0..width {
            for c in 0..3 {
                let mut acc = 0.0;
                for (i, t) in taps.iter().enumerate() {
                    let yy = (y as i64 + i as i64 - r).clamp(0, height as i64 - 1) as usize;
                    acc += t * tmp[(yy * width + x) * 3 + c];
                }
                img[(y * width + x) * 3 + c] = acc;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_amplitude_is_identity_and_blur_keeps_constants() {
        assert_eq!(Response::draw(3, 1, 0.0), Response::IDENTITY);
        let r = Response::draw(3, 1, 1.0);
        assert_eq!(r, Response::draw(3, 1, 1.0));
        assert_ne!(r, Response::draw(3, 2, 1.0));
        let mut img = vec![0.25; 6 * 5 * 3];
        blur(&mut img, 6, 5, 1.2);
        assert!(img.iter().all(|v| (v - 0.25).abs() < 1e-12));
        let rgb = vec![0.5; 4 * 4 * 3];
        let id = Response::IDENTITY.apply(&rgb, 4, 4, 0.0, 0);
        assert!(id.iter().all(|&v| v == 128));
    }
}
