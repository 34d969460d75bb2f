//! Similarity transforms `y = s·R·x + t` between two frames of the same
//! scene: fitted to matching camera centres (Umeyama 1991, least squares),
//! read from and written to a small text file, and applied to clouds so that
//! a reconstruction in a structure-from-motion frame (COLMAP's, arbitrary
//! scale) can be scored in the ground truth's frame.
//!
//! The file format (`sim3_*.txt`): `#` comment lines, then five lines of
//! numbers: `s`; the three rows of `R`; `t`.

use crate::error::{MvsError, Result};
use crate::io::cam::{read_cam, CamFile};
use crate::io::pair::read_pair;
use nalgebra::{Matrix3, Vector3};
use std::path::Path;

/// `y = scale · rotation · x + translation`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    pub scale: f64,
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Similarity {
    /// The map `x ↦ s·R·x + t`.
    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * x) + self.translation
    }

    /// [`Similarity::apply`] on single-precision points (computed in f64).
    pub fn apply_f32(&self, p: [f32; 3]) -> [f32; 3] {
        let y = self.apply(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        [y.x as f32, y.y as f32, y.z as f32]
    }

    /// The least-squares similarity taking `x[i]` to `y[i]` (Umeyama 1991):
    /// with centred point sets and `Σ = (1/n) Σ (y−ȳ)(x−x̄)ᵀ = U D Vᵀ`,
    /// `R = U S Vᵀ` (`S = diag(1, 1, det(UVᵀ))` keeps it a rotation),
    /// `s = tr(D S) / σ²_x`, `t = ȳ − s R x̄`. Needs at least three
    /// non-collinear points.
    pub fn fit(x: &[Vector3<f64>], y: &[Vector3<f64>]) -> Result<Self> {
        if x.len() != y.len() || x.len() < 3 {
            return Err(MvsError::invalid(
                "similarity fit",
                format!(
                    "needs two equally long lists of at least 3 points, got {} and {}",
                    x.len(),
                    y.len()
                ),
            ));
        }
        let n = x.len() as f64;
        let mean_x = x.iter().sum::<Vector3<f64>>() / n;
        let mean_y = y.iter().sum::<Vector3<f64>>() / n;
        let mut cov = Matrix3::zeros();
        let mut var_x = 0.0;
        for (a, b) in x.iter().zip(y) {
            cov += (b - mean_y) * (a - mean_x).transpose();
            var_x += (a - mean_x).norm_squared();
        }
        cov /= n;
        var_x /= n;
        let svd = cov.svd(true, true);
        let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
            return Err(MvsError::invalid(
                "similarity fit",
                "the SVD did not converge",
            ));
        };
        let sv = svd.singular_values;
        // Rank < 2 (all points on a line or one point): R is not determined.
        if var_x.is_nan()
            || var_x <= 0.0
            || sv[1].is_nan()
            || sv[1] <= 1e-12 * sv[0].max(f64::MIN_POSITIVE)
        {
            return Err(MvsError::invalid(
                "similarity fit",
                "the points are collinear or coincide: the rotation is not determined",
            ));
        }
        let reflect = if (u * v_t).determinant() < 0.0 {
            -1.0
        } else {
            1.0
        };
        let signs = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, reflect));
        let rotation = u * signs * v_t;
        let scale = (sv[0] + sv[1] + reflect * sv[2]) / var_x;
        let translation = mean_y - scale * (rotation * mean_x);
        Ok(Similarity {
            scale,
            rotation,
            translation,
        })
    }

    /// `|s R x_i + t − y_i|` per point pair.
    pub fn residuals(&self, x: &[Vector3<f64>], y: &[Vector3<f64>]) -> Vec<f64> {
        x.iter()
            .zip(y)
            .map(|(a, b)| (self.apply(a) - b).norm())
            .collect()
    }

    /// Reads the five-line format of this module's doc. The scale must be
    /// finite and positive and `R` a rotation (orthonormal within 1e-6,
    /// determinant +1).
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| MvsError::io(path, "reading the similarity", e))?;
        let mut rows: Vec<(usize, Vec<f64>)> = Vec::with_capacity(5);
        for (index, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            if rows.len() == 5 {
                return Err(MvsError::parse(
                    path,
                    format!("line {}", index + 1),
                    "more than five lines of numbers",
                ));
            }
            let numbers = line
                .split_whitespace()
                .map(|w| w.parse::<f64>().ok().filter(|v| v.is_finite()))
                .collect::<Option<Vec<f64>>>()
                .ok_or_else(|| {
                    MvsError::parse(
                        path,
                        format!("line {}", index + 1),
                        "expected finite numbers",
                    )
                })?;
            let expected = if rows.is_empty() { 1 } else { 3 };
            if numbers.len() != expected {
                return Err(MvsError::parse(
                    path,
                    format!("line {}", index + 1),
                    format!("expected {expected} numbers, found {}", numbers.len()),
                ));
            }
            rows.push((index + 1, numbers));
        }
        if rows.len() != 5 {
            return Err(MvsError::dataset(
                path,
                format!(
                    "expected five lines (s; R's three rows; t), found {}",
                    rows.len()
                ),
            ));
        }
        let scale = rows[0].1[0];
        if scale <= 0.0 {
            return Err(MvsError::parse(
                path,
                format!("line {}", rows[0].0),
                "the scale must be positive",
            ));
        }
        let rotation = Matrix3::from_fn(|r, c| rows[1 + r].1[c]);
        let orthonormality = (rotation.transpose() * rotation - Matrix3::identity())
            .abs()
            .max();
        if orthonormality > 1e-6 || rotation.determinant() < 0.0 {
            return Err(MvsError::dataset(
                path,
                format!(
                    "lines {}-{} are not a rotation (|RᵀR − I| = {orthonormality:.2e}, det {:.6})",
                    rows[1].0,
                    rows[3].0,
                    rotation.determinant()
                ),
            ));
        }
        let t = &rows[4].1;
        Ok(Similarity {
            scale,
            rotation,
            translation: Vector3::new(t[0], t[1], t[2]),
        })
    }

    /// Writes the format [`Similarity::read`] reads (atomically), full precision.
    pub fn write(&self, path: &Path, comment: &str) -> Result<()> {
        let r = &self.rotation;
        let t = &self.translation;
        let mut text = String::new();
        for line in comment.lines() {
            text.push_str(&format!("# {line}\n"));
        }
        text.push_str("# y = s * R @ x + t ; line 1: s, lines 2-4: R, line 5: t\n");
        text.push_str(&format!("{:e}\n", self.scale));
        for row in 0..3 {
            text.push_str(&format!(
                "{:e} {:e} {:e}\n",
                r[(row, 0)],
                r[(row, 1)],
                r[(row, 2)]
            ));
        }
        text.push_str(&format!("{:e} {:e} {:e}\n", t.x, t.y, t.z));
        crate::io::write_atomic(path, text.as_bytes())
    }
}

/// What [`camera_alignment`] returns.
pub struct CameraAlignment {
    /// SCENE frame -> GT frame.
    pub similarity: Similarity,
    /// Per view: id, centre error after the fit (GT units), angle between the
    /// optical axes after the fit (degrees).
    pub views: Vec<(usize, f64, f64)>,
}

/// Fits the similarity taking `scene`'s camera centres to `gt`'s (views
/// matched by the ids of `scene`'s pair.txt; each must exist in `gt/cams/`)
/// and measures each view's centre and axis error after it.
pub fn camera_alignment(scene: &Path, gt: &Path) -> Result<CameraAlignment> {
    let ids = read_pair(&scene.join("pair.txt"))?.reference_ids();
    let mut cams = Vec::with_capacity(ids.len());
    for &id in &ids {
        let name = format!("{id:08}_cam.txt");
        cams.push((
            read_cam(&scene.join("cams").join(&name))?,
            read_cam(&gt.join("cams").join(&name))?,
        ));
    }
    let ours: Vec<_> = cams.iter().map(|(a, _)| a.center()).collect();
    let theirs: Vec<_> = cams.iter().map(|(_, b)| b.center()).collect();
    let similarity = Similarity::fit(&ours, &theirs)?;
    let residuals = similarity.residuals(&ours, &theirs);
    // The optical axis in world coordinates is the third row of R_cam.
    let axis = |c: &CamFile| {
        nalgebra::Vector3::new(
            c.extrinsic[(2, 0)],
            c.extrinsic[(2, 1)],
            c.extrinsic[(2, 2)],
        )
        .normalize()
    };
    let views = ids
        .iter()
        .zip(&cams)
        .zip(residuals)
        .map(|((&id, (a, b)), residual)| {
            let cos = (similarity.rotation * axis(a))
                .dot(&axis(b))
                .clamp(-1.0, 1.0);
            (id, residual, cos.acos().to_degrees())
        })
        .collect();
    Ok(CameraAlignment { similarity, views })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn known() -> Similarity {
        let rotation = *nalgebra::Rotation3::from_euler_angles(0.3, -1.1, 2.0).matrix();
        Similarity {
            scale: 0.15,
            rotation,
            translation: Vector3::new(-0.04, 0.16, 0.06),
        }
    }

    #[test]
    fn fit_recovers_a_known_similarity_exactly() {
        let truth = known();
        let x: Vec<Vector3<f64>> = (0..10)
            .map(|i| {
                let f = i as f64;
                Vector3::new(f.sin() * 3.0, (0.7 * f).cos() * 2.0, 0.3 * f - 1.0)
            })
            .collect();
        let y: Vec<Vector3<f64>> = x.iter().map(|p| truth.apply(p)).collect();
        let fit = Similarity::fit(&x, &y).unwrap();
        assert!((fit.scale - truth.scale).abs() < 1e-12);
        assert!((fit.rotation - truth.rotation).abs().max() < 1e-12);
        assert!((fit.translation - truth.translation).abs().max() < 1e-12);
        assert!(fit.residuals(&x, &y).iter().all(|&r| r < 1e-12));
    }

    #[test]
    fn fit_refuses_collinear_points() {
        let x: Vec<Vector3<f64>> = (0..5).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
        let err = Similarity::fit(&x, &x).unwrap_err().to_string();
        assert!(err.contains("collinear"), "{err}");
        assert!(Similarity::fit(&x[..2], &x[..2]).is_err());
    }

    #[test]
    fn write_then_read_round_trips_and_bad_files_are_named() {
        let dir = std::env::temp_dir().join(format!("lamvs_align_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("sim3.txt");
        let truth = known();
        truth.write(&path, "test").unwrap();
        assert_eq!(Similarity::read(&path).unwrap(), truth);

        let bad = dir.join("bad.txt");
        for (text, needle) in [
            ("1\n1 0 0\n0 1 0\n0 0 1\n", "found 4"),
            ("-1\n1 0 0\n0 1 0\n0 0 1\n0 0 0\n", "positive"),
            ("1\n1 0 0\n0 1 0\n0 0 -1\n0 0 0\n", "not a rotation"),
            ("1\n2 0 0\n0 1 0\n0 0 1\n0 0 0\n", "not a rotation"),
            ("1\n1 0 0\n0 1 0\n0 0 1\n0 0 nan\n", "line 5"),
            ("1\n1 0\n0 1 0\n0 0 1\n0 0 0\n", "expected 3 numbers"),
        ] {
            std::fs::write(&bad, text).unwrap();
            let err = Similarity::read(&bad).unwrap_err().to_string();
            assert!(
                err.contains(needle) && err.contains("bad.txt"),
                "{text:?}: {err}"
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
