//! An imported scene and its MVSNet test layout (SPEC §10.1–10.2, §10.6):
//!
//! ```text
//! OUT/images/{id:08}.{png|jpg}   pinhole images (copied, or undistorted and written as PNG)
//! OUT/cams/{id:08}_cam.txt       extrinsic, K (MVSNet pixel convention), depth line
//!                                `depth_min interval num_depth depth_max`
//! OUT/pair.txt                   sources ranked by the MVSNet view-selection score
//! OUT/views.txt                  `id source_name` per view (ids follow the sorted names)
//! ```
//!
//! **Depth range rule** ([`DepthRule`]): from the depths `z > 0` of the
//! points a view sees (in its camera frame), the percentiles `p_lo`, `p_hi`
//! (linear interpolation between order statistics; default 1 % and 99 %)
//! are widened multiplicatively by the margin `m` (default 0.1):
//! `depth_min = p_lo · (1 − m)`, `depth_max = p_hi · (1 + m)`,
//! `interval = (depth_max − depth_min) / L` with `L = 192`, written as the
//! 4-value line `depth_min interval L depth_max`, so the test loader's
//! hypotheses (SPEC §8.2: steps of `⌊L⌋ · interval / L · 1.06`) span the
//! range and 6 % beyond. This is MVSNet's `colmap2mvsnet.py` rule
//! (`0.75 · z_1%`, `1.25 · z_99%`, i.e. `m = 0.25`) with a narrower default:
//! sparse points cover the visible surface only partly (on the Middlebury
//! temple their 1–99 % range is 30–60 % of the object's depth extent), and
//! `m = 0.1` covers the object (98.2–100 % of the camera-facing points of its
//! visual hull fall inside each view's range as the loader extends it; 100 %
//! with `m = 0.15`) while keeping the ranges 0.9–1.4 times as long as the
//! ground truth's, made from the bounding box. A view with no point
//! in front of it has no range and is skipped (named in
//! [`ImportedScene::skipped`]).
//!
//! **pair.txt** ([`rank_views`]): `score(i, j) = Σ_p G(θ_ij(p))` over the
//! points seen by both views, with `G` the piecewise Gaussian of the
//! triangulation angle (θ₀ = 5°, σ₁ = 1, σ₂ = 10; [`crate::data::views::angle_score`],
//! as MVSNet's `colmap2mvsnet.py`); per view the others by descending score,
//! ties by lower id, only positive scores, at most `max_sources` (10)
//! ([`crate::data::views::pair_from_scores`]).

use crate::data::views::{angle_score, pair_from_scores};
use crate::error::{MvsError, Result};
use crate::io::cam::{write_cam, CamFile, DepthLine};
use crate::io::pair::{write_pair, PairFile};
use nalgebra::{Matrix3, Matrix4, Vector3};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// How a view's depth range is derived from the depths of the points it sees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthRule {
    /// Lower and upper percentile, in percent (0 ≤ lo < hi ≤ 100). Default (1, 99).
    pub percentiles: (f64, f64),
    /// Multiplicative widening `m`: `[p_lo·(1 − m), p_hi·(1 + m)]` (0 ≤ m < 1). Default 0.1.
    pub margin: f64,
    /// `L`, the number of intervals in the depth line (the loader's hypothesis count). Default 192.
    pub num_depth: usize,
}

impl Default for DepthRule {
    fn default() -> Self {
        DepthRule {
            percentiles: (1.0, 99.0),
            margin: 0.1,
            num_depth: 192,
        }
    }
}

impl DepthRule {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        let (lo, hi) = self.percentiles;
        if !(lo >= 0.0 && lo < hi && hi <= 100.0) {
            return Err(MvsError::invalid(
                "depth_percentiles",
                format!("need 0 <= lo < hi <= 100 (percent), got {lo}, {hi}"),
            ));
        }
        if !(self.margin >= 0.0 && self.margin < 1.0) {
            return Err(MvsError::invalid(
                "depth_margin",
                format!("need a fraction 0 <= m < 1, got {}", self.margin),
            ));
        }
        if self.num_depth < 2 {
            return Err(MvsError::invalid(
                "num_depth",
                format!("need at least 2 intervals, got {}", self.num_depth),
            ));
        }
        Ok(())
    }

    /// The depth line for a view seeing points at `depths`, or `None` when
    /// none is in front of the camera (or the range is empty: one depth and `m = 0`).
    pub fn depth_line(&self, depths: &[f64]) -> Option<DepthLine> {
        let mut z: Vec<f64> = depths
            .iter()
            .copied()
            .filter(|z| *z > 0.0 && z.is_finite())
            .collect();
        if z.is_empty() {
            return None;
        }
        z.sort_by(f64::total_cmp);
        let lo = percentile(&z, self.percentiles.0);
        let hi = percentile(&z, self.percentiles.1);
        let depth_min = lo * (1.0 - self.margin);
        let depth_max = hi * (1.0 + self.margin);
        if depth_max.partial_cmp(&depth_min) != Some(std::cmp::Ordering::Greater) {
            return None;
        }
        Some(range_line(depth_min, depth_max, self.num_depth))
    }
}

/// `depth_min (max − min)/num num max`: the 4-value depth line of a range.
pub fn range_line(depth_min: f64, depth_max: f64, num_depth: usize) -> DepthLine {
    DepthLine {
        depth_min,
        interval: (depth_max - depth_min) / num_depth as f64,
        num: Some(num_depth as f64),
        depth_max: Some(depth_max),
    }
}

/// The `p`-th percentile (percent) of sorted `z`, interpolating linearly
/// between the order statistics at `p/100 · (n − 1)` (NumPy's default).
pub fn percentile(z: &[f64], p: f64) -> f64 {
    let pos = p / 100.0 * (z.len() - 1) as f64;
    let i = pos.floor() as usize;
    let j = (i + 1).min(z.len() - 1);
    z[i] + (z[j] - z[i]) * (pos - i as f64)
}

/// Where a view's image comes from and how it is written.
#[derive(Debug, Clone, PartialEq)]
pub enum ImageSource {
    /// Copied byte for byte (PNG / JPEG of the right size).
    Copy(PathBuf),
    /// Decoded, undistorted with this COLMAP camera, written as PNG.
    Undistort(PathBuf, super::colmap::Camera),
    /// Decoded and re-encoded as PNG (other formats).
    Convert(PathBuf),
}

impl ImageSource {
    /// The input image file.
    pub fn path(&self) -> &Path {
        match self {
            ImageSource::Copy(p) | ImageSource::Undistort(p, _) | ImageSource::Convert(p) => p,
        }
    }
}

/// One view of an imported scene.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneView {
    /// The source image name (COLMAP `NAME`, Middlebury file name).
    pub name: String,
    pub image: ImageSource,
    /// World → camera `[R t; 0 0 0 1]`.
    pub extrinsic: Matrix4<f64>,
    /// `K` of the written image, MVSNet convention (top-left pixel centre at (0, 0)).
    pub intrinsic: Matrix3<f64>,
    pub depth: DepthLine,
}

impl SceneView {
    /// The camera centre `−Rᵀ t`.
    pub fn center(&self) -> Vector3<f64> {
        let r = self.extrinsic.fixed_view::<3, 3>(0, 0);
        let t = self.extrinsic.fixed_view::<3, 1>(0, 3);
        -(r.transpose() * t)
    }
}

/// A scene ready to be written: views `0 … n−1`, their pair file and the
/// input views left out (name, reason).
#[derive(Debug, Clone, PartialEq)]
pub struct ImportedScene {
    pub views: Vec<SceneView>,
    pub pair: PairFile,
    pub skipped: Vec<(String, String)>,
}

/// Ranks the views for `pair.txt` from points and the views that see each
/// (indices into `centers`; repeated indices count once).
pub fn rank_views(
    centers: &[Vector3<f64>],
    points: &[(Vector3<f64>, Vec<usize>)],
    max_sources: usize,
) -> PairFile {
    let n = centers.len();
    let mut score = vec![0.0f64; n * n];
    let mut seen = Vec::new();
    for (p, views) in points {
        seen.clear();
        seen.extend(views.iter().copied().filter(|&v| v < n));
        seen.sort_unstable();
        seen.dedup();
        for (a, &i) in seen.iter().enumerate() {
            for &j in &seen[a + 1..] {
                let (ri, rj) = (centers[i] - p, centers[j] - p);
                let denom = ri.norm() * rj.norm();
                if denom == 0.0 {
                    continue;
                }
                let cos = (ri.dot(&rj) / denom).clamp(-1.0, 1.0);
                let s = angle_score(cos.acos().to_degrees());
                score[i * n + j] += s;
                score[j * n + i] += s;
            }
        }
    }
    pair_from_scores(&score, n, max_sources, false)
}

/// The size of an image file from its header.
pub fn image_size(path: &Path) -> Result<(usize, usize)> {
    let (w, h) = image::image_dimensions(path).map_err(|e| MvsError::Image {
        path: path.to_path_buf(),
        message: format!("cannot read the image size: {e}"),
    })?;
    Ok((w as usize, h as usize))
}

/// Writes the scene in the MVSNet test layout under `out` (created), calling
/// `tick` after each view's image.
pub fn write_scene(out: &Path, scene: &ImportedScene, tick: &dyn Fn()) -> Result<()> {
    let mut names = String::from("# id source_name\n");
    for (id, view) in scene.views.iter().enumerate() {
        let base = out.join("images").join(format!("{id:08}"));
        match &view.image {
            ImageSource::Copy(src) => {
                let ext = src
                    .extension()
                    .and_then(|e| e.to_str())
                    .map(str::to_ascii_lowercase)
                    .unwrap_or_default();
                let bytes = crate::io::read_bytes(src)?;
                crate::io::write_atomic(&base.with_extension(ext), &bytes)?;
            }
            ImageSource::Undistort(src, camera) => {
                let (h, w, rgb) = crate::io::image::read_rgb8(src)?;
                if (w, h) != (camera.width, camera.height) {
                    return Err(MvsError::dataset(
                        src,
                        format!(
                            "the image is {w} x {h}, camera {} says {} x {}",
                            camera.id, camera.width, camera.height
                        ),
                    ));
                }
                let undistorted = camera.undistort_rgb8(&rgb)?;
                crate::io::image::write_rgb8(&base.with_extension("png"), h, w, &undistorted)?;
            }
            ImageSource::Convert(src) => {
                let (h, w, rgb) = crate::io::image::read_rgb8(src)?;
                crate::io::image::write_rgb8(&base.with_extension("png"), h, w, &rgb)?;
            }
        }
        write_cam(
            &out.join("cams").join(format!("{id:08}_cam.txt")),
            &CamFile {
                extrinsic: view.extrinsic,
                intrinsic: view.intrinsic,
                depth: Some(view.depth),
            },
        )?;
        let _ = writeln!(names, "{id:08} {}", view.name);
        tick();
    }
    write_pair(&out.join("pair.txt"), &scene.pair)?;
    crate::io::write_atomic(&out.join("views.txt"), names.as_bytes())
}

/// How an input image is carried over: copied when it is a PNG or JPEG and
/// needs no undistortion, else decoded (and undistorted) and written as PNG.
pub fn image_source(path: PathBuf, undistort: Option<super::colmap::Camera>) -> ImageSource {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match (undistort, ext.as_deref()) {
        (Some(camera), _) => ImageSource::Undistort(path, camera),
        (None, Some("png" | "jpg" | "jpeg")) => ImageSource::Copy(path),
        (None, _) => ImageSource::Convert(path),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_interpolate_like_numpy() {
        let z = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(percentile(&z, 0.0), 1.0);
        assert_eq!(percentile(&z, 100.0), 5.0);
        assert_eq!(percentile(&z, 50.0), 3.0);
        assert!((percentile(&z, 10.0) - 1.4).abs() < 1e-12);
    }

    #[test]
    fn depth_rule_widens_and_spans_num_intervals() {
        let rule = DepthRule {
            percentiles: (0.0, 100.0),
            margin: 0.1,
            num_depth: 192,
        };
        let d = rule.depth_line(&[2.0, 3.0, -1.0, 4.0]).unwrap();
        assert!((d.depth_min - 1.8).abs() < 1e-12);
        assert!((d.depth_max.unwrap() - 4.4).abs() < 1e-12);
        assert!((d.depth_min + 192.0 * d.interval - 4.4).abs() < 1e-12);
        assert_eq!(rule.depth_line(&[]), None);
        assert_eq!(rule.depth_line(&[-1.0, -2.0]), None);
        let one = rule.depth_line(&[3.0]).unwrap();
        assert!((one.depth_min - 2.7).abs() < 1e-12);
        assert_eq!(
            DepthRule {
                margin: 0.0,
                ..rule
            }
            .depth_line(&[3.0]),
            None
        );
        assert!(DepthRule {
            margin: 1.0,
            ..rule
        }
        .validate()
        .is_err());
        assert!(DepthRule {
            percentiles: (50.0, 5.0),
            ..rule
        }
        .validate()
        .is_err());
    }

    #[test]
    fn ranking_prefers_the_five_degree_baseline() {
        // Point at the origin, cameras on a circle at 5, 20 and 0.5 degrees from view 0.
        let at = |deg: f64| {
            let a = deg.to_radians();
            Vector3::new(10.0 * a.sin(), 0.0, -10.0 * a.cos())
        };
        let centers = vec![
            at(0.0),
            at(5.0),
            at(20.0),
            at(0.5),
            Vector3::new(0.0, 50.0, 0.0),
        ];
        let points = vec![(Vector3::zeros(), vec![0, 1, 2, 3, 3])];
        let pair = rank_views(&centers, &points, 10);
        assert_eq!(pair.entries[0].source_ids(), vec![1, 2, 3]);
        assert!(pair.entries[4].sources.is_empty()); // sees nothing shared
        let pair = rank_views(&centers, &points, 1);
        assert_eq!(pair.entries[0].source_ids(), vec![1]);
    }
}
