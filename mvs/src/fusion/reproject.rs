//! The reprojection test of SPEC §9.1: reference pixel → source view → back.
//!
//! For a reference pixel `p = (x, y)` with depth `D_r(p)`:
//!
//! ```text
//! X_r  = D_r(p) · K_r⁻¹ [x, y, 1]ᵀ          X_s = (E_s E_r⁻¹ [X_r; 1])[0:3]
//! (u, v) = (K_s X_s)[0:2] / (K_s X_s)[2]    (no guard)
//! d̂, û  = bilinear(D_s, U_s³) at (u, v)    (pixel centres at integers, 0 outside)
//! X'_s = d̂ · K_s⁻¹ [u, v, 1]ᵀ              X'_r = (E_r E_s⁻¹ [X'_s; 1])[0:3]
//! d_re = X'_r.z    z' = (K_r X'_r).z (+1e-5 if 0)    (x', y') = (K_r X'_r)[0:2] / z'
//! dist = ‖(x', y') − (x, y)‖,  Δd = |d_re − D_r(p)|
//! ```
//!
//! The two chains are folded into per-pair 3 × 3 matrices and offsets once
//! ([`PairGeometry::new`]): `K_s X_s = D · A [x, y, 1]ᵀ + b` with
//! `A = K_s R_sr K_r⁻¹`, `b = K_s t_sr`, and `X'_r = d̂ · B [u, v, 1]ᵀ + c`,
//! `K_r X'_r = d̂ · C [u, v, 1]ᵀ + e` with `B = R_rs K_s⁻¹`, `c = t_rs`,
//! `C = K_r B`, `e = K_r c`; so a pixel costs two 3 × 3 products and two
//! bilinear reads, with no allocation.
//!
//! Precision, following the official NumPy code's dtypes: camera values are
//! rounded to float32 when read (its reader parses float32), geometry is in
//! float64 (NumPy promotes the integer pixel grid times float32 depth to
//! float64), the sampling position, `d̂`, `û`, `d_re`, `x'` and `y'` are cast to
//! float32 as there, `Δd` is a float32 difference and `dist` a float64 norm of
//! float32 − integer. The official code inverts and multiplies the 4 × 4 and
//! 3 × 3 camera matrices in float32; here they are float64 (a difference of
//! ~1e-7 relative, visible only at exact threshold ties).

use crate::io::cam::CamFile;
use nalgebra::{Matrix3, Vector3};

/// A depth (or confidence) map, row-major `height · width`.
#[derive(Debug, Clone, Copy)]
pub struct MapRef<'a> {
    pub height: usize,
    pub width: usize,
    pub data: &'a [f32],
}

/// The bilinear footprint of position `(u, v)`: top-left neighbour and the
/// weights, or `None` when the position is not finite or farther than one
/// pixel outside the image (every neighbour outside: the sample is 0).
#[derive(Debug, Clone, Copy)]
pub struct Footprint {
    x0: isize,
    y0: isize,
    wx: f64,
    wy: f64,
    /// All four neighbours inside the image (no bounds checks needed).
    interior: bool,
}

impl Footprint {
    #[inline(always)]
    pub fn new(width: usize, height: usize, u: f32, v: f32) -> Option<Footprint> {
        if !(u > -1.0 && v > -1.0 && u < width as f32 && v < height as f32) {
            return None;
        }
        let (uf, vf) = (u as f64, v as f64);
        // floor(u) for u > −1 without a libm call: u + 1 > 0 truncates to
        // ⌊u⌋ + 1, and the sum is exact (u is an f32 below 2^29 in magnitude).
        let x0 = (uf + 1.0) as isize - 1;
        let y0 = (vf + 1.0) as isize - 1;
        Some(Footprint {
            x0,
            y0,
            wx: uf - x0 as f64,
            wy: vf - y0 as f64,
            interior: x0 >= 0 && y0 >= 0 && x0 + 1 < width as isize && y0 + 1 < height as isize,
        })
    }

    /// The blend `(1−wy)·((1−wx)·a + wx·b) + wy·((1−wx)·c + wx·d)` in f64,
    /// neighbours outside the image contributing 0, rounded to f32.
    #[inline(always)]
    pub fn sample(&self, map: MapRef<'_>) -> f32 {
        let w = map.width;
        let (a, b, c, d) = if self.interior {
            let i = self.y0 as usize * w + self.x0 as usize;
            (
                map.data[i] as f64,
                map.data[i + 1] as f64,
                map.data[i + w] as f64,
                map.data[i + w + 1] as f64,
            )
        } else {
            let at = |yy: isize, xx: isize| -> f64 {
                if xx >= 0 && yy >= 0 && (xx as usize) < w && (yy as usize) < map.height {
                    map.data[yy as usize * w + xx as usize] as f64
                } else {
                    0.0
                }
            };
            (
                at(self.y0, self.x0),
                at(self.y0, self.x0 + 1),
                at(self.y0 + 1, self.x0),
                at(self.y0 + 1, self.x0 + 1),
            )
        };
        let top = (1.0 - self.wx) * a + self.wx * b;
        let bottom = (1.0 - self.wx) * c + self.wx * d;
        ((1.0 - self.wy) * top + self.wy * bottom) as f32
    }
}

/// Bilinear sample of `map` at `(u, v)` (pixel centres at integer
/// coordinates), each out-of-image neighbour contributing 0 (SPEC §9.1 step 2,
/// the zero padding of §4.5). Positions that are not finite, or farther than
/// one pixel outside the image, give 0. Weights and the blend are in f64 from
/// the f32 position; the result is rounded to f32.
#[inline]
pub fn bilinear_zero(map: MapRef<'_>, u: f32, v: f32) -> f32 {
    Footprint::new(map.width, map.height, u, v).map_or(0.0, |f| f.sample(map))
}

/// The outcome of the reprojection test at one pixel for one source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reprojection {
    /// `‖(x', y') − (x, y)‖` in pixels (f64 of the f32 `x'`, `y'`).
    pub dist: f64,
    /// `d_re = X'_r.z`, rounded to f32.
    pub depth: f32,
    /// `û`: the source's final confidence at `(u, v)` (0 when not sampled).
    pub src_conf: f32,
}

/// The per-pair constants of the reprojection of reference `r` into source `s`.
#[derive(Debug, Clone, Copy)]
pub struct PairGeometry {
    a: [[f64; 3]; 3],
    b: [f64; 3],
    bb: [[f64; 3]; 3],
    c: [f64; 3],
    cc: [[f64; 3]; 3],
    e: [f64; 3],
}

fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|r| [m[(r, 0)], m[(r, 1)], m[(r, 2)]])
}

/// `m · [x, y, 1]ᵀ` for a row-major 3 × 3.
#[inline]
fn apply(m: &[[f64; 3]; 3], x: f64, y: f64) -> [f64; 3] {
    [0, 1, 2].map(|r| m[r][0] * x + m[r][1] * y + m[r][2])
}

impl PairGeometry {
    /// Folds `K_r, E_r, K_s, E_s` into the matrices of the module docs.
    /// `None` if `K_r`, `K_s`, `E_r` or `E_s` is singular.
    pub fn new(reference: &CamFile, source: &CamFile) -> Option<PairGeometry> {
        let (kr, ks) = (&reference.intrinsic, &source.intrinsic);
        let kr_inv = kr.try_inverse()?;
        let ks_inv = ks.try_inverse()?;
        let t_sr = source.extrinsic * reference.extrinsic.try_inverse()?;
        let t_rs = reference.extrinsic * source.extrinsic.try_inverse()?;
        let r_sr: Matrix3<f64> = t_sr.fixed_view::<3, 3>(0, 0).into();
        let tr_sr: Vector3<f64> = t_sr.fixed_view::<3, 1>(0, 3).into();
        let r_rs: Matrix3<f64> = t_rs.fixed_view::<3, 3>(0, 0).into();
        let tr_rs: Vector3<f64> = t_rs.fixed_view::<3, 1>(0, 3).into();
        let a = ks * r_sr * kr_inv;
        let b = ks * tr_sr;
        let bb = r_rs * ks_inv;
        let cc = kr * bb;
        let e = kr * tr_rs;
        Some(PairGeometry {
            a: rows(&a),
            b: [b.x, b.y, b.z],
            bb: rows(&bb),
            c: [tr_rs.x, tr_rs.y, tr_rs.z],
            cc: rows(&cc),
            e: [e.x, e.y, e.z],
        })
    }

    /// The test at reference pixel `(x, y)` with depth `depth`, against the
    /// source depth map `src_depth` and (if given) its confidence `src_conf`.
    /// With `min_conf`, returns `None` as soon as `û > min_conf` fails (the
    /// back-projection is then not needed).
    #[inline(always)]
    pub fn reproject(
        &self,
        x: usize,
        y: usize,
        depth: f32,
        src_depth: MapRef<'_>,
        src_conf: Option<(MapRef<'_>, f32)>,
    ) -> Option<Reprojection> {
        let (xf, yf, d) = (x as f64, y as f64, depth as f64);
        let ap = apply(&self.a, xf, yf);
        let q = [0, 1, 2].map(|i| d * ap[i] + self.b[i]);
        let (u, v) = (q[0] / q[2], q[1] / q[2]);
        let (uf, vf) = (u as f32, v as f32);
        // Depth and confidence share the footprint (same size, same position).
        let foot = Footprint::new(src_depth.width, src_depth.height, uf, vf);
        let conf = match (foot, src_conf) {
            (Some(f), Some((m, _))) => f.sample(m),
            _ => 0.0,
        };
        if let Some((_, bound)) = src_conf {
            // Not `û > bound` (NaN fails too).
            if conf.is_nan() || conf <= bound {
                return None;
            }
        }
        let d_src = foot.map_or(0.0, |f| f.sample(src_depth)) as f64;
        let bp = apply(&self.bb, u, v);
        let depth_re = d_src * bp[2] + self.c[2];
        let cp = apply(&self.cc, u, v);
        let qr = [0, 1, 2].map(|i| d_src * cp[i] + self.e[i]);
        let z = if qr[2] == 0.0 { qr[2] + 1e-5 } else { qr[2] };
        let xr = (qr[0] / z) as f32 as f64;
        let yr = (qr[1] / z) as f32 as f64;
        let (dx, dy) = (xr - xf, yr - yf);
        Some(Reprojection {
            dist: (dx * dx + dy * dy).sqrt(),
            depth: depth_re as f32,
            src_conf: conf,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The literal chain of the module docs, with 4 × 4 matrices, as a twin.
    fn literal(r: &CamFile, s: &CamFile, x: f64, y: f64, d: f64, src: MapRef<'_>) -> (f64, f32) {
        let (rk, re, sk, se) = (r.intrinsic, r.extrinsic, s.intrinsic, s.extrinsic);
        let xr = rk.try_inverse().unwrap() * Vector3::new(x, y, 1.0) * d;
        let xs = se * re.try_inverse().unwrap() * xr.push(1.0);
        let q = sk * xs.xyz();
        let (u, v) = (q.x / q.z, q.y / q.z);
        let dh = bilinear_zero(src, u as f32, v as f32) as f64;
        let xs2 = sk.try_inverse().unwrap() * Vector3::new(u, v, 1.0) * dh;
        let xr2 = (re * se.try_inverse().unwrap() * xs2.push(1.0)).xyz();
        let qr = rk * xr2;
        let (x2, y2) = (
            (qr.x / qr.z) as f32 as f64 - x,
            (qr.y / qr.z) as f32 as f64 - y,
        );
        ((x2 * x2 + y2 * y2).sqrt(), xr2.z as f32)
    }

    fn camera(tx: f64, yaw: f64) -> CamFile {
        let k = Matrix3::new(50.0, 0.0, 20.0, 0.0, 52.0, 15.0, 0.0, 0.0, 1.0);
        let rot = nalgebra::Rotation3::from_euler_angles(0.01, yaw, 0.02);
        CamFile::from_pose(rot.matrix(), &Vector3::new(tx, 3.0, 1.0), k).rounded_to_f32()
    }

    #[test]
    fn folded_matrices_equal_the_literal_chain() {
        let (r, s) = (camera(0.0, 0.0), camera(-40.0, 0.05));
        let (h, w) = (30, 40);
        let depth: Vec<f32> = (0..h * w).map(|i| 500.0 + (i % 7) as f32).collect();
        let src = MapRef {
            height: h,
            width: w,
            data: &depth,
        };
        let g = PairGeometry::new(&r, &s).unwrap();
        for (x, y, d) in [
            (0, 0, 500.0f32),
            (13, 7, 503.0),
            (39, 29, 650.0),
            (20, 15, 0.0),
        ] {
            let fast = g.reproject(x, y, d, src, None).unwrap();
            let (dist, dre) = literal(&r, &s, x as f64, y as f64, d as f64, src);
            assert!((fast.dist - dist).abs() < 1e-6, "{fast:?} vs {dist}");
            assert!((fast.depth - dre).abs() <= 1e-4 * dre.abs().max(1.0));
        }
    }

    #[test]
    fn bilinear_blends_and_pads_with_zero() {
        let data = [1.0, 2.0, 3.0, 4.0];
        let m = MapRef {
            height: 2,
            width: 2,
            data: &data,
        };
        assert_eq!(bilinear_zero(m, 0.0, 0.0), 1.0);
        assert_eq!(bilinear_zero(m, 1.0, 1.0), 4.0);
        assert_eq!(bilinear_zero(m, 0.5, 0.5), 2.5);
        // Half a pixel left of the image: half of the first column.
        assert_eq!(bilinear_zero(m, -0.5, 0.0), 0.5);
        assert_eq!(bilinear_zero(m, 1.5, 1.0), 2.0);
        assert_eq!(bilinear_zero(m, -1.0, 0.0), 0.0);
        assert_eq!(bilinear_zero(m, f32::NAN, 0.0), 0.0);
        assert_eq!(bilinear_zero(m, f32::INFINITY, 0.0), 0.0);
    }
}
