//! Silhouette scores for scenes with object masks (Middlebury):
//!
//! * precision: the share of points that project inside the silhouette in
//!   every view (a point behind a camera or outside an image counts as outside);
//! * completeness: the share of silhouette pixels that the projected cloud
//!   covers, each point covering the pixel it falls in (nearest pixel centre)
//!   and its neighbours up to `radius` pixels (a `(2r+1)²` square), over all views.
//!
//! Per view the inside share and the coverage are reported too.

use crate::error::{MvsError, Result};
use crate::io::cam::read_cam;
use crate::io::image::read_gray;
use crate::io::pair::read_pair;
use nalgebra::{Matrix3, Matrix4, Vector4};
use rayon::prelude::*;
use serde_json::{json, Value};
use std::path::Path;

/// One view: camera at the mask's resolution and the silhouette (row-major).
pub struct SilhouetteView {
    pub id: usize,
    pub k: Matrix3<f64>,
    pub e: Matrix4<f64>,
    pub height: usize,
    pub width: usize,
    pub inside: Vec<bool>,
}

/// Per-view numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewSilhouette {
    pub id: usize,
    /// Share of points inside this view's silhouette.
    pub inside: f64,
    /// Covered silhouette pixels / silhouette pixels.
    pub coverage: f64,
    pub silhouette_pixels: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SilhouetteScores {
    pub points: usize,
    /// Share of points inside every silhouette.
    pub precision: f64,
    /// Covered / all silhouette pixels over all views.
    pub completeness: f64,
    pub radius: usize,
    pub views: Vec<ViewSilhouette>,
}

impl SilhouetteScores {
    pub fn json(&self) -> Value {
        json!({
            "points": self.points,
            "precision": self.precision,
            "completeness": self.completeness,
            "radius_px": self.radius,
            "views": self.views.iter().map(|v| json!({
                "id": v.id, "inside": v.inside, "coverage": v.coverage,
                "silhouette_pixels": v.silhouette_pixels,
            })).collect::<Vec<_>>(),
        })
    }
}

/// The pixel `(x, y)` that world point `p` falls in (pixel centres at
/// integers), if it is in front of the camera and inside the image.
#[inline]
pub fn project_pixel(
    k: &Matrix3<f64>,
    e: &Matrix4<f64>,
    height: usize,
    width: usize,
    p: [f32; 3],
) -> Option<(usize, usize, f64)> {
    let c = e * Vector4::new(p[0] as f64, p[1] as f64, p[2] as f64, 1.0);
    if c.z.is_nan() || c.z <= 0.0 {
        return None;
    }
    let q = k * c.xyz();
    let (u, v) = ((q.x / q.z + 0.5).floor(), (q.y / q.z + 0.5).floor());
    if u >= 0.0 && v >= 0.0 && u < width as f64 && v < height as f64 {
        Some((u as usize, v as usize, c.z))
    } else {
        None
    }
}

/// `mask` (`h × w`) grown by the `(2r + 1)²` square: a pixel is set when a
/// set pixel lies within `r` of it on both axes. Separable (rows, then
/// columns) with running counts, so O(pixels) whatever `r` (painting each
/// point's square cost `(2r + 1)²` per point, and a huge `r` wrapped).
pub fn dilate(mask: &mut [bool], h: usize, w: usize, r: usize) {
    if r == 0 || h == 0 || w == 0 {
        return;
    }
    let mut line = vec![false; h.max(w)];
    let mut sums = vec![0usize; h.max(w) + 1];
    let mut grow = |src: &mut dyn FnMut(usize) -> bool, n: usize, out: &mut [bool]| {
        for i in 0..n {
            sums[i + 1] = sums[i] + usize::from(src(i));
        }
        for (i, o) in out.iter_mut().enumerate().take(n) {
            let hi = i.saturating_add(r).min(n - 1) + 1;
            *o = sums[hi] > sums[i.saturating_sub(r)];
        }
    };
    for y in 0..h {
        let row = &mask[y * w..(y + 1) * w];
        grow(&mut |x| row[x], w, &mut line);
        mask[y * w..(y + 1) * w].copy_from_slice(&line[..w]);
    }
    for x in 0..w {
        grow(&mut |y| mask[y * w + x], h, &mut line);
        for y in 0..h {
            mask[y * w + x] = line[y];
        }
    }
}

/// Scores `points` against `views` (module docs).
pub fn silhouette_scores(
    points: &[[f32; 3]],
    views: &[SilhouetteView],
    radius: usize,
) -> Result<SilhouetteScores> {
    if views.is_empty() || points.is_empty() {
        return Err(MvsError::invalid(
            "silhouette",
            format!(
                "need points and views, got {} points and {} views",
                points.len(),
                views.len()
            ),
        ));
    }
    let mut all_inside = vec![true; points.len()];
    let mut per_view = Vec::with_capacity(views.len());
    let (mut covered_total, mut sil_total) = (0usize, 0usize);
    for v in views {
        if v.inside.len() != v.height * v.width {
            return Err(MvsError::invalid(
                "silhouette",
                format!("view {}: mask size mismatch", v.id),
            ));
        }
        let hits: Vec<Option<(usize, usize)>> = points
            .par_iter()
            .map(|&p| project_pixel(&v.k, &v.e, v.height, v.width, p).map(|(x, y, _)| (x, y)))
            .collect();
        let mut covered = vec![false; v.height * v.width];
        let mut inside_count = 0usize;
        for (i, hit) in hits.iter().enumerate() {
            let inside = hit.is_some_and(|(x, y)| v.inside[y * v.width + x]);
            inside_count += usize::from(inside);
            all_inside[i] &= inside;
            if let Some((x, y)) = *hit {
                covered[y * v.width + x] = true;
            }
        }
        dilate(&mut covered, v.height, v.width, radius);
        let sil = v.inside.iter().filter(|&&b| b).count();
        let cov = v
            .inside
            .iter()
            .zip(&covered)
            .filter(|(&s, &c)| s && c)
            .count();
        covered_total += cov;
        sil_total += sil;
        per_view.push(ViewSilhouette {
            id: v.id,
            inside: inside_count as f64 / points.len() as f64,
            coverage: if sil == 0 {
                f64::NAN
            } else {
                cov as f64 / sil as f64
            },
            silhouette_pixels: sil,
        });
    }
    Ok(SilhouetteScores {
        points: points.len(),
        precision: all_inside.iter().filter(|&&b| b).count() as f64 / points.len() as f64,
        completeness: if sil_total == 0 {
            f64::NAN
        } else {
            covered_total as f64 / sil_total as f64
        },
        radius,
        views: per_view,
    })
}

/// The views of `scene`'s `pair.txt` with their silhouettes
/// `mask_dir/{id:08}.png` (> 127 = object) and cameras `scene/cams/` (K at
/// the mask's resolution), for [`silhouette_scores`].
pub fn silhouette_views(scene: &Path, mask_dir: &Path) -> Result<Vec<SilhouetteView>> {
    let mut views = Vec::new();
    let ids = read_pair(&scene.join("pair.txt"))?.reference_ids();
    for id in ids {
        let mask = read_gray(&mask_dir.join(format!("{id:08}.png")))?;
        let cam = read_cam(&scene.join("cams").join(format!("{id:08}_cam.txt")))?;
        views.push(SilhouetteView {
            id,
            k: cam.intrinsic,
            e: cam.extrinsic,
            height: mask.height,
            width: mask.width,
            inside: mask.data.iter().map(|&v| v > 127).collect(),
        });
    }
    Ok(views)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dilation_matches_the_naive_squares() {
        let (h, w) = (7, 11);
        let mut mask = vec![false; h * w];
        for j in [0, 15, 40, 76] {
            mask[j] = true;
        }
        for r in [0, 1, 2, 5, usize::MAX] {
            let mut naive = vec![false; h * w];
            for (j, _) in mask.iter().enumerate().filter(|m| *m.1) {
                let (y, x) = (j / w, j % w);
                for (k, n) in naive.iter_mut().enumerate() {
                    let (yy, xx) = (k / w, k % w);
                    *n |= yy.abs_diff(y) <= r && xx.abs_diff(x) <= r;
                }
            }
            let mut fast = mask.clone();
            dilate(&mut fast, h, w, r);
            assert_eq!(fast, naive, "r = {r}");
        }
    }

    #[test]
    fn hand_made_silhouettes() {
        // Camera at the origin looking down +z, f = 10, centre (2, 2), 5 x 5 image.
        let k = Matrix3::new(10.0, 0.0, 2.0, 0.0, 10.0, 2.0, 0.0, 0.0, 1.0);
        let e = Matrix4::identity();
        // Silhouette: the 3 x 3 centre block.
        let inside: Vec<bool> = (0..25)
            .map(|i| (1..4).contains(&(i % 5)) && (1..4).contains(&(i / 5)))
            .collect();
        let view = SilhouetteView {
            id: 0,
            k,
            e,
            height: 5,
            width: 5,
            inside,
        };
        // (2,2) centre, (1,1) corner of the block, (0,0) outside, one behind the camera.
        let pts = [
            [0.0, 0.0, 10.0],
            [-0.1, -0.1, 1.0],
            [-0.2, -0.2, 1.0],
            [0.0, 0.0, -5.0],
        ];
        let s = silhouette_scores(&pts, &[view], 0).unwrap();
        assert_eq!(s.precision, 0.5);
        // Covered block pixels: (2,2) and (1,1) of 9.
        assert!((s.completeness - 2.0 / 9.0).abs() < 1e-12);
        let view = SilhouetteView {
            id: 0,
            k,
            e,
            height: 5,
            width: 5,
            inside: vec![true; 25],
        };
        let s = silhouette_scores(&pts[..1], &[view], 1).unwrap();
        assert!((s.completeness - 9.0 / 25.0).abs() < 1e-12);
    }
}
