//! Multi-scale solid texture: sums of hashed 3-D value noise.
//!
//! `value(x) = Σ_k a_k · noise(x / λ_k)` with wavelengths `λ_k = λ_0 · 2^k`
//! from about 2.5 px to 80 px at the scene's nominal depth, so every cascade
//! stage (¼, ½, 1 × resolution) sees texture at the scales it matches. The
//! texture is a function of the 3-D point, so every view sees the same
//! colour at the same surface point (Lambertian scene).
//!
//! Natural-image textures: a few public-domain / CC0 photographs
//! (`mvs/assets/textures/`, provenance and licences in its README) are
//! embedded in the binary and mapped by a triplanar projection: the three
//! axis-aligned planar projections of the point, blended with weights
//! `|n_k|⁴ / Σ|n_j|⁴` of the geometric normal — again a function of the
//! surface point alone, so every view sees the same colour there.

use crate::io::image::parse_rgb;
use nalgebra::Vector3;
use std::path::Path;
use std::sync::OnceLock;

/// The embedded photographs: `(file name, encoded bytes)`.
pub const PHOTOS: [(&str, &[u8]); 7] = [
    (
        "brick.png",
        include_bytes!("../../assets/textures/brick.png"),
    ),
    (
        "grass.png",
        include_bytes!("../../assets/textures/grass.png"),
    ),
    (
        "gravel.png",
        include_bytes!("../../assets/textures/gravel.png"),
    ),
    (
        "coffee.jpg",
        include_bytes!("../../assets/textures/coffee.jpg"),
    ),
    (
        "chelsea.jpg",
        include_bytes!("../../assets/textures/chelsea.jpg"),
    ),
    (
        "rocket.jpg",
        include_bytes!("../../assets/textures/rocket.jpg"),
    ),
    (
        "astronaut.jpg",
        include_bytes!("../../assets/textures/astronaut.jpg"),
    ),
];

/// A decoded photograph: planar RGB `[3, h, w]` in `[0, 1]`.
#[derive(Debug)]
pub struct Photo {
    pub height: usize,
    pub width: usize,
    pub data: Vec<f32>,
}

impl Photo {
    /// Bilinear sample at texel coordinates `(x, y)`, wrapping (tiling).
    fn sample(&self, x: f64, y: f64) -> [f64; 3] {
        let (h, w) = (self.height as i64, self.width as i64);
        let (fx, fy) = (x.floor(), y.floor());
        let (ax, ay) = (x - fx, y - fy);
        let (x0, y0) = (fx as i64, fy as i64);
        let mut out = [0.0; 3];
        for (dy, wy) in [(0, 1.0 - ay), (1, ay)] {
            for (dx, wx) in [(0, 1.0 - ax), (1, ax)] {
                let xi = (x0 + dx).rem_euclid(w) as usize;
                let yi = (y0 + dy).rem_euclid(h) as usize;
                for (c, o) in out.iter_mut().enumerate() {
                    let v = self.data[(c * self.height + yi) * self.width + xi] as f64;
                    *o += wx * wy * v;
                }
            }
        }
        out
    }
}

/// The decoded [`PHOTOS`] (decoded once, on first use).
pub fn photos() -> &'static [Photo] {
    static DECODED: OnceLock<Vec<Photo>> = OnceLock::new();
    DECODED.get_or_init(|| {
        PHOTOS
            .iter()
            .map(|(name, bytes)| {
                // Compile-time constant data, checked by a unit test.
                let t = parse_rgb(Path::new(name), bytes).expect("embedded texture decodes");
                Photo {
                    height: t.shape()[1],
                    width: t.shape()[2],
                    data: t.data().to_vec(),
                }
            })
            .collect()
    })
}

/// A photograph mapped onto a surface.
#[derive(Debug, Clone, PartialEq)]
pub struct PhotoMap {
    /// Index into [`PHOTOS`].
    pub photo: usize,
    /// Scene units per texel.
    pub texel: f64,
    /// Offset of the projection (so objects do not share one tiling).
    pub offset: Vector3<f64>,
}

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
    /// Multiplier of the procedural luminance contrast (1 = the default;
    /// small for dark, nearly uniform backgrounds).
    pub contrast: f64,
    /// Amplitude of the coarse per-channel colour variation (0.2 = the
    /// default; small for the plain, weakly textured studio objects).
    pub chroma: f64,
    /// A photograph instead of the procedural pattern.
    pub photo: Option<PhotoMap>,
}

impl Texture {
    /// A procedural texture of the default contrast.
    pub fn procedural(seed: u64, finest: f64, octaves: usize, tint: [f64; 3]) -> Self {
        Texture {
            seed,
            finest,
            octaves,
            tint,
            contrast: 1.0,
            chroma: 0.2,
            photo: None,
        }
    }

    /// Albedo RGB in `[0, 1]` at world point `p` with unit surface normal `n`.
    pub fn albedo_at(&self, p: &Vector3<f64>, n: &Vector3<f64>) -> [f64; 3] {
        let Some(map) = &self.photo else {
            return self.albedo(p);
        };
        let photo = &photos()[map.photo % PHOTOS.len()];
        let q = (p + map.offset) / map.texel;
        let w = n.map(|v| v.powi(4));
        let sum = w.sum().max(1e-300);
        // Projection along axis k uses the other two coordinates.
        let planes = [(q.y, q.z), (q.x, q.z), (q.x, q.y)];
        let mut rgb = [0.0; 3];
        for (k, &(a, b)) in planes.iter().enumerate() {
            if w[k] / sum < 1e-4 {
                continue;
            }
            let s = photo.sample(a, b);
            for c in 0..3 {
                rgb[c] += w[k] / sum * s[c];
            }
        }
        for (c, v) in rgb.iter_mut().enumerate() {
            *v = (*v * (0.4 + 0.6 * self.tint[c]) * 1.1).clamp(0.0, 1.0);
        }
        rgb
    }

    /// Procedural albedo RGB in `[0, 1]` at world point `p`.
    pub fn albedo(&self, p: &Vector3<f64>) -> [f64; 3] {
        // Luminance: equal weight per octave (a flat spectrum over the band);
        // the sum of K centred noises is divided by √K to keep its spread.
        let mut dev = 0.0;
        for k in 0..self.octaves {
            let lambda = self.finest * (1u64 << k) as f64;
            dev += value_noise(p / lambda, self.seed.wrapping_add(k as u64)) - 0.5;
        }
        let contrast = 1.3 * self.contrast * dev / (self.octaves.max(1) as f64).sqrt();
        let mut rgb = [0.0; 3];
        for (c, out) in rgb.iter_mut().enumerate() {
            // A coarse per-channel variation so colours, not only brightness, vary.
            let lambda = self.finest * (1u64 << (self.octaves.saturating_sub(2))) as f64;
            let chroma = value_noise(p / lambda, self.seed.wrapping_add(1000 + c as u64)) - 0.5;
            *out = (self.tint[c] * (0.5 + contrast) + self.chroma * chroma).clamp(0.0, 1.0);
        }
        rgb
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn photos_decode_and_map_deterministically() {
        for (p, (name, _)) in photos().iter().zip(PHOTOS) {
            assert!(p.height >= 64 && p.width >= 64, "{name}");
            assert_eq!(p.data.len(), 3 * p.height * p.width);
        }
        let mut t = Texture::procedural(5, 1.0, 4, [0.9, 0.8, 0.7]);
        t.photo = Some(PhotoMap {
            photo: 3,
            texel: 0.5,
            offset: Vector3::new(1.0, 2.0, 3.0),
        });
        let p = Vector3::new(3.3, -1.7, 8.1);
        let n = Vector3::new(0.3, -0.5, 0.81).normalize();
        assert_eq!(t.albedo_at(&p, &n), t.albedo_at(&p, &n));
        assert_ne!(t.albedo_at(&p, &n), t.albedo_at(&(p * 1.1), &n));
        // Tiling: one photo period along a projected axis gives the same colour.
        let z = Vector3::new(0.0, 0.0, 1.0);
        let shift = Vector3::new(256.0 * 0.5, 0.0, 0.0);
        let (a, b) = (t.albedo_at(&p, &z), t.albedo_at(&(p + shift), &z));
        for c in 0..3 {
            assert!((a[c] - b[c]).abs() < 1e-9);
        }
    }
}
