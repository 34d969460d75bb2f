//! Similarity transforms `y = s·R·x + t` between two frames of the same
//! scene: fitted to matching camera centres (Umeyama 1991, least squares) or
//! to the cameras' rays ([`AlignFit::Rays`]), read from and written to a small
//! text file, and applied to clouds so that a reconstruction in a
//! structure-from-motion frame (COLMAP's, arbitrary scale) can be scored in
//! the ground truth's frame.
//!
//! **Rays.** Two camera sets of one scene never differ by a similarity
//! alone, and a fit to the centres weights most what a picture shows least:
//! a camera's position along its own optical axis, which structure from
//! motion constrains least and which moves the image little. A cloud made
//! through one set is seen through the other pixel by pixel, so the rays fit
//! samples, per view, a 7 × 7 grid of pixels `p` at 5 depths `z` spread over
//! the view's depth range (10 … 90 %, the scene's depth lines),
//! back-projects them through the scene's camera (`X_c`), and finds the
//! similarity minimising `Σ dist(S X_c, ray_gt(p))²`, the distance to the GT
//! camera's ray through the same pixel: starting from the centre fit, each
//! round takes the point of the GT ray nearest to `S X_c` as its partner and
//! refits Umeyama on the pairs (an ICP on rays; rounds until `S` moves by
//! less than 1e-12, at most 100). Both fits report that discrepancy in
//! pixels: the distance from `p` of `S X_c` projected by the GT camera. What
//! differs per camera (a principal point, an orientation error) no global
//! similarity removes; it stays in that figure.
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

/// How [`camera_alignment_with`] fits the similarity (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AlignFit {
    /// Least squares over the camera centres.
    Centres,
    /// Least squares over the distance of the scene's rays, inside the
    /// views' depth ranges, from the GT cameras' rays through the same pixels
    /// (the images' agreement rather than the centres').
    Rays,
}

/// What [`camera_alignment`] returns.
pub struct CameraAlignment {
    /// SCENE frame -> GT frame.
    pub similarity: Similarity,
    /// Per view: id, centre error after the fit (GT units), angle between the
    /// optical axes after the fit (degrees).
    pub views: Vec<(usize, f64, f64)>,
    /// Per view, the mean distance in GT pixels between the sample pixels and
    /// their scene-camera points projected by the GT camera after the fit
    /// (module docs); empty when the scene's cameras carry no depth lines.
    pub ray_px: Vec<f64>,
}

/// A view's samples: scene-frame points and the GT camera's ray (origin,
/// unit direction) through the same pixel, with the pixel.
struct RaySample {
    x: Vector3<f64>,
    origin: Vector3<f64>,
    direction: Vector3<f64>,
    pixel: (f64, f64),
    view: usize,
}

/// The image size `(w, h)` of view `id` of `scene` from its image header,
/// else from the principal point (`2 c + 1`).
fn view_size(scene: &Path, id: usize, cam: &CamFile) -> (f64, f64) {
    for ext in ["jpg", "png", "jpeg"] {
        let p = scene.join("images").join(format!("{id:08}.{ext}"));
        if let Ok((w, h)) = image::image_dimensions(&p) {
            return (w as f64, h as f64);
        }
    }
    (
        2.0 * cam.intrinsic[(0, 2)] + 1.0,
        2.0 * cam.intrinsic[(1, 2)] + 1.0,
    )
}

/// Back-projects pixel `p` at depth `z` through `cam` to world coordinates.
fn back_project(cam: &CamFile, p: (f64, f64), z: f64) -> Option<Vector3<f64>> {
    let ray = cam.intrinsic.try_inverse()? * Vector3::new(p.0, p.1, 1.0);
    let x_cam = ray * (z / ray.z);
    let r = cam.extrinsic.fixed_view::<3, 3>(0, 0).into_owned();
    let t = cam.extrinsic.fixed_view::<3, 1>(0, 3).into_owned();
    Some(r.transpose() * (x_cam - t))
}

/// The samples of the rays fit; empty when a scene camera has no depth line.
fn ray_samples(scene: &Path, cams: &[(usize, CamFile, CamFile)]) -> Vec<RaySample> {
    const GRID: usize = 7;
    const DEPTHS: usize = 5;
    let mut samples = Vec::new();
    for (view, (id, ours, theirs)) in cams.iter().enumerate() {
        let Some(line) = ours.depth else {
            return Vec::new();
        };
        let far = line
            .depth_max
            .unwrap_or(line.depth_min + line.interval * line.num.unwrap_or(192.0));
        let (w, h) = view_size(scene, *id, ours);
        let Some(k_inv) = theirs.intrinsic.try_inverse() else {
            return Vec::new();
        };
        let r = theirs.extrinsic.fixed_view::<3, 3>(0, 0).into_owned();
        for gy in 0..GRID {
            for gx in 0..GRID {
                let pixel = (
                    (gx as f64 + 0.5) / GRID as f64 * w - 0.5,
                    (gy as f64 + 0.5) / GRID as f64 * h - 0.5,
                );
                let direction =
                    (r.transpose() * (k_inv * Vector3::new(pixel.0, pixel.1, 1.0))).normalize();
                for k in 0..DEPTHS {
                    let z = line.depth_min + (0.1 + 0.2 * k as f64) * (far - line.depth_min);
                    if let Some(x) = back_project(ours, pixel, z) {
                        samples.push(RaySample {
                            x,
                            origin: theirs.center(),
                            direction,
                            pixel,
                            view,
                        });
                    }
                }
            }
        }
    }
    samples
}

/// Refines `start` to the rays fit (module docs).
fn fit_rays(start: Similarity, samples: &[RaySample]) -> Result<Similarity> {
    let mut s = start;
    let xs: Vec<Vector3<f64>> = samples.iter().map(|r| r.x).collect();
    for _ in 0..100 {
        let partners: Vec<Vector3<f64>> = samples
            .iter()
            .map(|r| {
                let y = s.apply(&r.x);
                r.origin + r.direction * (y - r.origin).dot(&r.direction)
            })
            .collect();
        let next = Similarity::fit(&xs, &partners)?;
        let moved = (next.scale - s.scale).abs()
            + (next.rotation - s.rotation).abs().max()
            + (next.translation - s.translation).abs().max();
        s = next;
        if moved < 1e-12 {
            break;
        }
    }
    Ok(s)
}

/// Per view, the mean GT-pixel distance of the samples after `s`.
fn ray_pixels(
    s: &Similarity,
    samples: &[RaySample],
    cams: &[(usize, CamFile, CamFile)],
) -> Vec<f64> {
    let mut sum = vec![0.0; cams.len()];
    let mut count = vec![0usize; cams.len()];
    for r in samples {
        let theirs = &cams[r.view].2;
        let y = s.apply(&r.x);
        let x_cam = theirs.extrinsic.fixed_view::<3, 3>(0, 0) * y
            + theirs.extrinsic.fixed_view::<3, 1>(0, 3);
        if x_cam.z <= 0.0 {
            continue;
        }
        let p = theirs.intrinsic * (x_cam / x_cam.z);
        sum[r.view] += ((p.x - r.pixel.0).powi(2) + (p.y - r.pixel.1).powi(2)).sqrt();
        count[r.view] += 1;
    }
    sum.iter()
        .zip(&count)
        .map(|(s, &n)| if n > 0 { s / n as f64 } else { f64::NAN })
        .collect()
}

/// [`camera_alignment_with`] by the camera centres.
pub fn camera_alignment(scene: &Path, gt: &Path) -> Result<CameraAlignment> {
    camera_alignment_with(scene, gt, AlignFit::Centres)
}

/// Fits the similarity taking `scene`'s cameras to `gt`'s (views matched
/// by the ids of `scene`'s pair.txt; each must exist in `gt/cams/`) by
/// `fit`, and measures each view's centre and axis error after it, and the
/// rays' pixel discrepancy (module docs).
pub fn camera_alignment_with(scene: &Path, gt: &Path, fit: AlignFit) -> Result<CameraAlignment> {
    let ids = read_pair(&scene.join("pair.txt"))?.reference_ids();
    let mut cams = Vec::with_capacity(ids.len());
    for &id in &ids {
        let name = format!("{id:08}_cam.txt");
        cams.push((
            id,
            read_cam(&scene.join("cams").join(&name))?,
            read_cam(&gt.join("cams").join(&name))?,
        ));
    }
    let ours: Vec<_> = cams.iter().map(|(_, a, _)| a.center()).collect();
    let theirs: Vec<_> = cams.iter().map(|(_, _, b)| b.center()).collect();
    let centres = Similarity::fit(&ours, &theirs)?;
    let samples = ray_samples(scene, &cams);
    let similarity = match fit {
        AlignFit::Centres => centres,
        AlignFit::Rays => {
            if samples.is_empty() {
                return Err(MvsError::dataset(
                    scene,
                    "the rays fit needs a depth line in every camera of the scene (cams/, line 12)",
                ));
            }
            fit_rays(centres, &samples)?
        }
    };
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
    let views = cams
        .iter()
        .zip(residuals)
        .map(|((id, a, b), residual)| {
            let cos = (similarity.rotation * axis(a))
                .dot(&axis(b))
                .clamp(-1.0, 1.0);
            (*id, residual, cos.acos().to_degrees())
        })
        .collect();
    let ray_px = if samples.is_empty() {
        Vec::new()
    } else {
        ray_pixels(&similarity, &samples, &cams)
    };
    Ok(CameraAlignment {
        similarity,
        views,
        ray_px,
    })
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
    /// Cameras on a ring around the origin looking at it (GT frame), and the
    /// same cameras in the frame `x = S⁻¹ y` of `truth` (scaled by `1/s`), with
    /// the principal point of the latter moved by `pp_shift` pixels.
    fn ring(truth: &Similarity, pp_shift: f64) -> Vec<(usize, CamFile, CamFile)> {
        let k = Matrix3::new(1500.0, 0.0, 319.5, 0.0, 1500.0, 239.5, 0.0, 0.0, 1.0);
        (0..8)
            .map(|i| {
                let a = i as f64 * std::f64::consts::TAU / 8.0;
                let centre = Vector3::new(0.6 * a.cos(), 0.6 * a.sin(), 0.2);
                let z = (-centre).normalize();
                let x = z.cross(&Vector3::z()).normalize();
                let y = z.cross(&x);
                let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
                let t = -(r * centre);
                let mut gt = nalgebra::Matrix4::identity();
                gt.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
                gt.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
                // x_cam = R (s R_S x + t_S) + t, in units of 1/s.
                let mut ours = nalgebra::Matrix4::identity();
                ours.fixed_view_mut::<3, 3>(0, 0)
                    .copy_from(&(r * truth.rotation));
                ours.fixed_view_mut::<3, 1>(0, 3)
                    .copy_from(&((r * truth.translation + t) / truth.scale));
                let mut k_ours = k;
                k_ours[(0, 2)] += pp_shift;
                let line = crate::io::cam::DepthLine {
                    depth_min: 0.4 / truth.scale,
                    interval: 0.4 / truth.scale / 192.0,
                    num: Some(192.0),
                    depth_max: Some(0.8 / truth.scale),
                };
                (
                    i,
                    CamFile {
                        extrinsic: ours,
                        intrinsic: k_ours,
                        depth: Some(line),
                    },
                    CamFile {
                        extrinsic: gt,
                        intrinsic: k,
                        depth: None,
                    },
                )
            })
            .collect()
    }

    #[test]
    fn rays_fit_recovers_a_similarity_and_allows_for_other_intrinsics() {
        let truth = known();
        let nowhere = Path::new("/nonexistent-scene");
        // Exact cameras: from a start off by a few percent, the rays fit
        // lands on the similarity and the rays agree to the pixel.
        let cams = ring(&truth, 0.0);
        let samples = ray_samples(nowhere, &cams);
        assert_eq!(samples.len(), 8 * 7 * 7 * 5);
        let start = Similarity {
            scale: truth.scale * 1.03,
            rotation: truth.rotation
                * *nalgebra::Rotation3::from_euler_angles(0.01, -0.02, 0.015).matrix(),
            translation: truth.translation + Vector3::new(0.004, -0.003, 0.002),
        };
        let fit = fit_rays(start, &samples).unwrap();
        assert!(
            (fit.scale / truth.scale - 1.0).abs() < 1e-9,
            "{}",
            fit.scale
        );
        assert!((fit.rotation - truth.rotation).abs().max() < 1e-9);
        assert!((fit.translation - truth.translation).abs().max() < 1e-9);
        assert!(ray_pixels(&fit, &samples, &cams).iter().all(|&p| p < 1e-6));
        assert!(ray_pixels(&start, &samples, &cams).iter().all(|&p| p > 1.0));

        // Camera centres off along their own optical axes (what SfM
        // constrains least: it changes the image little), by up to 3 mm in GT
        // units: the centre fit follows the centres; the rays fit follows the
        // images and lands nearer the similarity.
        let mut cams = ring(&truth, 0.0);
        for (i, c) in cams.iter_mut().enumerate() {
            let shift = 0.003 / truth.scale * (3.0 * i as f64 + 1.0).sin();
            c.1.extrinsic[(2, 3)] += shift; // along z of the camera
        }
        let samples = ray_samples(nowhere, &cams);
        let ours: Vec<_> = cams.iter().map(|c| c.1.center()).collect();
        let theirs: Vec<_> = cams.iter().map(|c| c.2.center()).collect();
        let centres = Similarity::fit(&ours, &theirs).unwrap();
        let rays = fit_rays(centres, &samples).unwrap();
        let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len() as f64;
        let by_centres = mean(ray_pixels(&centres, &samples, &cams));
        let by_rays = mean(ray_pixels(&rays, &samples, &cams));
        let off = |s: &Similarity| (s.translation - truth.translation).norm();
        println!(
            "centres: {by_centres:.3} px, {:.2e} off; rays: {by_rays:.3} px, {:.2e} off",
            off(&centres),
            off(&rays)
        );
        assert!(by_rays < by_centres, "{by_rays} vs {by_centres}");
        assert!(off(&rays) < 0.5 * off(&centres));
    }
}
