//! Multi-scale solid texture: sums of hashed 3-D value noise.
//!
//! `value(x) = Σ_k a_k · noise(x / λ_k)` with wavelengths `λ_k = λ_0 · 2^k`
//! from about 2.5 px to 80 px at the scene's nominal depth, so every cascade
//! stage (¼, ½, 1 × resolution) sees texture at the scales it matches. The
//! texture is a function of the 3-D point, so every view sees the same
//! colour at the same surface point (Lambertian scene).

use nalgebra::Vector3;

/// A 64-bit integer hash (SplitMix64 finaliser).
fn hash(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Pseudo-random value in `[0, 1)` at integer lattice point `(i, j, k)`.
fn lattice(i: i64, j: i64, k: i64, seed: u64) -> f64 {
    let h = hash(
        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ hash((i as u64).wrapping_mul(0x8CB9_2BA7_2F3D_8DD7))
            ^ hash(
                (j as u64)
                    .wrapping_mul(0xD6E8_FEB8_6659_FD93)
                    .wrapping_add(1),
            )
            ^ hash(
                (k as u64)
                    .wrapping_mul(0xA076_1D64_78BD_642F)
                    .wrapping_add(2),
            ),
    );
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Trilinear value noise with smoothstep weights (C¹), values in `[0, 1]`.
fn value_noise(p: Vector3<f64>, seed: u64) -> f64 {
    let base = p.map(f64::floor);
    let f = p - base;
    let s = f.map(|v| v * v * (3.0 - 2.0 * v));
    let (i, j, k) = (base.x as i64, base.y as i64, base.z as i64);
    let mut acc = 0.0;
    for (di, wi) in [(0, 1.0 - s.x), (1, s.x)] {
        for (dj, wj) in [(0, 1.0 - s.y), (1, s.y)] {
            for (dk, wk) in [(0, 1.0 - s.z), (1, s.z)] {
                acc += wi * wj * wk * lattice(i + di, j + dj, k + dk, seed);
            }
        }
    }
    acc
}

/// A coloured solid texture.
#[derive(Debug, Clone, PartialEq)]
pub struct Texture {
    pub seed: u64,
    /// Finest wavelength in scene units.
    pub finest: f64,
    /// Number of octaves (wavelength doubles each time).
    pub octaves: usize,
    /// Base colour (each channel in `(0, 1]`).
    pub tint: [f64; 3],
}

impl Texture {
    /// Albedo RGB in `[0, 1]` at world point `p`.
    pub fn albedo(&self, p: &Vector3<f64>) -> [f64; 3] {
        // Luminance: equal weight per octave (a flat spectrum over the band);
        // the sum of K centred noises is divided by √K to keep its spread.
        let mut dev = 0.0;
        for k in 0..self.octaves {
            let lambda = self.finest * (1u64 << k) as f64;
            dev += value_noise(p / lambda, self.seed.wrapping_add(k as u64)) - 0.5;
        }
        let contrast = 1.3 * dev / (self.octaves.max(1) as f64).sqrt();
        let mut rgb = [0.0; 3];
        for (c, out) in rgb.iter_mut().enumerate() {
            // A coarse per-channel variation so colours, not only brightness, vary.
            let lambda = self.finest * (1u64 << (self.octaves.saturating_sub(2))) as f64;
            let chroma = value_noise(p / lambda, self.seed.wrapping_add(1000 + c as u64)) - 0.5;
            *out = (self.tint[c] * (0.5 + contrast) + 0.2 * chroma).clamp(0.0, 1.0);
        }
        rgb
    }
}
